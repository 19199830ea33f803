"""ROS 2 adapters: the controller as the node ``auvctl_controller``, the project's plant as
the lock-step node ``auvctl_plant`` (``auvctl ros control``, ``auvctl ros sim``).

The nodes convert messages and frames (`auvctl.ros.frames`) and call the same controller,
plant and simulation loop that ``auvctl simulate`` uses. rclpy is imported only by the node
modules, so the rest of auvctl never needs it; `require_rclpy` turns its absence into one
message (exit code 2).
"""

from __future__ import annotations

from auvctl.errors import AuvctlError

INSTALL_HINT = (
    "the ROS 2 commands need rclpy and the standard messages: pip install 'auvctl[ros]' "
    "(PyPI wheels ros-rclpy[fastrtps], ros-nav-msgs, ros-geometry-msgs, ros-rosgraph-msgs, "
    "ros-diagnostic-msgs, ros-visualization-msgs), or source a ROS 2 installation (its "
    "rclpy) before running auvctl"
)


class RosUnavailable(AuvctlError):
    """rclpy or a message package cannot be imported."""


def require_rclpy() -> None:
    """Import rclpy and the message packages the nodes use, or raise `RosUnavailable`."""
    try:
        import diagnostic_msgs.msg  # noqa: F401
        import geometry_msgs.msg  # noqa: F401
        import nav_msgs.msg  # noqa: F401
        import rclpy  # noqa: F401
        import rosgraph_msgs.msg  # noqa: F401
        import visualization_msgs.msg  # noqa: F401
    except ImportError as exc:
        raise RosUnavailable(f"{INSTALL_HINT} ({exc})") from None

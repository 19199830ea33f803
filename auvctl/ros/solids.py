"""An obstacle as a marker's solid on the wire (no message package): where it is and how
big, the geometry and the colours of `auvctl.ros.markers.marker_of_obstacle`, shared with
the MCAP export (`auvctl.export`), which builds its messages without ROS."""

from __future__ import annotations

import math

import numpy as np

from auvctl.kinematics import Array
from auvctl.obstacles import Obstacle
from auvctl.ros import frames as fr

#: an obstacle's colour (grey), as RGBA
OBSTACLE_COLOR = (0.5, 0.5, 0.5, 1.0)
#: the height (m) an inflated cylinder of every depth is drawn with (a display needs one)
UNBOUNDED_HEIGHT = 1000.0
#: the inflated obstacles' colour (orange, translucent) and their namespace's prefix
INFLATED_COLOR = (1.0, 0.5, 0.0, 0.4)
INFLATED_NS = "inflated/"


def solid_of_obstacle(o: Obstacle, t: float, frames: fr.Frames, grow: float = 0.0,
                      unbounded_height: float = math.inf) -> tuple[Array, Array]:
    """``o`` at time ``t`` (s, on ``o``'s clock) as a SPHERE or CYLINDER marker's
    ``pose.position`` (3,) in the wire's world frame and ``scale`` (3,), m, grown by
    ``grow`` m (radius, and a cylinder's span at both ends, as the QPs' rows grow it); a
    cylinder of every depth is ``unbounded_height`` m tall, centred at depth 0."""
    c = o.center_at(t)
    d = 2.0 * (o.radius + grow)
    scale = np.array([d, d, d])
    if o.shape == "cylinder":
        z = o.z_range + t * o.velocity[2]
        if np.all(np.isfinite(z)):
            c[2], scale[2] = 0.5 * (z[0] + z[1]), float(z[1] - z[0]) + 2.0 * grow
        else:
            c[2], scale[2] = 0.0, unbounded_height
    return fr.position_to_wire(c, frames), scale

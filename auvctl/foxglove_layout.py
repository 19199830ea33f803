"""A Foxglove layout for an auvctl run (docs/foxglove.md).

`foxglove_layout` gives the layout with which an auvctl run opens in Foxglove: an MCAP file
of ``auvctl export`` or the live view of ``auvctl simulate --live``, which carry the same
channels (docs/ros.md#export). It has

- a 3D panel: the world frame fixed, the camera following the body frame's position (the
  view keeps the world's orientation), with the true pose ``/odometry``, the estimate
  ``/estimate``, the MPC's predicted path ``/predicted_path``, the reference ``/reference``
  (``y^d``), the governor's reachable reference ``/reachable`` (``r``), the obstacles
  ``/obstacles`` and ``/obstacles/inflated``, and a grid in the world's x-y plane;
- plots against the message time: the position error ``/error.data[0..2]`` (m, NED) and the
  attitude error ``/error.data[3..5]`` (rad), the force and the torque of ``/wrench`` (N,
  N m, body frame) and the thruster forces ``/thrust.data[:]`` (N, one series per
  thruster);
- a diagnostics summary of ``/diagnostics`` (the status of each QP).

The panels' configs come from the Foxglove SDK's layout model (``foxglove.layouts``): its
config keys are the app's. The SDK writes a layout as a tree of splits in its own format
(the input of its notebook and embedded viewer); `app_layout` turns that tree into the
format of the app's *Layouts → Import from file…* (also Lichtblick's): the panels' configs
by panel id and a binary split tree of the ids.

The frame ids are those of the convention, `auvctl.ros.frames.FRAME_IDS`. The shipped files
docs/foxglove/auvctl-ned.json and docs/foxglove/auvctl-enu.json are this function's output;
``python -m auvctl.foxglove_layout DIR`` writes them again.
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path
from typing import Any

from auvctl.ros.frames import FRAME_IDS, FRAMES

#: the axes' names of the body frame in each convention (FRD or REP-103's FLU)
_BODY_AXES = {"ned": ("forward", "right", "down"), "enu": ("forward", "left", "up")}
#: the app's panel type of each SDK panel type this layout uses
_APP_PANEL_TYPES = {"ThreeDee": "3D", "Plot": "Plot", "DiagnosticsSummary": "DiagnosticSummary"}


def _timed_plot(fl: Any, title: str, series: list[tuple[str, str]], y_label: str,
                array_expansion: str | None = None) -> Any:
    """A plot of message fields against the message time (the log time of an MCAP file,
    which is the simulated time ``t_k``).

    Parameters
    ----------
    fl : module
        ``foxglove.layouts``.
    title : str
        The panel's title.
    series : list of (str, str)
        ``(message path, legend label)`` of each series.
    y_label : str
        The y-axis label (with the unit).
    array_expansion : {"byIndex"}, optional
        For a path that is an array slice: ``"byIndex"`` plots one series per element.
    """
    # enabled: the app's plot draws a series only when it says so
    paths = [fl.PlotSeries(value=value, label=label, enabled=True,
                           timestamp_method="receiveTime", array_expansion=array_expansion)
             for value, label in series]
    return fl.PlotPanel(title=title, config=fl.PlotConfig(
        paths=paths, x_axis_val="timestamp", is_synced=True, show_legend=True,
        legend_display="floating", y_axis_label=y_label, x_axis_label="t (s)"))


def _scene(fl: Any, world: str, body: str) -> Any:
    """The 3D panel: the world frame fixed, the camera following the body frame."""
    topics = {
        # the body frame's axes (from /tf) show the attitude; the arrows compare the poses
        "/odometry": fl.BaseRendererPoseTopicSettings(
            visible=True, type="arrow", color="#3498db"),
        "/estimate": fl.BaseRendererPoseTopicSettings(
            visible=True, type="arrow", color="#9b59b6"),
        "/predicted_path": fl.BaseRendererPosesTopicSettings(
            visible=True, type="line", line_width=0.05, gradient=("#2ecc71", "#27ae6040")),
        "/reference": fl.BaseRendererPoseTopicSettings(
            visible=True, type="arrow", color="#e74c3c"),
        "/reachable": fl.BaseRendererPoseTopicSettings(
            visible=True, type="arrow", color="#f39c12"),
        "/obstacles": fl.BaseRendererRosMarkerTopicSettings(visible=True),
        "/obstacles/inflated": fl.BaseRendererRosMarkerTopicSettings(visible=True),
    }
    grid = fl.BaseRendererGridLayerSettings(
        visible=True, instance_id="grid", label="Grid (world x-y plane)", frame_id=world,
        size=40.0, divisions=40, line_width=1.0, color="#248eff40")
    return fl.ThreeDeePanel(title="Vehicle", config=fl.ThreeDeeConfig(
        fixed_frame=world, follow_tf=body, follow_mode="follow-position",
        camera_state=fl.ThreeDeeCameraState(distance=25.0, perspective=True),
        topics=topics, layers={"grid": grid},
        transforms={world: fl.BaseRendererLayerSettingsTransform(visible=True),
                    body: fl.BaseRendererLayerSettingsTransform(visible=True)}))


def _panel_id(kind: str, title: str) -> str:
    """The panel's id in the app: its type and a name from its title (lower case, words
    joined by ``-``, without a part in parentheses), e.g. ``Plot!position-error``. Fixed
    names (the app makes random ones) keep the files the same from one run to the next."""
    name = re.sub(r"\s*\([^)]*\)", "", title).strip().lower().replace(" ", "-")
    return f"{kind}!{name}"


def _app_panel(panel: dict[str, Any], config_by_id: dict[str, Any]) -> str:
    """Enter an SDK panel into ``config_by_id`` (its config with its title) and give its id."""
    kind = _APP_PANEL_TYPES[panel["panelType"]]
    title = panel["title"]
    panel_id = _panel_id(kind, title)
    if panel_id in config_by_id:
        raise ValueError(f"two panels have the id {panel_id!r}")
    config = dict(panel.get("config", {}))
    if kind == "3D" and "transforms" in config:
        # the app keys a frame's settings by "frame:<frame id>" (the SDK by the bare id)
        config["transforms"] = {f"frame:{frame}": settings
                                for frame, settings in config["transforms"].items()}
    config["foxglovePanelTitle"] = title
    config_by_id[panel_id] = config
    return panel_id


def _mosaic(content: dict[str, Any], config_by_id: dict[str, Any]) -> str | dict[str, Any]:
    """The app's split tree of an SDK content node (a panel or a split).

    A split of n items becomes nested splits of two: the first item against a split of the
    rest, its ``splitPercentage`` the first item's share of the proportions (in %).
    """
    if content["type"] == "panel":
        return _app_panel(content, config_by_id)
    if content["type"] != "split":
        raise ValueError(f"no conversion for a {content['type']!r} container")
    items = content["items"]
    if not items:
        raise ValueError("a split without items")
    first = _mosaic(items[0]["content"], config_by_id)
    if len(items) == 1:
        return first
    rest = {"type": "split", "direction": content["direction"], "items": items[1:]}
    total = sum(item["proportion"] for item in items)
    return {"direction": content["direction"], "first": first,
            "second": _mosaic(rest, config_by_id),
            "splitPercentage": 100 * items[0]["proportion"] / total}


def app_layout(sdk_layout: dict[str, Any]) -> dict[str, Any]:
    """The app's layout (*Layouts → Import from file…*) of a layout in the SDK's format.

    Parameters
    ----------
    sdk_layout : dict
        The parsed ``to_json()`` of a ``foxglove.layouts.Layout`` whose content is panels
        (3D, Plot, Diagnostics Summary, each with a title) in splits.

    Returns
    -------
    dict
        ``configById`` (each panel's config by its id ``TYPE!name``, its title in
        ``foxglovePanelTitle``), ``globalVariables``, ``userNodes``, ``playbackConfig`` and
        ``layout``, the split tree: a panel id or ``{"direction", "first", "second",
        "splitPercentage"}``.

    Raises
    ------
    ValueError
        If the content holds tabs or stacks, an empty split, or two panels with one id.
    KeyError
        If a panel is of another type or has no title.
    """
    config_by_id: dict[str, Any] = {}
    mosaic = _mosaic(sdk_layout["content"], config_by_id)
    return {"configById": config_by_id,
            "globalVariables": sdk_layout.get("variables", {}),
            "userNodes": sdk_layout.get("userScripts", {}),  # the same {name, sourceCode}
            "playbackConfig": {"speed": 1}, "layout": mosaic}


def foxglove_layout(frames: str = "ned") -> str:
    """The Foxglove layout of an auvctl run, as JSON text.

    Parameters
    ----------
    frames : {"ned", "enu"}
        The run's frame convention (``auvctl export --frames``): the frame ids of the 3D panel
        and the names of the body axes in the wrench plots. The error plots are in NED in
        both (``/error`` does not depend on the convention).

    Returns
    -------
    str
        The layout in the Foxglove app's format (`app_layout`), indented by two spaces,
        without a final newline.

    Raises
    ------
    ValueError
        If ``frames`` is neither ``"ned"`` nor ``"enu"``.
    ImportError
        If the Foxglove SDK (the ``foxglove-sdk`` package) is not installed.
    """
    if frames not in FRAMES:
        raise ValueError(f"frames must be one of {FRAMES}, not {frames!r}")
    import foxglove.layouts as fl  # optional and heavy: only when a layout is asked for

    world, body = FRAME_IDS[frames]
    axes = list(zip("xyz", _BODY_AXES[frames], strict=True))
    force = [(f"/wrench.wrench.force.{a}", f"{a} ({name})") for a, name in axes]
    torque = [(f"/wrench.wrench.torque.{a}", f"{a} ({name})") for a, name in axes]
    errors = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(content=_timed_plot(fl, "Position error (NED)", [
            ("/error.data[0]", "x (north)"), ("/error.data[1]", "y (east)"),
            ("/error.data[2]", "z (down)")], "eta - y^d (m)")),
        fl.SplitItem(content=_timed_plot(fl, "Attitude error", [
            ("/error.data[3]", "roll"), ("/error.data[4]", "pitch"),
            ("/error.data[5]", "yaw")], "eta - y^d (rad)")),
        fl.SplitItem(content=fl.DiagnosticsSummaryPanel(
            title="QP status", config=fl.DiagnosticsSummaryConfig(
                topic_to_render="/diagnostics", min_level=0, pinned_ids=[],
                hardware_id_filter="", sort_by_level=True))),
    ])
    # one series per thruster, labelled by its index (a plain slice would be one series)
    thrust = _timed_plot(fl, "Thruster forces", [("/thrust.data[:]", "F")], "F (N)",
                         array_expansion="byIndex")
    inputs = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(content=_timed_plot(fl, f"Force ({body})", force, "tau force (N)")),
        fl.SplitItem(content=_timed_plot(fl, f"Torque ({body})", torque, "tau torque (N m)")),
        fl.SplitItem(content=thrust),
    ])
    layout = fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=2, content=_scene(fl, world, body)),
        fl.SplitItem(proportion=1, content=errors),
        fl.SplitItem(proportion=1, content=inputs),
    ]))
    # indented, a change to the layout reads as a diff
    return json.dumps(app_layout(json.loads(layout.to_json())), indent=2)


def write_layouts(directory: str | Path) -> list[Path]:
    """Write ``auvctl-ned.json`` and ``auvctl-enu.json`` (the layouts, newline at the end).

    Parameters
    ----------
    directory : str or Path
        Where to write them (docs/foxglove in the repository); made if missing.

    Returns
    -------
    list of Path
        The files written.
    """
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for frames in FRAMES:
        path = out / f"auvctl-{frames}.json"
        path.write_text(foxglove_layout(frames) + "\n", encoding="utf-8")
        written.append(path)
    return written


if __name__ == "__main__":  # python -m auvctl.foxglove_layout docs/foxglove
    for written_path in write_layouts(sys.argv[1] if len(sys.argv) > 1 else "docs/foxglove"):
        print(written_path)

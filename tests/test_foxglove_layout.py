"""The Foxglove layout (auvctl.foxglove_layout, docs/foxglove.md): the shipped files are the
function's output in the Foxglove app's layout format, and the layout names only the run's
channels and the convention's frame ids."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import pytest
from cli_helpers import fresh_python

from auvctl.ros.frames import FRAME_IDS

ROOT = Path(__file__).resolve().parent.parent

#: the channels of an exported or live run (docs/ros.md#export), written out here
CHANNELS = {
    "/clock", "/odometry", "/estimate", "/measurement", "/tf", "/reference", "/reachable",
    "/predicted_path", "/wrench", "/thrust", "/obstacles", "/obstacles/inflated",
    "/diagnostics", "/error",
}
#: what the 3D panel shows
SCENE_TOPICS = {"/odometry", "/predicted_path", "/reference", "/reachable", "/obstacles",
                "/obstacles/inflated"}
#: keys whose value is a frame id
FRAME_KEYS = ("fixedFrame", "followTf", "frameId")
#: the app's panel types (the id's part before "!") that the layout may use
PANEL_TYPES = {"3D", "Plot", "DiagnosticSummary"}


def _sdk() -> None:
    pytest.importorskip("foxglove.layouts", reason="the Foxglove SDK: pip install foxglove-sdk")


def _layout(frames: str) -> dict[str, Any]:
    _sdk()
    from auvctl.foxglove_layout import foxglove_layout

    return json.loads(foxglove_layout(frames))


def _walk(node: Any):
    """Every dict inside ``node`` (itself included)."""
    if isinstance(node, dict):
        yield node
        for value in node.values():
            yield from _walk(value)
    elif isinstance(node, list):
        for value in node:
            yield from _walk(value)


def _leaves(mosaic: Any) -> list[str]:
    """The panel ids of a split tree, first to last."""
    if isinstance(mosaic, str):
        return [mosaic]
    return _leaves(mosaic["first"]) + _leaves(mosaic["second"])


def _splits(mosaic: Any):
    """Every split node of a split tree."""
    if isinstance(mosaic, dict):
        yield mosaic
        yield from _splits(mosaic["first"])
        yield from _splits(mosaic["second"])


def _panels(layout: dict[str, Any]) -> dict[str, tuple[str, dict[str, Any]]]:
    """``title: (panel type, config)`` of each panel."""
    panels = {config["foxglovePanelTitle"]: (panel_id.split("!")[0], config)
              for panel_id, config in layout["configById"].items()}
    assert len(panels) == len(layout["configById"]), "two panels with one title"
    return panels


def _topics_named(layout: dict[str, Any]) -> set[str]:
    """Every topic the layout refers to: the 3D panel's topic keys, the diagnostics topic and
    the topic of each plotted message path (up to its first field, ``.``, or index, ``[``)."""
    named = set()
    for config in layout["configById"].values():
        named |= set(config.get("topics", {}))
        if "topicToRender" in config:
            named.add(config["topicToRender"])
        for series in config.get("paths", []):
            named.add(re.match(r"[^.\[]+", series["value"]).group())
    return named


@pytest.mark.parametrize("frames", ["ned", "enu"])
def test_the_shipped_files_are_the_functions_output(frames: str):
    _sdk()
    from auvctl.foxglove_layout import foxglove_layout

    shipped = (ROOT / "docs" / "foxglove" / f"auvctl-{frames}.json").read_text(encoding="utf-8")
    # regenerate with: python -m auvctl.foxglove_layout docs/foxglove
    assert shipped == foxglove_layout(frames) + "\n"


@pytest.mark.parametrize("frames", ["ned", "enu"])
def test_the_file_is_in_the_apps_layout_format(frames: str):
    layout = _layout(frames)
    assert set(layout) == {"configById", "globalVariables", "userNodes", "playbackConfig",
                           "layout"}
    leaves = _leaves(layout["layout"])
    assert len(set(leaves)) == len(leaves), leaves
    assert set(leaves) == set(layout["configById"])
    assert {panel_id.split("!")[0] for panel_id in leaves} <= PANEL_TYPES
    for split in _splits(layout["layout"]):
        assert split["direction"] in ("row", "column")
        assert 0 < split["splitPercentage"] < 100
    # the 3D panel takes half the width, the error and the input columns a quarter each
    root = layout["layout"]
    assert (root["first"], root["splitPercentage"]) == ("3D!vehicle", 50)
    assert root["second"]["splitPercentage"] == 50


def test_a_split_of_n_items_is_nested_splits_of_two():
    _sdk()
    import foxglove.layouts as fl

    from auvctl.foxglove_layout import app_layout

    def plot(title: str) -> Any:
        return fl.PlotPanel(title=title, config=fl.PlotConfig(paths=[]))

    sdk = fl.Layout(content=fl.SplitContainer(direction="column", items=[
        fl.SplitItem(proportion=1, content=plot("A")),
        fl.SplitItem(proportion=2, content=plot("B (x)")),
        fl.SplitItem(proportion=1, content=fl.SplitContainer(direction="row", items=[
            fl.SplitItem(content=plot("C")),
        ])),
    ]))
    app = app_layout(json.loads(sdk.to_json()))
    # A: 1 of 4, then B: 2 of the remaining 3; a split of one item is that item
    assert app["layout"] == {
        "direction": "column", "first": "Plot!a", "splitPercentage": 25,
        "second": {"direction": "column", "first": "Plot!b", "second": "Plot!c",
                   "splitPercentage": pytest.approx(200 / 3)},
    }
    assert app["configById"]["Plot!b"] == {"paths": [], "foxglovePanelTitle": "B (x)"}
    with pytest.raises(ValueError, match="Plot!a"):
        app_layout(json.loads(fl.Layout(content=fl.SplitContainer(items=[
            fl.SplitItem(content=plot("A")), fl.SplitItem(content=plot("a"))])).to_json()))


@pytest.mark.parametrize("frames", ["ned", "enu"])
def test_the_layout_names_only_the_runs_channels(frames: str):
    named = _topics_named(_layout(frames))
    assert named <= CHANNELS, named - CHANNELS
    assert SCENE_TOPICS | {"/error", "/wrench", "/thrust", "/diagnostics"} <= named


@pytest.mark.parametrize("frames", ["ned", "enu"])
def test_the_frame_ids_are_those_of_the_convention(frames: str):
    layout = _layout(frames)
    world, body = FRAME_IDS[frames]
    scene = _panels(layout)["Vehicle"][1]
    assert scene["fixedFrame"] == world
    assert scene["followTf"] == body
    used = {d[k] for d in _walk(layout) for k in FRAME_KEYS if k in d}
    for d in _walk(layout):
        # the app keys a frame's settings by "frame:<frame id>"
        for key in d.get("transforms", {}):
            assert key.startswith("frame:"), key
            used.add(key.removeprefix("frame:"))
    assert used == {world, body}


@pytest.mark.parametrize("frames", ["ned", "enu"])
def test_the_panels_and_their_series(frames: str):
    panels = _panels(_layout(frames))
    body = FRAME_IDS[frames][1]
    kinds = {title: kind for title, (kind, _) in panels.items()}
    assert kinds == {
        "Vehicle": "3D", "Position error (NED)": "Plot", "Attitude error": "Plot",
        "QP status": "DiagnosticSummary", f"Force ({body})": "Plot",
        f"Torque ({body})": "Plot", "Thruster forces": "Plot",
    }

    def values(title: str) -> list[str]:
        return [s["value"] for s in panels[title][1]["paths"]]

    # /error is eta - y^d: x, y, z first (m), then roll, pitch, yaw (rad)
    assert values("Position error (NED)") == [f"/error.data[{i}]" for i in range(3)]
    assert values("Attitude error") == [f"/error.data[{i}]" for i in range(3, 6)]
    assert values(f"Force ({body})") == [f"/wrench.wrench.force.{a}" for a in "xyz"]
    assert values(f"Torque ({body})") == [f"/wrench.wrench.torque.{a}" for a in "xyz"]
    thrust = panels["Thruster forces"][1]["paths"]
    assert [(s["value"], s["arrayExpansion"]) for s in thrust] == [("/thrust.data[:]",
                                                                   "byIndex")]
    for title, (kind, config) in panels.items():
        if kind == "Plot":  # against the message time, every series drawn
            assert config["xAxisVal"] == "timestamp", title
            assert all(s["enabled"] for s in config["paths"]), title
    assert panels["QP status"][1]["topicToRender"] == "/diagnostics"
    scene_topics = panels["Vehicle"][1]["topics"]
    assert all(scene_topics[t]["visible"] for t in SCENE_TOPICS)


def test_an_unknown_convention_is_refused():
    from auvctl.foxglove_layout import foxglove_layout

    with pytest.raises(ValueError, match="frames"):
        foxglove_layout("xyz")


def test_the_module_loads_without_the_sdk():
    # the SDK loads when a layout is asked for, not when auvctl.foxglove_layout is imported
    out = fresh_python("import sys\nimport auvctl.foxglove_layout\n"
                       "print('foxglove' in sys.modules)")
    assert out.split() == ["False"]

"""The Foxglove layout (auvctl.layout, docs/foxglove.md): the shipped files are the function's
output, and the layout names only the run's channels and the convention's frame ids."""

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


def _layout(frames: str) -> dict[str, Any]:
    pytest.importorskip("foxglove.layouts", reason="the Foxglove SDK: pip install foxglove-sdk")
    from auvctl.layout import foxglove_layout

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


def _panels(layout: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """The panels by title."""
    panels = [d for d in _walk(layout) if d.get("type") == "panel"]
    titles = [p["title"] for p in panels]
    assert len(set(titles)) == len(titles), titles
    return {p["title"]: p for p in panels}


def _topics_named(layout: dict[str, Any]) -> set[str]:
    """Every topic the layout refers to: the 3D panel's topic keys, the diagnostics topic and
    the topic of each plotted message path (up to its first field, ``.``, or index, ``[``)."""
    named = set()
    for d in _walk(layout):
        if "panelType" not in d:
            continue
        config = d["config"]
        named |= set(config.get("topics", {}))
        if "topicToRender" in config:
            named.add(config["topicToRender"])
        for series in config.get("paths", []):
            named.add(re.match(r"[^.\[]+", series["value"]).group())
    return named


@pytest.mark.parametrize("frames", ["ned", "enu"])
def test_the_shipped_files_are_the_functions_output(frames: str):
    pytest.importorskip("foxglove.layouts", reason="the Foxglove SDK: pip install foxglove-sdk")
    from auvctl.layout import foxglove_layout

    shipped = (ROOT / "docs" / "foxglove" / f"auvctl-{frames}.json").read_text(encoding="utf-8")
    # regenerate with: python -m auvctl.layout docs/foxglove
    assert shipped == foxglove_layout(frames) + "\n"


@pytest.mark.parametrize("frames", ["ned", "enu"])
def test_the_layout_names_only_the_runs_channels(frames: str):
    named = _topics_named(_layout(frames))
    assert named <= CHANNELS, named - CHANNELS
    assert SCENE_TOPICS | {"/error", "/wrench", "/thrust", "/diagnostics"} <= named


@pytest.mark.parametrize("frames", ["ned", "enu"])
def test_the_frame_ids_are_those_of_the_convention(frames: str):
    layout = _layout(frames)
    world, body = FRAME_IDS[frames]
    scene = _panels(layout)["Vehicle"]["config"]
    assert scene["fixedFrame"] == world
    assert scene["followTf"] == body
    used = {d[k] for d in _walk(layout) for k in FRAME_KEYS if k in d}
    for d in _walk(layout):
        used |= set(d.get("transforms", {}))
    assert used == {world, body}


@pytest.mark.parametrize("frames", ["ned", "enu"])
def test_the_panels_and_their_series(frames: str):
    panels = _panels(_layout(frames))
    body = FRAME_IDS[frames][1]
    kinds = {title: p["panelType"] for title, p in panels.items()}
    assert kinds == {
        "Vehicle": "ThreeDee", "Position error (NED)": "Plot", "Attitude error": "Plot",
        "QP status": "DiagnosticsSummary", f"Force ({body})": "Plot",
        f"Torque ({body})": "Plot", "Thruster forces": "Plot",
    }

    def values(title: str) -> list[str]:
        return [s["value"] for s in panels[title]["config"]["paths"]]

    # /error is eta - y^d: x, y, z first (m), then roll, pitch, yaw (rad)
    assert values("Position error (NED)") == [f"/error.data[{i}]" for i in range(3)]
    assert values("Attitude error") == [f"/error.data[{i}]" for i in range(3, 6)]
    assert values(f"Force ({body})") == [f"/wrench.wrench.force.{a}" for a in "xyz"]
    assert values(f"Torque ({body})") == [f"/wrench.wrench.torque.{a}" for a in "xyz"]
    thrust = panels["Thruster forces"]["config"]["paths"]
    assert [(s["value"], s["arrayExpansion"]) for s in thrust] == [("/thrust.data[:]",
                                                                   "byIndex")]
    for title, panel in panels.items():
        if panel["panelType"] == "Plot":  # against the message time
            assert panel["config"]["xAxisVal"] == "timestamp", title
    assert panels["QP status"]["config"]["topicToRender"] == "/diagnostics"
    scene_topics = panels["Vehicle"]["config"]["topics"]
    assert all(scene_topics[t]["visible"] for t in SCENE_TOPICS)


def test_an_unknown_convention_is_refused():
    from auvctl.layout import foxglove_layout

    with pytest.raises(ValueError, match="frames"):
        foxglove_layout("xyz")


def test_the_module_loads_without_the_sdk():
    # the SDK loads when a layout is asked for, not when auvctl.layout is imported
    out = fresh_python("import sys\nimport auvctl.layout\nprint('foxglove' in sys.modules)")
    assert out.split() == ["False"]

"""File names made from text (`auvctl.files.safe_name`): each use keeps the names it gave
before the three sanitisers became one, since study folders and the bench's replay cache
are found again by name. The expected names were written down from the former functions."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from auvctl.bench.replay import replay_cache_path
from auvctl.files import safe_name
from auvctl.montecarlo import default_outdir as montecarlo_outdir
from auvctl.sweep import _slug as sweep_log_stem
from auvctl.sweep import default_outdir as sweep_outdir

#: text, the study's run-name part (tagged), the sweep's plot part, the bench's cache part
NAMES = [
    ("0.05", "0.05", "0.05", "0.05"),
    ("controller.R", "controller.R", "controller.R", "controller.R"),
    ("1e-3", "1e-3", "1e-3", "1e-3"),
    ("case1_spiral", "case1_spiral", "case1_spiral", "case1_spiral"),
    ("x+y", "x+y", "x+y", "x_y"),  # the bench does not keep "+"
    ("[1,2,3]", "_1_2_3_-9ef50c", "_1_2_3_", "_1_2_3_"),
    ("a b/c", "a_b_c-fa4fb7", "a_b_c", "a_b_c"),
    ('"fast"', "_fast_-b24e4b", "_fast_", "_fast_"),
    ("Naminow D (µ)", "Naminow_D____-a7bee8", "Naminow_D____", "Naminow_D____"),
]


@pytest.mark.parametrize(("text", "study", "plot", "cache"), NAMES)
def test_each_use_names_a_text_as_before(text, study, plot, cache):
    assert safe_name(text) == study
    assert safe_name(text, tagged=False) == plot
    assert safe_name(text, keep="._-", tagged=False) == cache
    loaded = SimpleNamespace(scenario=SimpleNamespace(name=text))
    assert replay_cache_path(loaded, "c").name == f"bench-replay-{cache}.h5"


def test_an_empty_scenario_name_has_a_cache_file_all_the_same():
    loaded = SimpleNamespace(scenario=SimpleNamespace(name=""))
    assert replay_cache_path(loaded).as_posix() == "outputs/bench-replay-scenario.h5"


def test_the_studies_name_their_runs_and_folders_as_before():
    assert sweep_log_stem("Q", "[1,2,3]", 4) == "Q=_1_2_3_-9ef50c_seed4"
    assert montecarlo_outdir("my scenarios/a b.toml").as_posix() == (
        "outputs/montecarlo-a_b-7dbde9")
    assert sweep_outdir("controller.R").as_posix() == "outputs/sweep-controller.R"

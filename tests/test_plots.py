"""The paper's figures from real short runs: files of every format, legends, limit lines,
the workspace box, Fig. 7's rows, and robustness to NaN rows and missing metadata."""

from __future__ import annotations

import copy
import dataclasses
import math
import re
import tomllib
import xml.etree.ElementTree as ET

import matplotlib as mpl
import matplotlib.image as mpimg
import numpy as np
import pytest
from matplotlib.patches import Rectangle

from auvctl.plots import build_figures, prediction_instants, render_figures, run_label
from auvctl.run import run_scenario
from auvctl.scenario import load_scenario

# the figure files the issue and the CLI ask for (paper Figs. 3-9)
EXPECTED = (
    "fig3_waves", "fig4_trajectory_3d", "fig5_errors", "fig5_inputs", "fig6_velocities",
    "fig7_predicted_dnu", "fig8_profiles", "fig9_xy",
)
# paper Section IV-A, docs/scenario.md#limits
TAU_MAX = [600.0, 600.0, 600.0, 300.0, 300.0, 300.0]
VELOCITY_MAX = [1.5, 1.0, 0.5]
# a unit in brackets at the end, optionally with a note: "y (m, east)"
UNIT = re.compile(r"\((m|rad|N|N m|N, N m|m/s|rad/s|s)(, [^)]*)?\)$")


@pytest.fixture(scope="module")
def case2():
    """Case 2 Test 2 (workspace |x| <= 16, |y| <= 25), 3 s = 30 control steps."""
    return run_scenario(load_scenario("case2_test2", ["simulation.duration=3"]))


@pytest.fixture(scope="module")
def case1():
    """Case 1 (no workspace), 3 s."""
    return run_scenario(load_scenario("case1_spiral", ["simulation.duration=3"]))


def _variant(result, **changes):
    """A copy of a result with some arrays or metadata replaced (the original is shared
    by the module's tests, so arrays are copied before they are changed)."""
    out = dataclasses.replace(result, metadata=copy.deepcopy(result.metadata))
    for name, value in changes.items():
        setattr(out, name, value)
    return out


def _legend_texts(fig) -> list[str]:
    legends = list(fig.legends) + [ax.get_legend() for ax in fig.axes if ax.get_legend()]
    return [t.get_text() for lg in legends for t in lg.get_texts()]


def _axis(fig, ylabel_start: str):
    """The panel whose y label starts with ``ylabel_start``."""
    found = [ax for ax in fig.axes if ax.get_ylabel().startswith(ylabel_start)]
    assert len(found) == 1, [ax.get_ylabel() for ax in fig.axes]
    return found[0]


def _limit_levels(ax) -> list[float]:
    return sorted(float(ln.get_ydata()[0]) for ln in ax.get_lines() if ln.get_gid() == "limit")


def _workspace_artists(fig):
    ax = fig.axes[0]
    return [a for a in [*ax.patches, *ax.lines] if a.get_gid() == "workspace"]


@pytest.mark.parametrize("fmt", ["png", "pdf", "svg"])
def test_every_figure_is_written_as_a_real_file_of_the_format(case1, case2, tmp_path, fmt):
    outdir = tmp_path / "nested" / "figures"  # created on demand
    paths = render_figures([case1, case2], outdir, fmt=fmt)
    assert paths == [outdir / f"{name}.{fmt}" for name in EXPECTED]
    for p in paths:
        data = p.read_bytes()
        assert len(data) > 1000, p
        if fmt == "png":
            assert data[:8] == b"\x89PNG\r\n\x1a\n"
            img = mpimg.imread(p)
            h, w = img.shape[:2]
            # ~7-13 in wide at 150 dpi
            assert 900 <= w <= 2200 and 400 <= h <= 1600, (p.name, w, h)
            assert img.shape[2] in (3, 4)
            assert img[..., :3].std() > 0.01  # not a blank canvas
        elif fmt == "pdf":
            assert data.startswith(b"%PDF-")
            assert data.rstrip().endswith(b"%%EOF")
        else:
            root = ET.fromstring(data)
            assert root.tag == "{http://www.w3.org/2000/svg}svg"
            assert root.get("width", "").endswith("pt") and root.get("viewBox")


def test_unknown_format_is_a_value_error_and_writes_nothing(case2, tmp_path):
    with pytest.raises(ValueError, match="jpg"):
        render_figures([case2], tmp_path / "out", fmt="jpg")
    assert not (tmp_path / "out").exists()


def test_no_results_is_a_value_error():
    with pytest.raises(ValueError, match="no results"):
        build_figures([])


def test_overlaid_runs_are_labelled_by_scenario_and_controller(case1, case2):
    figs = build_figures([case1, case2])
    assert list(figs) == list(EXPECTED)
    # names from the scenario files, controller from their [controller] type
    for name, fig in figs.items():
        texts = " | ".join(_legend_texts(fig))
        assert "case1_spiral (velocity)" in texts, name
        assert "case2_test2 (velocity)" in texts, name


def test_labels_fall_back_when_metadata_is_missing(case2):
    assert run_label(_variant(case2, metadata={})) == "run"
    assert run_label(_variant(case2, metadata={"source": "/x/runs/my_run.h5"})) == "my_run"
    assert run_label(_variant(case2, metadata={"scenario_name": "s"})) == "s"
    # metadata-less runs still plot, without limit lines (nothing says where they are)
    figs = build_figures([_variant(case2, metadata={})])
    assert _limit_levels(_axis(figs["fig5_inputs"], r"$\tau_X$")) == []
    assert _workspace_artists(figs["fig9_xy"]) == []


def test_same_scenario_twice_is_told_apart_by_seed(case2):
    other = _variant(case2)
    other.metadata["seed"] = 7
    texts = _legend_texts(build_figures([case2, other])["fig9_xy"])
    assert "case2_test2 (velocity), seed 0" in texts
    assert "case2_test2 (velocity), seed 7" in texts


def test_input_limits_are_dashed_lines_at_plus_minus_tau_max(case2):
    figs = build_figures([case2])
    for fig_name in ("fig5_inputs", "fig8_profiles"):
        fig = figs[fig_name]
        for dof, tmax in zip("XYZKMN", TAU_MAX, strict=True):
            ax = _axis(fig, rf"$\tau_{dof}$")
            assert _limit_levels(ax) == [-tmax, tmax], (fig_name, dof)
            assert ax.get_ylabel().endswith("(N)" if dof in "XYZ" else "(N m)")
            assert all(ln.get_linestyle() == "--" for ln in ax.get_lines()
                       if ln.get_gid() == "limit")


def test_limit_lines_follow_the_runs_limits(case2):
    other = _variant(case2)
    other.metadata["limits"]["tau_max"] = [500.0, 450.0, 400.0, 250.0, 200.0, 150.0]
    fig = build_figures([other])["fig5_inputs"]
    assert _limit_levels(_axis(fig, r"$\tau_Y$")) == [-450.0, 450.0]
    assert _limit_levels(_axis(fig, r"$\tau_N$")) == [-150.0, 150.0]
    # two runs with different limits: both sets are drawn
    both = build_figures([case2, other])["fig5_inputs"]
    assert _limit_levels(_axis(both, r"$\tau_K$")) == [-300.0, -250.0, 250.0, 300.0]


def test_limits_are_read_from_the_scenario_text_when_the_metadata_lacks_them(case2):
    other = _variant(case2)
    del other.metadata["limits"]
    fig = build_figures([other])["fig5_inputs"]
    assert _limit_levels(_axis(fig, r"$\tau_M$")) == [-300.0, 300.0]


def test_linear_velocities_have_their_bounds_and_angular_ones_none(case2):
    fig = build_figures([case2])["fig6_velocities"]
    for name, vmax in zip("uvw", VELOCITY_MAX, strict=True):
        ax = _axis(fig, f"${name}$")
        assert _limit_levels(ax) == [-vmax, vmax]
        assert ax.get_ylabel().endswith("(m/s)")
    for name in "pqr":
        ax = _axis(fig, f"${name}$")
        assert _limit_levels(ax) == []
        assert ax.get_ylabel().endswith("(rad/s)")


def test_workspace_box_is_drawn_exactly_when_the_scenario_has_one(case1, case2):
    (box,) = _workspace_artists(build_figures([case2])["fig9_xy"])
    # case2_test2: |x| <= 16, |y| <= 25 (docs/scenario.md)
    assert isinstance(box, Rectangle)
    assert (box.get_x(), box.get_y()) == (-16.0, -25.0)
    assert (box.get_width(), box.get_height()) == (32.0, 50.0)
    assert box.get_linestyle() == "--"
    assert _workspace_artists(build_figures([case1])["fig9_xy"]) == []
    # overlay of a run with and one without: the one box
    assert len(_workspace_artists(build_figures([case1, case2])["fig9_xy"])) == 1


def test_workspace_bounded_in_x_only_draws_two_vertical_lines(case2):
    other = _variant(case2)
    other.metadata["workspace"] = {"x": [-2.0, 12.0], "y": None, "z": None}
    lines = _workspace_artists(build_figures([other])["fig9_xy"])
    assert sorted(float(ln.get_xdata()[0]) for ln in lines) == [-2.0, 12.0]


def _fig7_curves(run, at: list[float], col: int) -> list:
    ax = _axis(build_figures([run], at=at)["fig7_predicted_dnu"],
               rf"$\Delta {'uvwpqr'[col]}$")
    return [ln for ln in ax.get_lines() if ln.get_label().startswith(run_label(run))]


def test_fig7_plots_the_row_nearest_each_instant(case2):
    Ts = 0.1
    at = [1.04, 2.26]
    fig = build_figures([case2], at=at)["fig7_predicted_dnu"]
    for col, name in enumerate(("u", "v", "w", "p", "q", "r")):
        ax = _axis(fig, rf"$\Delta {name}$")
        curves = [ln for ln in ax.get_lines() if ln.get_label().startswith("case2_test2")]
        assert len(curves) == len(at)
        for ln, t in zip(curves, at, strict=True):
            k = round(t / Ts)  # rows are t_k = k Ts
            assert ln.get_label().endswith(f"t = {k * Ts:g} s")
            N = case2.dnu.shape[1]
            np.testing.assert_array_equal(ln.get_xdata(), np.arange(1, N + 1))
            np.testing.assert_array_equal(ln.get_ydata(), case2.dnu[k, :, col])


def test_fig7_shows_the_terminal_condition_the_qp_imposes(case2):
    # Delta nu(k+N|k) = 0 is imposed as Delta nu(k+Nu|k) = 0, with the input held beyond
    # Nu. The sparse MPC's point j = Nu is the solver's answer (its rows beyond Nu are
    # filled with zeros by the controller, so they prove nothing); the condensed MPC
    # computes every row j = 1..N through its prediction model, so there the whole tail
    # must come out at zero from the dynamics.
    at = [1.04, 2.26]
    Nu = tomllib.loads(case2.metadata["scenario"])["controller"]["Nu"]
    condensed = run_scenario(load_scenario("case2_test2", ["simulation.duration=3",
                                                           'solver.formulation="condensed"']))
    for col in range(6):
        for sparse_ln, cond_ln in zip(_fig7_curves(case2, at, col),
                                      _fig7_curves(condensed, at, col), strict=True):
            scale = np.max(np.abs(sparse_ln.get_ydata()[:Nu]))
            assert scale > 1e-6, col  # the plan moves: the zero is not trivial
            assert abs(sparse_ln.get_ydata()[Nu - 1]) <= 1e-9 * scale, col
            tail = np.abs(cond_ln.get_ydata()[Nu - 1:])
            assert tail.max() <= 1e-9 * np.max(np.abs(cond_ln.get_ydata())), col


def test_default_instants_are_the_papers_when_the_run_covers_them(case2):
    assert prediction_instants([case2]) == pytest.approx([0.75, 1.5, 2.25])
    long = _variant(case2, time=np.arange(3601) * 0.1)
    assert prediction_instants([long]) == [349.8, 350.2]
    with pytest.raises(ValueError, match="50 s is outside"):
        prediction_instants([case2], at=[50.0])


def test_runs_with_nan_rows_still_plot(case2, tmp_path):
    # a partial run as a log might hold it: the last rows never filled
    nan_rows = {}
    for name in ("time", "eta", "nu", "tau", "desired", "reachable", "tau_wave", "dnu"):
        a = getattr(case2, name).copy()
        a[-10:] = np.nan
        nan_rows[name] = a
    partial = _variant(case2, complete=False, stop_reason="test", **nan_rows)
    paths = render_figures([partial], str(tmp_path), fmt="PNG", at=[1.5])
    assert paths == [tmp_path / f"{name}.png" for name in EXPECTED]
    assert all(p.stat().st_size > 1000 for p in paths)
    fig = build_figures([partial])["fig9_xy"]
    path = [ln for ln in fig.axes[0].get_lines() if ln.get_label() == "case2_test2 (velocity)"]
    assert np.isfinite(path[0].get_xdata()).sum() == case2.n - 10


def test_no_predictions_at_the_instants_is_said_on_the_figure(case2):
    blank = _variant(case2, dnu=np.full_like(case2.dnu, np.nan))
    fig = build_figures([blank])["fig7_predicted_dnu"]
    assert any("no predictions" in t.get_text() for t in fig.texts)


def test_wave_panel_is_single_when_all_dofs_share_it_else_one_per_dof(case2):
    fig = build_figures([case2])["fig3_waves"]
    assert np.allclose(case2.tau_wave, case2.tau_wave[:, :1])  # the default: one signal
    assert len(fig.axes) == 1
    independent = _variant(case2, tau_wave=case2.tau_wave * np.arange(1, 7))
    fig = build_figures([independent])["fig3_waves"]
    assert len(fig.axes) == 6
    assert _axis(fig, r"$\tau_{w,M}$").get_ylabel().endswith("(N m)")


def test_orientation_errors_are_wrapped_to_plus_minus_pi(case2):
    eta = case2.eta.copy()
    eta[:, 5] = case2.desired[:, 5] + 2 * math.pi + 0.1  # a full turn plus 0.1 rad
    fig = build_figures([_variant(case2, eta=eta)])["fig5_errors"]
    ax = _axis(fig, r"error $\psi$")
    (ln,) = [ln for ln in ax.get_lines() if ln.get_label() == "case2_test2 (velocity)"]
    np.testing.assert_allclose(ln.get_ydata(), 0.1, atol=1e-9)


def test_time_axes_are_shared_and_every_axis_has_units(case1, case2):
    figs = build_figures([case1, case2])
    for name, fig in figs.items():
        axes = fig.axes
        for ax in axes:
            assert UNIT.search(ax.get_ylabel()), (name, ax.get_ylabel())
        if name in ("fig4_trajectory_3d", "fig9_xy"):
            for ax in axes:
                assert UNIT.search(ax.get_xlabel()), (name, ax.get_xlabel())
                if ax.name == "3d":
                    assert UNIT.search(ax.get_zlabel()), (name, ax.get_zlabel())
            continue
        shared = axes[0].get_shared_x_axes()
        assert all(shared.joined(axes[0], ax) for ax in axes[1:]), name
        bottom = {ax.get_xlabel() for ax in axes if ax.get_xlabel()}
        assert bottom == ({"prediction step j"} if name.startswith("fig7") else {"t (s)"})


def test_3d_trajectory_has_z_down_inverted_so_up_is_up(case1):
    ax = build_figures([case1])["fig4_trajectory_3d"].axes[0]
    lo, hi = ax.get_zlim()
    assert lo > hi  # NED z grows downwards: inverted, larger depth at the bottom
    assert "down" in ax.get_zlabel()


def test_global_rcparams_are_left_alone(case2, tmp_path):
    before = dict(mpl.rcParams)
    render_figures([case2], tmp_path, fmt="svg")
    after = dict(mpl.rcParams)
    assert {k for k in before if before[k] != after[k]} == set()



def test_estimate_figure_is_drawn_only_for_runs_with_estimates_and_shows_the_window(
        case2, tmp_path):
    from auvctl.metrics import DOCKING_WINDOW

    rng = np.random.default_rng(1)
    noisy = _variant(case2, measured_eta=case2.eta + 0.01 * rng.standard_normal(case2.eta.shape),
                     estimated_eta=case2.eta + 0.001)
    noisy.metadata["scenario_name"] = "noisy"  # told apart from case2 in the overlay
    assert "fig10_estimate" not in build_figures([case2])
    paths = render_figures([noisy], tmp_path, fmt="png")
    assert paths[-1] == tmp_path / "fig10_estimate.png"
    img = mpimg.imread(paths[-1])
    assert img[..., :3].std() > 0.01
    fig = build_figures([noisy, case2])["fig10_estimate"]
    ax = _axis(fig, r"$z$")
    lines = {ln.get_label(): ln for ln in ax.get_lines()}
    label = run_label(noisy)
    assert set(lines) == {f"{label}: measured", f"{label}: estimated", f"{label}: true"}
    rows = case2.time >= case2.time[-1] - DOCKING_WINDOW
    np.testing.assert_array_equal(lines[f"{label}: estimated"].get_ydata(),
                                  noisy.estimated_eta[rows, 2])
    np.testing.assert_array_equal(lines[f"{label}: measured"].get_xdata(), case2.time[rows])
    np.testing.assert_array_equal(lines[f"{label}: true"].get_ydata(), case2.eta[rows, 2])


def test_labels_tell_the_formulations_of_one_scenario_apart(case2):
    md = {"scenario_name": "case1_spiral", "controller": "velocity"}
    assert run_label(_variant(case2, metadata=md)) == "case1_spiral (velocity)"
    assert (run_label(_variant(case2, metadata={**md, "preview": True}))
            == "case1_spiral (velocity, preview)")
    assert (run_label(_variant(case2, metadata={**md, "preview": True,
                                                "scheduling": "predicted"}))
            == "case1_spiral (velocity, preview, predicted scheduling)")

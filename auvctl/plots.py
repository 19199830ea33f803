"""The paper's figures (Section IV, Figs. 3-9) from one or more runs, headless.

`build_figures` turns `SimulationResult` objects (from `auvctl.run.run_scenario` or read
from a log) into matplotlib `Figure` objects, one per figure of the paper; `render_figures`
saves them as PNG, PDF or SVG files. Several runs overlay on the same axes, each labelled
``"<scenario_name> (<controller>)"`` from its metadata. Limits (``tau_max``,
``velocity_max``, the workspace box) are drawn as green dashed lines, as in the paper.
A run with obstacles has them in the 3D and xy figures (the outline grown by the hull
radius and the margin dashed; a moving one at its first and last position, an arrow
between) and a figure of its clearance from each over time.

Figures are built on `matplotlib.figure.Figure` directly (no pyplot, so no GUI backend and
no global figure registry) inside a style context, so the caller's rcParams are untouched.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib as mpl
import matplotlib.style
import matplotlib.ticker
import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Rectangle

from auvctl.controller.settings import workspace_bounds
from auvctl.kinematics import wrap_angle
from auvctl.simulator import SimulationResult

#: Figure names, in the order `render_figures` writes them (file name ``<name>.<fmt>``).
FIGURES = (
    "fig3_waves",
    "fig4_trajectory_3d",
    "fig5_errors",
    "fig5_inputs",
    "fig6_velocities",
    "fig7_predicted_dnu",
    "fig8_profiles",
    "fig9_xy",
    "fig10_estimate",
    "fig11_thrust",
    "fig12_clearance",
)
#: Figures drawn only when a run has what they show (`build_figures` leaves them out else).
OPTIONAL_FIGURES = {
    # the estimate against the truth and the measurements (docs/results.md#sensors)
    "fig10_estimate": lambda r: r.measured_eta is not None or r.estimated_eta is not None,
    # the thruster forces of a vehicle with thrusters, with their bounds and faults
    "fig11_thrust": lambda r: r.thrust is not None,
    # the clearance from each obstacle of a run with obstacles
    "fig12_clearance": lambda r: bool((r.metadata or {}).get("obstacles")),
}
#: File formats `render_figures` writes.
FORMATS = ("png", "pdf", "svg")
#: The instants of the paper's Fig. 7 (spiral-to-docking transition of Case 1), s.
PAPER_INSTANTS = (349.8, 350.2)
#: Raster resolution of PNG files, dots per inch.
DPI = 150

#: Applied through `matplotlib.style.context` while figures are built and saved.
STYLE: dict[str, object] = {
    "font.size": 9,
    "axes.titlesize": 9,
    "axes.labelsize": 9,
    "legend.fontsize": 8,
    "xtick.labelsize": 8,
    "ytick.labelsize": 8,
    "figure.titlesize": 10,
    "axes.grid": True,
    "grid.alpha": 0.35,
    "grid.linewidth": 0.6,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "lines.linewidth": 1.2,
    "legend.frameon": False,
    "savefig.dpi": DPI,
    "pdf.fonttype": 42,  # embed TrueType: text stays selectable
    "svg.fonttype": "path",  # no dependence on the viewer's fonts
}

LIMIT_STYLE = {"color": "tab:green", "linestyle": "--", "linewidth": 1.0}
FAULT_STYLE = {"color": "tab:red", "linestyle": "--", "linewidth": 1.0}
ACTUAL_STYLE = {"linestyle": ":", "linewidth": 1.0}
DESIRED_STYLE = {"linestyle": "--", "linewidth": 1.0}
REACHABLE_STYLE = {"linestyle": ":", "linewidth": 1.6}
DESIRED_COLOR = "0.15"
OBSTACLE_COLOR = "0.35"
INFLATED_STYLE = {"color": OBSTACLE_COLOR, "linestyle": "--", "linewidth": 0.8}
#: the clearance figure's y axis stops at this many metres (far obstacles would flatten it)
CLEARANCE_TOP = 6.0

POSITION = ((r"$x$", "m"), (r"$y$", "m"), (r"$z$", "m"))
ORIENTATION = ((r"$\phi$", "rad"), (r"$\theta$", "rad"), (r"$\psi$", "rad"))
INPUTS = (
    (r"$\tau_X$", "N"), (r"$\tau_Y$", "N"), (r"$\tau_Z$", "N"),
    (r"$\tau_K$", "N m"), (r"$\tau_M$", "N m"), (r"$\tau_N$", "N m"),
)
VELOCITIES = (
    (r"$u$", "m/s"), (r"$v$", "m/s"), (r"$w$", "m/s"),
    (r"$p$", "rad/s"), (r"$q$", "rad/s"), (r"$r$", "rad/s"),
)
DNU = (
    (r"$\Delta u$", "m/s"), (r"$\Delta v$", "m/s"), (r"$\Delta w$", "m/s"),
    (r"$\Delta p$", "rad/s"), (r"$\Delta q$", "rad/s"), (r"$\Delta r$", "rad/s"),
)
WAVE = (
    (r"$\tau_{w,X}$", "N"), (r"$\tau_{w,Y}$", "N"), (r"$\tau_{w,Z}$", "N"),
    (r"$\tau_{w,K}$", "N m"), (r"$\tau_{w,M}$", "N m"), (r"$\tau_{w,N}$", "N m"),
)
TIME_LABEL = "t (s)"


@dataclass
class _Run:
    """One result with what the figures need from its metadata."""

    result: SimulationResult
    label: str
    color: str
    limits: dict | None
    workspace: dict | None


# ---------------------------------------------------------------------------------------
# public API


def run_label(result: SimulationResult) -> str:
    """Legend label of a run: ``"<scenario_name> (<controller>)"`` from its metadata, with
    ``", preview"`` and ``", predicted scheduling"`` when the run used them.

    Falls back to the stem of ``metadata["source"]`` (or ``"run"``) for the name and drops
    the parentheses when the controller is unknown.
    """
    md = result.metadata or {}
    name = md.get("scenario_name") or Path(str(md.get("source") or "run")).stem or "run"
    controller = md.get("controller")
    # runs of one scenario that differ in the formulation beyond the paper (preview, scheduling)
    if controller and md.get("preview"):
        controller += ", preview"
    if controller and md.get("scheduling") == "predicted":
        controller += ", predicted scheduling"
    return f"{name} ({controller})" if controller else str(name)


def prediction_instants(
    results: Sequence[SimulationResult], at: Sequence[float] | None = None
) -> list[float]:
    """The instants of Fig. 7, s.

    Parameters
    ----------
    results : sequence of SimulationResult
    at : sequence of float, optional
        Requested instants, s. Default: the paper's `PAPER_INSTANTS` when some run covers
        them, else three evenly spaced instants inside the runs' time span.

    Returns
    -------
    list of float

    Raises
    ------
    ValueError
        An instant in ``at`` lies outside every run.
    """
    spans = [s for s in (_time_span(r) for r in results) if s is not None]
    if at:
        out = [float(t) for t in at]
        for t in out:
            if not any(lo - tol <= t <= hi + tol for lo, hi, tol in spans):
                known = ", ".join(f"{lo:g}-{hi:g} s" for lo, hi, _ in spans) or "no data"
                raise ValueError(f"instant {t:g} s is outside the runs ({known})")
        return out
    for lo, hi, _ in spans:
        if lo <= min(PAPER_INSTANTS) and max(PAPER_INSTANTS) <= hi:
            return list(PAPER_INSTANTS)
    if not spans:
        return []
    lo, hi = min(s[0] for s in spans), max(s[1] for s in spans)
    return [float(t) for t in np.linspace(lo, hi, 5)[1:-1]]


def build_figures(
    results: Sequence[SimulationResult], at: Sequence[float] | None = None
) -> dict[str, Figure]:
    """Build the paper's figures for one or more runs, overlaid.

    Parameters
    ----------
    results : sequence of SimulationResult
        Runs to plot; rows that are NaN (a run stopped early) leave gaps.
    at : sequence of float, optional
        Instants of Fig. 7, s (see `prediction_instants`).

    Returns
    -------
    dict of str to Figure
        Keyed by the names in `FIGURES`, in that order; the `OPTIONAL_FIGURES` only when
        some run has their data (``fig10_estimate``: measurements or estimates).

    Raises
    ------
    ValueError
        No results, or an instant in ``at`` outside every run.
    """
    if len(results) == 0:
        raise ValueError("no results to plot")
    instants = prediction_instants(results, at)
    with mpl.style.context(["default", STYLE]):
        runs = _runs(results)
        return {name: _BUILDERS[name](runs, instants) for name in FIGURES
                if name not in OPTIONAL_FIGURES
                or any(OPTIONAL_FIGURES[name](r) for r in results)}


def render_figures(
    results: Sequence[SimulationResult],
    outdir: str | Path,
    fmt: str = "png",
    at: Sequence[float] | None = None,
) -> list[Path]:
    """Write the paper's figures as files ``<outdir>/<name>.<fmt>``.

    Parameters
    ----------
    results : sequence of SimulationResult
        Runs to overlay.
    outdir : str or Path
        Folder, created if missing.
    fmt : {"png", "pdf", "svg"}
        File format; PNG at `DPI` dots per inch.
    at : sequence of float, optional
        Instants of Fig. 7, s (see `prediction_instants`).

    Returns
    -------
    list of Path
        The files written, in the order of `FIGURES` (see `build_figures` for the
        optional ones).

    Raises
    ------
    ValueError
        Unknown format, no results, or an instant in ``at`` outside every run.
    """
    fmt = str(fmt).lower()
    if fmt not in FORMATS:
        raise ValueError(f"unknown figure format {fmt!r} (choose from {', '.join(FORMATS)})")
    figures = build_figures(results, at)
    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    with mpl.style.context(["default", STYLE]):
        for name, fig in figures.items():
            path = out / f"{name}.{fmt}"
            # constrained layout already fits 2D figures; 3D axes need the tight box
            tight = "tight" if any(ax.name == "3d" for ax in fig.axes) else None
            fig.savefig(path, format=fmt, dpi=DPI, bbox_inches=tight, pad_inches=0.08)
            paths.append(path)
    return paths


# ---------------------------------------------------------------------------------------
# the figures


def _fig_waves(runs: list[_Run]) -> Figure:
    """Fig. 3: the wave force; one panel when it is the same signal in all six DoFs.

    Runs with the same seed share the same wave: it is drawn once, labelled with all of them.
    """
    groups: list[tuple[_Run, list[str]]] = []
    for r in runs:
        for first, labels in groups:
            if _same_rows(first.result.tau_wave, r.result.tau_wave):
                labels.append(r.label)
                break
        else:
            groups.append((r, [r.label]))
    same = all(_columns_equal(r.result.tau_wave) for r in runs)
    if same:
        fig, ax = _figure((8.0, 3.2))
        for r, labels in groups:
            ax.plot(r.result.time, r.result.tau_wave[:, 0], color=r.color, label=", ".join(labels))
        ax.set_ylabel(r"$\tau_w$ (N, N m)")
        ax.set_xlabel(TIME_LABEL)
        ax.set_title("the same wave signal acts in all six DoFs (N in X, Y, Z; N m in K, M, N)")
        axes = [ax]
    else:
        fig, axs = _grid((10.0, 6.5))
        for i, ax in enumerate(_by_dof(axs)):
            for r, labels in groups:
                ax.plot(r.result.time, r.result.tau_wave[:, i], color=r.color,
                        label=", ".join(labels))
            _ylabel(ax, *WAVE[i])
        axes = list(axs.flat)
    fig.suptitle("Wave disturbance (paper Fig. 3)")
    _figure_legend(fig, axes)
    return fig


def _fig_trajectory_3d(runs: list[_Run]) -> Figure:
    """Fig. 4: 3D path against the reference; NED, so the z axis is inverted (up is up)."""
    fig = Figure(figsize=(7.5, 6.5), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(projection="3d")
    for kind, label, color, ref in _references(runs):
        style = DESIRED_STYLE if kind == "desired" else REACHABLE_STYLE
        ax.plot(ref[:, 0], ref[:, 1], ref[:, 2], color=color, label=label, **style)
    for r in runs:
        eta = r.result.eta
        ax.plot(eta[:, 0], eta[:, 1], eta[:, 2], color=r.color, label=r.label)
        _mark_ends(ax, r, eta[:, 0], eta[:, 1], eta[:, 2])
    if _obstacles_3d(ax, runs):
        ax.set_aspect("equal", adjustable="datalim")  # round spheres and cylinders
    else:
        _min_span_3d(ax)
    ax.set_xlabel("x (m, north)")
    ax.set_ylabel("y (m, east)")
    ax.set_zlabel("z (m, down; axis inverted)")
    ax.invert_zaxis()
    ax.set_box_aspect(None, zoom=0.88)  # room for the z label
    ax.set_title("3D trajectory (paper Fig. 4)")
    ax.legend(loc="upper left", fontsize=8)
    return fig


def _fig_errors(runs: list[_Run]) -> Figure:
    """Fig. 5 (left): ``eta - y^d``, angles wrapped to [-pi, pi)."""
    fig, axs = _grid((10.0, 6.5))
    names = POSITION + ORIENTATION
    for r in runs:
        err = r.result.eta - r.result.desired
        err[:, 3:] = wrap_angle(err[:, 3:])
        for i, ax in enumerate(_by_dof(axs)):
            ax.plot(r.result.time, err[:, i], color=r.color, label=r.label)
    for i, ax in enumerate(_by_dof(axs)):
        _ylabel(ax, "error " + names[i][0], names[i][1])
    fig.suptitle(r"Position and orientation errors $\eta - y^d$ (paper Fig. 5, left)")
    _figure_legend(fig, axs.flat)
    return fig


def _fig_inputs(runs: list[_Run]) -> Figure:
    """Fig. 5 (right): the six inputs with ``+-tau_max`` (none for a vehicle with
    thrusters: ``tau = T F``, the forces' bounds in Fig. 11)."""
    fig, axs = _grid((10.0, 6.5))
    for i, ax in enumerate(_by_dof(axs)):
        _plot_inputs(ax, runs, i)
    if all(r.result.thrust is not None for r in runs):
        fig.suptitle(r"Input forces and moments $\tau = T F$ of the thruster commands "
                     "(paper Fig. 5, right)")
    else:
        fig.suptitle(r"Input forces and moments with the limits $\pm\tau_{max}$ "
                     "(paper Fig. 5, right)")
    _figure_legend(fig, axs.flat)
    return fig


def _fig_velocities(runs: list[_Run]) -> Figure:
    """Fig. 6: linear velocities with ``+-velocity_max`` (left), angular (right)."""
    fig, axs = _grid((10.0, 6.5))
    for i, ax in enumerate(_by_dof(axs)):
        for r in runs:
            ax.plot(r.result.time, r.result.nu[:, i], color=r.color, label=r.label)
        if i < 3:
            _limit_lines(ax, _limit_values(runs, "velocity_max", i), r"limit $\pm$velocity_max")
        _ylabel(ax, *VELOCITIES[i])
    axs[0, 0].set_title("linear velocities")
    axs[0, 1].set_title("angular velocities")
    fig.suptitle("Body velocities (paper Fig. 6)")
    _figure_legend(fig, axs.flat)
    return fig


def _fig_predicted_dnu(runs: list[_Run], instants: list[float]) -> Figure:
    """Fig. 7: predicted ``Delta nu(k+j|k)``, ``j = 1..N``, at the row nearest each instant.

    Velocity-form controllers constrain ``Delta nu(k+N|k) = 0``: the last point of every
    curve lands on the zero line.
    """
    fig, axs = _grid((10.0, 6.5), sharex=True)
    markers = "osD^vP*X"
    linestyles = ("-", "--", "-.", ":")
    palette = mpl.rcParams["axes.prop_cycle"].by_key()["color"]
    curves = 0
    horizon = 0
    for ri, r in enumerate(runs):
        res = r.result
        horizon = max(horizon, res.dnu.shape[1] if res.dnu.ndim == 3 else 0)
        for ti, t in enumerate(instants):
            k = _nearest_row(res, t)
            if k is None or not np.any(np.isfinite(res.dnu[k])):
                continue
            j = np.arange(1, res.dnu.shape[1] + 1)
            color = palette[curves % len(palette)]
            label = f"{r.label}, t = {res.time[k]:.6g} s"
            for i, ax in enumerate(_by_dof(axs)):
                ax.plot(
                    j, res.dnu[k, :, i], color=color, marker=markers[ti % len(markers)],
                    markersize=3.5, linestyle=linestyles[ri % len(linestyles)], label=label,
                )
            curves += 1
    for i, ax in enumerate(_by_dof(axs)):
        ax.axhline(0.0, color="0.45", linewidth=0.8)
        if horizon:
            ax.axvline(horizon, color="0.45", linewidth=0.8, linestyle=":")
            ax.set_xlim(0.5, horizon + 0.5)
        ax.xaxis.set_major_locator(mpl.ticker.MaxNLocator(integer=True))
        _ylabel(ax, *DNU[i])
    for ax in axs[-1]:
        ax.set_xlabel("prediction step j")
    if curves == 0:
        fig.text(0.5, 0.5, "no predictions recorded at the chosen instants",
                 ha="center", va="center", fontsize=11, color="0.3")
    fig.suptitle(r"Predicted velocity increments $\Delta\nu(k+j|k)$; terminal "
                 r"$\Delta\nu(k+N|k) = 0$ at $j = N$ (paper Fig. 7)")
    _figure_legend(fig, axs.flat)
    return fig


def _fig_profiles(runs: list[_Run]) -> Figure:
    """Fig. 8: x, y, z against the desired and reachable references, and the inputs."""
    fig, axs = _grid((13.0, 7.0), ncols=3)
    refs = _references(runs)
    for i in range(3):
        ax = axs[i, 0]
        for kind, label, color, ref in refs:
            style = DESIRED_STYLE if kind == "desired" else REACHABLE_STYLE
            ax.plot(_ref_time(runs, ref), ref[:, i], color=color, label=label, **style)
        for r in runs:
            ax.plot(r.result.time, r.result.eta[:, i], color=r.color, label=r.label)
        _ylabel(ax, *POSITION[i])
    for i in range(6):
        _plot_inputs(axs[i % 3, 1 + i // 3], runs, i)
    axs[0, 0].set_title("positions")
    axs[0, 1].set_title("forces")
    axs[0, 2].set_title("moments")
    fig.suptitle("Position and input time profiles (paper Fig. 8)")
    _figure_legend(fig, axs.flat)
    return fig


def _fig_xy(runs: list[_Run]) -> Figure:
    """Fig. 9: the xy-plane path, the references and the workspace box."""
    fig, ax = _figure((7.0, 6.5))
    drawn: list[dict] = []
    for r in runs:
        if r.workspace is None or any(_same_workspace(r.workspace, w) for w in drawn):
            continue
        label = "workspace" if len(runs) == 1 else f"workspace, {r.label}"
        _workspace_box(ax, r.workspace, label)
        drawn.append(r.workspace)
    for kind, label, color, ref in _references(runs):
        style = DESIRED_STYLE if kind == "desired" else REACHABLE_STYLE
        ax.plot(ref[:, 0], ref[:, 1], color=color, label=label, **style)
    for r in runs:
        eta = r.result.eta
        ax.plot(eta[:, 0], eta[:, 1], color=r.color, label=r.label)
        _mark_ends(ax, r, eta[:, 0], eta[:, 1])
    for obstacles, grow, (t0, t1) in _obstacle_sets(runs):
        for i, o in enumerate(obstacles):
            _obstacle_xy(ax, o, i, grow, t0, t1)
    ax.set_xlabel("x (m, north)")
    ax.set_ylabel("y (m, east)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title("Motion in the xy-plane (paper Fig. 9)")
    ax.legend(loc="best", fontsize=8)
    return fig


def _fig_estimate(runs: list[_Run]) -> Figure:
    """The pose the controller was given against the true one over the docking window
    (the final ``metrics.DOCKING_WINDOW`` seconds): measurements as dots, the estimate
    dashed, the true pose solid."""
    from auvctl.metrics import DOCKING_WINDOW  # the window the docking error is taken over

    fig, axs = _grid((10.0, 6.5))
    names = POSITION + ORIENTATION
    shown = [r for r in runs if OPTIONAL_FIGURES["fig10_estimate"](r.result)]
    for r in shown:
        # one run: the truth in near-black, so that it stands out from the run's colour
        truth = DESIRED_COLOR if len(shown) == 1 else r.color
        res = r.result
        t = res.time
        finite = t[np.isfinite(t)]
        if finite.size == 0:
            continue
        rows = t >= finite[-1] - DOCKING_WINDOW
        for i, ax in enumerate(_by_dof(axs)):
            if res.measured_eta is not None:
                ax.plot(t[rows], res.measured_eta[rows, i], color=r.color, linestyle="none",
                        marker=".", markersize=2.5, alpha=0.45, label=f"{r.label}: measured")
            if res.estimated_eta is not None:
                ax.plot(t[rows], res.estimated_eta[rows, i], color=r.color, linestyle="--",
                        linewidth=1.4, label=f"{r.label}: estimated")
            ax.plot(t[rows], res.eta[rows, i], color=truth, linewidth=1.0,
                    label=f"{r.label}: true")
    for i, ax in enumerate(_by_dof(axs)):
        _ylabel(ax, *names[i])
    fig.suptitle(f"What the controller was given against the true pose, final "
                 f"{DOCKING_WINDOW:g} s")
    _figure_legend(fig, axs.flat)
    return fig


def _fig_thrust(runs: list[_Run]) -> Figure:
    """The thruster commands ``F(k)`` (steps, held on ``[t_k, t_{k+1})``) and the plant's
    actual forces (dotted) with the vehicle's bounds; a fault is a red line at its time
    and its bounds from then on."""
    shown = [r for r in runs if OPTIONAL_FIGURES["fig11_thrust"](r.result)]
    m = max(r.result.thrust.shape[1] for r in shown)
    nrows = math.ceil(m / 2)
    fig = Figure(figsize=(10.0, 1.7 * nrows + 1.2), layout="constrained")
    FigureCanvasAgg(fig)
    axs = fig.subplots(nrows, 2, sharex=True, squeeze=False)
    for ax in axs[-1]:
        ax.set_xlabel(TIME_LABEL)
    for ax in axs.flat[m:]:
        ax.set_visible(False)
    for i, ax in enumerate(axs.flat[:m]):
        for r in shown:
            _plot_thruster(ax, r, i)
        _ylabel(ax, f"$F_{{T{i + 1}}}$", "N")
    fig.suptitle("Thruster forces: command (steps), actual (dotted), bounds (dashed)")
    _figure_legend(fig, axs.flat[:m])
    return fig


def _plot_thruster(ax: Axes, r: _Run, i: int) -> None:
    """Thruster ``i`` (from 0) of one run in its panel, with its bounds and faults."""
    from auvctl.faults import faults_from

    res, md = r.result, r.result.metadata or {}
    if i >= res.thrust.shape[1]:
        return
    ax.step(res.time, res.thrust[:, i], where="post", color=r.color, label=r.label)
    if res.thrust_actual is not None:
        ax.plot(res.time, res.thrust_actual[:, i], color=r.color, label=f"{r.label}: actual",
                **ACTUAL_STYLE)
    table = md.get("thrusters")
    if table:
        for key in ("f_min", "f_max"):
            ax.axhline(float(table[key][i]), gid="limit", label="thruster bounds",
                       **LIMIT_STYLE)
    Ts, t_end = float(md.get("Ts") or 0.0), float(np.nanmax(res.time))
    for f in faults_from(md.get("faults", [])):
        if f.index != i or not Ts:
            continue
        t = f.step(Ts) * Ts
        ax.axvline(t, gid="fault", label="fault", **FAULT_STYLE)
        ax.hlines([f.lo, f.hi], t, t_end, gid="fault", label="bounds after the fault",
                  **FAULT_STYLE)


def _fig_clearance(runs: list[_Run]) -> Figure:
    """The signed clearance of the hull sphere from each obstacle over time, with the
    margin (dashed) and contact (0, red); the stretches the controller flagged stuck
    shaded."""
    from auvctl.metrics import run_clearance, run_obstacles

    fig, ax = _figure((8.0, 4.0))
    shown = [r for r in runs if OPTIONAL_FIGURES["fig12_clearance"](r.result)]
    palette = mpl.rcParams["axes.prop_cycle"].by_key()["color"]
    linestyles = ("-", "--", "-.", ":")
    top = 0.0
    margins: list[float] = []
    for r in shown:
        obstacles, _, margin = run_obstacles(r.result)
        c = run_clearance(r.result)
        for i, o in enumerate(obstacles):
            name = f"obstacles[{i}] ({o.shape})"
            if len(shown) == 1:
                ax.plot(r.result.time, c[:, i], color=palette[i % len(palette)], label=name)
            else:
                ax.plot(r.result.time, c[:, i], color=r.color,
                        linestyle=linestyles[i % len(linestyles)], label=f"{r.label}: {name}")
        finite = c[np.isfinite(c)]
        top = max(top, float(finite.max()) if finite.size else 0.0, margin)
        if margin not in margins:
            margins.append(margin)
        _shade_stuck(ax, r)
    for m in margins:
        ax.axhline(m, gid="margin", label="margin", **LIMIT_STYLE)
    ax.axhline(0.0, gid="contact", label="contact", color="tab:red", linewidth=1.0)
    ax.set_ylim(top=min(top * 1.05 + 0.1, max(CLEARANCE_TOP, 2.0 * max(margins))))
    ax.set_xlabel(TIME_LABEL)
    _ylabel(ax, "clearance", "m")
    ax.set_title("Signed clearance, hull sphere to each obstacle's surface (negative: "
                 "contact)")
    ax.legend(loc="best", fontsize=8)
    return fig


def _shade_stuck(ax: Axes, r: _Run) -> None:
    """Shade the rows a run's controller flagged stuck (one legend entry)."""
    stuck = r.result.obstacle_stuck
    if stuck is None or not np.any(stuck):
        return
    from auvctl.metrics import stretches

    t = r.result.time
    for run in stretches(np.asarray(stuck, dtype=bool)):
        end = t[min(run.stop, len(t) - 1)]
        ax.axvspan(t[run.start], end, color=r.color, alpha=0.15, gid="stuck",
                   label=_once(ax, f"{r.label}: stuck"))


_BUILDERS: dict[str, Callable[[list[_Run], list[float]], Figure]] = {
    "fig3_waves": lambda runs, _: _fig_waves(runs),
    "fig4_trajectory_3d": lambda runs, _: _fig_trajectory_3d(runs),
    "fig5_errors": lambda runs, _: _fig_errors(runs),
    "fig5_inputs": lambda runs, _: _fig_inputs(runs),
    "fig6_velocities": lambda runs, _: _fig_velocities(runs),
    "fig7_predicted_dnu": _fig_predicted_dnu,
    "fig8_profiles": lambda runs, _: _fig_profiles(runs),
    "fig9_xy": lambda runs, _: _fig_xy(runs),
    "fig10_estimate": lambda runs, _: _fig_estimate(runs),
    "fig11_thrust": lambda runs, _: _fig_thrust(runs),
    "fig12_clearance": lambda runs, _: _fig_clearance(runs),
}


# ---------------------------------------------------------------------------------------
# helpers


def _runs(results: Sequence[SimulationResult]) -> list[_Run]:
    base = [run_label(r) for r in results]
    labels = list(base)
    for i, lab in enumerate(base):
        dup = [j for j, other in enumerate(base) if other == lab]
        if len(dup) > 1:  # same scenario and controller twice: tell them apart
            seeds = [(results[j].metadata or {}).get("seed") for j in dup]
            seed = (results[i].metadata or {}).get("seed")
            labels[i] = (f"{lab}, seed {seed}" if len(set(map(str, seeds))) == len(dup)
                         else f"{lab} #{dup.index(i) + 1}")
    palette = mpl.rcParams["axes.prop_cycle"].by_key()["color"]
    return [
        _Run(r, labels[i], palette[i % len(palette)], _limits(r), _workspace(r))
        for i, r in enumerate(results)
    ]


def _scenario_section(result: SimulationResult, key: str) -> dict | None:
    """A section of the scenario stored in the metadata (logs written by older tools)."""
    text = (result.metadata or {}).get("scenario")
    if not text:
        return None
    from auvctl.scenario import scenario_from_text

    try:
        section = getattr(scenario_from_text(str(text)).scenario, key)
    except Exception:  # a damaged scenario text only costs the limit lines
        return None
    return None if section is None else section.model_dump()


def _limits(result: SimulationResult) -> dict | None:
    """The run's limits as they apply: for a vehicle with thrusters without ``tau_max``
    (their bounds are Fig. 11's)."""
    md = result.metadata or {}
    limits = md["limits"] if md.get("limits") else _scenario_section(result, "limits")
    if limits is not None and result.thrust is not None:
        limits = {k: v for k, v in limits.items() if k != "tau_max"}
    return limits


def _workspace(result: SimulationResult) -> dict | None:
    md = result.metadata or {}
    if "workspace" in md:
        return md["workspace"] or None
    return _scenario_section(result, "workspace")


def _obstacle_sets(runs: list[_Run]) -> list[tuple[list, float, tuple[float, float]]]:
    """The distinct obstacle sets of the runs: ``(obstacles, hull_radius + margin, (t0,
    t1))``, with the time span of the first run that has each (a moving obstacle is drawn
    at both ends)."""
    from auvctl.metrics import run_obstacles

    seen: list[dict] = []
    out = []
    for r in runs:
        meta = (r.result.metadata or {}).get("obstacles")
        span = _time_span(r.result)
        if not meta or meta in seen or span is None:
            continue
        seen.append(meta)
        obstacles, hull, margin = run_obstacles(r.result)
        out.append((obstacles, hull + margin, (span[0], span[1])))
    return out


def _obstacle_xy(ax: Axes, o, i: int, grow: float, t0: float, t1: float) -> None:
    """Obstacle ``i`` in the xy plane: its disc (a sphere's at its centre's depth) and the
    dashed outline grown by ``grow`` (m), at ``t0`` and, for a moving one, lighter at
    ``t1`` with an arrow between the centres."""
    times = (t0, t1) if o.moving else (t0,)
    for j, t in enumerate(times):
        c = o.center_at(t)[:2]
        alpha = 0.35 if j == 0 else 0.15
        ax.add_patch(Circle(c, o.radius, facecolor=OBSTACLE_COLOR, alpha=alpha,
                            edgecolor=OBSTACLE_COLOR, gid="obstacle" if j == 0 else
                            "obstacle_end", label=_once(ax, "obstacle")))
        ax.add_patch(Circle(c, o.radius + grow, fill=False, gid="obstacle_inflated",
                            label=_once(ax, "obstacle + hull radius + margin"),
                            **INFLATED_STYLE))
    c0 = o.center_at(t0)[:2]
    ax.annotate(f"{i}", c0, ha="center", va="center", fontsize=8, gid="obstacle_index")
    if o.moving:
        arrow = ax.annotate("", o.center_at(t1)[:2], c0,
                            arrowprops={"arrowstyle": "->", "color": OBSTACLE_COLOR})
        arrow.set_gid("obstacle_motion")


def _obstacles_3d(ax: Axes, runs: list[_Run]) -> bool:
    """The obstacles in the 3D figure: a sphere as a wireframe with its grown outline's
    equator dashed, a cylinder as a vertical wireframe (an unbounded one over the
    drawing's depths) with its grown outline's rims dashed; a moving one at both ends of
    the run (the later lighter) with its centre's path dotted. Whether there were any."""
    z_lo, z_hi = _depth_span(runs)
    sets = _obstacle_sets(runs)
    for obstacles, grow, (t0, t1) in sets:
        for o in obstacles:
            for j, t in enumerate((t0, t1) if o.moving else (t0,)):
                alpha = 0.6 if j == 0 else 0.25
                c = o.center_at(t)
                if o.shape == "sphere":
                    _sphere_3d(ax, c, o.radius, grow, alpha)
                else:
                    dz = t * o.velocity[2]
                    top = o.z_range[0] + dz if np.isfinite(o.z_range[0]) else z_lo
                    bottom = o.z_range[1] + dz if np.isfinite(o.z_range[1]) else z_hi
                    _cylinder_3d(ax, c, o.radius, grow, top, bottom, alpha)
            if o.moving:
                path = o.center_at(np.array([t0, t1]))
                ax.plot(path[:, 0], path[:, 1], path[:, 2], color=OBSTACLE_COLOR,
                        linestyle=":", marker=">", markevery=[1], gid="obstacle_motion",
                        label="_nolegend_")
    return bool(sets)


def _depth_span(runs: list[_Run]) -> tuple[float, float]:
    """The depths (m) the runs' paths and references cover, 1 m more at each end."""
    z = np.concatenate([np.r_[r.result.eta[:, 2], r.result.desired[:, 2]] for r in runs])
    z = z[np.isfinite(z)]
    return (float(z.min()) - 1.0, float(z.max()) + 1.0) if z.size else (-1.0, 1.0)


def _sphere_3d(ax: Axes, c: np.ndarray, radius: float, grow: float, alpha: float) -> None:
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, 17), np.linspace(0, np.pi, 9))
    ax.plot_wireframe(c[0] + radius * np.cos(u) * np.sin(v),
                      c[1] + radius * np.sin(u) * np.sin(v), c[2] + radius * np.cos(v),
                      color=OBSTACLE_COLOR, linewidth=0.5, alpha=alpha, gid="obstacle",
                      label=_once(ax, "obstacle"))
    a = np.linspace(0, 2 * np.pi, 61)
    R = radius + grow
    ax.plot(c[0] + R * np.cos(a), c[1] + R * np.sin(a), np.full_like(a, c[2]),
            gid="obstacle_inflated", alpha=alpha,
            label=_once(ax, "obstacle + hull radius + margin"), **INFLATED_STYLE)


def _cylinder_3d(ax: Axes, c: np.ndarray, radius: float, grow: float, top: float,
                 bottom: float, alpha: float) -> None:
    a, z = np.meshgrid(np.linspace(0, 2 * np.pi, 17), np.linspace(top, bottom, 5))
    ax.plot_wireframe(c[0] + radius * np.cos(a), c[1] + radius * np.sin(a), z,
                      color=OBSTACLE_COLOR, linewidth=0.5, alpha=alpha, gid="obstacle",
                      label=_once(ax, "obstacle"))
    a = np.linspace(0, 2 * np.pi, 61)
    R = radius + grow
    for zr in (top, bottom):
        ax.plot(c[0] + R * np.cos(a), c[1] + R * np.sin(a), np.full_like(a, zr),
                gid="obstacle_inflated", alpha=alpha,
                label=_once(ax, "obstacle + hull radius + margin"), **INFLATED_STYLE)


def _once(ax: Axes, label: str) -> str:
    """``label`` the first time an artist of the axes carries it, ``"_nolegend_"`` after."""
    have = {a.get_label() for a in (*ax.lines, *ax.patches, *ax.collections)}
    return "_nolegend_" if label in have else label


def _same_workspace(a: dict, b: dict) -> bool:
    (la, ha), (lb, hb) = workspace_bounds(a), workspace_bounds(b)
    return bool(np.array_equal(la, lb) and np.array_equal(ha, hb))


def _workspace_box(ax: Axes, ws: dict, label: str) -> None:
    """The xy part of the workspace: a dashed box, or dashed lines on a bounded axis only."""
    lo, hi = workspace_bounds(ws)
    bx, by = np.isfinite(lo[0]) and np.isfinite(hi[0]), np.isfinite(lo[1]) and np.isfinite(hi[1])
    if bx and by:
        box = Rectangle((lo[0], lo[1]), hi[0] - lo[0], hi[1] - lo[1], fill=False,
                        label=label, gid="workspace", **LIMIT_STYLE)
        ax.add_patch(box)
        return
    for bounded, bounds, line in ((bx, (lo[0], hi[0]), ax.axvline),
                                  (by, (lo[1], hi[1]), ax.axhline)):
        if bounded:
            for v in bounds:
                line(v, gid="workspace", label=label, **LIMIT_STYLE)
                label = "_nolegend_"


def _limit_values(runs: list[_Run], key: str, i: int) -> list[float]:
    """Distinct bounds ``limits[key][i]`` over the runs that know them."""
    vals: list[float] = []
    for r in runs:
        try:
            v = float(r.limits[key][i])  # type: ignore[index]
        except (TypeError, KeyError, IndexError, ValueError):
            continue
        if v not in vals and math.isfinite(v):
            vals.append(v)
    return vals


def _limit_lines(ax: Axes, values: list[float], label: str) -> None:
    """Dashed lines at ``+-value``; one legend entry per figure."""
    for v in values:
        for s in (1.0, -1.0):
            ax.axhline(s * v, gid="limit", label=label, **LIMIT_STYLE)
            label = "_nolegend_"


def _plot_inputs(ax: Axes, runs: list[_Run], i: int) -> None:
    for r in runs:
        # tau(k) is held on [t_k, t_k+1): a step plot shows what the plant received
        ax.step(r.result.time, r.result.tau[:, i], where="post", color=r.color, label=r.label)
    _limit_lines(ax, _limit_values(runs, "tau_max", i), r"limit $\pm\tau_{max}$")
    _ylabel(ax, *INPUTS[i])


def _references(runs: list[_Run]) -> list[tuple[str, str, str, np.ndarray]]:
    """Distinct references to draw: ``(kind, label, color, rows)``.

    A desired trajectory shared by all runs is drawn once, in near-black; a reachable
    reference is drawn only where it differs from its run's desired one.
    """
    desired: list[tuple[_Run, np.ndarray]] = []
    for r in runs:
        if not any(_same_rows(r.result.desired, d) for _, d in desired):
            desired.append((r, r.result.desired))
    out = []
    for r, d in desired:
        if len(desired) == 1:
            out.append(("desired", r"desired $y^d$", DESIRED_COLOR, d))
        else:
            out.append(("desired", rf"desired $y^d$, {r.label}", r.color, d))
    for r in runs:
        reach = r.result.reachable
        if _same_rows(reach, r.result.desired) or not np.any(np.isfinite(reach)):
            continue
        label = r"reachable $r$" if len(runs) == 1 else rf"reachable $r$, {r.label}"
        out.append(("reachable", label, r.color, reach))
    return out


def _ref_time(runs: list[_Run], ref: np.ndarray) -> np.ndarray:
    for r in runs:
        if ref is r.result.desired or ref is r.result.reachable:
            return r.result.time
    raise LookupError("reference without a run")  # pragma: no cover - internal invariant


def _same_rows(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and bool(np.allclose(a, b, rtol=0.0, atol=1e-6, equal_nan=True))


def _columns_equal(a: np.ndarray) -> bool:
    return a.size == 0 or bool(np.allclose(a, a[:, :1], rtol=0.0, atol=1e-12, equal_nan=True))


def _time_span(result: SimulationResult) -> tuple[float, float, float] | None:
    """``(first, last, tolerance)`` of the finite times, s; tolerance is half a step."""
    t = result.time[np.isfinite(result.time)]
    if t.size == 0:
        return None
    step = float(np.median(np.diff(t))) if t.size > 1 else float(
        (result.metadata or {}).get("Ts") or 0.0)
    return float(t[0]), float(t[-1]), 0.5 * step


def _nearest_row(result: SimulationResult, t: float) -> int | None:
    """Row whose time is nearest ``t``, or None when ``t`` is outside the run."""
    span = _time_span(result)
    if span is None or not span[0] - span[2] <= t <= span[1] + span[2]:
        return None
    dist = np.abs(result.time - t)
    return int(np.nanargmin(dist))


def _min_span_3d(ax: Axes, fraction: float = 0.1) -> None:
    """Give every axis at least ``fraction`` of the largest span, so that millimetre noise
    on a planar path is not blown up to the full height of the box."""
    lims = [ax.get_xlim3d(), ax.get_ylim3d(), ax.get_zlim3d()]
    least = fraction * max(hi - lo for lo, hi in lims)
    setters = (ax.set_xlim3d, ax.set_ylim3d, ax.set_zlim3d)
    for (lo, hi), setter in zip(lims, setters, strict=True):
        if hi - lo < least:
            mid = 0.5 * (lo + hi)
            setter(mid - 0.5 * least, mid + 0.5 * least)


def _figure(size: tuple[float, float]) -> tuple[Figure, Axes]:
    fig = Figure(figsize=size, layout="constrained")
    FigureCanvasAgg(fig)
    return fig, fig.add_subplot()


def _grid(
    size: tuple[float, float], ncols: int = 2, sharex: bool = True
) -> tuple[Figure, np.ndarray]:
    """A 3-row grid sharing the time axis; the bottom row carries the axis label."""
    fig = Figure(figsize=size, layout="constrained")
    FigureCanvasAgg(fig)
    axs = fig.subplots(3, ncols, sharex=sharex, squeeze=False)
    for ax in axs[-1]:
        ax.set_xlabel(TIME_LABEL)
    return fig, axs


def _by_dof(axs: np.ndarray) -> list[Axes]:
    """Axes in DoF order: first column X, Y, Z (or u, v, w), second column K, M, N."""
    return [axs[i % 3, i // 3] for i in range(6)]


def _ylabel(ax: Axes, name: str, unit: str) -> None:
    ax.set_ylabel(f"{name} ({unit})")


def _mark_ends(ax: Axes, r: _Run, *coords: np.ndarray) -> None:
    """Start (circle) and last finite point (square) of a path."""
    ok = np.all([np.isfinite(c) for c in coords], axis=0)
    if not np.any(ok):
        return
    first, last = np.argmax(ok), len(ok) - 1 - np.argmax(ok[::-1])
    ax.plot(*[[c[first]] for c in coords], marker="o", color=r.color, markersize=5,
            linestyle="none", label="_nolegend_")
    ax.plot(*[[c[last]] for c in coords], marker="s", color=r.color, markersize=5,
            linestyle="none", label="_nolegend_")


def _figure_legend(fig: Figure, axes) -> None:
    """One legend below the panels with every distinct label of the figure."""
    handles: dict[str, Line2D] = {}
    for ax in axes:
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            handles.setdefault(lab, h)
    if handles:
        fig.legend(list(handles.values()), list(handles), loc="outside lower center",
                   ncols=min(len(handles), 4))

"""Benchmark of the control step: replay one run's states through fresh controllers.

The bench takes the state sequence of a closed-loop run (a log written by ``auvctl
simulate``, or one run of the scenario made here and cached under
``outputs/bench-replay-<scenario>.h5``) and feeds it, step by step, to a freshly built
controller: ``x(k)``, ``x(k-1)`` and ``tau(k-1)`` all come from the log, never from the
controller under test, so every solver and formulation sees exactly the same sequence of
problems. Each ``controller.step`` is timed with `time.perf_counter`.

Reported, per phase of the reference (``trajectory``, ``transition``, ``hold``) and overall:
median, p90, p99 and max of the step time and of its parts (the LPV model and parameter
update, i.e. the step minus its QP solve calls; the governor (20); the MPC (22)), solver
iterations, how often the governor was skipped, fallbacks; the one-time build time of the
problems and the first step (CVXPY compiles each problem on its first solve). Several
solvers, formulations and interfaces (``solver.interface``) are compared with the Clarabel
default path (largest ``|tau(k)|`` difference). The plant's control interval is timed
against the numpy reference path of the same model. Optionally a whole run is split into
its parts in this process, and a full ``auvctl simulate`` of the scenario runs in a
subprocess for its wall time, real-time factor, peak memory and log size.

Step 0 carries the compile time, so it is reported on its own (``first_step_ms``) and left
out of the step statistics. Times are in ms, sizes in MB (1e6 bytes).

Modules: `variants` (what is compared, and which combinations exist), `replay` (the
replayed sequence and replaying a controller), `stats`, `plant`, `whole` (a whole run in
parts; ``simulate`` in a subprocess), `machine`, `report` (the typed report and its JSON
file), `tables` (its rendering on a terminal) and `run` (`run_bench`).
"""

from auvctl.bench.replay import ReplayRun, load_replay, replay_controller, replay_variant
from auvctl.bench.report import AGREEMENT_TOLERANCE, BenchReport, write_report
from auvctl.bench.run import load_bench_scenario, run_bench
from auvctl.bench.stats import agreement, median_over_repeats, step_statistics
from auvctl.bench.variants import Variant, resolve_solvers
from auvctl.bench.whole import run_shares

__all__ = [
    "AGREEMENT_TOLERANCE", "BenchReport", "ReplayRun", "Variant", "agreement",
    "load_bench_scenario", "load_replay", "median_over_repeats", "replay_controller",
    "replay_variant", "resolve_solvers", "run_bench", "run_shares", "step_statistics",
    "write_report",
]

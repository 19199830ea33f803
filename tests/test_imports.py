"""The core (simulator, log, metrics, plots, scenario, vehicle) loads without the solver
stack, and the controllers still load from ``auvctl.controller`` when asked for."""

from __future__ import annotations

import os

from cli_helpers import fresh_python

CORE = ("auvctl.simulator", "auvctl.log", "auvctl.metrics", "auvctl.plots",
        "auvctl.scenario", "auvctl.vehicle")


def _loaded_after(code: str) -> set[str]:
    """Top-level module names in ``sys.modules`` after running ``code`` in a fresh
    interpreter (this process has loaded CVXPY long ago)."""
    out = fresh_python(f"{code}\nimport sys\nprint(' '.join(sys.modules))")
    return {name.split(".")[0] for name in out.split()}


def test_the_core_does_not_import_the_solver_stack():
    loaded = _loaded_after("\n".join(f"import {m}" for m in CORE))
    assert "auvctl" in loaded  # the imports ran
    assert not loaded & {"cvxpy", "clarabel", "osqp", "daqp", "piqp", "scs"}


def test_the_bench_report_loads_without_the_solver_stack():
    # the report and its tables read a bench.json; CVXPY loads when solvers are resolved
    loaded = _loaded_after("import auvctl.bench.report\nimport auvctl.bench.tables\n"
                           "import auvctl.bench")
    assert "auvctl" in loaded
    assert not loaded & {"cvxpy", "clarabel", "osqp", "daqp", "piqp", "scs"}


def test_the_controllers_load_on_first_use():
    # the names resolve lazily; the controllers' modules are numpy, and CVXPY loads with
    # the first CVXPY solver (the default controller's), not before
    loaded = _loaded_after(
        "import sys\n"
        "import auvctl.controller as c\n"
        "assert 'cvxpy' not in sys.modules\n"
        "from auvctl.controller import build_controller, VelocityFormMPC\n"
        "assert build_controller.__module__ == 'auvctl.controller.factory'\n"
        "assert VelocityFormMPC.__module__ == 'auvctl.controller.velocity_mpc'\n"
        "assert 'cvxpy' not in sys.modules\n"
        "from auvctl.run import build_run\n"
        "from auvctl.scenario import load_scenario\n"
        "build_run(load_scenario('case1_spiral'))\n")
    assert "cvxpy" in loaded


def test_the_command_line_sizes_blas_to_one_thread_before_numpy_loads():
    # BLAS reads its thread count once, when numpy loads it: the command line module must
    # not import numpy before `main` sets it; a user's own setting is kept
    code = ("import os, sys\n"
            "import auvctl.cli as cli\n"
            "assert 'numpy' not in sys.modules\n"
            "cli.one_blas_thread()\n"
            "print(os.environ['OPENBLAS_NUM_THREADS'], os.environ['MKL_NUM_THREADS'])\n")
    env = {k: v for k, v in os.environ.items()
           if k not in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "OMP_NUM_THREADS")}
    assert fresh_python(code, env).split() == ["1", "1"]
    assert fresh_python(code, {**env, "OPENBLAS_NUM_THREADS": "2"}).split() == ["2", "1"]

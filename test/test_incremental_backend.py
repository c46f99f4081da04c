"""The back end with the incremental solver (``solver_mode``), fed as the node's timer would."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from posegraph_ros.backend import Backend
from posegraph_ros.backend.config import Config
from posegraph_ros.bench.online import feed, stream_from_graph
from posegraph_ros.core import se2
from posegraph_ros.core.graph import FactorKind
from posegraph_ros.core.incremental import IncrementalSolver
from posegraph_ros.core.solver import Solver, SolverOptions, chi2
from posegraph_ros.offline.simulate import simulate_manhattan

EVERY_MESSAGE = {
    "min_translation_m": 0.0,
    "min_rotation_rad": 0.0,
    "optimize_on_loop_closure": False,
    "covariance_mode": "message",
}
EXACT = SolverOptions(rel_chi2_tol=1e-10, max_iterations=100)


def _backend(**overrides) -> Backend:
    return Backend(Config.from_dict({**EVERY_MESSAGE, **overrides}))


def _stream(n: int = 600, seed: int = 2):
    return stream_from_graph("sim", simulate_manhattan(n, seed=seed).to_graph())


def test_default_mode_is_incremental():
    b = _backend()
    assert b.config.solver_mode == "incremental"
    assert isinstance(b._get_solver(), IncrementalSolver)
    assert isinstance(_backend(solver_mode="batch")._get_solver(), Solver)


def test_timer_ticks_stay_near_the_optimum_and_optimize_is_exact():
    stream = _stream()
    b = _backend()
    reference = Solver(EXACT)
    n = stream.stamps_ns.shape[0]
    worst = 0.0
    online = 0
    for t, lo in enumerate(range(0, n, 10)):
        feed(b, stream, lo, min(n, lo + 10))
        result = b.optimize(skip_if_settled=True)
        online += result is not None and result.linear_solver == "incremental"
        if t % 6 == 0 and b.num_factors:
            g = b.graph_snapshot()
            optimum = reference.solve(g, g.poses_xyt.copy()).final_chi2
            # Relative to the optimum, with a floor for the first ticks (chi2 near 0).
            worst = max(worst, (chi2(g) - optimum) / max(optimum, 1e-3))
    assert worst <= 1e-3
    assert online > 20  # the timer's solves were incremental ticks
    # ~/optimize right after the ticks (nothing changed): still an exact solve, the batch optimum.
    g = b.graph_snapshot()
    batch = reference.solve(g, g.poses_xyt.copy())
    result = b.optimize()
    assert result is not None and result.linear_solver != "incremental"
    assert abs(result.final_chi2 - batch.final_chi2) <= 1e-6 * batch.final_chi2
    assert b.optimize() is None  # now exact and unchanged
    b.add_odometry(int(stream.stamps_ns[-1]) + 100_000_000, stream.odom_xyt[-1] + [0.5, 0, 0])
    result = b.optimize()  # and after a change
    assert result.linear_solver != "incremental"
    g = b.graph_snapshot()
    batch = reference.solve(g, g.poses_xyt.copy())
    assert abs(result.final_chi2 - batch.final_chi2) <= 1e-6 * batch.final_chi2
    assert b.diagnostics()["solver_fallbacks"] == 0
    # The newest keyframe's covariance came from the solve (finite, positive definite).
    _, _, cov = b.latest_pose()
    assert np.all(np.linalg.eigvalsh(cov) > 0)


def test_reset_load_and_parameter_change_rebuild_the_incremental_state(tmp_path):
    stream = _stream(300)
    b = _backend()
    for lo in range(0, 200, 10):
        feed(b, stream, lo, lo + 10)
        b.optimize(skip_if_settled=True)
    solver = b._get_solver()

    def restarts() -> int:  # rebuilds from no state (invalidated), not by a limit
        return solver.rebuild_reasons.get("no state", 0)

    before = restarts()
    b.save(tmp_path / "g.g2o")
    # A load: the state restarts from the loaded graph (not extended).
    b.load(tmp_path / "g.g2o")
    feed(b, stream, 200, 210)
    b.optimize(skip_if_settled=True)
    assert restarts() == before + 1
    # A reset: an empty graph that grows again.
    b.reset()
    feed(b, stream, 0, 20)
    b.optimize(skip_if_settled=True)
    assert restarts() == before + 2
    # New parameters: a new solver with them.
    b.update_config(b.config.replace(robust_kernel="cauchy"))
    feed(b, stream, 20, 30)
    b.optimize(skip_if_settled=True)
    assert b._get_solver() is not solver
    assert b._get_solver().options.robust_kernel == "cauchy"


def test_fallbacks_are_counted_in_the_diagnostics(monkeypatch):
    stream = _stream(200)
    b = _backend()
    for lo in range(0, 100, 10):
        feed(b, stream, lo, lo + 10)
        b.optimize(skip_if_settled=True)
    solver = b._get_solver()

    def broken(*_args, **_kwargs):
        raise np.linalg.LinAlgError("injected")

    monkeypatch.setattr(solver, "_reduced_step", broken)
    feed(b, stream, 100, 110)
    result = b.optimize(skip_if_settled=True)
    assert result is not None and "batch fallback" in result.reason
    assert b.diagnostics()["solver_fallbacks"] == 1
    assert b.diagnostics()["last_solve"]["applied"]


@pytest.mark.parametrize("kernel", ["dcs", "cauchy"])
def test_gate_and_robust_kernels_work_with_incremental_ticks(kernel):
    from posegraph_ros.core.gating import chi2_threshold

    stream = _stream(300, seed=4)
    b = _backend(loop_chi2_gate=chi2_threshold(0.999), robust_kernel=kernel, robust_scale=2.0)
    for lo in range(0, 300, 10):
        feed(b, stream, lo, lo + 10)
        b.optimize(skip_if_settled=True)
    g = b.graph_snapshot()
    # A false closure (3 m and 1 rad off the estimate) is rejected by the gate.
    z_false = se2.between(g.poses_xyt[20][None], g.poses_xyt[250][None])[0] + [3.0, -2.0, 1.0]
    status = b.add_loop_closure(
        int(stream.stamps_ns[20]), int(stream.stamps_ns[250]), z_false, np.diag([0.01, 0.01, 1e-3])
    )
    assert not status.accepted and status.reason == "chi2_gate"
    # A true one goes in, and the next tick is still near the optimum.
    z_true = se2.between(g.poses_xyt[30][None], g.poses_xyt[260][None])[0]
    assert b.add_loop_closure(
        int(stream.stamps_ns[30]), int(stream.stamps_ns[260]), z_true, np.diag([0.01, 0.01, 1e-3])
    ).accepted
    result = b.optimize(skip_if_settled=True)
    assert result is not None and result.loop_weights is not None
    g = b.graph_snapshot()
    optimum = Solver(
        SolverOptions(
            rel_chi2_tol=1e-10, max_iterations=100, robust_kernel=kernel, robust_scale=2.0
        )
    ).solve(g, g.poses_xyt.copy())
    assert result.final_chi2 <= optimum.final_chi2 * (1 + 1e-3)


def test_bench_stream_reproduces_the_graph_in_the_back_end():
    sim = simulate_manhattan(80, seed=6)
    source = sim.to_graph()
    stream = stream_from_graph("sim", source)
    b = _backend()
    feed(b, stream, 0, 80)
    g = b.graph_snapshot()
    relative = np.flatnonzero(g.factor_kind != FactorKind.PRIOR)  # the back end's own anchor
    assert g.num_poses == 80 and relative.shape[0] == source.num_factors
    # Same measurements and information (message covariances, every message a keyframe).
    a = np.lexsort((source.factor_i, source.factor_j))
    c = relative[np.lexsort((g.factor_i[relative], g.factor_j[relative]))]
    np.testing.assert_array_equal(source.factor_i[a], g.factor_i[c])
    np.testing.assert_allclose(source.factor_z_xyt[a], g.factor_z_xyt[c], atol=1e-9)
    scale = np.abs(source.factor_info[a]).max(axis=(1, 2))[:, None, None]
    np.testing.assert_allclose(source.factor_info[a] / scale, g.factor_info[c] / scale, atol=1e-9)


def _run_fresh(script: str, env: dict[str, str] | None = None) -> dict:
    """Run ``script`` in a fresh interpreter on this tree's sources; its last line as JSON."""
    out = subprocess.run(
        [sys.executable, "-c", script],
        cwd=Path(__file__).resolve().parents[1],
        env=env,
        capture_output=True,
        text=True,
        check=True,
        timeout=300,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


_BLAS_THREADS_SCRIPT = """
import ctypes, json, os
from posegraph_ros.backend import Backend
from posegraph_ros.backend.config import Config
from posegraph_ros.bench.online import feed, stream_from_graph
from posegraph_ros.core import linear
from posegraph_ros.offline.simulate import simulate_manhattan

stream = stream_from_graph("sim", simulate_manhattan(60, seed=1).to_graph())
b = Backend(Config.from_dict({"min_translation_m": 0.0, "min_rotation_rad": 0.0,
                              "optimize_on_loop_closure": False}))
feed(b, stream, 0, 60)
result = b.optimize(skip_if_settled=True)  # an online tick: the batch path never ran
counts = {}
for path in linear._loaded_openblas_paths():
    library = ctypes.CDLL(path, mode=os.RTLD_NOLOAD)
    for name in ("openblas_get_num_threads", "scipy_openblas_get_num_threads64_",
                 "scipy_openblas_get_num_threads"):
        getter = getattr(library, name, None)
        if getter is not None:
            counts[path] = int(getter())
            break
print(json.dumps({"linear_solver": result.linear_solver, "counts": counts}))
"""


@pytest.mark.skipif((os.cpu_count() or 1) < 2, reason="one core: OpenBLAS starts one thread")
def test_an_online_tick_runs_with_one_blas_thread():
    # A fresh process: the limit is applied once per process (another test may have set it).
    env = {
        k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")
    }
    report = _run_fresh(_BLAS_THREADS_SCRIPT, env)
    assert report["linear_solver"] == "incremental"
    assert report["counts"], "no OpenBLAS found in the process"
    assert set(report["counts"].values()) == {1}, report["counts"]


_NO_COMPILE_SCRIPT = """
import json
from numba.core import dispatcher
from posegraph_ros.backend import Backend
from posegraph_ros.backend.config import Config
from posegraph_ros.bench.online import feed, stream_from_graph
from posegraph_ros.offline.simulate import simulate_manhattan

stream = stream_from_graph("sim", simulate_manhattan(1500, seed=4).to_graph())
b = Backend(Config.from_dict({"min_translation_m": 0.0, "min_rotation_rad": 0.0,
                              "optimize_on_loop_closure": False}))
b._get_solver()  # start-up: every kernel is loaded here
compiled = []
original = dispatcher.Dispatcher._compile_for_args
def spy(self, *args, **kwargs):
    compiled.append(self.py_func.__name__)
    return original(self, *args, **kwargs)
dispatcher.Dispatcher._compile_for_args = spy
for lo in range(0, 1500, 10):
    feed(b, stream, lo, lo + 10)
    b.optimize(skip_if_settled=True)
b.optimize()  # the exact final solve
print(json.dumps({"compiled": compiled, "rebuilds": b._get_solver().rebuilds}))
"""


def test_no_kernel_is_compiled_or_loaded_inside_a_solve():
    """Every tick's arrays have the types start-up loaded the kernels for.

    A new type (a read-only or non-contiguous view, another dtype) makes numba
    compile, or load from its cache, another version inside a tick: tens of
    milliseconds, once per process (a fresh one here: this one has others).
    """
    report = _run_fresh(_NO_COMPILE_SCRIPT)
    assert report["rebuilds"] > 1  # the stream exercised rebuilds and updates
    assert report["compiled"] == []

"""Solver safety at back-end level: no prior, disconnected poses, zero-information directions.

The input path cannot build these graphs (the first keyframe always gets a
prior, every keyframe is chained, every covariance is floored), so they are
loaded from a save or injected into the graph; the back end's guard around the
solver is what is under test: no crash, no hang, no NaN, chi2 never higher than
the estimate it replaces, a clear warning.
"""

from __future__ import annotations

import json
import logging
import threading

import numpy as np
from test_backend import loop_backend
from test_bad_input import graph_arrays

from posegraph_ros.backend import Backend
from posegraph_ros.core.solver import chi2

SOLVE_TIMEOUT_SEC = 60.0  # generous: "no hang" on a loaded 2-core machine


def solve_bounded(b: Backend):
    """``b.optimize()`` in a thread; fails the test if it does not return."""
    out: dict = {}
    thread = threading.Thread(target=lambda: out.setdefault("result", b.optimize()))
    thread.start()
    thread.join(SOLVE_TIMEOUT_SEC)
    assert not thread.is_alive(), "optimize() hung"
    return out.get("result")


def assert_sound(b: Backend, chi2_before: float) -> None:
    g = b.graph_snapshot()
    assert np.all(np.isfinite(g.poses_xyt))
    assert np.all(np.isfinite(b.path()[1]))
    assert chi2(g) <= chi2_before * (1 + 1e-12) + 1e-12


def test_save_without_prior_loads_and_solves_with_gauge_held(tmp_path, caplog):
    b, _ = loop_backend()
    b.optimize()
    path = tmp_path / "noprior.g2o"
    b.save(path)
    side = tmp_path / "noprior.g2o.json"
    record = json.loads(side.read_text())
    graph = record["graph"]
    assert graph["factor_kind"][0] == 2  # the first keyframe's prior
    for key in ("factor_i", "factor_j", "factor_z_xyt", "factor_info", "factor_kind"):
        graph[key] = graph[key][1:]
    record["chain_next_factor"] = [f - 1 if f >= 0 else f for f in record["chain_next_factor"]]
    side.write_text(json.dumps(record))
    loaded = Backend.from_file(path, b.config)
    start = graph_arrays(loaded)
    chi2_before = chi2(loaded.graph_snapshot())
    with caplog.at_level(logging.WARNING):
        result = solve_bounded(loaded)
    assert result is not None
    assert_sound(loaded, chi2_before)
    if result.success:
        # The solver fixes the gauge itself and says so.
        assert any("no prior" in r.getMessage() for r in caplog.records)
        assert (
            loaded.graph_snapshot().poses_xyt[0].tolist()
            == b.graph_snapshot().poses_xyt[0].tolist()
        )
    else:
        assert graph_arrays(loaded) == start


def test_disconnected_pose_keeps_previous_estimate_with_warning(caplog):
    b, _ = loop_backend()
    assert b.optimize().success
    # Inject a pose no factor reaches (a graph the input path cannot build).
    with b._lock:
        b._graph.add_pose(np.array([100.0, 0.0, 0.0]), 1)
        b._touch_structure()
    before = graph_arrays(b)
    chi2_before = chi2(b.graph_snapshot())
    with caplog.at_level(logging.WARNING, logger="posegraph_ros.backend"):
        solve_bounded(b)
    assert graph_arrays(b) == before
    assert_sound(b, chi2_before)
    d = b.diagnostics()
    assert d["solve_failures"] == 1 and d["last_solve"]["applied"] is False
    warned = [
        r.getMessage() for r in caplog.records if "keeping the previous estimate" in r.getMessage()
    ]
    assert warned and "not connected" in warned[0]
    # Nothing changed since: the same graph is not retried (no busy loop).
    assert b.optimize() is None


def test_zero_information_direction_never_gives_nan_or_higher_chi2(caplog):
    b, _ = loop_backend()
    assert b.optimize().success
    stamps = b.graph_snapshot().stamps_ns
    assert b.add_loop_closure(int(stamps[3]), int(stamps[9]), np.zeros(3)).accepted
    with b._lock:
        # No factor informs any heading: the yaw directions have zero information.
        for f, info in enumerate(b._graph.factor_info.copy()):
            info[2, :] = info[:, 2] = 0.0
            b._graph.set_factor(f, info=info)
        b._touch_structure()
    chi2_before = chi2(b.graph_snapshot())
    before = graph_arrays(b)
    with caplog.at_level(logging.WARNING, logger="posegraph_ros.backend"):
        solve_bounded(b)
    assert_sound(b, chi2_before)
    record = b.diagnostics()["last_solve"]
    if not record["applied"]:
        assert graph_arrays(b) == before
        assert any("keeping the previous estimate" in r.getMessage() for r in caplog.records)


def test_resolving_a_converged_graph_never_raises_chi2(tmp_path):
    b, _ = loop_backend()
    assert b.optimize().success
    path = tmp_path / "converged.g2o"
    b.save(path)
    again = Backend.from_file(path, b.config)  # a load asks for one more solve
    chi2_before = chi2(again.graph_snapshot())
    for _ in range(3):
        solve_bounded(again)
        assert_sound(again, chi2_before)
        chi2_before = chi2(again.graph_snapshot())

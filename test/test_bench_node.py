"""bench_node's ingestion part forces real solves and reports them; its DDS domain choice."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import rclpy_helpers
from rclpy.callback_groups import ReentrantCallbackGroup

from posegraph_ros.backend import Backend
from posegraph_ros.bench import node as bench_node
from posegraph_ros.bench.node import ForcedSolves


def test_solve_trigger_names_what_session_asked_for() -> None:
    # The arguments Session.solve passes for the timer, a closure and ~/optimize.
    assert bench_node.solve_trigger({"skip_if_settled": True, "online": True}) == "timer"
    assert bench_node.solve_trigger({"skip_if_settled": False, "online": True}) == "closure"
    assert bench_node.solve_trigger({"skip_if_settled": False, "online": False}) == "optimize"
    assert bench_node.solve_trigger({}) == "optimize"


def test_count_values_keeps_first_occurrence_order() -> None:
    assert bench_node.count_values(["ok", "queued", "ok"]) == {"ok": 2, "queued": 1}
    assert list(bench_node.count_values(["b", "a", "b"])) == ["b", "a"]


def test_overlap_summary_counts_solves_touching_the_window() -> None:
    solves = [
        (0.0, 0.9, 0.9),  # ends before the window
        (0.5, 1.5, 1.0),  # runs into it
        (2.0, 2.2, 0.2),  # inside
        (2.9, 3.5, 0.6),  # runs out of it
        (3.0, 3.1, 0.1),  # starts at its end: not during
    ]
    triggers = ["timer", "closure", "closure", "optimize", "timer"]
    out = bench_node.overlap_summary(solves, triggers, 1.0, 3.0)
    assert out["solves_during_ingestion"] == 3
    assert out["solves_during_ingestion_by_trigger"] == {"closure": 2, "optimize": 1}
    assert out["solves_per_s_during_ingestion"] == 1.5
    assert out["solve_time_during_ingestion"]["median_ms"] == 600.0


def test_closure_routes_split_arrival_to_path_at_the_solve() -> None:
    closures = [(1.0, True), (1.5, False), (2.05, True), (2.1, True), (9.0, True)]
    solves = [(1.2, 1.4, 0.15), (2.0, 2.3, 0.25), (2.4, 2.6, 0.2)]
    paths = [1.3, 1.45, 2.35, 2.65, 2.7]
    routes = bench_node.closure_routes(closures, solves, paths)
    # 1.0: solve 1.2-1.4 (the Path at 1.3 came before its end), Path 1.45. 1.5 refused.
    # 2.05 and 2.1: the solve running at their arrival does not count; 2.4-2.6, Path 2.65.
    # 9.0: no solve after it.
    np.testing.assert_allclose(routes.total, [0.45, 0.6, 0.55])
    np.testing.assert_allclose(routes.wait, [0.2, 0.35, 0.3])
    np.testing.assert_allclose(routes.solve, [0.2, 0.2, 0.2])
    np.testing.assert_allclose(routes.publish, [0.05, 0.05, 0.05])


def test_closure_schedule_spacing_and_lag() -> None:
    forced = ForcedSolves(closure_hz=2.0, closure_lag=1000)
    # 5,000 msg/s, 2 closures/s: one every 2,500 messages, each back 1,000 messages.
    assert bench_node.closure_schedule(10_000, 5_000.0, forced, 25) == {
        2500: (1499, 2499),
        5000: (3999, 4999),
        7500: (6499, 7499),
    }
    assert bench_node.closure_schedule(10_000, 5_000.0, ForcedSolves(closure_hz=0.0), 25) == {}


def test_ingestion_overlaps_forced_solves() -> None:
    # Chain growth alone leaves the estimate settled (the timer skips): closures and
    # ~/optimize calls must make the node solve while odometry streams in.
    domain = rclpy_helpers.next_domain_id()
    closures = bench_node.bench_ingestion(
        2_000, 2_000.0, 200, 0, domain, ForcedSolves(closure_hz=4.0, closure_lag=200)
    )
    assert closures["lost"] == 0
    assert closures["closures_sent"] == 3
    assert closures["closures_received"] == closures["closures_accepted"] == 3
    assert set(closures["closure_outcomes"]) <= {"ok", "queued"}
    assert closures["solves_during_ingestion_by_trigger"].get("closure", 0) >= 1
    assert closures["domain_id"] == domain
    calls = bench_node.bench_ingestion(
        2_000,
        2_000.0,
        200,
        0,
        rclpy_helpers.next_domain_id(),
        ForcedSolves(closure_hz=0.0, optimize_hz=5.0),
    )
    assert calls["closures_sent"] == 0
    assert calls["optimize_calls"] >= 2
    assert calls["solves_during_ingestion_by_trigger"].get("optimize", 0) >= 1


def test_preload_runs_before_the_node_spins_and_leaves_an_online_solve() -> None:
    # The optimize timer must not solve a half-fed graph: the preload happens before
    # the executor thread exists, and ends with an online tick of the whole graph.
    stream = bench_node.simulated_stream(300, 0)
    seen: dict[str, object] = {}

    def before_spin(backend: Backend) -> None:
        seen["spinning"] = any(t.name == "bench-spin" for t in threading.enumerate())
        bench_node.preload_stream(backend, stream, 300)
        seen["solves"] = backend.diagnostics()["solves"]

    live = bench_node.LiveNode({}, rclpy_helpers.next_domain_id(), before_spin)
    try:
        backend = live.node.backend
        assert seen == {"spinning": False, "solves": 2}  # the exact solve, then the online tick
        assert backend.num_poses == 300
        assert backend.last_solve is not None and backend.last_solve.applied
        assert not backend.changed  # nothing left for the first live solve but the live input
    finally:
        live.close()


def test_close_shuts_the_executor_down_only_once_its_callbacks_finished() -> None:
    # Jazzy's Executor.shutdown does not wait for running callbacks; one starting or
    # ending after it met a destroyed guard condition ("exception was never retrieved").
    live = bench_node.LiveNode({}, rclpy_helpers.next_domain_id())
    started, finished = threading.Event(), threading.Event()

    def slow() -> None:
        started.set()
        time.sleep(0.3)
        finished.set()

    live.driver.create_timer(0.01, slow, callback_group=ReentrantCallbackGroup())
    at_shutdown: dict[str, object] = {}
    shutdown = live.executor.shutdown

    def recorded_shutdown(*args: object, **kwargs: object) -> bool:
        at_shutdown["finished"] = finished.is_set()
        at_shutdown["in_flight"] = sum(not t.done() for t in live.executor._futures)
        at_shutdown["nodes"] = len(live.executor.get_nodes())
        return shutdown(*args, **kwargs)

    live.executor.shutdown = recorded_shutdown
    assert started.wait(10.0)
    live.close()
    assert at_shutdown == {"finished": True, "in_flight": 0, "nodes": 0}


@pytest.mark.parametrize("module", ["posegraph_ros.bench.node", "posegraph_ros.bench.soak"])
def test_bench_refuses_an_invalid_domain_id(module: str) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", module, "--domain-id", "150"],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 2
    assert "not valid with Fast DDS" in proc.stderr

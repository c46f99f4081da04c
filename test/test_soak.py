"""Soak: 10 sim minutes at 10x into the live node; nothing lost, it keeps up, memory bounded.

The in-process node runs on ``use_sim_time``; ``posegraph_ros.bench.soak``
drives it with ``/clock`` at 10x wall time, 100 Hz odometry of laps around a
rectangle and 1 Hz loop closures to the state one lap back (60,000 odometry
messages, 573 closures: the first lap has nothing to close against).
"""

from __future__ import annotations

import math
import os

import pytest
from rclpy_helpers import next_domain_id

from posegraph_ros.bench import soak as bench_soak
from posegraph_ros.bench.soak import ODOM_RATE_HZ, SoakResult

SIM_SEC = 600.0
SPEEDUP = 10.0
# The odometry history must cover the same sim time as the default depth of
# 1,000 does at real time (10 s of 100 Hz): at 10x that takes 10x the depth.
ODOM_QOS_DEPTH = 10 * 1000
# "Keeps up", without a wall-clock window: a node that keeps up drains what waits
# (odometry not yet taken, closures not yet applied) again and again: it holds
# messages back only while one solve or one Path publish has the interpreter, or
# while the machine is busy with something else. One that does not keep up falls
# further behind every second and never drains. So in each of the last quarter's
# DRAIN_WINDOWS windows (50 sim s, 5 s of wall time each) what waits must, at least
# once, come down to what arrives in LAG_BOUND_SIM_SEC (five optimize periods). A
# node ingesting even 10 % too slowly is thousands of messages behind by then, and
# never comes back; a stall of a few seconds of a loaded machine does not fail it.
LAG_BOUND_SIM_SEC = 5.0
DRAIN_WINDOWS = 3
# Memory: growth over the second half must be explained by the graph. Per pose
# added: its column of the Cholesky factor, with closures spanning one lap
# (~150 poses: 150 x 3 x 3 doubles x 8 B ~ 11 KB), plus its rows in the graph,
# the Jacobians and H (~2 KB); rounded up to 16 KB. Plus a fixed 16 MB for the
# allocator's high-water mark (freed transients of the last solves and Paths
# stay mapped). A leak per message (30,000 in the second half) of even 1 KB
# would exceed both together.
RSS_BUDGET_PER_POSE_MB = 16.0 / 1024.0
RSS_BUDGET_FIXED_MB = 16.0


@pytest.fixture(scope="module")
def soak() -> SoakResult:
    # The harness owns its context; domain and namespace keep it apart from
    # other tests (/clock is a global topic, so the domain is what isolates it).
    return bench_soak.run_soak(
        SIM_SEC,
        SPEEDUP,
        next_domain_id(),
        f"/soak{os.getpid()}",
        sample_every_sim_sec=1.0,
        params={"odom_qos_depth": ODOM_QOS_DEPTH},
    )


@pytest.mark.slow
def test_no_message_lost(soak: SoakResult) -> None:
    assert soak.odom_published == round(SIM_SEC * ODOM_RATE_HZ)
    diag = soak.final_diagnostics
    assert diag["received"] == {
        "odometry": soak.odom_published,
        "loop_closure": soak.loops_published,
    }
    assert diag["accepted"] == diag["received"], "every message and every closure accepted"
    assert diag["rejected_total"] == 0, diag["rejected"]
    assert diag["loop_factors"] == soak.loops_published


@pytest.mark.slow
def test_node_keeps_up(soak: SoakResult) -> None:
    odom_bound = round(LAG_BOUND_SIM_SEC * ODOM_RATE_HZ)
    loop_bound = round(LAG_BOUND_SIM_SEC)  # closures come at 1 Hz of sim time
    last_quarter = [s for s in soak.samples if s.sim_sec >= 0.75 * SIM_SEC]
    assert len(last_quarter) >= 0.25 * SIM_SEC - 1
    size = -(-len(last_quarter) // DRAIN_WINDOWS)
    for k in range(0, len(last_quarter), size):
        window = last_quarter[k : k + size]
        label = f"sim {window[0].sim_sec:.0f}-{window[-1].sim_sec:.0f} s"
        assert min(s.odom_backlog for s in window) <= odom_bound, f"odometry never drained, {label}"
        assert min(s.loop_backlog for s in window) <= loop_bound, f"closures never drained, {label}"
        assert min(s.loop_queue for s in window) <= loop_bound, f"queue never drained, {label}"
    # After the last message everything comes in and the queue empties (waited on the
    # counters; bench_soak prints how long it took, its timeout only bounds a hang).
    assert math.isfinite(soak.catch_up_wall_sec), "the node never took every message"
    # The last Path ends at the last odometry stamp (keyframes plus the latest pose).
    assert soak.path_last_stamp_ns == soak.last_odom_stamp_ns


@pytest.mark.slow
def test_buffers_stay_within_their_caps(soak: SoakResult) -> None:
    buffer_cap, queue_cap = soak.caps["odom_buffer_size"], soak.caps["loop_queue_size"]
    assert max(s.odom_buffer for s in soak.samples) <= buffer_cap
    assert max(s.loop_queue for s in soak.samples) <= queue_cap
    # 60,000 messages, far more than the cap: the cap is what holds the buffer.
    assert soak.odom_published > buffer_cap
    assert soak.final_diagnostics["odom_buffer"] == buffer_cap


@pytest.mark.slow
def test_memory_growth_explained_by_the_graph(soak: SoakResult) -> None:
    second_half = [s for s in soak.samples if s.sim_sec >= 0.5 * SIM_SEC]
    start = second_half[0]
    peak_mb = max(s.rss_mb for s in second_half)
    poses_added = second_half[-1].poses - start.poses
    assert poses_added > 0
    budget_mb = RSS_BUDGET_FIXED_MB + RSS_BUDGET_PER_POSE_MB * poses_added
    assert peak_mb - start.rss_mb <= budget_mb, (
        f"RSS {start.rss_mb:.1f} -> peak {peak_mb:.1f} MB for {poses_added} poses added"
    )

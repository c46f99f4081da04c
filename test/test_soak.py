"""Soak: 10 sim minutes at 10x into the live node; nothing lost, it keeps up, memory bounded.

The in-process node runs on ``use_sim_time``; ``posegraph_ros.bench_soak``
drives it with ``/clock`` at 10x wall time, 100 Hz odometry of laps around a
rectangle and 1 Hz loop closures to the state one lap back (60,000 odometry
messages, 573 closures: the first lap has nothing to close against).
"""

from __future__ import annotations

import os

import pytest
from rclpy_helpers import next_domain_id

from posegraph_ros import bench_soak
from posegraph_ros.bench_soak import ODOM_RATE_HZ, SoakResult

SIM_SEC = 600.0
SPEEDUP = 10.0
# The odometry history must cover the same sim time as the default depth of
# 1,000 does at real time (10 s of 100 Hz): at 10x that takes 10x the depth.
ODOM_QOS_DEPTH = 10 * 1000
# "Keeps up": whatever waits (odometry not yet taken, closures not yet applied)
# stays within what arrives in a few sim seconds. 5 s of sim time is five
# optimize periods (1 s each): a node that keeps up holds messages back only
# while one solve or one Path publish has the interpreter; one that does not
# falls further behind every second, far past this bound by the end of a
# 10-minute run.
LAG_BOUND_SIM_SEC = 5.0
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
    assert max(s.odom_backlog for s in last_quarter) <= odom_bound
    assert max(s.loop_backlog for s in last_quarter) <= loop_bound
    assert max(s.loop_queue for s in last_quarter) <= loop_bound
    # After the last message: everything in and the queue empty within the bound.
    assert soak.catch_up_wall_sec * SPEEDUP <= LAG_BOUND_SIM_SEC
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

"""The session: what goes out when, on one schedule, for any transport (no ROS here)."""

from __future__ import annotations

from typing import Any

import numpy as np
from test_backend import make, square_odometry, stamp

from posegraph_ros.core import se2
from posegraph_ros.driver.session import Session

SEC = 1_000_000_000


class RecordingOutputs:
    """An ``Outputs`` that keeps every call as ``(what, now_ns, payload)``."""

    def __init__(self, markers: bool = True) -> None:
        self.calls: list[tuple[str, int, Any]] = []
        self._markers = markers

    def publish_estimate(self, estimate, now_ns):
        self.calls.append(("estimate", now_ns, estimate))

    def publish_empty_path(self, now_ns):
        self.calls.append(("empty_path", now_ns, None))

    def publish_markers(self, estimate, now_ns):
        self.calls.append(("markers", now_ns, estimate))

    def publish_loop_events(self, events, now_ns):
        self.calls.append(("events", now_ns, events))

    def echo_rejected(self, msg, now_ns, reason):
        self.calls.append(("echo", now_ns, msg))

    def publish_diagnostics(self, values, now_ns):
        self.calls.append(("diagnostics", now_ns, values))

    def wants_markers(self):
        return self._markers

    def path_pending(self, version):
        return False

    def kinds(self) -> list[str]:
        return [c[0] for c in self.calls]


def test_live_throttle_then_a_closure_solves_at_once_and_publishes_everything():
    b = make(optimize_on_loop_closure=True)
    out = RecordingOutputs()
    session = Session(b, out, live_publish_period_sec=0.25)
    poses = square_odometry(60)
    for k in range(60):  # 10 Hz of stamps; the session's clock is the stamps here
        b.add_odometry(stamp(k), poses[k])
        session.after_input(stamp(k), odometry=True)
    estimates = [c for c in out.calls if c[0] == "estimate"]
    # At most one estimate per 0.25 s of clock: messages 0, 3, 6, ... (0.3 s apart).
    assert [c[1] for c in estimates] == [stamp(k) for k in range(0, 60, 3)]
    assert "diagnostics" not in out.kinds()  # only solves and timer periods publish them
    out.calls.clear()
    assert b.add_loop_closure(stamp(2), stamp(59), se2.between(poses[2], poses[59])).accepted
    session.after_input(stamp(59) + 1, odometry=False)
    # The closure's echo at once (the estimate of 0.2 s ago holds the throttle), then the
    # immediate solve's full set.
    assert out.kinds() == ["events", "estimate", "markers", "diagnostics"]
    assert out.calls[0][2][0].accepted
    solved = out.calls[1][2]
    assert b.last_solve is not None and b.last_solve.applied
    assert solved.version == b.graph_version and solved.loop_edges is not None


def test_a_closure_asks_the_transport_to_solve_before_echoing_and_sends_no_stale_estimate():
    b = make(optimize_on_loop_closure=True)
    out = RecordingOutputs()
    session = Session(
        b,
        out,
        live_publish_period_sec=0.25,
        request_solve=lambda: out.calls.append(("request", 0, None)),
    )
    poses = square_odometry(60)
    for k in range(60):
        b.add_odometry(stamp(k), poses[k])
        session.after_input(stamp(k), odometry=True)
    out.calls.clear()
    assert b.add_loop_closure(stamp(2), stamp(59), se2.between(poses[2], poses[59])).accepted
    # Past the throttle, so without the request the old estimate would go out here.
    session.after_input(stamp(59) + SEC, odometry=False)
    assert out.kinds() == ["request", "events"]
    assert out.calls[1][2][0].accepted
    assert b.last_solve is None  # not solved in the call
    out.calls.clear()
    session.on_solve_request(stamp(59) + SEC)  # the transport's thread
    assert out.kinds() == ["estimate", "markers", "diagnostics"]
    assert out.calls[0][2].version == b.graph_version
    assert b.last_solve.applied and b.last_solve.num_poses == b.num_poses


def test_one_schedule_in_stamp_time_and_the_snapshot_is_one_state():
    b = make(optimize_period_sec=1.0)
    out = RecordingOutputs(markers=False)
    solves: list[tuple[str, int]] = []
    session = Session(b, out, on_solve=lambda trigger, t: solves.append((trigger, t)))
    poses = square_odometry(40)
    for k in range(40):
        session.tick(stamp(k))
        b.add_odometry(stamp(k), poses[k])
        session.after_input(stamp(k), odometry=True)
    # First tick starts the period; then one timer period per second of clock, each
    # with the diagnostics of its (solved or skipped) outputs and of the period itself.
    periods = [c[1] for c in out.calls if c[0] == "diagnostics"]
    assert periods == [stamp(10)] * 2 + [stamp(20)] * 2 + [stamp(30)] * 2
    # The first period solves; later ones only see chain growth: skipped, published as solved.
    assert solves == [("timer", stamp(10))]
    assert b.skipped_solves == 2
    session.flush(stamp(40))
    estimate = [c for c in out.calls if c[0] == "estimate"][-1][2]
    # Path, latest pose and map->odom of one snapshot agree with each other.
    stamp_ns, pose_xyt, cov_xyt = estimate.latest
    assert estimate.path_stamps_ns[-1] == stamp_ns == stamp(39)
    np.testing.assert_array_equal(estimate.path_xyt[-1], pose_xyt)
    np.testing.assert_allclose(
        se2.compose(estimate.map_to_odom_xyt, poses[39]), pose_xyt, atol=1e-9
    )
    assert not estimate.path_xyt.flags.writeable and cov_xyt.shape == (3, 3)


def test_a_backward_clock_jump_resets_and_publishes_an_empty_path():
    b = make()
    out = RecordingOutputs()
    session = Session(b, out)
    poses = square_odometry(30)
    for k in range(30):
        session.tick(stamp(k))
        b.add_odometry(stamp(k), poses[k])
    assert b.num_poses > 0
    session.tick(stamp(29) - 5 * SEC)  # beyond clock_jump_threshold_sec: a looping bag
    assert b.num_poses == 0 and ("empty_path", stamp(29) - 5 * SEC, None) in out.calls


def test_without_outputs_the_decisions_stay_with_the_back_end():
    b = make(loop_queue_timeout_sec=2.0)
    session = Session(b)
    poses = square_odometry(30)
    for k in range(20):
        b.add_odometry(stamp(k), poses[k])
    assert b.add_loop_closure(stamp(1), stamp(35), np.zeros(3)).queued
    session.tick(stamp(19 + 21))  # 2.1 s after it was queued, in stamp time
    assert [e.reason for e in b.pop_loop_events()] == ["queue_timeout"]

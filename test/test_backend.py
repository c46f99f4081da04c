"""Backend: keyframes, covariance modes, stamp association, queue, solves, outputs."""

import itertools
import math
import threading
import weakref

import numpy as np
import pytest
import se2_reference as ref

from posegraph_ros.backend import Backend
from posegraph_ros.backend.config import Config
from posegraph_ros.backend.solve import PoseGraphSolver, run_solver
from posegraph_ros.core import se2
from posegraph_ros.core.graph import FactorKind, PoseGraph
from posegraph_ros.core.solver import Solver, SolveResult, SolverOptions, chi2
from posegraph_ros.driver.session import Session

_SESSIONS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def tick(b: Backend, now_ns: int):
    """``Session.tick`` of the one session that drives ``b`` (the timer in stamp time)."""
    session = _SESSIONS.get(b)
    if session is None:
        session = _SESSIONS[b] = Session(b)
    return session.tick(now_ns)


T0 = 1_700_000_000_000_000_000  # a realistic epoch stamp (ns)
DT = 100_000_000  # 10 Hz odometry


def stamp(k: float) -> int:
    return T0 + round(k * DT)


def make(**overrides) -> Backend:
    base = {"min_translation_m": 0.5, "min_rotation_rad": 0.5, "stamp_tolerance_sec": 0.001}
    return Backend(Config.from_dict({**base, **overrides}))


def square_odometry(n: int, step_m: float = 0.1, side: int = 20, drift=(0.002, 0.0, 0.003)):
    """(n, 3) odom poses driving a square with a small systematic drift per step."""
    poses = np.zeros((n, 3))
    x = np.zeros(3)
    for k in range(n):
        turn = (np.pi / 2) / 5 if k % side >= side - 5 else 0.0
        x = se2.compose(x, np.array([step_m, 0.0, turn]) + np.asarray(drift))
        poses[k] = x
    return poses


def feed(backend: Backend, poses, first: int = 0, covs=None):
    statuses = []
    for k, pose in enumerate(poses):
        cov = None if covs is None else covs[k]
        statuses.append(backend.add_odometry(stamp(first + k), pose, cov))
    return statuses


def graph_state(backend: Backend):
    g = backend.graph_snapshot()
    return (
        g.poses_xyt.copy(),
        g.stamps_ns.copy(),
        g.factor_i.copy(),
        g.factor_j.copy(),
        g.factor_z_xyt.copy(),
        g.factor_info.copy(),
    )


def assert_graph_unchanged(before, backend):
    after = graph_state(backend)
    for a, b in zip(before, after, strict=True):
        np.testing.assert_array_equal(a, b)


# ----------------------------------------------------------------- keyframes
def test_translation_threshold_makes_keyframes():
    b = make(min_translation_m=0.5, min_rotation_rad=0.0)
    poses = np.column_stack([0.1 * np.arange(1, 23), np.zeros(22), np.zeros(22)])
    statuses = feed(b, poses)
    # First message, then every 5 steps of 0.1 m (0.5 m reached).
    keyframes = [k for k, s in enumerate(statuses) if s.keyframe]
    assert keyframes == [0, 5, 10, 15, 20]
    assert all(s.accepted for s in statuses)
    stamps, _ = b.path()
    assert list(stamps[:-1]) == [stamp(k) for k in keyframes]


@pytest.mark.parametrize("direction", [1.0, -1.0], ids=["left", "right"])
def test_rotation_threshold_makes_keyframes(direction):
    b = make(min_translation_m=0.0, min_rotation_rad=0.3)
    poses = np.column_stack([np.zeros(10), np.zeros(10), direction * 0.1 * np.arange(10)])
    keyframes = [k for k, s in enumerate(feed(b, poses)) if s.keyframe]
    # 0.1 rad per message either way (doc/backend.md: |yaw|): 0.3 rad reached after 3 messages.
    assert keyframes == [0, 3, 6, 9]


def test_both_thresholds_zero_make_every_message_a_keyframe():
    b = make(min_translation_m=0.0, min_rotation_rad=0.0)
    poses = np.zeros((6, 3))  # even a robot standing still
    assert all(s.keyframe for s in feed(b, poses))
    assert b.num_poses == 6


def test_max_interval_makes_keyframes_while_standing_still():
    b = make(max_interval_sec=0.35)
    statuses = feed(b, np.zeros((10, 3)))
    # 0.1 s per message: 0.35 s passed after 4 messages.
    assert [k for k, s in enumerate(statuses) if s.keyframe] == [0, 4, 8]
    b_off = make(max_interval_sec=0.0)
    assert sum(s.keyframe for s in feed(b_off, np.zeros((10, 3)))) == 1


def test_first_keyframe_has_prior_at_its_odom_pose_and_chain_of_relative_motion():
    b = make()
    poses = square_odometry(60)
    feed(b, poses)
    g = b.graph_snapshot()
    kinds = g.factor_kind
    assert kinds[0] == FactorKind.PRIOR and g.factor_i[0] == 0
    np.testing.assert_allclose(g.factor_z_xyt[0], poses[0])
    odom = b.odom_poses()
    odo = np.flatnonzero(kinds == FactorKind.ODOMETRY)
    # Each odometry factor is the relative motion between consecutive keyframes.
    np.testing.assert_allclose(
        g.factor_z_xyt[odo], se2.between(odom[g.factor_i[odo]], odom[g.factor_j[odo]]), atol=1e-12
    )
    assert np.all(g.factor_j[odo] == g.factor_i[odo] + 1)


# --------------------------------------------------------- covariance modes
def odometry_factor_covariances(b: Backend):
    """Covariances (frame i) of the odometry factors, from their information."""
    g = b.graph_snapshot()
    odo = np.flatnonzero(g.factor_kind == FactorKind.ODOMETRY)
    out = []
    for f in odo:
        t = np.eye(3)
        c, s = np.cos(g.factor_z_xyt[f, 2]), np.sin(g.factor_z_xyt[f, 2])
        t[:2, :2] = [[c, -s], [s, c]]
        out.append(t @ np.linalg.inv(g.factor_info[f]) @ t.T)
    return out


def test_fixed_mode_uses_configured_sigmas_per_step():
    b = make(
        covariance_mode="fixed",
        fixed_sigma_x_m=0.2,
        fixed_sigma_y_m=0.1,
        fixed_sigma_yaw_rad=0.05,
    )
    feed(b, square_odometry(60))
    covs = odometry_factor_covariances(b)
    assert len(covs) > 5
    for cov in covs:
        np.testing.assert_allclose(cov, np.diag([0.04, 0.01, 0.0025]), atol=1e-12)


def test_motion_scaled_sigmas_grow_with_distance_and_rotation():
    cfg = {
        "covariance_mode": "motion_scaled",
        "min_translation_m": 0.0,
        "min_rotation_rad": 0.0,
        "motion_sigma_xy_floor_m": 0.01,
        "motion_sigma_yaw_floor_rad": 0.001,
        "motion_sigma_xy_per_m": 0.1,
        "motion_sigma_xy_per_rad": 0.02,
        "motion_sigma_yaw_per_m": 0.03,
        "motion_sigma_yaw_per_rad": 0.2,
    }
    b = make(**cfg)
    steps = [(0.0, 0.0, 0.0), (0.5, 0.0, 0.0), (1.5, 0.0, 0.0), (1.5, 0.0, 0.4)]
    feed(b, np.array(steps))
    covs = odometry_factor_covariances(b)
    for cov, (dist, rot) in zip(covs, [(0.5, 0.0), (1.0, 0.0), (0.0, 0.4)], strict=True):
        var_xy = 0.01**2 + (0.1 * dist) ** 2 + (0.02 * rot) ** 2
        var_yaw = 0.001**2 + (0.03 * dist) ** 2 + (0.2 * rot) ** 2
        np.testing.assert_allclose(np.diag(cov), [var_xy, var_xy, var_yaw], rtol=1e-9)
    assert covs[1][0, 0] > covs[0][0, 0]  # twice the distance, larger sigma


def test_message_mode_information_rotates_anisotropic_covariance_into_residual_frame():
    b = make(covariance_mode="message", min_translation_m=0.0, min_rotation_rad=0.0)
    # Forward-uncertain step that also turns 60 degrees.
    sigma = np.diag([0.3**2, 0.01**2, 0.02**2])
    b.add_odometry(stamp(0), np.zeros(3), None)
    b.add_odometry(stamp(1), np.array([1.0, 0.2, np.pi / 3]), sigma)
    g = b.graph_snapshot()
    f = int(np.flatnonzero(g.factor_kind == FactorKind.ODOMETRY)[0])
    info, z = g.factor_info[f], g.factor_z_xyt[f]
    # A small error delta of Z (in frame i) must cost delta^T Sigma^-1 delta.
    rng = np.random.default_rng(0)
    xi = np.zeros((1, 3))
    for _ in range(5):
        delta = rng.normal(size=3) * 1e-4
        xj = (z + delta)[None]
        e = se2.edge_error(xi, xj, z[None])[0]
        expected = delta @ np.linalg.inv(sigma) @ delta
        assert e @ info @ e == pytest.approx(expected, rel=1e-3)
    # Without the rotation the cost would be clearly different (anisotropic case).
    assert not np.allclose(info, np.linalg.inv(sigma), rtol=0.1)


def test_message_mode_accumulates_covariance_between_keyframes_like_monte_carlo():
    b = make(covariance_mode="message", min_translation_m=10.0, min_rotation_rad=10.0)
    step = np.array([0.2, 0.0, 0.15])
    step_cov = np.diag([0.01**2, 0.004**2, 0.003**2])
    n_steps = 12
    poses = [np.zeros(3)]
    for _ in range(n_steps):
        poses.append(se2.compose(poses[-1], step))
    feed(b, np.array(poses), covs=[None] + [step_cov] * n_steps)
    # Force the keyframe at the last message through a prior at its stamp.
    assert b.add_pose_prior(stamp(n_steps), poses[-1], np.eye(3)).accepted
    covs = odometry_factor_covariances(b)
    assert len(covs) == 1
    # Monte Carlo: compose noisy steps (noise additive in each step's frame).
    rng = np.random.default_rng(1)
    samples = 20000
    x = np.zeros((samples, 3))
    for _ in range(n_steps):
        noise = rng.normal(size=(samples, 3)) * np.sqrt(np.diag(step_cov))
        x = se2.compose(x, step + noise)
    mean = se2.compose(np.zeros(3), poses[-1])
    dev = x - mean
    dev[:, 2] = se2.wrap_angle(dev[:, 2])
    empirical = dev.T @ dev / samples
    np.testing.assert_allclose(covs[0], empirical, rtol=0.08, atol=2e-6)


def test_message_mode_missing_covariance_falls_back_and_nan_is_rejected():
    b = make(covariance_mode="message", min_translation_m=0.0, min_rotation_rad=0.0)
    b.add_odometry(stamp(0), np.zeros(3), None)
    assert b.add_odometry(stamp(1), np.array([0.5, 0.0, 0.0]), np.zeros((3, 3))).accepted
    before = graph_state(b)
    bad = np.eye(3)
    bad[0, 0] = np.nan
    status = b.add_odometry(stamp(2), np.array([1.0, 0.0, 0.0]), bad)
    assert not status.accepted and status.reason == "nonfinite_covariance"
    assert_graph_unchanged(before, b)


# ----------------------------------------------------- stamp association
def test_loop_closure_between_keyframes_interpolates_pose_at_exact_stamp():
    b = make(covariance_mode="fixed")
    poses = square_odometry(80)
    feed(b, poses)
    n_before = b.num_poses
    g_before = b.graph_snapshot()
    # Stamp 12.5: between messages 12 and 13, and between keyframes.
    si = stamp(12.5)
    assert si not in set(g_before.stamps_ns.tolist())
    status = b.add_loop_closure(si, stamp(77), np.array([0.1, 0.0, 0.0]))
    assert status.accepted, status
    g = b.graph_snapshot()
    assert b.num_poses == n_before + 2  # stamp 77 is no keyframe either
    p = int(np.flatnonzero(g.stamps_ns == si)[0])
    odom = b.odom_poses()
    expected = se2.interpolate(poses[12], poses[13], 0.5)
    np.testing.assert_allclose(odom[p], expected, atol=1e-12)
    # The odometry factor around p was split: a->p and p->b compose to the old a->b.
    odo = g.factor_kind == FactorKind.ODOMETRY
    into_p = np.flatnonzero(odo & (g.factor_j == p))
    out_of_p = np.flatnonzero(odo & (g.factor_i == p))
    assert len(into_p) == 1 and len(out_of_p) == 1
    a, bb = int(g.factor_i[into_p[0]]), int(g.factor_j[out_of_p[0]])
    old = np.flatnonzero((g_before.factor_i == a) & (g_before.factor_j == bb))
    assert len(old) == 1
    np.testing.assert_allclose(
        se2.compose(g.factor_z_xyt[into_p[0]], g.factor_z_xyt[out_of_p[0]]),
        g_before.factor_z_xyt[old[0]],
        atol=1e-12,
    )
    # Covariances add up to the original (isotropic fixed sigmas: frames do not matter).
    cov = lambda info: np.linalg.inv(info)  # noqa: E731
    total = cov(g.factor_info[into_p[0]]) + cov(g.factor_info[out_of_p[0]])
    np.testing.assert_allclose(total, cov(g_before.factor_info[old[0]]), rtol=1e-9, atol=1e-15)
    # The new pose sits on the odometry between its neighbours (no jump).
    stamps, path = b.path()
    k = int(np.flatnonzero(stamps == si)[0])
    np.testing.assert_allclose(
        path[k], se2.compose(path[k - 1], se2.between(odom[a], odom[p])), atol=1e-12
    )


def test_stamp_within_tolerance_snaps_to_keyframe():
    b = make(stamp_tolerance_sec=0.02)
    feed(b, square_odometry(60))
    g = b.graph_snapshot()
    kf_stamp = int(g.stamps_ns[3])
    n = b.num_poses
    status = b.add_loop_closure(kf_stamp + 15_000_000, stamp(55), np.zeros(3))
    assert status.accepted
    g2 = b.graph_snapshot()
    loops = np.flatnonzero(g2.factor_kind == FactorKind.LOOP)
    assert g2.factor_i[loops[0]] == 3
    # Only stamp j (a non-keyframe message) needed a new pose.
    assert b.num_poses == n + 1


def test_closure_at_latest_odometry_after_last_keyframe_becomes_keyframe():
    b = make()
    poses = square_odometry(23)
    feed(b, poses)
    tail_stamp = b.graph_snapshot().stamps_ns.max()
    assert tail_stamp < stamp(22)
    assert b.add_loop_closure(stamp(2), stamp(21.5), np.zeros(3)).accepted
    g = b.graph_snapshot()
    assert g.stamps_ns.max() == stamp(21.5)
    # Later odometry continues from the new keyframe.
    feed(b, square_odometry(40)[23:], first=23)
    stamps, _ = b.path()
    assert np.all(np.diff(stamps) > 0)


def test_closure_ahead_of_odometry_waits_then_applies():
    b = make()
    poses = square_odometry(80)
    feed(b, poses[:40])
    status = b.add_loop_closure(stamp(5), stamp(60), np.array([0.0, 0.1, 0.0]))
    assert not status.accepted and status.queued
    assert b.diagnostics()["loop_queue"] == 1
    assert b.diagnostics()["loop_factors"] == 0
    feed(b, poses[40:], first=40)
    d = b.diagnostics()
    assert d["loop_queue"] == 0 and d["loop_factors"] == 1
    events = b.pop_loop_events()
    assert [(e.accepted, e.stamp_j_ns) for e in events] == [(True, stamp(60))]
    assert b.pop_loop_events() == []


def test_closure_before_any_odometry_waits_and_is_then_judged():
    b = make()
    assert b.add_loop_closure(stamp(2), stamp(30), np.zeros(3)).queued
    assert b.add_loop_closure(stamp(-50), stamp(-40), np.zeros(3)).queued
    feed(b, square_odometry(40))
    d = b.diagnostics()
    assert d["loop_factors"] == 1
    assert d["rejected"]["loop_closure"] == {"before_first_pose": 1}


def test_queued_closure_times_out_in_stamp_time():
    b = make(loop_queue_timeout_sec=2.0)
    poses = square_odometry(200)
    feed(b, poses[:20])
    assert b.add_loop_closure(stamp(1), stamp(35), np.zeros(3)).queued  # 1.5 s ahead
    # Odometry stalls short of stamp 35 but time advances via ticks.
    tick(b, stamp(25))
    assert b.diagnostics()["loop_queue"] == 1
    tick(b, stamp(19 + 21))  # 2.1 s after it was queued
    d = b.diagnostics()
    assert d["loop_queue"] == 0
    assert d["rejected"]["loop_closure"] == {"queue_timeout": 1}
    assert [e.reason for e in b.pop_loop_events()] == ["queue_timeout"]


def test_score_and_source_reach_every_decision_event_unchanged():
    b = make(loop_queue_timeout_sec=2.0)
    poses = square_odometry(200)
    feed(b, poses[:40])
    z = np.array([0.0, 0.1, 0.0])
    assert b.add_loop_closure(stamp(5), stamp(30), z, score=0.9, source="direct")
    assert b.add_loop_closure(stamp(6), stamp(45), z, score=0.8, source="queued").queued
    assert b.add_loop_closure(stamp(7), stamp(58), z, source="expires").queued
    assert not b.add_loop_closure(stamp(-9), stamp(8), z, score=-1.0, source="early")
    feed(b, poses[40:50], first=40)  # covers stamp 45; stamp 58 never arrives in time
    tick(b, stamp(49 + 21))
    events = {e.source: (e.accepted, e.reason, e.score) for e in b.pop_loop_events()}
    assert events == {
        "direct": (True, "ok", 0.9),
        "queued": (True, "ok", 0.8),
        "expires": (False, "queue_timeout", None),
        "early": (False, "before_first_pose", -1.0),
    }


def test_queued_score_and_source_survive_a_save(tmp_path):
    b = make()
    feed(b, square_odometry(40))
    assert b.add_loop_closure(stamp(5), stamp(60), np.zeros(3), score=0.5, source="s").queued
    b.save(tmp_path / "g.g2o")
    loaded = make(load_path=str(tmp_path / "g.g2o"))
    assert loaded.resume_from_load_path()
    feed(loaded, square_odometry(80)[40:], first=40)
    [event] = loaded.pop_loop_events()
    assert (event.accepted, event.score, event.source) == (True, 0.5, "s")


def test_pending_input_of_an_older_save_has_no_score_or_source():
    from posegraph_ros.backend.status import PendingInput

    item = PendingInput("loop_closure", 1, 2, np.zeros(3), None, 3, 0.5, "src")
    record = item.to_dict()
    again = PendingInput.from_dict(record)
    assert (again.score, again.source) == (0.5, "src")
    older = {k: v for k, v in record.items() if k not in ("score", "source")}
    assert (PendingInput.from_dict(older).score, PendingInput.from_dict(older).source) == (None, "")


def test_expire_queue_drops_a_waiting_closure_without_odometry():
    b = make(loop_queue_timeout_sec=2.0)
    feed(b, square_odometry(20))
    assert b.add_loop_closure(stamp(1), stamp(30), np.zeros(3)).queued  # queued at stamp(19)
    assert b.expire_queue(0) == 0  # sim time before /clock: no time yet
    assert b.expire_queue(stamp(19 + 20)) == 0  # exactly the timeout: still waiting
    assert b.diagnostics()["loop_queue"] == 1
    assert b.expire_queue(stamp(19 + 21)) == 1
    d = b.diagnostics()
    assert d["loop_queue"] == 0 and d["loop_factors"] == 0
    assert d["rejected"]["loop_closure"] == {"queue_timeout": 1}
    assert [e.reason for e in b.pop_loop_events()] == ["queue_timeout"]
    # The stamp-time "now" moved on: a later closure waits from there.
    assert b.add_loop_closure(stamp(2), stamp(50), np.zeros(3)).queued
    assert b.expire_queue(stamp(19 + 21 + 20)) == 0
    assert b.expire_queue(stamp(19 + 21 + 21)) == 1


def test_future_beyond_timeout_and_queue_full_rejected():
    b = make(loop_queue_timeout_sec=1.0, loop_queue_size=2)
    feed(b, square_odometry(20))
    assert b.add_loop_closure(stamp(1), stamp(19 + 50), np.zeros(3)).reason == "future_stamp"
    assert b.add_loop_closure(stamp(1), stamp(22), np.zeros(3)).queued
    assert b.add_loop_closure(stamp(2), stamp(23), np.zeros(3)).queued
    assert b.add_loop_closure(stamp(3), stamp(24), np.zeros(3)).reason == "queue_full"


def test_before_first_pose_rejected():
    b = make()
    feed(b, square_odometry(30), first=10)
    before = graph_state(b)
    status = b.add_loop_closure(stamp(5), stamp(25), np.zeros(3))
    assert not status.accepted and status.reason == "before_first_pose"
    assert_graph_unchanged(before, b)
    edges = b.loop_edges()
    assert edges.rejected_reasons == ["before_first_pose"]
    assert edges.rejected_stamps_ns.tolist() == [[stamp(5), stamp(25)]]
    assert np.all(np.isnan(edges.rejected_xyt_i)) and np.all(np.isfinite(edges.rejected_xyt_j))


@pytest.mark.parametrize(
    ("args", "reason"),
    [
        ((stamp(3), stamp(50), [np.nan, 0.0, 0.0], None), "nonfinite_pose"),
        ((stamp(3), stamp(50), [0.0, np.inf, 0.0], None), "nonfinite_pose"),
        ((stamp(3), stamp(50), [0.0, 0.0], None), "malformed_pose"),
        ((stamp(3), stamp(50), [0.0, 0.0, 0.0], np.full((3, 3), np.nan)), "nonfinite_covariance"),
        ((stamp(3), stamp(50), [0.0, 0.0, 0.0], np.eye(2)), "malformed_covariance"),
        ((stamp(30), stamp(30), [0.0, 0.0, 0.0], None), "self_loop"),
        ((0, stamp(50), [0.0, 0.0, 0.0], None), "zero_stamp"),
        ((-5, stamp(50), [0.0, 0.0, 0.0], None), "invalid_stamp"),
        ((1.5e18, stamp(50), [0.0, 0.0, 0.0], None), "invalid_stamp"),
    ],
)
def test_malformed_loop_closures_rejected_graph_unchanged(args, reason):
    b = make()
    feed(b, square_odometry(60))
    before = graph_state(b)
    status = b.add_loop_closure(*args)
    assert not status.accepted and status.reason == reason
    assert_graph_unchanged(before, b)
    assert b.diagnostics()["rejected"]["loop_closure"] == {reason: 1}


def test_self_loop_onto_one_keyframe_and_duplicate_rejected():
    b = make(stamp_tolerance_sec=0.05)
    feed(b, square_odometry(60))
    kf = int(b.graph_snapshot().stamps_ns[2])
    before = graph_state(b)
    # Two different stamps that snap to the same keyframe.
    assert b.add_loop_closure(kf - 40_000_000, kf + 40_000_000, np.zeros(3)).reason == "self_loop"
    assert_graph_unchanged(before, b)
    z = np.array([0.1, 0.2, 0.3])
    assert b.add_loop_closure(stamp(4), stamp(50), z).accepted
    after_first = graph_state(b)
    assert b.add_loop_closure(stamp(4), stamp(50), z).reason == "duplicate"
    assert_graph_unchanged(after_first, b)
    # Same pair with a different measurement is new information, not a duplicate.
    assert b.add_loop_closure(stamp(4), stamp(50), z + 0.01).accepted


def test_self_loop_of_two_stamps_within_tolerance_away_from_keyframes_rejected():
    b = make(stamp_tolerance_sec=0.01)
    feed(b, square_odometry(60))
    keyframe_stamps = b.graph_snapshot().stamps_ns
    middle = stamp(2.5)  # 50 ms from its odometry neighbours
    assert np.abs(keyframe_stamps - middle).min() > 10_000_000  # no keyframe within tolerance
    before = graph_state(b)
    # 4 ms apart: one state within stamp_tolerance_sec, not a relative measurement.
    status = b.add_loop_closure(middle - 2_000_000, middle + 2_000_000, [0.01, 0.0, 0.0])
    assert status.reason == "self_loop"
    assert_graph_unchanged(before, b)
    # 20 ms apart, beyond the tolerance: two states (both interpolated), accepted.
    assert b.add_loop_closure(middle - 10_000_000, middle + 10_000_000, [0.02, 0.0, 0.0]).accepted


def test_closure_older_than_odometry_buffer_located_between_keyframes():
    b = make(odom_buffer_size=10)
    feed(b, square_odometry(60))
    n = b.num_poses
    # Interpolated between the keyframes around it (test_old_stamps has the details).
    assert b.add_loop_closure(stamp(12.5), stamp(58), np.zeros(3)).accepted
    assert stamp(12.5) in b.graph_snapshot().stamps_ns and b.num_poses == n + 1
    # A keyframe stamp remains usable after its messages left the buffer.
    kf = int(b.graph_snapshot().stamps_ns[2])
    assert b.add_loop_closure(kf, stamp(58), np.zeros(3) + 0.01).accepted


@pytest.mark.parametrize(
    ("stamp_ns", "pose", "reason"),
    [
        (0, [0.0, 0.0, 0.0], "zero_stamp"),
        (stamp(100), [np.nan, 0.0, 0.0], "nonfinite_pose"),
        (stamp(100), [1.0, 2.0], "malformed_pose"),
        (stamp(59), [0.0, 0.0, 0.0], "duplicate_stamp"),
        (stamp(58), [0.0, 0.0, 0.0], "stamp_not_increasing"),
    ],
)
def test_bad_odometry_rejected_graph_unchanged(stamp_ns, pose, reason):
    b = make()
    feed(b, square_odometry(60))
    before = graph_state(b)
    latest = b.latest_pose()
    status = b.add_odometry(stamp_ns, pose)
    assert not status.accepted and status.reason == reason
    assert_graph_unchanged(before, b)
    assert b.latest_pose()[0] == latest[0]
    assert b.diagnostics()["rejected"]["odometry"] == {reason: 1}


def test_pose_prior_at_interpolated_stamp_pulls_estimate():
    b = make()
    poses = square_odometry(60)
    feed(b, poses)
    target = se2.compose(poses[30], np.array([0.5, -0.3, 0.1]))
    status = b.add_pose_prior(stamp(30.5), target, np.diag([1e-4, 1e-4, 1e-5]))
    assert status.accepted
    assert b.optimize() is not None
    stamps, path = b.path()
    k = int(np.flatnonzero(stamps == stamp(30.5))[0])
    # The strong prior wins over the odometry chain near its stamp.
    assert np.linalg.norm(path[k, :2] - target[:2]) < 0.05


# ------------------------------------------------------------- optimization
def loop_backend(**overrides) -> tuple[Backend, np.ndarray]:
    b = make(**overrides)
    poses = square_odometry(80)
    feed(b, poses)
    # Revisits of the square: true relative pose is identity (the drift is the error).
    assert b.add_loop_closure(stamp(0), stamp(78.5), np.zeros(3)).accepted
    assert b.add_loop_closure(stamp(19), stamp(39), np.zeros(3)).accepted
    return b, poses


def test_optimize_returns_none_when_nothing_changed():
    b, _ = loop_backend()
    assert b.changed and b.wants_immediate_solve
    result = b.optimize()
    assert result is not None and result.success
    assert not b.changed and not b.wants_immediate_solve
    assert b.optimize() is None
    # New odometry that is not a keyframe changes nothing in the graph either.
    poses_before = b.num_poses
    status = b.add_odometry(stamp(80), square_odometry(81)[80])
    assert status.accepted and not status.keyframe
    assert b.num_poses == poses_before and not b.changed
    assert b.optimize() is None
    assert b.diagnostics()["solves"] == 1


def reference_keyframe_graph(cfg: Config, stamps, poses, loops) -> tuple[list[int], PoseGraph]:
    """The keyframe graph of doc/backend.md built from the raw messages, with its own simple code.

    Keyframe when the straight-line translation or |yaw| since the last one
    reaches the thresholds; motion-scaled covariance of each step from the path
    length d and rotation r summed over its messages, in the older keyframe's
    frame (information (T^T Sigma T)^-1); the first keyframe gets the gauge prior;
    loops ``(message i, message j, z)`` must land on keyframes.
    """
    keyframes = [0]
    for k in range(1, len(poses)):
        rel = ref.between(poses[keyframes[-1]], poses[k])
        if math.hypot(rel[0], rel[1]) >= cfg.min_translation_m:
            keyframes.append(k)
        elif abs(rel[2]) >= cfg.min_rotation_rad:
            keyframes.append(k)
    graph = PoseGraph()
    graph.add_poses(poses[keyframes], np.asarray(stamps)[keyframes])
    prior_var = [cfg.first_pose_prior_sigma_xy_m**2] * 2 + [cfg.first_pose_prior_sigma_yaw_rad**2]
    graph.add_prior(0, poses[0], ref.information(np.diag(prior_var), poses[0, 2]))
    for n, (a, b) in enumerate(itertools.pairwise(keyframes)):
        steps = [ref.between(poses[k - 1], poses[k]) for k in range(a + 1, b + 1)]
        d = sum(math.hypot(st[0], st[1]) for st in steps)
        r = sum(abs(st[2]) for st in steps)
        var_xy = (
            cfg.motion_sigma_xy_floor_m**2
            + (cfg.motion_sigma_xy_per_m * d) ** 2
            + (cfg.motion_sigma_xy_per_rad * r) ** 2
        )
        var_yaw = (
            cfg.motion_sigma_yaw_floor_rad**2
            + (cfg.motion_sigma_yaw_per_m * d) ** 2
            + (cfg.motion_sigma_yaw_per_rad * r) ** 2
        )
        z = ref.between(poses[a], poses[b])
        info = ref.information(np.diag([var_xy, var_xy, var_yaw]), z[2])
        graph.add_factor(n, n + 1, z, info, FactorKind.ODOMETRY)
    loop_cov = np.diag([cfg.loop_sigma_x_m**2, cfg.loop_sigma_y_m**2, cfg.loop_sigma_yaw_rad**2])
    for i, j, z in loops:
        graph.add_factor(
            keyframes.index(i),
            keyframes.index(j),
            z,
            ref.information(loop_cov, z[2]),
            FactorKind.LOOP,
        )
    return keyframes, graph


def test_path_equals_batch_optimum_of_an_independently_built_graph():
    b = make()  # default motion_scaled covariances, 0.5 m / 0.5 rad keyframes
    poses = square_odometry(80)
    keyframes, _ = reference_keyframe_graph(b.config, [stamp(k) for k in range(80)], poses, [])
    # Closures between keyframes with the drift-free relative poses: first to last,
    # and across the second side of the square.
    true = square_odometry(80, drift=(0.0, 0.0, 0.0))
    pairs = [(0, keyframes[-1]), (next(k for k in keyframes if k >= 20), keyframes[-8])]
    loops = [(i, j, se2.between(true[i], true[j])) for i, j in pairs]
    feed(b, poses)
    for i, j, z in loops:
        assert b.add_loop_closure(stamp(i), stamp(j), z).accepted
    assert b.optimize().success
    _, graph = reference_keyframe_graph(b.config, [stamp(k) for k in range(80)], poses, loops)
    assert b.num_poses == graph.num_poses and b.num_factors == graph.num_factors
    batch = Solver(SolverOptions(rel_chi2_tol=1e-12, step_tol=1e-12)).solve(graph)
    assert batch.success
    stamps, path = b.path()
    np.testing.assert_array_equal(stamps[: len(keyframes)], [stamp(k) for k in keyframes])
    np.testing.assert_allclose(path[: len(keyframes), :2], batch.poses_xyt[:, :2], atol=1e-6)
    yaw = se2.wrap_angle(path[: len(keyframes), 2] - batch.poses_xyt[:, 2])
    assert np.abs(yaw).max() < 1e-6
    # The loops pulled the path away from the drifting odometry.
    assert np.abs(path[: len(keyframes)] - poses[keyframes]).max() > 0.05


def test_map_to_odom_maps_latest_odometry_to_latest_path_pose():
    b, _poses = loop_backend()
    b.optimize()
    extra = square_odometry(84)[80:]
    feed(b, extra, first=80)
    stamps, path = b.path()
    assert stamps[-1] == stamp(83)
    correction = b.map_to_odom()
    np.testing.assert_allclose(path[-1], se2.compose(correction, extra[-1]), atol=1e-12)
    latest = b.latest_pose()
    assert latest[0] == stamp(83)
    np.testing.assert_allclose(latest[1], path[-1], atol=1e-12)
    assert np.all(np.linalg.eigvalsh(latest[2]) > 0)
    # The newest keyframe too: map_to_odom * its odom pose = its map pose.
    g = b.graph_snapshot()
    tail = int(np.argmax(g.stamps_ns))
    np.testing.assert_allclose(
        se2.compose(correction, b.odom_poses()[tail]), g.poses_xyt[tail], atol=1e-12
    )
    assert not np.allclose(correction, 0.0, atol=1e-3)


class _HookSolver(PoseGraphSolver):
    """Real solver that runs a callback in the middle of solve (outside the lock)."""

    def __init__(self, hook):
        self.inner = Solver()
        self.hook = hook

    def solve(self, graph, initial_xyt=None):
        result = self.inner.solve(graph, initial_xyt)
        self.hook()
        return result


def test_data_added_during_solve_is_kept_and_placed_by_composition():
    more = square_odometry(110)[80:]
    holder = {}

    def add_more():
        feed(holder["b"], more, first=80)
        holder["b"].add_loop_closure(stamp(45), stamp(85.5), np.zeros(3))

    b, _ = loop_backend()
    b._solver = _HookSolver(add_more)  # inject after construction
    holder["b"] = b
    n_snapshot = b.num_poses
    result = b.optimize()
    assert result.success
    assert b.num_poses > n_snapshot + 3
    g = b.graph_snapshot()
    odom = b.odom_poses()
    np.testing.assert_allclose(g.poses_xyt[:n_snapshot], result.poses_xyt, atol=0)
    # New poses follow the optimized predecessor by odometry: no jump back.
    order = np.argsort(g.stamps_ns)
    for prev, cur in itertools.pairwise(order):
        if cur >= n_snapshot:
            expected = se2.compose(g.poses_xyt[prev], se2.between(odom[prev], odom[cur]))
            np.testing.assert_allclose(g.poses_xyt[cur], expected, atol=1e-9)
    # The new data still needs a solve.
    assert b.changed
    b._solver = Solver()
    assert b.optimize().success and not b.changed


def test_ingestion_continues_while_solving_in_another_thread():
    started, release = threading.Event(), threading.Event()

    class SlowSolver(PoseGraphSolver):
        def solve(self, graph, initial_xyt=None):
            started.set()
            release.wait(60)  # bounds a hang only: the test releases it
            return Solver().solve(graph, initial_xyt)

    b, _ = loop_backend()
    b._solver = SlowSolver()
    worker = threading.Thread(target=b.optimize)
    worker.start()
    assert started.wait(60)
    # While the solver is blocked, every message gets in.
    statuses = feed(b, square_odometry(130)[80:], first=80)
    assert all(s.accepted for s in statuses)
    assert b.optimize() is None  # a solve is already running
    release.set()
    worker.join(60)
    assert not worker.is_alive()
    assert b.latest_pose()[0] == stamp(129)


def _fake_result(poses, success=True, initial=10.0, final=5.0):
    return SolveResult(poses, 3, initial, final, "fake", success)


class _BadSolver(PoseGraphSolver):
    def __init__(self, mode):
        self.mode = mode

    def solve(self, graph, initial_xyt=None):
        poses = np.asarray(initial_xyt) + 1.0
        if self.mode == "raise":
            raise RuntimeError("boom")
        if self.mode == "fail":
            return _fake_result(poses, success=False)
        if self.mode == "nan":
            poses[0, 0] = np.nan
            return _fake_result(poses)
        if self.mode == "chi2_up":
            return _fake_result(poses, initial=5.0, final=7.0)
        if self.mode == "shape":
            return _fake_result(poses[:-1])
        raise AssertionError(self.mode)


@pytest.mark.parametrize("mode", ["raise", "fail", "nan", "chi2_up", "shape"])
def test_failed_solve_keeps_previous_estimate(mode):
    b, _ = loop_backend()
    assert b.optimize().success
    assert b.add_loop_closure(stamp(10), stamp(70), np.zeros(3)).accepted
    before_path = b.path()[1]
    before = graph_state(b)
    b._solver = _BadSolver(mode)
    b.optimize()
    np.testing.assert_array_equal(b.path()[1], before_path)
    np.testing.assert_array_equal(graph_state(b)[0], before[0])
    d = b.diagnostics()
    assert d["solve_failures"] == 1 and d["last_solve"]["applied"] is False
    # The same graph is not retried until something changes.
    assert b.optimize() is None


def test_tick_solves_once_per_period_in_its_clock():
    b, _ = loop_backend(optimize_period_sec=1.0)
    assert tick(b, stamp(80)) is None  # first tick starts the period
    assert tick(b, stamp(85)) is None  # 0.5 s
    result = tick(b, stamp(90))  # 1.0 s
    assert result is not None and result.success
    b.add_loop_closure(stamp(30), stamp(60), np.zeros(3))
    assert tick(b, stamp(95)) is None  # next boundary is at stamp(100)
    assert tick(b, stamp(100)) is not None
    assert tick(b, stamp(130)) is None  # due, but nothing changed


def test_clock_jump_back_resets_or_is_ignored():
    b, _ = loop_backend()
    assert not b.handle_clock(stamp(100))
    assert not b.handle_clock(0)  # sim time before the first /clock
    assert not b.handle_clock(stamp(95))  # 0.5 s back: below the 1 s threshold
    assert b.handle_clock(stamp(50))
    assert b.num_poses == 0 and b.path()[0].size == 0
    assert b.diagnostics()["resets"] == 1
    feed(b, square_odometry(10), first=60)
    assert b.num_poses >= 1
    ignoring = make(clock_jump_action="ignore")
    feed(ignoring, square_odometry(10))
    ignoring.handle_clock(stamp(100))
    assert not ignoring.handle_clock(stamp(10)) and ignoring.num_poses > 0


def test_odometry_stamp_jumping_far_back_restarts_graph():
    b = make()
    feed(b, square_odometry(60), first=100)
    status = b.add_odometry(stamp(0), np.zeros(3))  # 10 s back: a looping bag
    assert status.accepted and status.keyframe
    assert b.num_poses == 1


def test_reset_clears_graph_and_queue():
    b, _ = loop_backend()
    b.add_loop_closure(stamp(5), stamp(85), np.zeros(3))
    b.reset()
    d = b.diagnostics()
    assert d["poses"] == 0 and d["loop_queue"] == 0 and d["factors"] == 0
    assert b.latest_pose() is None and b.optimize() is None
    np.testing.assert_array_equal(b.map_to_odom(), np.zeros(3))


# ------------------------------------------------------------- covariance
def test_latest_covariance_marginal_equals_propagation_on_a_chain_and_shrinks_with_loops():
    chain = make(compute_pose_covariance=False)
    marginal = make(compute_pose_covariance=True)
    poses = square_odometry(80)
    for b in (chain, marginal):
        feed(b, poses)
        assert b.optimize().success
    # Odometry only: the graph is a tree, so the marginal of the newest keyframe
    # equals the first-order propagation of the odometry covariances.
    np.testing.assert_allclose(marginal.latest_pose()[2], chain.latest_pose()[2], rtol=1e-6)
    before = marginal.latest_pose()[2]
    assert marginal.add_loop_closure(stamp(0), stamp(79), np.zeros(3), np.eye(3) * 1e-4).accepted
    assert marginal.optimize().success
    after = marginal.latest_pose()[2]
    # A tight closure to the first pose makes the newest pose much more certain.
    assert np.trace(after) < 0.2 * np.trace(before)
    assert np.all(np.linalg.eigvalsh(after) > 0)


def test_reset_during_solve_discards_the_result():
    holder = {}
    b, _ = loop_backend()
    b._solver = _HookSolver(lambda: holder["b"].reset())
    holder["b"] = b
    assert b.optimize() is not None
    assert b.num_poses == 0 and b.path()[0].size == 0


def test_message_mode_early_keyframe_splits_open_segment_covariance():
    step_cov = np.diag([0.01**2, 0.01**2, 0.002**2])
    poses = np.column_stack([0.1 * np.arange(11), np.zeros(11), np.zeros(11)])
    backends = []
    for with_closure in (False, True):
        b = make(covariance_mode="message", min_translation_m=10.0, min_rotation_rad=10.0)
        feed(b, poses, covs=[None] + [step_cov] * 10)
        if with_closure:
            # A closure at message 4 makes it a keyframe before the latest message (10).
            assert b.add_loop_closure(stamp(0), stamp(4), np.array([0.4, 0.0, 0.0])).accepted
        assert b.add_pose_prior(stamp(10), poses[10], np.eye(3)).accepted
        backends.append(odometry_factor_covariances(b))
    (whole,), (first, second) = backends
    # 10 steps of 0.1 m accumulated vs. a split after 4 of them: motion fractions 0.4 / 0.6
    # (straight motion, so re-expressing the rest in the new keyframe's frame is the identity).
    assert whole[1, 1] > 10 * step_cov[1, 1]  # yaw uncertainty leaks into lateral
    np.testing.assert_allclose(first, 0.4 * whole, rtol=1e-9)
    np.testing.assert_allclose(second, 0.6 * whole, rtol=1e-9)


def test_closure_given_newer_to_older_is_kept_as_given():
    b = make()
    feed(b, square_odometry(60))
    z = np.array([0.3, -0.1, 0.2])
    assert b.add_loop_closure(stamp(50), stamp(5), z).accepted
    g = b.graph_snapshot()
    loop = int(np.flatnonzero(g.factor_kind == FactorKind.LOOP)[0])
    assert g.stamps_ns[g.factor_i[loop]] == stamp(50)
    assert g.stamps_ns[g.factor_j[loop]] == stamp(5)
    np.testing.assert_array_equal(g.factor_z_xyt[loop], z)


def test_chi2_gate_rejects_a_false_closure_and_keeps_true_ones():
    from posegraph_ros.core.gating import chi2_threshold

    poses = square_odometry(80)
    cov = np.diag([0.01, 0.01, 0.001])
    gated = make(loop_chi2_gate=chi2_threshold(0.999))
    ungated = make()
    for b in (gated, ungated):
        feed(b, poses)
    # True: the odometry itself (the estimate before any closure), at a keyframe
    # pair and at a stamp between keyframes (an interpolated state), off by ~1 sigma.
    noise = np.array([0.08, -0.05, 0.02])
    z_keyframes = se2.between(poses[5], poses[75]) + noise
    z_between = se2.between(poses[7], poses[72]) - noise
    # False: 3 m and 1 rad away from what the odometry says.
    z_false = se2.between(poses[10], poses[70]) + np.array([3.0, -2.0, 1.0])
    assert gated.add_loop_closure(stamp(5), stamp(75), z_keyframes, cov).accepted
    assert gated.add_loop_closure(stamp(7), stamp(72), z_between, cov).accepted
    before = graph_state(gated)
    gated.pop_loop_events()
    status = gated.add_loop_closure(stamp(10), stamp(70), z_false, cov)
    assert not status.accepted and status.reason == "chi2_gate"
    assert_graph_unchanged(before, gated)
    assert [(e.accepted, e.reason) for e in gated.pop_loop_events()] == [(False, "chi2_gate")]
    assert gated.diagnostics()["rejected"]["loop_closure"] == {"chi2_gate": 1}
    # Off by default: the same false closure goes in.
    assert ungated.config.loop_chi2_gate == 0.0
    assert ungated.add_loop_closure(stamp(10), stamp(70), z_false, cov).accepted


def test_diagnostics_report_buffer_and_queue_caps_beside_their_lengths():
    b = make(odom_buffer_size=37, loop_queue_size=11)
    feed(b, square_odometry(5))
    d = b.diagnostics()
    assert (d["odom_buffer_capacity"], d["loop_queue_capacity"]) == (37, 11)
    assert 0 < d["odom_buffer"] <= d["odom_buffer_capacity"]
    assert d["loop_queue"] <= d["loop_queue_capacity"]


# ------------------------------------------------------- settled estimate
def _settled_after_loops(**overrides) -> tuple[Backend, np.ndarray]:
    """A square with two closures, solved to convergence: the estimate is settled."""
    b, poses = loop_backend(**overrides)
    result = b.optimize()
    assert result.success and result.reason in ("rel_chi2", "step") and b.settled
    return b, poses


def test_timer_skips_the_solve_when_the_graph_only_grew_along_the_chain():
    b, _ = _settled_after_loops(optimize_period_sec=1.0)
    solved = b.graph_snapshot()
    feed(b, square_odometry(120)[80:], first=80)
    assert b.changed and b.settled
    tick(b, stamp(200))  # the first tick starts the period
    assert tick(b, stamp(200) + 2_000_000_000) is None  # due, but settled
    assert b.skipped_solves == 1 and not b.changed and b.diagnostics()["skipped_solves"] == 1
    grown = b.graph_snapshot()
    n = solved.num_poses
    # The solved poses are untouched and the new factors add nothing to chi2 ...
    np.testing.assert_array_equal(grown.poses_xyt[:n], solved.poses_xyt)
    assert chi2(grown) == pytest.approx(chi2(solved), rel=1e-12, abs=1e-12)
    # ... so a solve from there (the back end's tolerance) has nothing left to do.
    again = Solver(SolverOptions(rel_chi2_tol=1e-10)).solve(grown)
    assert again.final_chi2 == pytest.approx(again.initial_chi2, rel=1e-9)
    np.testing.assert_allclose(again.poses_xyt, grown.poses_xyt, atol=1e-6)


@pytest.mark.parametrize("change", ["loop", "prior", "inserted_pose", "config"])
def test_any_other_change_unsettles_and_the_timer_solves(change):
    b, _ = _settled_after_loops(optimize_period_sec=1.0)
    feed(b, square_odometry(100)[80:], first=80)
    if change == "loop":
        assert b.add_loop_closure(stamp(40), stamp(99), np.zeros(3)).accepted
    elif change == "prior":
        assert b.add_pose_prior(stamp(90), np.array([1.0, 2.0, 0.1]), np.eye(3) * 1e-2).accepted
    elif change == "inserted_pose":
        # Between two keyframes: a new pose splits an odometry factor.
        assert b.add_loop_closure(stamp(3.5), stamp(97.5), np.zeros(3)).accepted
    else:
        b.update_config(b.config.replace(robust_kernel="cauchy"))
    assert not b.settled
    tick(b, stamp(200))
    assert tick(b, stamp(200) + 2_000_000_000) is not None
    assert b.skipped_solves == 0


def test_unconverged_solve_does_not_settle():
    b, _ = loop_backend(max_iterations=1)
    result = b.optimize()
    assert result.reason == "max_iterations" and not b.settled


def test_explicit_optimize_always_solves():
    b, _ = _settled_after_loops()
    feed(b, square_odometry(100)[80:], first=80)
    assert b.settled and b.optimize() is not None and b.skipped_solves == 0


def test_time_limited_solve_is_applied_and_does_not_settle():
    b, _ = loop_backend(max_solve_time_sec=1e-9)
    first = b.optimize()
    assert first.reason == "time_limit" and first.iterations == 1 and not b.settled
    assert b.diagnostics()["last_solve"]["applied"]
    # The estimate moved; more odometry then makes the timer solve again (not skipped).
    feed(b, square_odometry(90)[80:], first=80)
    tick(b, stamp(100))
    assert tick(b, stamp(100) + 2_000_000_000) is not None and b.skipped_solves == 0


def test_both_solvers_have_the_solver_protocol_and_its_reads():
    from posegraph_ros.core.incremental import IncrementalSolver

    batch, online = Solver(), IncrementalSolver()
    assert isinstance(batch, PoseGraphSolver) and isinstance(online, PoseGraphSolver)
    assert (batch.supports_exact, batch.fallbacks, batch.rebuilds) == (False, 0, 0)
    assert online.supports_exact and (online.fallbacks, online.rebuilds) == (0, 0)
    batch.invalidate()  # keeps nothing: a no-op that must exist


class _RecordingSolver(PoseGraphSolver):
    """A fake with an online mode: records the ``exact`` it is asked and each invalidate."""

    supports_exact = True

    def __init__(self) -> None:
        self.exact: list[bool] = []
        self.invalidated = 0
        self.fallbacks = 2

    def solve(self, graph, initial_xyt=None, exact=True):
        self.exact.append(exact)
        return Solver().solve(graph, initial_xyt)

    def invalidate(self) -> None:
        self.invalidated += 1


def test_run_solver_asks_exact_only_of_a_solver_that_supports_it():
    b, _ = loop_backend()
    snapshot = b.graph_snapshot()
    online = _RecordingSolver()
    result, problem, _ = run_solver(online, snapshot, exact=False)
    assert problem == "" and result.success and online.exact == [False]
    # A fake that subclasses the protocol and keeps its defaults is never passed exact.
    result, problem, _ = run_solver(_BadSolver("fail"), snapshot, exact=False)
    assert result is not None and problem == "solver failed (fake)"


def test_reset_invalidates_the_solver_and_diagnostics_read_its_fallbacks():
    b, _ = loop_backend()
    fake = _RecordingSolver()
    b._solver = fake  # inject after construction
    assert b.diagnostics()["solver_fallbacks"] == 2
    b.reset()
    feed(b, square_odometry(10))
    assert b.optimize() is not None
    assert fake.invalidated == 1

"""Stamps older than the odometry buffer but inside the trajectory are located, not rejected.

A closure or prior names a stamp whose messages left the buffer
(``odom_buffer_sec``); the back end puts a pose there on the arc between the
keyframes around it and splits their odometry factor as the buffered path
does. Only stamps before the first keyframe (or in an odometry gap) are refused.
"""

import numpy as np
import pytest
import se2_lie

from posegraph_ros.backend import Backend
from posegraph_ros.backend import covariance as cv
from posegraph_ros.backend.config import Config
from posegraph_ros.core import se2
from posegraph_ros.core.graph import FactorKind

T0 = 1_700_000_000_000_000_000
HZ = 10
SPEED = 0.5  # m/s
TURN = 0.02  # rad/s: a constant-curvature arc, on which the SE(2) interpolation is exact


def stamp(t_sec: float) -> int:
    return T0 + round(t_sec * 1e9)


def arc_pose(t_sec: float) -> np.ndarray:
    return se2_lie.expmap(np.array([[SPEED * t_sec, 0.0, TURN * t_sec]]))[0]


def make(**overrides) -> Backend:
    base = {"min_translation_m": 0.5, "min_rotation_rad": 0.5, "stamp_tolerance_sec": 0.001}
    return Backend(Config.from_dict({**base, **overrides}))


def drive(b: Backend, t_from: float, t_to: float) -> None:
    for k in range(round(t_from * HZ), round(t_to * HZ)):
        assert b.add_odometry(stamp(k / HZ), arc_pose(k / HZ)).accepted


def odometry_factors(b: Backend):
    g = b.graph_snapshot()
    rows = np.flatnonzero(g.factor_kind == FactorKind.ODOMETRY)
    return g, rows


@pytest.fixture(scope="module")
def long_run() -> tuple[Backend, Backend]:
    """500 s of odometry into a 300 s buffer, and the same into a buffer that keeps all."""
    short = make(odom_buffer_sec=300.0)
    full = make(odom_buffer_sec=0.0)
    drive(short, 0.0, 500.0)
    drive(full, 0.0, 500.0)
    return short, full


def test_closure_400_s_back_is_located_between_the_keyframes_around_it(long_run):
    short, full = long_run
    t_old, t_new = 99.95, 499.9  # 400 s apart; t_old is between two keyframes (1 s apart)
    assert short._trajectory.buffer.first_stamp_ns > stamp(t_old)  # left the 300 s buffer
    n_before = short.num_poses
    g0, rows0 = odometry_factors(short)
    status = short.add_loop_closure(stamp(t_old), stamp(t_new), np.array([1.0, 0.0, 0.1]))
    assert status.accepted, status.reason
    assert short.num_poses == n_before + 2  # both stamps are between messages
    g, rows = odometry_factors(short)
    (p,) = np.flatnonzero(g.stamps_ns == stamp(t_old))
    # Its odom pose is the true one (exact on an arc) ...
    np.testing.assert_allclose(short.odom_poses()[p], arc_pose(t_old), atol=1e-9)
    # ... and the factor around it was split in two that compose to the original.
    into = rows[g.factor_j[rows] == p]
    out_of = rows[g.factor_i[rows] == p]
    assert len(into) == 1 and len(out_of) == 1
    a, b_ = int(g.factor_i[into[0]]), int(g.factor_j[out_of[0]])
    original = rows0[(g0.factor_i[rows0] == a) & (g0.factor_j[rows0] == b_)]
    assert len(original) == 1
    z_ap, z_pb = g.factor_z_xyt[into[0]], g.factor_z_xyt[out_of[0]]
    composed = se2.compose_scalar(z_ap, z_pb)
    np.testing.assert_allclose(composed, g0.factor_z_xyt[original[0]], atol=1e-12)
    # The covariance is split, not duplicated: the parts add up to the original's.
    cov_ab = cv.covariance_from_information(g0.factor_info[original[0]], composed[2])
    cov_ap = cv.covariance_from_information(g.factor_info[into[0]], z_ap[2])
    cov_pb = cv.covariance_from_information(g.factor_info[out_of[0]], z_pb[2])
    cov_apb = cov_ap + cv.reframe_covariance(cov_pb, -z_ap[2])
    np.testing.assert_allclose(cov_apb, cov_ab, rtol=1e-9, atol=1e-18)
    # The same closure through a buffer that still holds t_old gives the same graph.
    assert full.add_loop_closure(stamp(t_old), stamp(t_new), np.array([1.0, 0.0, 0.1])).accepted
    gf, _ = odometry_factors(full)
    np.testing.assert_array_equal(gf.factor_i, g.factor_i)
    np.testing.assert_array_equal(gf.factor_j, g.factor_j)
    # The buffer interpolates translation linearly between messages 0.1 s apart: on this
    # arc that is off by the sagitta, about 1.3e-5 m; the keyframe path is exact.
    np.testing.assert_allclose(gf.factor_z_xyt, g.factor_z_xyt, atol=3e-5)
    np.testing.assert_allclose(gf.factor_info, g.factor_info, rtol=2e-3, atol=1e-6)


def test_prior_older_than_the_buffer_is_located():
    b = make(odom_buffer_sec=30.0)
    drive(b, 0.0, 100.0)
    n_before = b.num_poses
    status = b.add_pose_prior(stamp(20.05), arc_pose(20.05), np.diag([0.1, 0.1, 0.01]))
    assert status.accepted, status.reason
    g = b.graph_snapshot()
    assert b.num_poses == n_before + 1 and g.stamps_ns[n_before] == stamp(20.05)
    prior_rows = np.flatnonzero(g.factor_kind == FactorKind.PRIOR)
    assert n_before in g.factor_i[prior_rows]


def test_stamps_outside_the_trajectory_are_still_rejected():
    b = make(odom_buffer_sec=30.0)
    drive(b, 10.0, 100.0)
    status = b.add_loop_closure(stamp(5.0), stamp(99.0), np.zeros(3))
    assert status.reason == "before_first_pose"
    # Newer than the odometry: waits in the queue, as before.
    assert b.add_loop_closure(stamp(50.0), stamp(100.5), np.zeros(3)).reason == "queued"


def test_old_stamp_in_an_odometry_gap_is_rejected_but_next_to_it_located():
    b = make(odom_buffer_sec=30.0, max_odom_gap_sec=2.0)
    drive(b, 0.0, 20.0)
    drive(b, 30.0, 100.0)  # 10 s of silence from 19.9 s to 30 s
    assert b._trajectory.buffer.first_stamp_ns > stamp(30.0)
    n_before = b.num_poses
    status = b.add_loop_closure(stamp(25.0), stamp(99.0), np.zeros(3))
    assert status.reason == "in_odom_gap"
    assert b.num_poses == n_before
    assert b.add_loop_closure(stamp(19.55), stamp(99.0), np.array([0.1, 0.0, 0.0])).accepted
    assert b.add_loop_closure(stamp(30.35), stamp(99.0), np.array([0.2, 0.0, 0.0])).accepted
    stamps = b.graph_snapshot().stamps_ns
    assert stamp(19.55) in stamps and stamp(30.35) in stamps and stamp(25.0) not in stamps


def test_stamp_between_the_newest_keyframe_and_the_buffer_uses_the_oldest_message():
    # Standing still for longer than the buffer: no keyframe after the stamp.
    b = make(odom_buffer_sec=30.0, max_odom_gap_sec=0.0)
    drive(b, 0.0, 20.0)
    # Back at the newest keyframe's pose and still (odometry jumps are not checked here).
    still = b.odom_poses()[int(b._trajectory.chain.tail_index)]
    for k in range(200, 800):
        assert b.add_odometry(stamp(k / HZ), still).accepted
    assert b._trajectory.buffer.first_stamp_ns > stamp(25.0)
    status = b.add_loop_closure(stamp(25.0), stamp(79.0), np.array([0.1, 0.0, 0.0]))
    assert status.accepted, status.reason
    g = b.graph_snapshot()
    p = int(np.flatnonzero(g.stamps_ns == stamp(25.0))[0])
    np.testing.assert_allclose(b.odom_poses()[p], still, atol=1e-9)


def test_closure_newer_to_older_through_the_api_is_kept_as_given():
    """doc/backend.md: the API takes either order (z is j in frame i); the wire decoder refuses."""
    forward, backward = make(), make()
    drive(forward, 0.0, 60.0)
    drive(backward, 0.0, 60.0)
    # Odometry's relative pose, 1 cm / 2 mrad off: the two forms agree to first order.
    z = se2.between(arc_pose(10.0), arc_pose(50.0)) + np.array([0.01, -0.005, 0.002])
    cov = np.diag([0.01, 0.02, 0.003])
    assert forward.add_loop_closure(stamp(10.0), stamp(50.0), z, cov).accepted
    # The same measurement stated from the newer state: the inverse pose, its covariance
    # carried through the inverse's Jacobian (central differences).
    z_inv = se2.inverse(z)
    eps = 1e-7
    jac = np.column_stack(
        [(se2.inverse(z + d) - se2.inverse(z - d)) / (2 * eps) for d in eps * np.eye(3)]
    )
    cov_inv = jac @ cov @ jac.T
    status = backward.add_loop_closure(stamp(50.0), stamp(10.0), z_inv, cov_inv)
    assert status.accepted, status.reason
    forward.optimize()
    backward.optimize()
    fwd, bwd = forward.graph_snapshot(), backward.graph_snapshot()
    np.testing.assert_array_equal(np.sort(fwd.stamps_ns), np.sort(bwd.stamps_ns))
    # Equal up to second order in the error (with a 20 m lever arm); a closure dropped or
    # applied the wrong way round would differ by the closure's pull, millimetres to cm.
    fwd_xyt = fwd.poses_xyt[np.argsort(fwd.stamps_ns)]
    np.testing.assert_allclose(bwd.poses_xyt[np.argsort(bwd.stamps_ns)], fwd_xyt, atol=5e-5)
    moved = np.abs(fwd_xyt - forward.odom_poses()[np.argsort(fwd.stamps_ns)])
    assert moved.max() > 2e-3

"""Splitting an odometry factor a->b at an inserted pose p: each part's share of the covariance.

doc/backend.md ("Stamp association"): a->p and p->b each get their motion fraction of
a->b's covariance, the p->b part re-expressed in frame p. The references here
are independent of the code under test: Monte Carlo sampling of the composed
motion and central-difference Jacobians of the plain composition formula
(``se2_reference``). Sigmas are anisotropic and the path turns, so a p->b share
left in frame a (instead of frame p) is visible: with isotropic x/y sigmas or
straight motion the rotation changes nothing.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import se2_reference as ref

from posegraph_ros.backend import Backend
from posegraph_ros.backend import covariance as cv
from posegraph_ros.backend.config import Config
from posegraph_ros.core.graph import FactorKind

T0 = 1_700_000_000_000_000_000
DT = 100_000_000

# Anisotropic a->b covariance in frame a (forward 0.3 m, lateral 0.03 m, correlated).
COV_AB = np.array(
    [
        [0.09, 0.004, 0.006],
        [0.004, 0.0009, 0.0003],
        [0.006, 0.0003, 0.0025],
    ]
)
Z_AP = np.array([0.8, 0.35, 0.9])  # a turning motion: p is 0.9 rad from a
Z_PB = np.array([0.6, -0.2, 0.7])
FRACTION = 0.4


def share_in_frame_a(cov_pb: np.ndarray) -> np.ndarray:
    """First-order image in frame a of a p->b covariance given in frame p."""
    jac = ref.numerical_jacobian(lambda z: ref.compose(Z_AP, z), Z_PB)
    return jac @ cov_pb @ jac.T


def test_split_shares_against_a_numerical_jacobian_of_the_composition():
    cov_ap, cov_pb = cv.split_covariance(COV_AB, Z_AP, FRACTION)
    np.testing.assert_allclose(cov_ap, FRACTION * COV_AB, rtol=0, atol=1e-15)
    # The composition is linear in z_pb's translation and its angle enters only
    # through theta_ap: the central differences are exact to ~1e-10 here.
    np.testing.assert_allclose(share_in_frame_a(cov_pb), (1 - FRACTION) * COV_AB, atol=1e-10)
    # p->b in frame p is not the same matrix as in frame a (what would go wrong unrotated).
    assert np.abs(cov_pb - (1 - FRACTION) * COV_AB).max() > 1e-2


def test_split_p_to_b_share_against_monte_carlo_of_the_composed_motion():
    _, cov_pb = cv.split_covariance(COV_AB, Z_AP, FRACTION)
    rng = np.random.default_rng(7)
    n = 200_000
    noise = rng.multivariate_normal(np.zeros(3), cov_pb, size=n)  # perturbs z_pb in frame p
    c, s = math.cos(Z_AP[2]), math.sin(Z_AP[2])
    pb = Z_PB + noise
    # b in frame a: z_ap * (z_pb + noise), written out (no posegraph_ros code).
    bx = Z_AP[0] + c * pb[:, 0] - s * pb[:, 1]
    by = Z_AP[1] + s * pb[:, 0] + c * pb[:, 1]
    bt = Z_AP[2] + pb[:, 2]
    sample = np.cov(np.column_stack([bx, by, bt]), rowvar=False)
    want = (1 - FRACTION) * COV_AB
    # Standard error of a sample covariance entry: sqrt((S_ii S_jj + S_ij^2) / n);
    # 5 of them leaves a false failure at ~1e-6 per entry (fixed seed: deterministic).
    d = np.diag(want)
    stderr = np.sqrt((np.outer(d, d) + want**2) / n)
    assert np.all(np.abs(sample - want) <= 5 * stderr), (sample - want) / stderr
    # The share left unrotated (in frame a) would be off by far more than the sampling error.
    unrotated = share_in_frame_a((1 - FRACTION) * COV_AB)
    assert np.abs(unrotated - want).max() > 100 * stderr.max()


# ------------------------------------------------------------- in the graph
SIGMAS = {"fixed_sigma_x_m": 0.3, "fixed_sigma_y_m": 0.03, "fixed_sigma_yaw_rad": 0.05}
STEP = np.array([0.2, 0.0, 0.12])  # 0.2 m forward and 0.12 rad left per message


def turning_odometry(n: int) -> np.ndarray:
    poses = np.zeros((n, 3))
    for k in range(1, n):
        poses[k] = ref.compose(poses[k - 1], STEP)
    return poses


def factor_between(graph, i: int, j: int) -> int:
    rows = np.flatnonzero(
        (graph.factor_i == i) & (graph.factor_j == j) & (graph.factor_kind == FactorKind.ODOMETRY)
    )
    assert len(rows) == 1, (i, j, rows)
    return int(rows[0])


@pytest.mark.parametrize("inserted", [1, 2, 4])
def test_inserted_pose_splits_the_factor_by_motion_with_p_to_b_in_frame_p(inserted):
    cfg = Config.from_dict(
        {
            "covariance_mode": "fixed",
            "min_translation_m": 0.95,
            "min_rotation_rad": 3.0,
            "stamp_tolerance_sec": 0.001,
            **SIGMAS,
        }
    )
    backend = Backend(cfg)
    poses = turning_odometry(16)
    stamps = [T0 + k * DT for k in range(len(poses))]
    keyframe_msgs = [
        k
        for k, (t, p) in enumerate(zip(stamps, poses, strict=True))
        if backend.add_odometry(t, p).keyframe
    ]
    assert keyframe_msgs[:3] == [0, 5, 10]  # 5 steps of 0.2 m on the arc: chord >= 0.95 m
    a_msg, b_msg = 5, 10
    p_msg = a_msg + inserted
    # A closure from p (a message between keyframes a and b) to the newest keyframe.
    z = ref.between(poses[p_msg], poses[15])
    assert backend.add_loop_closure(stamps[p_msg], stamps[15], z).accepted

    graph = backend.graph_snapshot()
    index = {int(t): k for k, t in enumerate(graph.stamps_ns)}
    a, p, b = index[stamps[a_msg]], index[stamps[p_msg]], index[stamps[b_msg]]
    f_ap, f_pb = factor_between(graph, a, p), factor_between(graph, p, b)
    z_ap, z_pb = graph.factor_z_xyt[f_ap], graph.factor_z_xyt[f_pb]
    np.testing.assert_allclose(z_ap, ref.between(poses[a_msg], poses[p_msg]), atol=1e-12)
    np.testing.assert_allclose(z_pb, ref.between(poses[p_msg], poses[b_msg]), atol=1e-12)

    # The motion fraction from the raw messages: distance + rotation (1 m per rad).
    per_step = math.hypot(STEP[0], STEP[1]) + abs(STEP[2])
    fraction = (inserted * per_step) / ((b_msg - a_msg) * per_step)
    cov_ab = np.diag([SIGMAS["fixed_sigma_x_m"] ** 2, SIGMAS["fixed_sigma_y_m"] ** 2, 0.05**2])

    cov_ap = ref.covariance(graph.factor_info[f_ap], z_ap[2])
    cov_pb = ref.covariance(graph.factor_info[f_pb], z_pb[2])
    np.testing.assert_allclose(cov_ap, fraction * cov_ab, rtol=0, atol=1e-12)
    jac = ref.numerical_jacobian(lambda zz: ref.compose(z_ap, zz), z_pb)
    np.testing.assert_allclose(jac @ cov_pb @ jac.T, (1 - fraction) * cov_ab, rtol=0, atol=1e-10)
    assert abs(z_ap[2]) > 0.1  # the path turned between a and p


def test_early_keyframe_takes_its_share_of_the_open_segment_and_the_rest_moves_to_its_frame():
    """Message mode: a closure state after the newest keyframe but before the latest message.

    The new keyframe p takes its motion fraction of the open segment's covariance
    (tail -> latest, frame tail); the rest stays open in frame p, so the latest
    pose's covariance is p's compounded with it.
    """
    from test_latest_pose import config, message_covariances, odometry, reference_latest

    cfg = config("message")
    backend = Backend(cfg)
    poses, covs = odometry(14), message_covariances(14)
    keyframes = []
    for k, pose in enumerate(poses):
        if backend.add_odometry(T0 + k * DT, pose, covs[k] if k else None).keyframe:
            keyframes.append(k)
    assert keyframes == [0, 5, 10]
    tail, p, latest = 10, 12, 13
    z_closure = ref.between(poses[5], poses[p])
    assert backend.add_loop_closure(T0 + 5 * DT, T0 + p * DT, z_closure).accepted

    # The open segment tail -> latest, compounded from the messages (frame tail).
    open_pose, open_cov = np.zeros(3), np.zeros((3, 3))
    for k in range(tail + 1, latest + 1):
        open_pose, open_cov = ref.compound(
            open_pose, open_cov, ref.between(poses[k - 1], poses[k]), covs[k]
        )
    steps = [ref.between(poses[k - 1], poses[k]) for k in range(tail + 1, latest + 1)]
    motion = [math.hypot(s[0], s[1]) + abs(s[2]) for s in steps]
    fraction = sum(motion[: p - tail]) / sum(motion)

    graph = backend.graph_snapshot()
    index = {int(t): k for k, t in enumerate(graph.stamps_ns)}
    f_tp = factor_between(graph, index[T0 + tail * DT], index[T0 + p * DT])
    z_tp = graph.factor_z_xyt[f_tp]
    scale = np.abs(open_cov).max()
    cov_tp = ref.covariance(graph.factor_info[f_tp], z_tp[2])
    np.testing.assert_allclose(cov_tp, fraction * open_cov, rtol=0, atol=1e-8 * scale)

    # Expected latest covariance: p's (propagated) compounded with the rest, whose
    # image in the tail's frame is (1 - fraction) of the open segment's.
    z_pl = ref.between(poses[p], poses[latest])
    jac = ref.numerical_jacobian(lambda zz: ref.compose(z_tp, zz), z_pl)
    rest = np.linalg.solve(jac, np.linalg.solve(jac, (1 - fraction) * open_cov).T).T
    tail_pose, tail_cov = reference_latest(cfg, poses, covs, [0, 5], tail)
    p_pose, p_cov = ref.compound(tail_pose, tail_cov, z_tp, fraction * open_cov)
    want_pose, want_cov = ref.compound(p_pose, p_cov, z_pl, rest)
    _, pose, cov = backend.latest_pose()
    np.testing.assert_allclose(pose, want_pose, atol=1e-9)
    np.testing.assert_allclose(cov, want_cov, rtol=0, atol=1e-8 * np.abs(want_cov).max())

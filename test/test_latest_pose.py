"""``Backend.latest_pose()`` between keyframes: the keyframe covariance compounded with the rest.

The reference is an independent first-order propagation written here
(``se2_reference``: central-difference Jacobians of the composition formula)
from the raw inputs: the first-pose prior, then every keyframe step's
covariance as doc/backend.md states it for each ``covariance_mode``, then the
odometry since the newest keyframe. On a chain (prior + odometry, no loop) the
solver's marginal of the newest keyframe is that same propagation, so the
reference holds before and after a solve.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import se2_reference as ref

from posegraph_ros.backend import Backend
from posegraph_ros.backend.config import Config

T0 = 1_700_000_000_000_000_000
DT = 100_000_000
STEPS = np.array([[0.2, 0.01, 0.12], [0.18, -0.02, 0.2], [0.22, 0.0, -0.05]])
N_MESSAGES = 14  # keyframes at messages 0, 5, 10; the latest (13) is 3 steps past the tail


def odometry(n: int) -> np.ndarray:
    poses = np.zeros((n, 3))
    poses[0] = [1.0, -2.0, 0.4]
    for k in range(1, n):
        poses[k] = ref.compose(poses[k - 1], STEPS[k % 3])
    return poses


def message_covariances(n: int) -> np.ndarray:
    """Anisotropic, correlated per-message covariances (frame of the previous message)."""
    covs = np.zeros((n, 3, 3))
    for k in range(1, n):
        sx, sy, st = 0.02 + 0.004 * (k % 4), 0.004 + 0.001 * (k % 3), 0.01 + 0.002 * (k % 2)
        covs[k] = np.diag([sx**2, sy**2, st**2])
        covs[k, 0, 2] = covs[k, 2, 0] = 0.3 * sx * st
    return covs


def config(mode: str) -> Config:
    return Config.from_dict(
        {
            "covariance_mode": mode,
            "min_translation_m": 0.95,
            "min_rotation_rad": 3.0,
            "fixed_sigma_x_m": 0.3,
            "fixed_sigma_y_m": 0.03,
            "fixed_sigma_yaw_rad": 0.05,
            "first_pose_prior_sigma_xy_m": 0.01,
            "first_pose_prior_sigma_yaw_rad": 0.02,
        }
    )


def step_covariance(cfg: Config, poses, covs, a: int, b: int) -> np.ndarray:
    """Covariance of the odometry from message a to message b in frame a (doc/backend.md)."""
    if cfg.covariance_mode == "fixed":
        return np.diag([cfg.fixed_sigma_x_m**2, cfg.fixed_sigma_y_m**2, cfg.fixed_sigma_yaw_rad**2])
    if cfg.covariance_mode == "motion_scaled":
        steps = [ref.between(poses[k - 1], poses[k]) for k in range(a + 1, b + 1)]
        d = sum(math.hypot(s[0], s[1]) for s in steps)
        r = sum(abs(s[2]) for s in steps)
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
        return np.diag([var_xy, var_xy, var_yaw])
    # message: compound the messages' own covariances from a (identity, zero covariance).
    pose, cov = np.zeros(3), np.zeros((3, 3))
    for k in range(a + 1, b + 1):
        pose, cov = ref.compound(pose, cov, ref.between(poses[k - 1], poses[k]), covs[k])
    return cov


def reference_latest(cfg: Config, poses, covs, keyframes: list[int], latest: int):
    prior = np.diag(
        [cfg.first_pose_prior_sigma_xy_m**2] * 2 + [cfg.first_pose_prior_sigma_yaw_rad**2]
    )
    pose, cov = poses[keyframes[0]].copy(), prior
    for a, b in zip([*keyframes, latest][:-1], [*keyframes, latest][1:], strict=True):
        z = ref.between(poses[a], poses[b])
        pose, cov = ref.compound(pose, cov, z, step_covariance(cfg, poses, covs, a, b))
    return pose, cov


def feed(backend: Backend, poses, covs) -> list[int]:
    keyframes = []
    for k, pose in enumerate(poses):
        status = backend.add_odometry(T0 + k * DT, pose, covs[k] if k else None)
        assert status.accepted
        if status.keyframe:
            keyframes.append(k)
    return keyframes


@pytest.mark.parametrize("mode", ["fixed", "motion_scaled", "message"])
@pytest.mark.parametrize("solve", [False, True], ids=["propagated", "marginal"])
def test_latest_pose_between_keyframes_compounds_the_odometry_since(mode, solve):
    cfg = config(mode)
    backend = Backend(cfg)
    poses, covs = odometry(N_MESSAGES), message_covariances(N_MESSAGES)
    keyframes = feed(backend, poses, covs)
    assert keyframes == [0, 5, 10]
    if solve:
        assert backend.optimize() is not None  # the tail's covariance is now its marginal
    stamp, pose, cov = backend.latest_pose()
    assert stamp == T0 + (N_MESSAGES - 1) * DT
    want_pose, want_cov = reference_latest(cfg, poses, covs, keyframes, N_MESSAGES - 1)
    np.testing.assert_allclose(pose, want_pose, atol=1e-9)
    # The central differences agree to ~4e-10 of the largest entry (measured); the solved
    # marginal as well, since the chain's optimum is its odometry (residuals start at 0).
    scale = np.abs(want_cov).max()
    np.testing.assert_allclose(cov, want_cov, rtol=0, atol=1e-8 * scale)
    # What the odometry since the keyframe adds is far above that tolerance.
    _, tail_cov = reference_latest(cfg, poses, covs, keyframes[:-1], keyframes[-1])
    assert np.abs(want_cov - tail_cov).max() > 1e-2 * scale


@pytest.mark.parametrize("mode", ["fixed", "message"])
def test_latest_pose_at_a_keyframe_is_its_propagated_covariance(mode):
    cfg = config(mode)
    backend = Backend(cfg)
    poses, covs = odometry(11), message_covariances(11)
    assert feed(backend, poses, covs) == [0, 5, 10]
    stamp, pose, cov = backend.latest_pose()
    assert stamp == T0 + 10 * DT
    want_pose, want_cov = reference_latest(cfg, poses, covs, [0, 5], 10)
    np.testing.assert_allclose(pose, want_pose, atol=1e-9)
    np.testing.assert_allclose(cov, want_cov, rtol=0, atol=1e-8 * np.abs(want_cov).max())

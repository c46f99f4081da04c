"""Covariances of the back end's odometry factors.

Plain functions on the values they are given; the state they update is owned
by :class:`~posegraph_ros.backend.trajectory.Trajectory`. Covariances are ``(3, 3)``
in the frame of the older state (doc/backend.md, "Odometry covariance"); stamps are integer
nanoseconds.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from posegraph_ros.backend import covariance as cv
from posegraph_ros.backend import keyframes as kf
from posegraph_ros.backend.config import BackendConfig
from posegraph_ros.core import se2

FloatArray = NDArray[np.float64]

# How the log names each covariance repair of ``covariance.check_covariance``.
ADJUSTMENT_TEXT = {
    "covariance_default": "unknown (all zero or a diagonal entry <= 0): default used",
    "covariance_asymmetric": "not symmetric: its symmetric part used",
    "covariance_floored": "not positive definite: eigenvalues raised to min_covariance_eigenvalue",
    "covariance_axes_unknown": "has axes with a variance <= 0 or >= 1e4: those axes are left "
    "unconstrained, the others kept",
}


def floor_covariance(cov: FloatArray, floor: float) -> FloatArray:
    """``cov`` with its eigenvalues raised to ``floor`` (unchanged when already above)."""
    values, vectors = np.linalg.eigh(0.5 * (cov + cov.T))
    if values.min() >= floor:
        return cov
    return (vectors * np.maximum(values, floor)) @ vectors.T


def first_prior_covariance(cfg: BackendConfig) -> FloatArray:
    """Covariance of the prior on the first keyframe (fixes the gauge)."""
    return cv.sigmas_covariance(
        cfg.first_pose_prior_sigma_xy_m,
        cfg.first_pose_prior_sigma_xy_m,
        cfg.first_pose_prior_sigma_yaw_rad,
    )


def accumulate_step(
    cfg: BackendConfig,
    open_cov: FloatArray,
    tail_odom_xyt: FloatArray,
    prev_odom_xyt: FloatArray,
    prev_travel: FloatArray,
    pose_xyt: FloatArray,
    travel: FloatArray,
    step_cov: FloatArray | None,
) -> FloatArray:
    """Open segment's covariance propagated by one message (first order).

    The step covariance is in the previous message's frame; composing the
    segment so far (tail keyframe -> previous message) with the step gives
    the covariance of tail -> this message in the tail keyframe's frame.
    A message without a usable covariance contributes the motion-scaled one.
    """
    step = se2.between_scalar(prev_odom_xyt, pose_xyt)
    if step_cov is None:
        d_travel = travel - prev_travel
        step_cov = cv.motion_scaled_covariance(cfg, d_travel[0], d_travel[1])
    so_far = se2.between_scalar(tail_odom_xyt, prev_odom_xyt)
    return cv.compound_covariance(so_far, open_cov, step, step_cov)


def segment_covariance(
    cfg: BackendConfig,
    *,
    tail_odom_xyt: FloatArray,
    tail_travel: FloatArray,
    tail_stamp_ns: int,
    odom_xyt: FloatArray,
    travel: FloatArray,
    stamp_ns: int,
    open_cov: FloatArray,
    latest_travel: FloatArray,
    latest_stamp_ns: int,
) -> tuple[FloatArray, FloatArray]:
    """Covariance of the odometry from the tail keyframe to a new one at ``stamp_ns``.

    In ``message`` mode the open segment's accumulated covariance is used;
    a new keyframe before the latest message takes its motion fraction of
    it and the rest stays open, re-expressed in the new keyframe's frame.

    Returns:
        ``(cov in the tail's frame, open_cov left for the segment after it)``.
    """
    if cfg.covariance_mode == "fixed":
        return cv.fixed_covariance(cfg), open_cov
    if cfg.covariance_mode == "motion_scaled":
        d_travel = travel - tail_travel
        return cv.motion_scaled_covariance(cfg, d_travel[0], d_travel[1]), open_cov
    if stamp_ns >= latest_stamp_ns:
        return open_cov, np.zeros((3, 3))
    fraction = kf.split_fraction(
        tail_travel, travel, latest_travel, tail_stamp_ns, stamp_ns, latest_stamp_ns
    )
    z = se2.between(tail_odom_xyt, odom_xyt)
    return cv.split_covariance(open_cov, z, fraction)


def factor_covariance(cfg: BackendConfig, segment_cov: FloatArray, across_gap: bool) -> FloatArray:
    """Covariance of an odometry factor: floored in ``message`` mode, weakened across a gap."""
    cov = segment_cov
    if cfg.covariance_mode == "message":
        # Accumulated message covariances can be singular (e.g. all-zero yaw).
        cov = floor_covariance(cov, cfg.min_covariance_eigenvalue)
    if across_gap:
        cov = cov + cv.sigmas_covariance(
            cfg.odom_gap_sigma_xy_m, cfg.odom_gap_sigma_xy_m, cfg.odom_gap_sigma_yaw_rad
        )
    return cov

"""Covariance models of factors and the one frame rule ``Omega = (T^T Sigma T)^-1``.

Conventions (doc/backend.md, "Odometry covariance"): a covariance of a relative
measurement Z is given in the frame of its older state i, as the additive
covariance of Z's ``[x, y, theta]``. The g2o residual's translation is
``R(theta_z)^T`` times the translation error, so the factor's information is
``Omega = (T^T Sigma T)^-1`` with ``T = blockdiag(R(theta_z), 1)``. The rule is
written once here, for one measurement (scalar ``theta_z``, the back end's
per-keyframe path) and for ``N`` of them (``(N,)`` ``theta_z``, the bag tools).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike, NDArray

if TYPE_CHECKING:  # only a type here: config imports prior_frames, which uses rotation_block
    from posegraph_ros.backend.config import BackendConfig

FloatArray = NDArray[np.float64]


# ------------------------------------------------------------- the frame rule
def rotation_block(theta: float) -> FloatArray:
    """``(3, 3)`` ``blockdiag(R(theta), 1)`` of one angle (scalar math: per-message path)."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_blocks(theta: FloatArray) -> FloatArray:
    """``(K, 3, 3)`` ``blockdiag(R(theta_k), 1)`` of ``(K,)`` angles."""
    c, s = np.cos(theta), np.sin(theta)
    out = np.zeros((theta.shape[0], 3, 3))
    out[:, 0, 0], out[:, 0, 1], out[:, 1, 0], out[:, 1, 1] = c, -s, s, c
    out[:, 2, 2] = 1.0
    return out


def _frame_blocks(z_theta: float | ArrayLike) -> FloatArray:
    """``T`` of one heading (``(3, 3)``) or of ``(N,)`` headings (``(N, 3, 3)``)."""
    if np.ndim(z_theta) == 0:
        return rotation_block(float(z_theta))
    return rotation_blocks(np.asarray(z_theta, dtype=np.float64))


def information_from_covariance(cov_xyt: ArrayLike, z_theta: float | ArrayLike) -> FloatArray:
    """Factor information from a measurement covariance given in frame i.

    Args:
        cov_xyt: ``(3, 3)`` (or ``(N, 3, 3)``) covariance of Z (m^2, rad^2),
            translation in frame i.
        z_theta: heading of the measurement Z (rad): a scalar, or ``(N,)``.

    Returns:
        ``(3, 3)`` (or ``(N, 3, 3)``) symmetric information ``(T^T Sigma T)^-1``.
    """
    t = _frame_blocks(z_theta)
    info = np.linalg.inv(np.swapaxes(t, -1, -2) @ cov_xyt @ t)
    return 0.5 * (info + np.swapaxes(info, -1, -2))


def covariance_from_information(info_xyt: ArrayLike, z_theta: float | ArrayLike) -> FloatArray:
    """Inverse of :func:`information_from_covariance`: ``Sigma = T Omega^-1 T^T`` in frame i.

    Args:
        info_xyt: ``(3, 3)`` (or ``(N, 3, 3)``) information of ``t2v(Z^-1 Xi^-1 Xj)``.
        z_theta: heading of the measurement Z (rad): a scalar, or ``(N,)``.

    Returns:
        ``(3, 3)`` (or ``(N, 3, 3)``) symmetric covariance of Z in frame i.
    """
    t = _frame_blocks(z_theta)
    cov = t @ np.linalg.inv(info_xyt) @ np.swapaxes(t, -1, -2)
    return 0.5 * (cov + np.swapaxes(cov, -1, -2))


# ----------------------------------------------------------------- the models
def reframe_covariance(cov_xyt: FloatArray, dtheta: float) -> FloatArray:
    """Express a frame-i covariance in a frame rotated by ``dtheta`` from frame i."""
    t = rotation_block(dtheta)
    return t.T @ cov_xyt @ t


def compound_covariance(
    a_xyt: FloatArray, cov_a: FloatArray, b_xyt: FloatArray, cov_b: FloatArray
) -> FloatArray:
    """First-order covariance of ``A * B`` (additive perturbations, as ``se2.retract``).

    ``cov_a`` is in A's reference frame, ``cov_b`` in A's own frame (the frame
    B is expressed in); the result is in A's reference frame. With ``J_A`` the
    derivative of ``A*B`` by A (identity plus the lever arm of B's translation
    on A's angle) and ``J_B = blockdiag(R(theta_A), 1)``:
    ``Sigma = J_A Sigma_A J_A^T + J_B Sigma_B J_B^T``.

    Args:
        a_xyt: ``(3,)`` first pose.
        cov_a: ``(3, 3)`` its covariance.
        b_xyt: ``(3,)`` relative pose composed onto A.
        cov_b: ``(3, 3)`` its covariance.

    Returns:
        ``(3, 3)`` covariance of the composition.
    """
    c, s = math.cos(a_xyt[2]), math.sin(a_xyt[2])
    lever_x = c * b_xyt[0] - s * b_xyt[1]
    lever_y = s * b_xyt[0] + c * b_xyt[1]
    jac = np.array(
        [
            [1.0, 0.0, -lever_y, c, -s, 0.0],
            [0.0, 1.0, lever_x, s, c, 0.0],
            [0.0, 0.0, 1.0, 0.0, 0.0, 1.0],
        ]
    )
    # [J_A J_B] blockdiag(Sigma_A, Sigma_B) [J_A J_B]^T in one product.
    stacked = np.zeros((6, 6))
    stacked[:3, :3] = cov_a
    stacked[3:, 3:] = cov_b
    out = jac @ stacked @ jac.T
    return 0.5 * (out + out.T)


def fixed_covariance(config: BackendConfig) -> FloatArray:
    """``(3, 3)`` covariance of one keyframe step in ``fixed`` mode (frame i)."""
    return np.diag(
        [config.fixed_sigma_x_m**2, config.fixed_sigma_y_m**2, config.fixed_sigma_yaw_rad**2]
    )


def motion_scaled_covariance(
    config: BackendConfig, distance_m: float, rotation_rad: float
) -> FloatArray:
    """``(3, 3)`` covariance of a step in ``motion_scaled`` mode.

    Sigmas grow linearly with the distance travelled and the rotation turned
    (odometry-motion-model style), added in quadrature to a floor:
    ``sigma_xy^2 = floor^2 + (a d)^2 + (b r)^2``, ``sigma_yaw^2 = floor^2 + (c d)^2 + (e r)^2``.
    The x-y part is isotropic, so the frame of the step does not matter.

    Args:
        config: the ``motion_sigma_*`` coefficients.
        distance_m: path length travelled in the step (m).
        rotation_rad: absolute rotation turned in the step (rad).
    """
    var_xy = (
        config.motion_sigma_xy_floor_m**2
        + (config.motion_sigma_xy_per_m * distance_m) ** 2
        + (config.motion_sigma_xy_per_rad * rotation_rad) ** 2
    )
    var_yaw = (
        config.motion_sigma_yaw_floor_rad**2
        + (config.motion_sigma_yaw_per_m * distance_m) ** 2
        + (config.motion_sigma_yaw_per_rad * rotation_rad) ** 2
    )
    return np.diag([var_xy, var_xy, var_yaw])


def sigmas_covariance(sigma_x: float, sigma_y: float, sigma_yaw: float) -> FloatArray:
    """``(3, 3)`` diagonal covariance of sigmas."""
    return np.diag([sigma_x**2, sigma_y**2, sigma_yaw**2])


# Asymmetry below this fraction of the largest entry is round-off (float32 sources), not an error.
_ASYMMETRY_RTOL = 1e-6


def parse_covariance(cov_xyt: object) -> tuple[FloatArray | None, str]:
    """``(cov, "")``: a float64 ``(3, 3)`` of an input, else ``(None, "malformed_covariance")``."""
    try:
        cov = np.asarray(cov_xyt, dtype=np.float64)
    except (TypeError, ValueError):
        return None, "malformed_covariance"
    if cov.shape != (3, 3):
        return None, "malformed_covariance"
    return cov, ""


def sanitize_covariance(cov_xyt: object, floor: float) -> tuple[FloatArray | None, str]:
    """Check an input covariance (see :func:`check_covariance`).

    Returns:
        ``(cov, "")`` with a usable covariance, ``(None, "")`` for unknown, or
        ``(None, reason)`` when the input must be rejected.
    """
    cov, reason, _ = check_covariance(cov_xyt, floor)
    return cov, reason


def check_covariance(cov_xyt: object, floor: float) -> tuple[FloatArray | None, str, str]:
    """Check an input covariance and say what was repaired.

    All-zero or a non-positive diagonal means "unknown" (the configured default
    applies); an asymmetric matrix is replaced by its symmetric part;
    eigenvalues below ``floor`` are raised to it, so any accepted covariance is
    positive definite. Only a non-finite or wrongly shaped one is rejected.

    Args:
        cov_xyt: ``(3, 3)`` covariance or None.
        floor: smallest allowed eigenvalue.

    Returns:
        ``(cov, reject_reason, adjustment)``: ``cov`` None for unknown or
        rejected; ``reject_reason`` "" unless rejected; ``adjustment`` "" or
        ``covariance_default`` / ``covariance_asymmetric`` / ``covariance_floored``
        (None input is a plain "no covariance": no adjustment reported).
    """
    if cov_xyt is None:
        return None, "", ""
    cov, malformed = parse_covariance(cov_xyt)
    if cov is None:
        return None, malformed, ""
    entries = cov.ravel().tolist()  # scalar checks: this runs for every odometry message
    if not all(math.isfinite(v) for v in entries):
        return None, "nonfinite_covariance", ""
    if entries[0] <= 0.0 or entries[4] <= 0.0 or entries[8] <= 0.0:
        return None, "", "covariance_default"  # all-zero is covered: its diagonal is zero
    adjustment = ""
    scale = max(abs(v) for v in entries)
    asymmetry = max(
        abs(entries[1] - entries[3]), abs(entries[2] - entries[6]), abs(entries[5] - entries[7])
    )
    if asymmetry > _ASYMMETRY_RTOL * scale:
        adjustment = "covariance_asymmetric"
    cov = 0.5 * (cov + cov.T)
    if _eigenvalues_above(cov, floor):
        return cov, "", adjustment
    values, vectors = np.linalg.eigh(cov)
    if values.min() < floor:
        cov = (vectors * np.maximum(values, floor)) @ vectors.T
        cov = 0.5 * (cov + cov.T)
        adjustment = adjustment or "covariance_floored"
    return cov, "", adjustment


def _eigenvalues_above(cov: FloatArray, floor: float) -> bool:
    """Cheap sufficient test that a symmetric 3x3 matrix has all eigenvalues >= floor.

    Positive leading minors (Sylvester) make it positive definite; then
    ``lambda_min >= det / lambda_max^2 >= det / trace^2``.
    """
    # Python floats: faster than numpy scalars here, and overflow gives inf without a warning.
    a, b, c, _, d, e, _, _, f = cov.ravel().tolist()
    minor2 = a * d - b * b
    det = a * (d * f - e * e) - b * (b * f - e * c) + c * (b * e - d * c)
    if a <= 0.0 or minor2 <= 0.0 or det <= 0.0:
        return False
    trace = a + d + f
    return det / (trace * trace) >= floor


def split_covariance(
    cov_ab: FloatArray, z_ap: FloatArray, fraction: float
) -> tuple[FloatArray, FloatArray]:
    """Split the covariance of a->b at p between a->p and p->b.

    Each part gets its fraction of the covariance (so the chain a->p->b keeps
    the uncertainty of a->b); the p->b part is re-expressed in frame p.

    Args:
        cov_ab: ``(3, 3)`` covariance of a->b in frame a.
        z_ap: ``(3,)`` relative pose a->p.
        fraction: share of the motion in a->p.

    Returns:
        ``(cov_ap in frame a, cov_pb in frame p)``.
    """
    cov_ap = fraction * cov_ab
    cov_pb = (1.0 - fraction) * reframe_covariance(cov_ab, float(z_ap[2]))
    return cov_ap, cov_pb

"""SE(2) as a Lie group: exponential, logarithm, adjoint, right Jacobians.

Tangent vectors are ``[vx, vy, omega]`` (translation first). Jacobians are
right (local) Jacobians, ``d f(x * Exp(d)) / d d`` at ``d = 0``, the convention
of GTSAM's ``Pose2``. The solver itself uses the additive retraction of
:mod:`posegraph_ros.se2`; these functions serve interpolation, evaluation and
cross-checks against published values. All functions take ``(N, 3)`` arrays.
"""

from __future__ import annotations

import numpy as np

from posegraph_ros import se2
from posegraph_ros.se2 import FloatArray

# Below this |omega| the closed forms lose precision to cancellation (w - sin w
# divided by w^2); Taylor series truncated after the w^4 terms are exact to
# double precision there.
_SMALL_ANGLE = 1e-3


def _v_coefficients(w: FloatArray) -> tuple[FloatArray, FloatArray]:
    """``sin(w)/w`` and ``(1 - cos(w))/w`` with their small-angle series."""
    small = np.abs(w) < _SMALL_ANGLE
    w_safe = np.where(small, 1.0, w)
    w2 = w * w
    a = np.where(small, 1.0 - w2 / 6.0 + w2 * w2 / 120.0, np.sin(w_safe) / w_safe)
    # 1 - cos(w) = 2 sin^2(w/2) avoids the cancellation of the direct form.
    b_closed = 2.0 * np.sin(w_safe / 2.0) ** 2 / w_safe
    b = np.where(small, w / 2.0 - w * w2 / 24.0 + w * w2 * w2 / 720.0, b_closed)
    return a, b


def expmap(xi: FloatArray) -> FloatArray:
    """Exponential map, tangent ``(N, 3)`` -> poses ``(N, 3)``."""
    xi = np.atleast_2d(np.asarray(xi, dtype=np.float64))
    a, b = _v_coefficients(xi[:, 2])
    out = np.empty_like(xi)
    out[:, 0] = a * xi[:, 0] - b * xi[:, 1]
    out[:, 1] = b * xi[:, 0] + a * xi[:, 1]
    out[:, 2] = se2.wrap_angle(xi[:, 2])
    return out


def logmap(poses: FloatArray) -> FloatArray:
    """Logarithm map, poses ``(N, 3)`` -> tangent ``(N, 3)`` (omega in (-pi, pi])."""
    poses = np.atleast_2d(np.asarray(poses, dtype=np.float64))
    w = se2.wrap_angle(poses[:, 2])
    a, b = _v_coefficients(w)
    det = a * a + b * b
    out = np.empty_like(poses)
    # Inverse of V = [[a, -b], [b, a]] applied to the translation.
    out[:, 0] = (a * poses[:, 0] + b * poses[:, 1]) / det
    out[:, 1] = (-b * poses[:, 0] + a * poses[:, 1]) / det
    out[:, 2] = w
    return out


def adjoint_map(poses: FloatArray) -> FloatArray:
    """Adjoint matrices ``(N, 3, 3)`` of poses ``(N, 3)``."""
    poses = np.atleast_2d(np.asarray(poses, dtype=np.float64))
    out = np.zeros((poses.shape[0], 3, 3))
    out[:, :2, :2] = se2.rot2(poses[:, 2])
    out[:, 0, 2] = poses[:, 1]
    out[:, 1, 2] = -poses[:, 0]
    out[:, 2, 2] = 1.0
    return out


def expmap_derivative(xi: FloatArray) -> FloatArray:
    """Right Jacobian of the exponential map, ``(N, 3, 3)``."""
    xi = np.atleast_2d(np.asarray(xi, dtype=np.float64))
    vx, vy, w = xi[:, 0], xi[:, 1], xi[:, 2]
    small = np.abs(w) < _SMALL_ANGLE
    w_safe = np.where(small, 1.0, w)
    a, b = _v_coefficients(w)
    w2 = w * w
    # p = (w - sin w) / w^2 and q = (1 - cos w) / w^2, series where they cancel.
    p = np.where(small, w / 6.0 - w * w2 / 120.0, (w_safe - np.sin(w_safe)) / w_safe**2)
    q = np.where(small, 0.5 - w2 / 24.0 + w2 * w2 / 720.0, b / w_safe)
    d0 = vx * p - vy * q
    d1 = vx * q + vy * p
    out = np.zeros((xi.shape[0], 3, 3))
    out[:, 0, 0], out[:, 0, 1], out[:, 0, 2] = a, b, d0
    out[:, 1, 0], out[:, 1, 1], out[:, 1, 2] = -b, a, d1
    out[:, 2, 2] = 1.0
    return out


def logmap_derivative(poses: FloatArray) -> FloatArray:
    """Right Jacobian of the logarithm map, ``(N, 3, 3)``."""
    return np.linalg.inv(expmap_derivative(logmap(poses)))


def compose_jacobians(a: FloatArray, b: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Right Jacobians of ``a * b`` w.r.t. ``a`` and ``b``, each ``(N, 3, 3)``."""
    b = np.atleast_2d(b)
    h1 = adjoint_map(se2.inverse(b))
    return h1, np.broadcast_to(np.eye(3), h1.shape).copy()


def between_jacobians(a: FloatArray, b: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Right Jacobians of ``a^-1 * b`` w.r.t. ``a`` and ``b``, each ``(N, 3, 3)``."""
    rel = np.atleast_2d(se2.between(a, b))
    h1 = -adjoint_map(se2.inverse(rel))
    return h1, np.broadcast_to(np.eye(3), h1.shape).copy()


def transform_from(poses: FloatArray, points: FloatArray) -> tuple[FloatArray, ...]:
    """Points ``(N, 2)`` from the pose frame to the world, with Jacobians.

    Returns:
        ``(q, H_pose (N, 2, 3), H_point (N, 2, 2))``.
    """
    poses = np.atleast_2d(poses)
    points = np.atleast_2d(points)
    rot = se2.rot2(poses[:, 2])
    q = np.einsum("nij,nj->ni", rot, points) + poses[:, :2]
    drot = np.stack([-points[:, 1], points[:, 0]], -1)
    h_pose = np.concatenate([rot, np.einsum("nij,nj->ni", rot, drot)[:, :, None]], axis=2)
    return q, h_pose, rot


def transform_to(poses: FloatArray, points: FloatArray) -> tuple[FloatArray, ...]:
    """World points ``(N, 2)`` into the pose frame, with Jacobians.

    Returns:
        ``(q, H_pose (N, 2, 3), H_point (N, 2, 2))``.
    """
    poses = np.atleast_2d(poses)
    points = np.atleast_2d(points)
    rot_t = np.swapaxes(se2.rot2(poses[:, 2]), 1, 2)
    q = np.einsum("nij,nj->ni", rot_t, points - poses[:, :2])
    h_pose = np.zeros((poses.shape[0], 2, 3))
    h_pose[:, 0, 0] = h_pose[:, 1, 1] = -1.0
    h_pose[:, 0, 2] = q[:, 1]
    h_pose[:, 1, 2] = -q[:, 0]
    return q, h_pose, rot_t


def local_coordinates(a: FloatArray, b: FloatArray) -> FloatArray:
    """Tangent ``Log(a^-1 b)``, ``(N, 3)``."""
    return logmap(se2.between(a, b))


def lie_retract(a: FloatArray, xi: FloatArray) -> FloatArray:
    """Lie-group retraction ``a * Exp(xi)``, ``(N, 3)``."""
    return se2.compose(a, expmap(xi))


def between_factor_error(
    xi: FloatArray, xj: FloatArray, z: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """GTSAM-style residual ``Log(Z^-1 Xi^-1 Xj)`` and its right Jacobians.

    Returns:
        ``(r (M, 3), dr/dxi (M, 3, 3), dr/dxj (M, 3, 3))``.
    """
    rel = se2.between(xi, xj)
    err_pose = se2.between(z, rel)
    jlog = logmap_derivative(err_pose)
    h1, _ = between_jacobians(xi, xj)
    return logmap(err_pose), jlog @ h1, jlog


def geodesic_interpolate(a: FloatArray, b: FloatArray, alpha: FloatArray) -> FloatArray:
    """``a * Exp(alpha * Log(a^-1 b))``: the constant-curvature arc from a to b, ``(N, 3)``.

    A robot between two keyframes drives close to such an arc, so this is the
    interpolation for poses sparser than the odometry messages.

    Args:
        a: ``(N, 3)`` poses at alpha = 0.
        b: ``(N, 3)`` poses at alpha = 1.
        alpha: ``(N,)`` fractions in [0, 1].
    """
    alpha = np.asarray(alpha, dtype=np.float64).reshape(-1, 1)
    return lie_retract(np.atleast_2d(a), alpha * local_coordinates(np.atleast_2d(a), b))

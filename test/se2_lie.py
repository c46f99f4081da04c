"""SE(2) as a Lie group: exponential, logarithm, adjoint, right Jacobians.

Tangent vectors are ``[vx, vy, omega]`` (translation first). Jacobians are
right (local) Jacobians, ``d f(x * Exp(d)) / d d`` at ``d = 0``, the convention
of GTSAM's ``Pose2``. The solver itself uses the additive retraction of
:mod:`posegraph_ros.core.se2`; these functions serve interpolation, evaluation and
cross-checks against published values. All functions take ``(N, 3)`` arrays.
"""

from __future__ import annotations

import numpy as np

from posegraph_ros.core import se2

# se2_lie keeps these names (tests call se2_lie.expmap); they live in core/geodesic.py.
from posegraph_ros.core.geodesic import (  # noqa: F401
    _SMALL_ANGLE,
    _v_coefficients,
    expmap,
    geodesic_interpolate,
    lie_retract,
    local_coordinates,
    logmap,
)
from posegraph_ros.core.se2 import FloatArray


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

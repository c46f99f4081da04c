"""Independent SE(2) references for tests: no posegraph_ros code is used here.

Poses are ``[x, y, theta]``; a covariance of a pose or of a relative
measurement is that of additive perturbations of its three numbers (the
convention of ``se2.retract``). First-order propagation uses
central-difference Jacobians of the plain composition formula, so it shares
nothing with the analytic Jacobians of the code under test.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

# Composition is linear in the translations and smooth in the angles; with
# this step the central-difference error (O(h^2) curvature, O(eps/h) round-off)
# stays below 1e-9 for poses of a few metres.
_STEP = 1e-6


def compose(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a * b`` of two ``(3,)`` poses, angle left unwrapped (differences stay smooth)."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return np.array([a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], a[2] + b[2]])


def between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a^-1 * b`` of two ``(3,)`` poses, angle wrapped to (-pi, pi]."""
    c, s = math.cos(a[2]), math.sin(a[2])
    dx, dy = b[0] - a[0], b[1] - a[1]
    dth = math.atan2(math.sin(b[2] - a[2]), math.cos(b[2] - a[2]))
    return np.array([c * dx + s * dy, -s * dx + c * dy, dth])


def numerical_jacobian(f: Callable[[np.ndarray], np.ndarray], x: np.ndarray) -> np.ndarray:
    """``(3, 3)`` central-difference Jacobian of ``f`` at ``x``."""
    x = np.asarray(x, dtype=float)
    jac = np.zeros((3, 3))
    for k in range(3):
        d = np.zeros(3)
        d[k] = _STEP
        jac[:, k] = (f(x + d) - f(x - d)) / (2.0 * _STEP)
    return jac


def compound(
    a: np.ndarray, cov_a: np.ndarray, b: np.ndarray, cov_b: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``a * b`` and its first-order covariance, a and b independent.

    ``cov_a`` is in a's reference frame, ``cov_b`` in a's own frame (b's
    numbers are expressed there); the result is in a's reference frame.
    """
    ja = numerical_jacobian(lambda x: compose(x, b), a)
    jb = numerical_jacobian(lambda z: compose(a, z), b)
    cov = ja @ cov_a @ ja.T + jb @ cov_b @ jb.T
    return compose(a, b), 0.5 * (cov + cov.T)


def residual_frame(theta: float) -> np.ndarray:
    """``blockdiag(R(theta), 1)``: the g2o residual of Z is ``T^T`` times Z's perturbation."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def information(cov: np.ndarray, z_theta: float) -> np.ndarray:
    """Factor information of a frame-i measurement covariance: ``(T^T Sigma T)^-1``."""
    t = residual_frame(z_theta)
    return np.linalg.inv(t.T @ cov @ t)


def covariance(info: np.ndarray, z_theta: float) -> np.ndarray:
    """Frame-i measurement covariance of a factor's information: ``T Omega^-1 T^T``."""
    t = residual_frame(z_theta)
    return t @ np.linalg.inv(info) @ t.T


def yaw_of_quaternion(x: float, y: float, z: float, w: float) -> float:
    """Heading of a quaternion (rotation about z; roll and pitch ignored)."""
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))

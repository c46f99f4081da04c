"""SE(2) exponential and logarithm maps and the geodesic interpolation between poses.

Tangent vectors are ``[vx, vy, omega]`` (translation first); all functions take
``(N, 3)`` arrays. The solver uses the additive retraction of
:mod:`posegraph_ros.core.se2`; these serve interpolation between keyframes
(``geodesic_interpolate``). The Lie-group cross-checks only tests use (adjoint,
Jacobians) are in ``test/se2_lie.py``.
"""

from __future__ import annotations

import numpy as np

from posegraph_ros.core import se2
from posegraph_ros.core.se2 import FloatArray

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


def local_coordinates(a: FloatArray, b: FloatArray) -> FloatArray:
    """Tangent ``Log(a^-1 b)``, ``(N, 3)``."""
    return logmap(se2.between(a, b))


def lie_retract(a: FloatArray, xi: FloatArray) -> FloatArray:
    """Lie-group retraction ``a * Exp(xi)``, ``(N, 3)``."""
    return se2.compose(a, expmap(xi))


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

"""Vectorized SE(2) on arrays of poses.

A pose is a row ``[x, y, theta]`` (metres, metres, radians), theta wrapped to
(-pi, pi]. Every function accepts ``(N, 3)`` arrays (or a single ``(3,)`` pose,
returned with the same rank) and never loops over poses in Python; the
``*_scalar`` functions at the end are the per-message exceptions (one pose with
``math``, where small numpy calls would cost more than the arithmetic).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

# Below this norm a quaternion carries no orientation (an all-zero message): the one bound of
# msg_adapters' decoders and the back end's checks.
MIN_QUATERNION_NORM = 1e-6

FloatArray = NDArray[np.float64]


def wrap_angle(theta: ArrayLike) -> FloatArray:
    """Wrap angles to (-pi, pi].

    Args:
        theta: angles in radians, any shape.

    Returns:
        Wrapped angles, same shape.
    """
    theta = np.asarray(theta, dtype=np.float64)
    shifted = theta + np.pi
    if shifted.ndim and shifted.size:
        # np.mod of a value in [0, 2 pi) is the value itself: only the angles out of
        # range (and NaN) take it, the same bits at a fraction of the time (11 vs 210 us
        # on 10,000 angles in range: a whole estimate's are, or nearly).
        if not (shifted.min() >= 0.0 and shifted.max() < 2.0 * np.pi):
            out = ~((shifted >= 0.0) & (shifted < 2.0 * np.pi))
            shifted[out] = np.mod(shifted[out], 2.0 * np.pi)
        wrapped = shifted - np.pi
        if wrapped.min() > -np.pi:
            return wrapped
    else:
        wrapped = np.mod(shifted, 2.0 * np.pi) - np.pi
    # np.mod maps +pi to -pi; the convention keeps +pi and maps -pi to +pi.
    return np.where(wrapped <= -np.pi, wrapped + 2.0 * np.pi, wrapped)


def _as_poses(a: ArrayLike) -> tuple[FloatArray, bool]:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim == 1:
        return arr.reshape(1, 3), True
    return arr, False


def _restore(arr: FloatArray, single: bool) -> FloatArray:
    return arr[0] if single else arr


def rot2(theta: ArrayLike) -> FloatArray:
    """Rotation matrices of angles.

    Args:
        theta: ``(N,)`` angles in radians.

    Returns:
        ``(N, 2, 2)`` rotation matrices.
    """
    theta = np.asarray(theta, dtype=np.float64)
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def compose(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """Compose poses, ``a * b``.

    Args:
        a: ``(N, 3)`` or ``(3,)`` poses.
        b: ``(N, 3)`` or ``(3,)`` poses (broadcast against ``a``).

    Returns:
        ``(N, 3)`` composed poses, theta wrapped.
    """
    a_arr, a_single = _as_poses(a)
    b_arr, b_single = _as_poses(b)
    c, s = np.cos(a_arr[:, 2]), np.sin(a_arr[:, 2])
    out = np.empty(np.broadcast_shapes(a_arr.shape, b_arr.shape))
    out[:, 0] = a_arr[:, 0] + c * b_arr[:, 0] - s * b_arr[:, 1]
    out[:, 1] = a_arr[:, 1] + s * b_arr[:, 0] + c * b_arr[:, 1]
    out[:, 2] = wrap_angle(a_arr[:, 2] + b_arr[:, 2])
    return _restore(out, a_single and b_single)


def inverse(a: ArrayLike) -> FloatArray:
    """Invert poses.

    Args:
        a: ``(N, 3)`` or ``(3,)`` poses.

    Returns:
        Inverse poses, same shape.
    """
    a_arr, single = _as_poses(a)
    c, s = np.cos(a_arr[:, 2]), np.sin(a_arr[:, 2])
    out = np.empty_like(a_arr)
    out[:, 0] = -c * a_arr[:, 0] - s * a_arr[:, 1]
    out[:, 1] = s * a_arr[:, 0] - c * a_arr[:, 1]
    out[:, 2] = wrap_angle(-a_arr[:, 2])
    return _restore(out, single)


def between(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """Relative pose of ``b`` in the frame of ``a``: ``a^-1 * b``.

    Args:
        a: ``(N, 3)`` or ``(3,)`` poses.
        b: ``(N, 3)`` or ``(3,)`` poses.

    Returns:
        ``(N, 3)`` relative poses.
    """
    a_arr, a_single = _as_poses(a)
    b_arr, b_single = _as_poses(b)
    c, s = np.cos(a_arr[:, 2]), np.sin(a_arr[:, 2])
    dx = b_arr[:, 0] - a_arr[:, 0]
    dy = b_arr[:, 1] - a_arr[:, 1]
    out = np.empty(np.broadcast_shapes(a_arr.shape, b_arr.shape))
    out[:, 0] = c * dx + s * dy
    out[:, 1] = -s * dx + c * dy
    out[:, 2] = wrap_angle(b_arr[:, 2] - a_arr[:, 2])
    return _restore(out, a_single and b_single)


def v2t(v: ArrayLike) -> FloatArray:
    """Homogeneous matrices of poses.

    Args:
        v: ``(N, 3)`` or ``(3,)`` poses.

    Returns:
        ``(N, 3, 3)`` (or ``(3, 3)``) homogeneous transforms.
    """
    v_arr, single = _as_poses(v)
    out = np.zeros((v_arr.shape[0], 3, 3))
    out[:, :2, :2] = rot2(v_arr[:, 2])
    out[:, :2, 2] = v_arr[:, :2]
    out[:, 2, 2] = 1.0
    return out[0] if single else out


def t2v(t: ArrayLike) -> FloatArray:
    """Poses of homogeneous matrices.

    Args:
        t: ``(N, 3, 3)`` or ``(3, 3)`` homogeneous transforms.

    Returns:
        ``(N, 3)`` (or ``(3,)``) poses, theta wrapped.
    """
    t_arr = np.asarray(t, dtype=np.float64)
    single = t_arr.ndim == 2
    t_arr = t_arr.reshape(-1, 3, 3)
    out = np.stack([t_arr[:, 0, 2], t_arr[:, 1, 2], np.arctan2(t_arr[:, 1, 0], t_arr[:, 0, 0])], -1)
    return out[0] if single else out


def edge_error(xi: FloatArray, xj: FloatArray, z: FloatArray) -> FloatArray:
    """g2o relative-pose residual ``e = t2v(Z^-1 (Xi^-1 Xj))``.

    Args:
        xi: ``(M, 3)`` poses of the older state.
        xj: ``(M, 3)`` poses of the newer state.
        z: ``(M, 3)`` measured pose of j in the frame of i.

    Returns:
        ``(M, 3)`` residuals, angle wrapped.
    """
    return between(z, between(xi, xj))


def retract(x: FloatArray, dx: FloatArray) -> FloatArray:
    """Apply the solver's additive update ``x + dx`` with the angle wrapped.

    Args:
        x: ``(N, 3)`` poses.
        dx: ``(N, 3)`` increments.

    Returns:
        ``(N, 3)`` updated poses.
    """
    out = x + dx
    out[..., 2] = wrap_angle(out[..., 2])
    return out


def interpolate(a: ArrayLike, b: ArrayLike, alpha: ArrayLike) -> FloatArray:
    """Pose between ``a`` and ``b``: translation linear, heading along the short arc.

    Args:
        a: ``(N, 3)`` poses at alpha = 0.
        b: ``(N, 3)`` poses at alpha = 1.
        alpha: ``(N,)`` fractions in [0, 1].

    Returns:
        ``(N, 3)`` interpolated poses.
    """
    a_arr, a_single = _as_poses(a)
    b_arr, _ = _as_poses(b)
    alpha = np.asarray(alpha, dtype=np.float64).reshape(-1)
    out = np.empty(np.broadcast_shapes(a_arr.shape, b_arr.shape))
    out[:, :2] = a_arr[:, :2] + alpha[:, None] * (b_arr[:, :2] - a_arr[:, :2])
    out[:, 2] = wrap_angle(a_arr[:, 2] + alpha * wrap_angle(b_arr[:, 2] - a_arr[:, 2]))
    return _restore(out, a_single)


# ------------------------------------------------------- scalar (one pose)
def wrap_scalar(theta: float) -> float:
    """One angle wrapped to (-pi, pi]; in-range angles are returned bit-exact."""
    if -math.pi < theta <= math.pi:
        return theta
    wrapped = math.fmod(theta + math.pi, 2.0 * math.pi)
    if wrapped < 0.0:
        wrapped += 2.0 * math.pi
    wrapped -= math.pi
    return math.pi if wrapped <= -math.pi else wrapped


def between_scalar(a: FloatArray, b: FloatArray) -> FloatArray:
    """``a^-1 * b`` of two ``(3,)`` poses with scalar math (per-message hot path)."""
    c, s = math.cos(a[2]), math.sin(a[2])
    dx, dy = b[0] - a[0], b[1] - a[1]
    return np.array([c * dx + s * dy, -s * dx + c * dy, wrap_scalar(b[2] - a[2])])


def compose_scalar(a: FloatArray, b: FloatArray) -> FloatArray:
    """``a * b`` of two ``(3,)`` poses with scalar math (per-keyframe hot path)."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return np.array(
        [a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], wrap_scalar(a[2] + b[2])]
    )

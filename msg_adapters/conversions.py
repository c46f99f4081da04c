"""Scalar and array conversions: stamps, quaternions, planar covariances.

Everything here is duck-typed on field names (``sec``/``nanosec``, ``x``/``y``/
``z``/``w``), so it works on rclpy messages, rosbags messages and any object
with those attributes.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from posegraph_ros.core.se2 import MIN_QUATERNION_NORM  # the one bound (re-exported)

FloatArray = NDArray[np.float64]

NS_PER_SEC = 1_000_000_000

# Indices of x, y and yaw in a row-major 6x6 ROS covariance (x, y, z, roll, pitch, yaw).
PLANAR_COV_INDICES = (0, 1, 5)
_PLANAR_FLAT = np.array([6 * r + c for r in PLANAR_COV_INDICES for c in PLANAR_COV_INDICES])

_INT32_MIN, _INT32_MAX = -(2**31), 2**31 - 1


class AdapterError(ValueError):
    """An incoming message cannot be converted.

    Attributes:
        reason: one line for the log, naming the offending field and value.
        code: stable short key for counters and throttling (``malformed_id``,
            ``stamp_order``, ``non_finite``, ``zero_quaternion``,
            ``bad_covariance``, ``wrong_frame``).
    """

    def __init__(self, reason: str, code: str) -> None:
        super().__init__(reason)
        self.reason = reason
        self.code = code


# ------------------------------------------------------------------- stamps
def stamp_to_ns(stamp: Any) -> int:
    """``builtin_interfaces/Time``-like object -> integer nanoseconds."""
    return int(stamp.sec) * NS_PER_SEC + int(stamp.nanosec)


def ns_to_sec_nanosec(stamp_ns: int) -> tuple[int, int]:
    """Integer ns -> ``(sec, nanosec)`` with nanosec in [0, 1e9) as ROS requires.

    Raises:
        ValueError: ``sec`` does not fit ``builtin_interfaces/Time`` (int32).
    """
    sec, nanosec = divmod(int(stamp_ns), NS_PER_SEC)
    if not _INT32_MIN <= sec <= _INT32_MAX:
        raise ValueError(f"stamp {stamp_ns} ns is outside builtin_interfaces/Time (int32 seconds)")
    return sec, nanosec


def stamps_to_ns(secs: ArrayLike, nanosecs: ArrayLike) -> NDArray[np.int64]:
    """Vectorized ``sec * 1e9 + nanosec`` as int64 (``(N,)`` each)."""
    return np.asarray(secs, np.int64) * NS_PER_SEC + np.asarray(nanosecs, np.int64)


# -------------------------------------------------------------- quaternions
def yaw_to_quaternion(yaw: ArrayLike) -> FloatArray:
    """Planar headings -> quaternions.

    Args:
        yaw: ``(N,)`` or scalar heading in radians.

    Returns:
        ``(N, 4)`` (or ``(4,)``) quaternions ``[x, y, z, w]``.
    """
    half = 0.5 * np.asarray(yaw, dtype=np.float64)
    zeros = np.zeros_like(half)
    return np.stack([zeros, zeros, np.sin(half), np.cos(half)], axis=-1)


def quaternion_to_rpy(xyzw: ArrayLike) -> FloatArray:
    """Quaternions -> roll, pitch, yaw (ZYX convention), normalizing first.

    Args:
        xyzw: ``(N, 4)`` or ``(4,)`` quaternions ``[x, y, z, w]``.

    Returns:
        ``(N, 3)`` (or ``(3,)``) angles in radians.
    """
    q = np.asarray(xyzw, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1)


def quaternion_to_yaw(xyzw: ArrayLike) -> FloatArray:
    """Heading of quaternions ``[x, y, z, w]`` (``(N, 4)`` -> ``(N,)``), radians."""
    q = np.asarray(xyzw, dtype=np.float64)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    # atan2 is scale invariant, so a non-unit quaternion still gives its heading.
    return np.arctan2(2.0 * (w * z + x * y), w * w + x * x - y * y - z * z)


def quaternion_msg_to_yaw(q: Any) -> float:
    """Heading of a ``geometry_msgs/Quaternion``-like object.

    Scalar ``math`` on purpose: this runs once per odometry message, where
    small numpy calls would cost more than the arithmetic.

    Raises:
        AdapterError: the quaternion is non-finite or (near) zero.
    """
    x, y, z, w = float(q.x), float(q.y), float(q.z), float(q.w)
    norm_sq = x * x + y * y + z * z + w * w
    if not math.isfinite(norm_sq):
        raise AdapterError("orientation is not finite", "non_finite")
    if norm_sq < MIN_QUATERNION_NORM**2:
        raise AdapterError("orientation quaternion is zero", "zero_quaternion")
    # atan2 is scale invariant, so a non-unit quaternion still gives its heading.
    return math.atan2(2.0 * (w * z + x * y), w * w + x * x - y * y - z * z)


def pose_msg_to_xyt(pose: Any) -> FloatArray:
    """``geometry_msgs/Pose``-like object -> planar ``[x, y, yaw]`` (``(3,)``).

    Raises:
        AdapterError: position or orientation is non-finite, or the quaternion is zero.
    """
    x, y = float(pose.position.x), float(pose.position.y)
    if not (math.isfinite(x) and math.isfinite(y)):
        raise AdapterError("position is not finite", "non_finite")
    return np.array([x, y, quaternion_msg_to_yaw(pose.orientation)])


def pose_msg_rpy(pose: Any) -> FloatArray:
    """Roll, pitch, yaw of a ``Pose``-like object (``(3,)``, radians), for planarity checks."""
    q = pose.orientation
    return quaternion_to_rpy(np.array([q.x, q.y, q.z, q.w], dtype=np.float64))


# ------------------------------------------------------------- covariances
def planar_block(covariance36: ArrayLike) -> FloatArray:
    """Rows/columns x, y, yaw of ROS 6x6 covariances.

    Args:
        covariance36: ``(36,)`` or ``(N, 36)`` row-major 6x6 covariances.

    Returns:
        ``(3, 3)`` or ``(N, 3, 3)`` blocks.
    """
    cov = np.asarray(covariance36, dtype=np.float64)
    return cov[..., _PLANAR_FLAT].reshape((*cov.shape[:-1], 3, 3))


def planar_to_covariance36(cov_xyt: ArrayLike | None) -> FloatArray:
    """3x3 (x, y, yaw) covariance -> row-major 6x6 (``(36,)``), other entries 0.

    ``None`` (unknown) gives all zeros, which the input convention reads as unknown.
    """
    out = np.zeros(36)
    if cov_xyt is not None:
        out[_PLANAR_FLAT] = np.asarray(cov_xyt, dtype=np.float64).reshape(9)
    return out


def is_unknown_covariance(cov_xyt: FloatArray) -> bool:
    """True when a 3x3 block means "unknown": all zero, or a diagonal entry <= 0.

    A zero variance is as unusable as a negative one, and the back end treats
    both as "use the configured default"; this keeps the two in agreement.
    """
    return bool(not cov_xyt.any() or min(cov_xyt[0, 0], cov_xyt[1, 1], cov_xyt[2, 2]) <= 0.0)


def covariance_problem(cov_xyt: FloatArray) -> str:
    """Why a 3x3 covariance is unusable (non-finite), or ``""`` when it is fine.

    Positive definiteness is not demanded here: the back end raises small or
    negative eigenvalues to its configured floor.
    """
    if not np.isfinite(cov_xyt).all():
        return "covariance is not finite"
    return ""


def planar_covariance(covariance36: ArrayLike) -> FloatArray | None:
    """Symmetrized x, y, yaw covariance of a message, ``None`` when unknown.

    Args:
        covariance36: ``(36,)`` row-major 6x6 covariance.

    Returns:
        ``(3, 3)`` symmetric block, or None for "unknown" (all zero or a
        diagonal entry <= 0: the configured default applies).

    Raises:
        AdapterError: the block has a NaN or infinite entry.
    """
    block = planar_block(covariance36)
    problem = covariance_problem(block)
    if problem:
        raise AdapterError(problem, "bad_covariance")
    if is_unknown_covariance(block):
        return None
    return 0.5 * (block + block.T)

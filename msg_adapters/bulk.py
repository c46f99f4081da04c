"""Lists of messages -> stacked arrays in one pass (offline replay, evaluation).

Attribute access is unavoidable per message; everything after it (quaternion
to yaw, covariance blocks, validity) runs vectorized over the whole list.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from msg_adapters.conversions import planar_block, quaternion_to_yaw, stamps_to_ns

FloatArray = NDArray[np.float64]


class PoseArrays(NamedTuple):
    """Stamped planar poses of N messages.

    ``valid`` is False where position or orientation is non-finite or the
    quaternion is zero; those rows hold NaN. ``quaternions_xyzw`` is the
    ``(N, 4)`` orientation as received, for the back end's planarity checks.
    """

    stamps_ns: NDArray[np.int64]
    poses_xyt: FloatArray
    cov_xyt: FloatArray
    valid: NDArray[np.bool_]
    quaternions_xyzw: FloatArray | None = None


def _pose_arrays(headers: Sequence[Any], poses_with_cov: Sequence[Any]) -> PoseArrays:
    """Shared core of the bulk converters (``header``s and ``PoseWithCovariance``s)."""
    n = len(headers)
    stamps = stamps_to_ns(
        np.fromiter((h.stamp.sec for h in headers), np.int64, n),
        np.fromiter((h.stamp.nanosec for h in headers), np.int64, n),
    )
    raw = np.array(
        [
            (
                pc.pose.position.x,
                pc.pose.position.y,
                pc.pose.orientation.x,
                pc.pose.orientation.y,
                pc.pose.orientation.z,
                pc.pose.orientation.w,
            )
            for pc in poses_with_cov
        ],
        dtype=np.float64,
    ).reshape(n, 6)
    cov36 = np.array([np.asarray(pc.covariance, np.float64) for pc in poses_with_cov]).reshape(
        n, 36
    )
    quats = raw[:, 2:6]
    valid = np.all(np.isfinite(raw), axis=1) & (np.linalg.norm(quats, axis=1) > 1e-6)
    poses = np.full((n, 3), np.nan)
    poses[valid, :2] = raw[valid, :2]
    poses[valid, 2] = quaternion_to_yaw(quats[valid])
    return PoseArrays(stamps, poses, planar_block(cov36), valid, quats.copy())


def odometry_arrays(msgs: Sequence[Any]) -> PoseArrays:
    """Stack ``nav_msgs/Odometry`` messages.

    Args:
        msgs: N odometry messages (rclpy or rosbags).

    Returns:
        ``PoseArrays`` with ``(N,)`` stamps, ``(N, 3)`` poses, ``(N, 3, 3)`` raw
        x/y/yaw covariance blocks (unvalidated) and the ``(N,)`` validity mask.
    """
    return _pose_arrays([m.header for m in msgs], [m.pose for m in msgs])


def pose_with_covariance_arrays(msgs: Sequence[Any]) -> PoseArrays:
    """Stack ``geometry_msgs/PoseWithCovarianceStamped`` messages (see ``odometry_arrays``)."""
    return _pose_arrays([m.header for m in msgs], [m.pose for m in msgs])

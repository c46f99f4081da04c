"""The corrected trajectory at every odometry stamp, from keyframe estimates and raw odometry.

The graph holds keyframes only. Between two keyframes a and b the map->odom
correction ``C = X_map * X_odom^-1`` of each is known; at a stamp t between
them the correction is interpolated on the SE(2) geodesic,
``C(t) = C_a * Exp(alpha * Log(C_a^-1 C_b))`` with ``alpha`` the time fraction,
and applied to the raw odometry pose: ``X(t) = C(t) * odom(t)``. At a keyframe
this is its estimate exactly; after the newest keyframe the newest correction
holds (the node's ``~/pose``). Arrays in, arrays out; no rclpy, no back end.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from posegraph_ros.core import geodesic, se2

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
_INITIAL_CAPACITY = 1024


class OdometryLog:
    """Accepted odometry stamps and raw odom-frame poses, in arrival (= stamp) order.

    Growable arrays (amortized O(1) appends); the back end appends each
    accepted message and clears it on a graph reset, so the log always
    describes the current graph's odometry.
    """

    def __init__(self) -> None:
        self._stamps = np.zeros(_INITIAL_CAPACITY, dtype=np.int64)
        self._poses = np.zeros((_INITIAL_CAPACITY, 3))
        self._n = 0

    def __len__(self) -> int:
        return self._n

    def append(self, stamp_ns: int, odom_xyt: FloatArray) -> None:
        """Record one accepted message: its stamp (ns) and ``(3,)`` odom pose."""
        if self._n == self._stamps.shape[0]:
            self._stamps = np.concatenate([self._stamps, np.zeros_like(self._stamps)])
            self._poses = np.concatenate([self._poses, np.zeros_like(self._poses)])
        self._stamps[self._n] = stamp_ns
        self._poses[self._n] = odom_xyt
        self._n += 1

    def clear(self) -> None:
        """Forget every message (the graph was reset)."""
        self._n = 0

    def arrays(self) -> tuple[IntArray, FloatArray]:
        """``(stamps_ns (M,), odom_xyt (M, 3))`` copies."""
        return self._stamps[: self._n].copy(), self._poses[: self._n].copy()


def corrected_poses(
    stamps_ns: IntArray,
    odom_xyt: FloatArray,
    key_stamps_ns: IntArray,
    key_map_xyt: FloatArray,
    key_odom_xyt: FloatArray,
) -> tuple[IntArray, FloatArray]:
    """Map poses at odometry stamps from the keyframes' corrections (module docstring).

    Args:
        stamps_ns: ``(M,)`` increasing odometry stamps.
        odom_xyt: ``(M, 3)`` raw odom poses at them.
        key_stamps_ns: ``(K,)`` increasing keyframe stamps (every graph pose).
        key_map_xyt: ``(K, 3)`` their estimates (map frame).
        key_odom_xyt: ``(K, 3)`` their odom poses.

    Returns:
        ``(stamps (M',), poses_xyt (M', 3))``: the stamps at or after the first
        keyframe (earlier ones have no correction) with their map poses.
    """
    stamps = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
    odom = np.asarray(odom_xyt, dtype=np.float64).reshape(-1, 3)
    keys = np.asarray(key_stamps_ns, dtype=np.int64).reshape(-1)
    if keys.size == 0:
        return np.zeros(0, np.int64), np.zeros((0, 3))
    keep = stamps >= keys[0]
    stamps, odom = stamps[keep], odom[keep]
    corrections = se2.compose(
        np.asarray(key_map_xyt, dtype=np.float64).reshape(-1, 3),
        se2.inverse(np.asarray(key_odom_xyt, dtype=np.float64).reshape(-1, 3)),
    ).reshape(-1, 3)
    # a: the keyframe at or before each stamp; b = a + 1 (clamped: hold after the last).
    a = np.searchsorted(keys, stamps, side="right") - 1
    b = np.minimum(a + 1, keys.size - 1)
    span = (keys[b] - keys[a]).astype(np.float64)
    alpha = np.where(span > 0, (stamps - keys[a]) / np.where(span > 0, span, 1.0), 0.0)
    c_t = geodesic.geodesic_interpolate(corrections[a], corrections[b], alpha)
    return stamps, se2.compose(c_t, odom).reshape(-1, 3)


def of_replay(result: Any) -> tuple[IntArray, FloatArray]:
    """The full-rate trajectory of a ``replay.ReplayResult`` whose back end kept an odometry log.

    Returns empty arrays when no log was kept.
    """
    log = getattr(result.backend, "odometry_log", None)
    if log is None or not len(log):
        return np.zeros(0, np.int64), np.zeros((0, 3))
    stamps, odom = log.arrays()
    return corrected_poses(
        stamps, odom, result.stamps_ns, result.optimized_xyt, result.odometry_xyt
    )

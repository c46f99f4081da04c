"""Keyframe policy: when odometry makes a keyframe, where a split falls, the chain.

The covariance models of the factors and their frame rule are in
``posegraph_ros.backend.covariance``; the scalar SE(2) of the per-message path in
``posegraph_ros.core.se2``.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from posegraph_ros.backend.config import BackendConfig
from posegraph_ros.core.growable import grow_fields

FloatArray = NDArray[np.float64]

# A split of a factor never gives one part less than this fraction of the
# motion, so neither part's information becomes numerically unbounded.
_MIN_SPLIT_FRACTION = 1e-3
# Motion within this of a threshold counts as reaching it (round-off of summed steps).
_THRESHOLD_SLACK = 1e-9
# Rotation and translation are mixed into one "motion" scalar at 1 m per rad.
_METRES_PER_RADIAN = 1.0


def is_keyframe_due(config: BackendConfig, rel_xyt: FloatArray, elapsed_ns: int) -> bool:
    """Whether the motion since the last keyframe makes the current message one.

    A threshold of 0 is off; both motion thresholds 0 make every message a keyframe.

    Args:
        config: thresholds ``min_translation_m``, ``min_rotation_rad``, ``max_interval_sec``.
        rel_xyt: ``(3,)`` odom motion since the last keyframe, in its frame.
        elapsed_ns: stamp difference to the last keyframe (ns).
    """
    min_t, min_r = config.min_translation_m, config.min_rotation_rad
    if min_t <= 0.0 and min_r <= 0.0:
        return True
    if min_t > 0.0 and math.hypot(rel_xyt[0], rel_xyt[1]) >= min_t - _THRESHOLD_SLACK:
        return True
    if min_r > 0.0 and abs(rel_xyt[2]) >= min_r - _THRESHOLD_SLACK:
        return True
    max_interval_ns = config.max_interval_sec * 1e9
    return max_interval_ns > 0.0 and elapsed_ns >= max_interval_ns


def split_fraction(
    travel_a: FloatArray, travel_p: FloatArray, travel_b: FloatArray, t_a: int, t_p: int, t_b: int
) -> float:
    """Fraction of the motion a->b that lies in a->p, clamped to ``(0, 1)``.

    The motion is distance plus rotation (1 m per rad) from the running travel
    totals; without motion the time fraction is used.

    Args:
        travel_a: ``(2,)`` running ``(distance_m, rotation_rad)`` at a.
        travel_p: the same at p.
        travel_b: the same at b.
        t_a: stamp of a (ns).
        t_p: stamp of p (ns), ``t_a < t_p < t_b``.
        t_b: stamp of b (ns).
    """
    motion_ab = (travel_b[0] - travel_a[0]) + _METRES_PER_RADIAN * (travel_b[1] - travel_a[1])
    if motion_ab > 1e-9:
        motion_ap = (travel_p[0] - travel_a[0]) + _METRES_PER_RADIAN * (travel_p[1] - travel_a[1])
        fraction = motion_ap / motion_ab
    else:
        fraction = (t_p - t_a) / max(t_b - t_a, 1)
    return min(max(fraction, _MIN_SPLIT_FRACTION), 1.0 - _MIN_SPLIT_FRACTION)


class KeyframeChain:
    """Graph poses in stamp order, with the odometry factor linking each to the next.

    Graph indices only grow, but an interpolated pose can be inserted between
    two keyframes; the chain keeps the time order: ``stamps_ns`` (sorted),
    ``indices`` (graph pose index) and ``next_factor`` (index of the odometry
    factor to the next chain entry, -1 for the last). Appends are amortized
    O(1); an insert shifts the tail (rare: only for interpolated poses).
    """

    def __init__(self) -> None:
        self._n = 0
        self._stamps = np.zeros(64, dtype=np.int64)
        self._indices = np.zeros(64, dtype=np.int64)
        self._next = np.zeros(64, dtype=np.int64)

    def __len__(self) -> int:
        return self._n

    @property
    def stamps_ns(self) -> NDArray[np.int64]:
        """``(K,)`` sorted stamps (view)."""
        return self._stamps[: self._n]

    @property
    def indices(self) -> NDArray[np.int64]:
        """``(K,)`` graph pose indices in stamp order (view)."""
        return self._indices[: self._n]

    @property
    def next_factor(self) -> NDArray[np.int64]:
        """``(K,)`` odometry factor to the next entry, -1 for the last (view)."""
        return self._next[: self._n]

    @property
    def tail_index(self) -> int:
        """Graph index of the newest keyframe (the chain must not be empty)."""
        return int(self._indices[self._n - 1])

    @property
    def tail_stamp_ns(self) -> int:
        """Stamp of the newest keyframe."""
        return int(self._stamps[self._n - 1])

    def _reserve(self, needed: int) -> None:
        # Rows past ``_n`` are zeros, so copying every row keeps the chain as it was.
        grow_fields(self, ("_stamps", "_indices", "_next"), needed)

    def append(self, stamp_ns: int, index: int, factor_from_prev: int) -> None:
        """Add the newest entry; ``factor_from_prev`` links the previous tail to it."""
        self._reserve(self._n + 1)
        if self._n:
            self._next[self._n - 1] = factor_from_prev
        self._stamps[self._n] = stamp_ns
        self._indices[self._n] = index
        self._next[self._n] = -1
        self._n += 1

    def insert(self, position: int, stamp_ns: int, index: int, factor_to_next: int) -> None:
        """Insert at ``position`` (0 < position < len); the factor into it keeps its index."""
        self._reserve(self._n + 1)
        for arr in (self._stamps, self._indices, self._next):
            arr[position + 1 : self._n + 1] = arr[position : self._n].copy()
        self._stamps[position] = stamp_ns
        self._indices[position] = index
        self._next[position] = factor_to_next
        self._n += 1

    @classmethod
    def from_arrays(
        cls,
        stamps_ns: NDArray[np.int64],
        indices: NDArray[np.int64],
        next_factor: NDArray[np.int64],
    ) -> KeyframeChain:
        """Chain of given (already sorted) arrays."""
        chain = cls()
        n = len(stamps_ns)
        chain._reserve(n)
        chain._stamps[:n] = stamps_ns
        chain._indices[:n] = indices
        chain._next[:n] = next_factor
        chain._n = n
        return chain

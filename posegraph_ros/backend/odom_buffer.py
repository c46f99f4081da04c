"""Bounded buffer of recent odometry: stamps, odom-frame poses and distance travelled.

It answers "where was the robot, in the odom frame, at stamp t?" for any t
inside the buffered window, by interpolating between the two neighbouring
messages, so a loop closure or prior can get a pose at exactly its stamp.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from posegraph_ros.core import se2

FloatArray = NDArray[np.float64]


class OdomBuffer:
    """Ring-like window of odometry messages with strictly increasing stamps.

    Storage is one array of twice the count limit; the live window slides
    forward and is moved back to the front when it reaches the end, so
    appends are amortized O(1) and lookups are a binary search.

    Besides the pose, each entry holds the running totals of distance
    travelled (m) and absolute rotation (rad) since the buffer was created;
    differences of these totals give the motion between any two stamps even
    after the messages in between were dropped.
    """

    def __init__(self, max_count: int, max_age_ns: int = 0) -> None:
        """Create an empty buffer.

        Args:
            max_count: most messages kept (>= 2).
            max_age_ns: messages older than the newest by more than this are
                dropped; 0 keeps by count only.
        """
        self.max_count = max(2, int(max_count))
        self.max_age_ns = int(max_age_ns)
        capacity = 2 * self.max_count
        self._stamps = np.zeros(capacity, dtype=np.int64)
        self._poses = np.zeros((capacity, 3))
        self._travel = np.zeros((capacity, 2))  # running (distance_m, rotation_rad)
        self._start = 0
        self._end = 0
        self.total_distance_m = 0.0
        self.total_rotation_rad = 0.0

    def __len__(self) -> int:
        return self._end - self._start

    @property
    def first_stamp_ns(self) -> int | None:
        """Oldest buffered stamp, None when empty."""
        return int(self._stamps[self._start]) if len(self) else None

    @property
    def last_stamp_ns(self) -> int | None:
        """Newest buffered stamp, None when empty."""
        return int(self._stamps[self._end - 1]) if len(self) else None

    @property
    def last_pose_xyt(self) -> FloatArray | None:
        """``(3,)`` newest odom pose (copy), None when empty."""
        return self._poses[self._end - 1].copy() if len(self) else None

    def clear(self) -> None:
        """Drop every message and zero the travel totals."""
        self._start = self._end = 0
        self.total_distance_m = 0.0
        self.total_rotation_rad = 0.0

    def to_dict(self) -> dict:
        """JSON-ready contents (for save files)."""
        live = slice(self._start, self._end)
        return {
            "stamps_ns": self._stamps[live].tolist(),
            "poses_xyt": self._poses[live].tolist(),
            "travel": self._travel[live].tolist(),
            "total_distance_m": self.total_distance_m,
            "total_rotation_rad": self.total_rotation_rad,
        }

    def restore(self, d: dict) -> None:
        """Replace the contents by :meth:`to_dict` output (limits stay as configured).

        Raises:
            ValueError: inconsistent or unsorted arrays.
        """
        stamps = np.asarray(d["stamps_ns"], dtype=np.int64).reshape(-1)
        poses = np.asarray(d["poses_xyt"], dtype=np.float64).reshape(len(stamps), 3)
        travel = np.asarray(d["travel"], dtype=np.float64).reshape(len(stamps), 2)
        if np.any(np.diff(stamps) <= 0) or not np.all(np.isfinite(poses)):
            raise ValueError("odometry buffer stamps must increase and poses be finite")
        keep = slice(max(0, len(stamps) - self.max_count), len(stamps))
        self.clear()
        self.total_distance_m = float(d["total_distance_m"])
        self.total_rotation_rad = float(d["total_rotation_rad"])
        n = len(stamps[keep])
        self._stamps[:n] = stamps[keep]
        self._poses[:n] = poses[keep]
        self._travel[:n] = travel[keep]
        self._end = n
        if n:
            self._trim()

    def append(self, stamp_ns: int, pose_xyt: FloatArray) -> tuple[float, float]:
        """Add the newest message; the caller guarantees the stamp increases.

        Args:
            stamp_ns: message stamp (ns), greater than :attr:`last_stamp_ns`.
            pose_xyt: ``(3,)`` odom-frame pose.

        Returns:
            ``(distance_m, rotation_rad)`` running totals at this message.
        """
        if len(self):
            prev = self._poses[self._end - 1]
            self.total_distance_m += math.hypot(pose_xyt[0] - prev[0], pose_xyt[1] - prev[1])
            dyaw = (pose_xyt[2] - prev[2] + math.pi) % (2.0 * math.pi) - math.pi
            self.total_rotation_rad += abs(dyaw)
        self._store(stamp_ns, pose_xyt)
        return self.total_distance_m, self.total_rotation_rad

    def _store(self, stamp_ns: int, pose_xyt: FloatArray) -> None:
        if self._end == self._stamps.shape[0]:
            self._compact()
        k = self._end
        self._stamps[k] = stamp_ns
        self._poses[k] = pose_xyt
        self._travel[k, 0] = self.total_distance_m
        self._travel[k, 1] = self.total_rotation_rad
        self._end += 1
        self._trim()

    def _compact(self) -> None:
        """Move the live window to the front of the storage."""
        n = len(self)
        for arr in (self._stamps, self._poses, self._travel):
            arr[:n] = arr[self._start : self._end]
        self._start, self._end = 0, n

    def _trim(self) -> None:
        """Drop the oldest messages beyond the count and age limits."""
        self._start = max(self._start, self._end - self.max_count)
        if self.max_age_ns > 0:
            oldest_kept = self._stamps[self._end - 1] - self.max_age_ns
            if self._stamps[self._start] >= oldest_kept:
                return  # common case: nothing too old
            live = self._stamps[self._start : self._end]
            self._start += int(np.searchsorted(live, oldest_kept, side="left"))

    def spacing_around_ns(self, stamp_ns: int) -> int:
        """Stamp spacing of the two messages around ``stamp_ns`` (0 on a message or outside).

        Interpolating across a long silence of the odometry would invent a pose,
        so the back end compares this with ``max_odom_gap_sec``.
        """
        if len(self) < 2:
            return 0
        stamps = self._stamps[self._start : self._end]
        k = int(np.searchsorted(stamps, stamp_ns, side="left"))
        if k == 0 or k == len(stamps) or stamps[k] == stamp_ns:
            return 0
        return int(stamps[k] - stamps[k - 1])

    def lookup(self, stamp_ns: int) -> tuple[FloatArray, FloatArray] | None:
        """Odom pose and travel totals at a stamp, interpolated between neighbours.

        Args:
            stamp_ns: query stamp (ns).

        Returns:
            ``(pose_xyt (3,), travel (2,))`` or None when the stamp is outside
            ``[first_stamp_ns, last_stamp_ns]``.
        """
        if not len(self):
            return None
        stamps = self._stamps[self._start : self._end]
        k = int(np.searchsorted(stamps, stamp_ns, side="left"))
        if k == len(stamps):
            return None
        base = self._start + k
        if stamps[k] == stamp_ns:
            return self._poses[base].copy(), self._travel[base].copy()
        if k == 0:
            return None
        t0, t1 = int(stamps[k - 1]), int(stamps[k])
        alpha = (stamp_ns - t0) / (t1 - t0)
        pose = se2.interpolate(self._poses[base - 1], self._poses[base], alpha)
        travel = self._travel[base - 1] + alpha * (self._travel[base] - self._travel[base - 1])
        return pose, travel

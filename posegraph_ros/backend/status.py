"""Results, events and the waiting queue of the back end's stamped inputs.

Loop closures and priors name their states by stamp. Those whose stamps are
not yet covered by odometry wait in a bounded :class:`PendingQueue`; every
decision (accepted or rejected, with the reason) is reported as a
:class:`LoopEvent` so the node can echo it.
"""

from __future__ import annotations

from collections import Counter, defaultdict, deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from posegraph_ros.core.se2 import wrap_scalar

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

LOOP_CLOSURE = "loop_closure"
POSE_PRIOR = "pose_prior"
ODOMETRY = "odometry"

# Reasons (the public vocabulary of Status.reason and the diagnostics counters).
OK = "ok"
QUEUED = "queued"
BEFORE_FIRST_POSE = "before_first_pose"
OUTSIDE_ODOM_BUFFER = "outside_odom_buffer"
SELF_LOOP = "self_loop"
DUPLICATE = "duplicate"
QUEUE_FULL = "queue_full"
QUEUE_TIMEOUT = "queue_timeout"
FUTURE_STAMP = "future_stamp"
CHI2_GATE = "chi2_gate"
INVALID_STAMP = "invalid_stamp"
NONFINITE_POSE = "nonfinite_pose"
MALFORMED_POSE = "malformed_pose"
STAMP_NOT_INCREASING = "stamp_not_increasing"
DUPLICATE_STAMP = "duplicate_stamp"
RESET = "reset"
ZERO_STAMP = "zero_stamp"
NONFINITE_COVARIANCE = "nonfinite_covariance"
MALFORMED_COVARIANCE = "malformed_covariance"
ZERO_QUATERNION = "zero_quaternion"
NON_UNIT_QUATERNION = "non_unit_quaternion"
NOT_PLANAR = "not_planar"
WRONG_FRAME = "wrong_frame"
WRONG_CHILD_FRAME = "wrong_child_frame"
MALFORMED_ID = "malformed_id"
STAMP_ORDER = "stamp_order"
MALFORMED_MESSAGE = "malformed_message"
IN_ODOM_GAP = "in_odom_gap"
OUT_OF_RANGE_POSE = "out_of_range_pose"
MAP_FIXED = "map_fixed"  # localization: an input touching only the fixed map

# Inputs the back end repaired instead of dropping (diagnostics "adjusted").
COVARIANCE_DEFAULT = "covariance_default"
COVARIANCE_ASYMMETRIC = "covariance_asymmetric"
COVARIANCE_FLOORED = "covariance_floored"

# Time events (diagnostics "time_events").
ODOM_GAP = "odom_gap"
CLOCK_JUMP_RESET = "clock_jump_reset"
CLOCK_JUMP_IGNORED = "clock_jump_ignored"
ODOM_STAMP_RESET = "odom_stamp_jump_reset"


# A coordinate beyond this (a million km) is a sensor fault; accepted, it would overflow
# compositions to inf and leave a factor that no solve can ever use.
MAX_COORDINATE_M = 1e9


def as_stamp(value: Any) -> int | None:
    """Positive integer nanoseconds, else None."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        return None
    stamp = int(value)
    return stamp if stamp > 0 else None


def stamp_reason(value: Any) -> str:
    """Why a stamp was refused by :func:`as_stamp`: zero (unset clock) or otherwise invalid."""
    is_int = isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))
    return ZERO_STAMP if is_int and int(value) == 0 else INVALID_STAMP


def as_pose(value: Any) -> tuple[FloatArray | None, str]:
    """``(3,)`` finite float pose with wrapped yaw, else ``(None, reason)``."""
    try:
        pose = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        return None, MALFORMED_POSE
    if pose.shape != (3,):
        return None, MALFORMED_POSE
    if not np.all(np.isfinite(pose)):
        return None, NONFINITE_POSE
    if abs(pose[0]) > MAX_COORDINATE_M or abs(pose[1]) > MAX_COORDINATE_M:
        return None, OUT_OF_RANGE_POSE
    pose = pose.copy()
    pose[2] = wrap_scalar(float(pose[2]))
    return pose, ""


@dataclass(frozen=True)
class Status:
    """Outcome of one input.

    Attributes:
        accepted: True when the input is in the graph (or the odometry buffer).
        reason: ``"ok"``, ``"queued"`` (waiting for odometry; not yet accepted)
            or why it was rejected.
        keyframe: for odometry, True when the message became a keyframe.
        decoded: False when a whole message could not be read into arrays
            (malformed ids, NaN, bad bytes): there are no stamps to echo it by.
    """

    accepted: bool
    reason: str = OK
    keyframe: bool = False
    decoded: bool = True

    @property
    def queued(self) -> bool:
        """True when the input waits for odometry to cover its stamps."""
        return self.reason == QUEUED

    def __bool__(self) -> bool:
        return self.accepted


@dataclass(frozen=True)
class PendingInput:
    """A loop closure or prior waiting for odometry.

    Attributes:
        kind: ``LOOP_CLOSURE`` or ``POSE_PRIOR``.
        stamp_i_ns: older state (equals ``stamp_j_ns`` for a prior).
        stamp_j_ns: newer state.
        z_xyt: ``(3,)`` measurement.
        cov_xyt: ``(3, 3)`` covariance, None for the configured default.
        queued_at_ns: stamp-time reference when it was queued.
        score: the front end's confidence as received (None: not given).
        source: what produced it, as received (carried to the echo, not used).
    """

    kind: str
    stamp_i_ns: int
    stamp_j_ns: int
    z_xyt: FloatArray
    cov_xyt: FloatArray | None
    queued_at_ns: int
    score: float | None = None
    source: str = ""

    @property
    def needed_stamp_ns(self) -> int:
        """Odometry must reach this stamp before the input can be applied."""
        return max(self.stamp_i_ns, self.stamp_j_ns)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready record."""
        return {
            "kind": self.kind,
            "stamp_i_ns": self.stamp_i_ns,
            "stamp_j_ns": self.stamp_j_ns,
            "z_xyt": self.z_xyt.tolist(),
            "cov_xyt": None if self.cov_xyt is None else self.cov_xyt.tolist(),
            "queued_at_ns": self.queued_at_ns,
            "score": self.score,
            "source": self.source,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PendingInput:
        """Inverse of :meth:`to_dict`."""
        cov = d.get("cov_xyt")
        return cls(
            kind=str(d["kind"]),
            stamp_i_ns=int(d["stamp_i_ns"]),
            stamp_j_ns=int(d["stamp_j_ns"]),
            z_xyt=np.asarray(d["z_xyt"], dtype=np.float64).reshape(3),
            cov_xyt=None if cov is None else np.asarray(cov, dtype=np.float64).reshape(3, 3),
            queued_at_ns=int(d["queued_at_ns"]),
            # Saves written before typed closures have neither.
            score=None if d.get("score") is None else float(d["score"]),
            source=str(d.get("source", "")),
        )


class PendingQueue:
    """Bounded FIFO of inputs waiting for odometry."""

    def __init__(self, max_size: int) -> None:
        self.max_size = int(max_size)
        self._items: list[PendingInput] = []
        self._min_needed_ns: int | None = None

    def __len__(self) -> int:
        return len(self._items)

    def items(self) -> list[PendingInput]:
        """Copy of the queued inputs, oldest first."""
        return list(self._items)

    def clear(self) -> None:
        """Drop everything."""
        self._items.clear()
        self._min_needed_ns = None

    def push(self, item: PendingInput) -> bool:
        """Queue an input; False when the queue is full."""
        if len(self._items) >= self.max_size:
            return False
        self._items.append(item)
        needed = item.needed_stamp_ns
        self._min_needed_ns = (
            needed if self._min_needed_ns is None else min(self._min_needed_ns, needed)
        )
        return True

    def might_have_ready(self, latest_odom_ns: int) -> bool:
        """Cheap test run per odometry message before :meth:`pop_ready`."""
        return self._min_needed_ns is not None and latest_odom_ns >= self._min_needed_ns

    def pop_ready(self, latest_odom_ns: int) -> list[PendingInput]:
        """Remove and return the inputs whose stamps odometry now covers."""
        return self._pop(lambda it: it.needed_stamp_ns <= latest_odom_ns)

    def pop_expired(self, now_ns: int, timeout_ns: int) -> list[PendingInput]:
        """Remove and return the inputs queued more than ``timeout_ns`` before ``now_ns``."""
        if not any(now_ns - it.queued_at_ns > timeout_ns for it in self._items):
            return []
        return self._pop(lambda it: now_ns - it.queued_at_ns > timeout_ns)

    def _pop(self, predicate) -> list[PendingInput]:
        out = [it for it in self._items if predicate(it)]
        if out:
            self._items = [it for it in self._items if not predicate(it)]
            needed = [it.needed_stamp_ns for it in self._items]
            self._min_needed_ns = min(needed) if needed else None
        return out


@dataclass(frozen=True)
class LoopEvent:
    """A decision on a loop closure or prior, for the node's echo topics.

    Attributes:
        kind: ``LOOP_CLOSURE`` or ``POSE_PRIOR``.
        accepted: True when added to the graph.
        stamp_i_ns, stamp_j_ns: the input's stamps (equal for a prior).
        z_xyt: ``(3,)`` measurement as received.
        cov_xyt: ``(3, 3)`` covariance as used (None: rejected before the default applied).
        reason: ``"ok"`` or the rejection reason.
        score: the front end's confidence as received (None: not given).
        source: what produced the input, as received.
    """

    kind: str
    accepted: bool
    stamp_i_ns: int
    stamp_j_ns: int
    z_xyt: FloatArray
    cov_xyt: FloatArray | None
    reason: str
    score: float | None = None
    source: str = ""


@dataclass
class RejectedLog:
    """Bounded history of rejected stamped inputs, for markers.

    ``odom_i_xyt``/``odom_j_xyt`` hold the odom-frame poses at the stamps when
    odometry covered them (NaN otherwise), so markers can draw the rejected
    edge on the current map estimate.
    """

    max_size: int
    entries: deque = field(default_factory=deque)

    def add(
        self,
        event: LoopEvent,
        odom_i_xyt: FloatArray,
        odom_j_xyt: FloatArray,
    ) -> None:
        """Record one rejection (oldest dropped beyond ``max_size``)."""
        if self.max_size <= 0:
            return
        self.entries.append((event, odom_i_xyt, odom_j_xyt))
        while len(self.entries) > self.max_size:
            self.entries.popleft()


@dataclass(frozen=True)
class LoopEdges:
    """Loop edges for markers.

    Attributes:
        accepted_ij: ``(A, 2)`` pose indices of the accepted loop factors.
        accepted_stamps_ns: ``(A, 2)`` their pose stamps.
        accepted_xyt_i: ``(A, 3)`` current map pose of state i.
        accepted_xyt_j: ``(A, 3)`` current map pose of state j.
        rejected_stamps_ns: ``(R, 2)`` stamps of rejected closures.
        rejected_xyt_i: ``(R, 3)`` map pose at stamp i (NaN when unknown).
        rejected_xyt_j: ``(R, 3)`` map pose at stamp j (NaN when unknown).
        rejected_reasons: ``R`` reasons.
    """

    accepted_ij: IntArray
    accepted_stamps_ns: IntArray
    accepted_xyt_i: FloatArray
    accepted_xyt_j: FloatArray
    rejected_stamps_ns: IntArray
    rejected_xyt_i: FloatArray
    rejected_xyt_j: FloatArray
    rejected_reasons: list[str]


@dataclass
class Counters:
    """Lifetime counts of the back end's inputs (they survive ``reset()``).

    Attributes:
        received: inputs seen, by kind.
        accepted: inputs taken, by kind.
        rejected: kind -> reason -> inputs dropped.
        adjusted: kind -> repair -> inputs whose covariance was repaired.
        time_events: clock and odometry-gap events.
    """

    received: Counter[str] = field(default_factory=Counter)
    accepted: Counter[str] = field(default_factory=Counter)
    rejected: defaultdict[str, Counter[str]] = field(default_factory=lambda: defaultdict(Counter))
    adjusted: defaultdict[str, Counter[str]] = field(default_factory=lambda: defaultdict(Counter))
    time_events: Counter[str] = field(default_factory=Counter)

    @property
    def rejected_total(self) -> int:
        """Inputs dropped, all kinds and reasons."""
        return sum(sum(v.values()) for v in self.rejected.values())

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready copies of the counts, keyed by the attribute names."""
        return {
            "received": dict(self.received),
            "accepted": dict(self.accepted),
            "rejected": {k: dict(v) for k, v in self.rejected.items()},
            "adjusted": {k: dict(v) for k, v in self.adjusted.items()},
            "time_events": dict(self.time_events),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Counters:
        """Inverse of :meth:`to_dict` (values already checked to be str -> int)."""
        return cls(
            Counter(d["received"]),
            Counter(d["accepted"]),
            defaultdict(Counter, {k: Counter(v) for k, v in d["rejected"].items()}),
            defaultdict(Counter, {k: Counter(v) for k, v in d["adjusted"].items()}),
            Counter(d["time_events"]),
        )

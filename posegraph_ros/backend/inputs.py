"""The back end's stamped inputs (loop closures, priors) and its record of input decisions.

:class:`Ledger` is the lifetime record: input counters, the decision events
the node echoes, and warnings throttled per key. :class:`StampedInputs` takes
a loop closure or prior from validation to the graph: its stamps are located
on the :class:`~posegraph_ros.backend.trajectory.Trajectory`, then it is
added as a factor, queued until odometry covers its stamps, or rejected.

No locking here: the :class:`~posegraph_ros.backend.Backend` holds its lock
around every call. Stamps are integer nanoseconds.
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from posegraph_ros.backend import covariance as cv
from posegraph_ros.backend import odometry_covariance as odometry
from posegraph_ros.backend import prior_axes
from posegraph_ros.backend import stamps as backend_stamps
from posegraph_ros.backend.config import BackendConfig
from posegraph_ros.backend.status import (
    CHI2_GATE,
    DUPLICATE,
    FUTURE_STAMP,
    LOOP_CLOSURE,
    MAP_FIXED,
    OK,
    QUEUE_FULL,
    QUEUE_TIMEOUT,
    QUEUED,
    SELF_LOOP,
    Counters,
    LoopEvent,
    PendingInput,
    PendingQueue,
    RejectedLog,
    Status,
    as_pose,
    as_stamp,
    stamp_reason,
)
from posegraph_ros.backend.trajectory import Trajectory
from posegraph_ros.core.graph import FactorKind

FloatArray = NDArray[np.float64]
_EVENTS_KEPT = 10000  # undrained decision events kept for the node's echoes


class Ledger:
    """Counters, decision events and throttled warnings; they survive a graph reset.

    Attributes:
        counts: lifetime input counters (replaced by a load).
        events: decisions on loop closures and priors not yet drained.
        throttle_sec: least time between two warnings of one key (s).
    """

    def __init__(self, logger: logging.Logger, throttle_sec: float) -> None:
        """Empty counters and events; warnings go to ``logger``."""
        self.counts = Counters()
        self.events: deque[LoopEvent] = deque(maxlen=_EVENTS_KEPT)
        self.throttle_sec = throttle_sec
        self._log = logger
        self._throttle: dict[str, tuple[float, int]] = {}  # key -> (last warned, suppressed)
        # (kind, error) naming the parameter to set (input_frames), each logged once.
        self.advice: list[tuple[str, str]] = []
        self._advised: set[str] = set()
        # Causes of covariance_axes_unknown already warned about: (kind, free axes).
        self._axes_warned: set[tuple[str, str]] = set()

    def warn(self, key: str, message: str) -> None:
        """Warning at most once per ``throttle_sec`` per key, counting the suppressed ones."""
        now = time.monotonic()
        last, suppressed = self._throttle.get(key, (-math.inf, 0))
        if now - last >= self.throttle_sec:
            extra = f" ({suppressed} similar suppressed)" if suppressed else ""
            self._log.warning(message + extra)
            self._throttle[key] = (now, 0)
        else:
            self._throttle[key] = (last, suppressed + 1)

    def reject(self, kind: str, reason: str, detail: str) -> Status:
        """Count and log (throttled) a rejected input; its refusing Status."""
        self.counts.rejected[kind][reason] += 1
        self.warn(f"{kind}:{reason}", f"dropped {kind} ({reason}): {detail}")
        return Status(False, reason)

    def nothing_taken(self, kind: str) -> bool:
        """True when every ``kind`` input received so far was rejected (none taken or queued)."""
        c = self.counts
        received = c.received.get(kind, 0)
        return received > 0 and sum(c.rejected.get(kind, {}).values()) == received

    def advise(self, key: str, kind: str, make_text: Callable[[int], str]) -> None:
        """ERROR once per ``key`` while nothing of ``kind`` was taken: what to change.

        Args:
            key: what the advice is about (e.g. ``odometry:odom_frame``).
            kind: the input kind.
            make_text: the message from the count received so far (built only when logged).
        """
        if key in self._advised or not self.nothing_taken(kind):
            return
        self._advised.add(key)
        text = make_text(self.counts.received[kind])
        self.advice.append((kind, text))
        self._log.error(text)

    def note_adjusted(
        self, kind: str, adjustment: str, stamp: int, cov: FloatArray | None = None
    ) -> None:
        """Count and log (throttled) an input covariance the back end repaired.

        Priors leaving axes free (``cov``: the stored ``(3, 3)`` covariance) are
        a property of their source, not of one message: every GPS fix is
        position-only. So they warn once per cause (kind and set of free axes),
        saying what to change; the counter counts each one.
        """
        self.counts.adjusted[kind][adjustment] += 1
        if adjustment == prior_axes.AXES_UNKNOWN and cov is not None:
            cause = (kind, prior_axes.unknown_axes_text(cov))
            if cause not in self._axes_warned:
                self._axes_warned.add(cause)
                self._log.warning(prior_axes.axes_unknown_warning(kind, stamp, cov))
            return
        what = odometry.ADJUSTMENT_TEXT.get(adjustment, adjustment)
        self.warn(f"adjusted:{kind}:{adjustment}", f"{kind} at {stamp}: covariance {what}")

    def pop_events(self) -> list[LoopEvent]:
        """The events since the last call, oldest first."""
        events = list(self.events)
        self.events.clear()
        return events


class StampedInputs:
    """Loop closures and priors of one graph: checked, then applied, queued or rejected.

    Attributes:
        config: parameters in use.
        queue: inputs waiting for odometry to cover their stamps.
        seen: ``(kind, stamp_i_ns, stamp_j_ns) -> z_xyt`` of inputs taken or
            queued, to refuse repeats.
        rejected_log: recent rejections with their odom poses, for markers.
        loop_since_solve: a loop factor was added since the owner last cleared it.
        last_tick_ns: latest timer time in stamp time (ns), None before any.
    """

    def __init__(
        self,
        config: BackendConfig,
        trajectory: Trajectory,
        ledger: Ledger,
        on_structure_change: Callable[[], None],
    ) -> None:
        """Create an empty set of inputs.

        Args:
            config: parameters.
            trajectory: where stamps are located and factors go.
            ledger: the owner's counters, events and warnings.
            on_structure_change: called once per factor added.
        """
        self.config = config
        self.queue = PendingQueue(config.loop_queue_size)
        self.seen: dict[tuple[str, int, int], FloatArray] = {}
        self.rejected_log = RejectedLog(config.rejected_history_size)
        self.loop_since_solve = False
        self.last_tick_ns: int | None = None
        self._trajectory = trajectory
        self._ledger = ledger
        self._touch = on_structure_change

    def restore(self, pending: list[PendingInput], seen: dict[tuple[str, int, int], Any]) -> None:
        """Take the queue and the seen inputs of a loaded save (into empty inputs)."""
        for item in pending:
            self.queue.push(item)
        self.seen = seen

    # ============================================================ intake
    def add(
        self,
        kind: str,
        stamp_i_ns: Any,
        stamp_j_ns: Any,
        z_xyt: Any,
        cov_xyt: Any,
        problem: tuple[str, str] = ("", ""),
        score: float | None = None,
        source: str = "",
    ) -> Status:
        """Validate a loop closure or prior, then apply, queue or reject it.

        ``problem`` is ``(reason, detail)`` of a check the caller already ran
        on the message (quaternion, frame); a non-empty reason rejects it.
        ``score`` and ``source`` are carried to the decision event unchanged.
        """
        tag = (score, source)
        si, sj = as_stamp(stamp_i_ns), as_stamp(stamp_j_ns)
        # Rejections are echoed by their stamps: 0 stands for an unusable one.
        raw_stamps = (si if si is not None else 0, sj if sj is not None else 0)
        self._ledger.counts.received[kind] += 1
        if si is None or sj is None:
            bad = stamp_i_ns if si is None else stamp_j_ns
            detail = f"stamps {stamp_i_ns!r}, {stamp_j_ns!r}"
            return self._reject(kind, stamp_reason(bad), detail, raw_stamps, tag=tag)
        z, why = as_pose(z_xyt)
        if z is None:
            return self._reject(kind, why, f"measurement {z_xyt!r}", raw_stamps, tag=tag)
        if problem[0]:
            detail = f"{problem[1]} ({si}->{sj})"
            return self._reject(kind, problem[0], detail, raw_stamps, z, tag=tag)
        floor = self.config.min_covariance_eigenvalue
        if kind == LOOP_CLOSURE:
            cov, why, adjusted = cv.check_covariance(cov_xyt, floor)
        else:  # a prior may leave axes unknown (prior_axes)
            cov, why, adjusted = prior_axes.check_prior_covariance(cov_xyt, floor)
        if why:
            detail = f"covariance of {kind} {si}->{sj}"
            return self._reject(kind, why, detail, raw_stamps, z, tag=tag)
        if adjusted:
            self._ledger.note_adjusted(kind, adjusted, sj, cov)
        if cov is None:
            cov = self._default_covariance(kind)
        if kind == LOOP_CLOSURE and abs(si - sj) <= self.config.stamp_tolerance_sec * 1e9:
            detail = f"stamps {si} and {sj}"
            return self._reject(kind, SELF_LOOP, detail, raw_stamps, z, cov, tag)
        seen = self.seen.get((kind, si, sj))
        if seen is not None and np.array_equal(seen, z):
            detail = f"{si}->{sj} seen already"
            return self._reject(kind, DUPLICATE, detail, raw_stamps, z, cov, tag)
        # Before any odometry there is no stamp-time "now": wait from the stamp itself.
        queued_at = self.time_ref_ns() or max(si, sj)
        return self._apply(PendingInput(kind, si, sj, z, cov, queued_at, score, source))

    def _default_covariance(self, kind: str) -> FloatArray:
        """``(3, 3)`` configured covariance of a loop closure or prior stated without one."""
        cfg = self.config
        if kind == LOOP_CLOSURE:
            return cv.sigmas_covariance(
                cfg.loop_sigma_x_m, cfg.loop_sigma_y_m, cfg.loop_sigma_yaw_rad
            )
        return cv.sigmas_covariance(
            cfg.prior_sigma_xy_m, cfg.prior_sigma_xy_m, cfg.prior_sigma_yaw_rad
        )

    def time_ref_ns(self) -> int:
        """Stamp-time "now": the latest odometry stamp or tick time, 0 before either."""
        return max(self._trajectory.latest_stamp_ns or 0, self.last_tick_ns or 0)

    def _reject(
        self,
        kind: str,
        reason: str,
        detail: str,
        stamps: tuple[int, int],
        z_xyt: FloatArray | None = None,
        cov_xyt: FloatArray | None = None,
        tag: tuple[float | None, str] = (None, ""),
    ) -> Status:
        """Count, log (throttled), echo and record a rejected input (``tag``: score, source)."""
        status = self._ledger.reject(kind, reason, detail)
        z = np.full(3, np.nan) if z_xyt is None else z_xyt
        event = LoopEvent(kind, False, stamps[0], stamps[1], z, cov_xyt, reason, *tag)
        self._ledger.events.append(event)
        odom_i, odom_j = self._trajectory.odom_at(stamps[0]), self._trajectory.odom_at(stamps[1])
        self.rejected_log.add(event, odom_i, odom_j)
        return status

    # ======================================================= application
    def _apply(self, item: PendingInput) -> Status:
        """Resolve the stamps of a valid input; add its factor, queue it, or reject it."""
        kind, si, sj, z, cov = item.kind, item.stamp_i_ns, item.stamp_j_ns, item.z_xyt, item.cov_xyt
        stamps, tag = (si, sj), (item.score, item.source)
        trajectory = self._trajectory
        loc_i = trajectory.locate(si)
        loc_j = trajectory.locate(sj) if kind == LOOP_CLOSURE else loc_i
        for loc in (loc_i, loc_j):
            if loc.kind == "reject":
                detail = f"stamp {loc.stamp_ns}"
                return self._reject(kind, loc.reason, detail, stamps, z, cov, tag)
        if "pending" in (loc_i.kind, loc_j.kind):
            return self._enqueue(item)
        if trajectory.map.frozen and all(
            loc.kind == "pose" and trajectory.map.contains(loc.index) for loc in (loc_i, loc_j)
        ):
            # In localization the map does not grow: only inputs on live poses count.
            return self._reject(kind, MAP_FIXED, f"stamps {si}, {sj} are map poses", stamps, z, cov)
        if (
            kind == LOOP_CLOSURE
            and loc_i.kind == loc_j.kind == "pose"
            and loc_i.index == loc_j.index
        ):
            detail = f"{si} and {sj} are one keyframe"
            return self._reject(kind, SELF_LOOP, detail, stamps, z, cov, tag)
        if kind == LOOP_CLOSURE:
            info = cv.information_from_covariance(cov, z[2])
        else:
            info = prior_axes.prior_information(cov, z[2])
        gate = self.config.loop_chi2_gate
        if kind == LOOP_CLOSURE and gate > 0.0:
            chi2 = backend_stamps.gate_chi2(
                trajectory.graph, trajectory.chain, loc_i, loc_j, z, info
            )
            if not chi2 <= gate:  # NaN fails too
                detail = f"chi2 {chi2:.3g} > {gate}"
                return self._reject(kind, CHI2_GATE, detail, stamps, z, cov, tag)
        i = trajectory.materialize(loc_i)
        if kind == LOOP_CLOSURE:
            # The chain may have changed when i was inserted: resolve j again.
            j = trajectory.materialize(trajectory.locate(sj))
            trajectory.graph.add_factor(i, j, z, info, FactorKind.LOOP)
            self.loop_since_solve = True
        else:
            trajectory.graph.add_prior(i, z, info)
            if prior_axes.constrains_position(cov) and trajectory.release_gauge():
                self._ledger.warn(
                    "gauge_released",
                    "first absolute prior with a position: the first-pose prior is "
                    "weakened to yaw only (sigma pi), the priors fix the map frame",
                )
        self._touch()
        self.seen[(kind, si, sj)] = z
        self._ledger.counts.accepted[kind] += 1
        self._ledger.events.append(LoopEvent(kind, True, si, sj, z, cov, OK, *tag))
        return Status(True, OK)

    # ============================================================= queue
    def _enqueue(self, item: PendingInput) -> Status:
        """Queue an input whose stamps odometry has not reached yet."""
        kind, z, cov = item.kind, item.z_xyt, item.cov_xyt
        stamps, tag = (item.stamp_i_ns, item.stamp_j_ns), (item.score, item.source)
        now = self.time_ref_ns()
        timeout_ns = self.config.loop_queue_timeout_sec * 1e9
        if now > 0 and item.needed_stamp_ns - now > timeout_ns:
            ahead = (item.needed_stamp_ns - now) / 1e9
            detail = f"{ahead:.3f} s ahead of odometry"
            return self._reject(kind, FUTURE_STAMP, detail, stamps, z, cov, tag)
        if not self.queue.push(item):
            return self._reject(kind, QUEUE_FULL, "waiting queue is full", stamps, z, cov, tag)
        self.seen[(kind, *stamps)] = z
        return Status(False, QUEUED)

    def process_queue(self) -> None:
        """Apply queued inputs odometry now covers; expire the ones waiting too long."""
        latest = self._trajectory.latest_stamp_ns
        if latest is not None and self.queue.might_have_ready(latest):
            for item in self.queue.pop_ready(latest):
                self.seen.pop((item.kind, item.stamp_i_ns, item.stamp_j_ns), None)
                self._apply(item)
        self.expire()

    def advance_time(self, now_ns: int) -> None:
        """Move the stamp-time "now" forward to ``now_ns`` (never back)."""
        self.last_tick_ns = max(self.last_tick_ns or 0, int(now_ns))

    def expire(self) -> int:
        """Reject queued inputs older than ``loop_queue_timeout_sec`` in stamp time; how many."""
        if not len(self.queue):
            return 0
        timeout_ns = int(self.config.loop_queue_timeout_sec * 1e9)
        expired = self.queue.pop_expired(self.time_ref_ns(), timeout_ns)
        for item in expired:
            self.seen.pop((item.kind, item.stamp_i_ns, item.stamp_j_ns), None)
            self._reject(
                item.kind,
                QUEUE_TIMEOUT,
                f"odometry did not reach stamp {item.needed_stamp_ns} in time",
                (item.stamp_i_ns, item.stamp_j_ns),
                item.z_xyt,
                item.cov_xyt,
                (item.score, item.source),
            )
        return len(expired)

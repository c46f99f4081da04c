"""The ROS-free back end: keyframes, stamp association, scheduling, persistence.

One :class:`Backend` is driven the same way by the live node and by offline
replay. Inputs are plain arrays with integer-nanosecond stamps (optionally with
the message's frames and quaternion, checked by ``validation``), or whole
messages (``add_*_msg``); every input method returns a :class:`Status` and
never raises on bad data: a refused input is counted per reason
(``diagnostics()["rejected"]``), logged (throttled) and leaves the graph as it was. All methods are
thread-safe: one re-entrant lock guards the state, and :meth:`Backend.optimize`
solves a snapshot outside it, so ingestion continues during a solve.

Frames (REP-105): odometry poses are in ``odom``; the graph's estimates, the
path and priors are in ``map``. The first keyframe gets a prior at its odom
pose, so ``map`` and ``odom`` coincide until loop closures or priors pull the
estimate away; :meth:`Backend.map_to_odom` is the correction.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from collections import Counter, defaultdict, deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from posegraph_ros import keyframes as kf
from posegraph_ros import marginals, persistence, se2, validation
from posegraph_ros.association import (
    BEFORE_FIRST_POSE,
    CHI2_GATE,
    CLOCK_JUMP_IGNORED,
    CLOCK_JUMP_RESET,
    DUPLICATE,
    DUPLICATE_STAMP,
    FUTURE_STAMP,
    IN_ODOM_GAP,
    INVALID_STAMP,
    LOOP_CLOSURE,
    MALFORMED_POSE,
    NONFINITE_POSE,
    ODOM_GAP,
    ODOM_STAMP_RESET,
    ODOMETRY,
    OK,
    OUT_OF_RANGE_POSE,
    OUTSIDE_ODOM_BUFFER,
    POSE_PRIOR,
    QUEUE_FULL,
    QUEUE_TIMEOUT,
    QUEUED,
    SELF_LOOP,
    STAMP_NOT_INCREASING,
    ZERO_STAMP,
    LoopEdges,
    LoopEvent,
    PendingInput,
    PendingQueue,
    RejectedLog,
    Status,
)
from posegraph_ros.config import Config
from posegraph_ros.graph import FactorKind, PoseGraph
from posegraph_ros.odom_buffer import OdomBuffer
from posegraph_ros.persistence import PersistenceError

__all__ = [
    "Backend",
    "LoopEdges",
    "LoopEvent",
    "PersistenceError",
    "SolveRecord",
    "Status",
]

FloatArray = NDArray[np.float64]
_NAN3 = np.full(3, np.nan)
_EVENTS_KEPT = 10000  # undrained decision events kept for the node's echoes
# A coordinate beyond this (a million km) is a sensor fault; accepted, it would overflow
# compositions to inf and leave a factor that no solve can ever use.
MAX_COORDINATE_M = 1e9


@dataclass(frozen=True)
class SolveRecord:
    """Summary of the last solve attempt, for diagnostics and reports.

    Attributes:
        applied: True when the result replaced the estimate.
        reason: solver stop reason, or why the result was not applied.
        iterations: solver iterations.
        initial_chi2: chi2 at the warm start.
        final_chi2: chi2 of the result.
        time_s: wall time of the solve (s).
        num_poses: poses in the solved snapshot.
        num_factors: factors in the solved snapshot.
    """

    applied: bool
    reason: str
    iterations: int
    initial_chi2: float
    final_chi2: float
    time_s: float
    num_poses: int
    num_factors: int


@dataclass
class _Location:
    """Where a stamp lands: an existing pose, a new interpolated one, pending, or rejected."""

    kind: str  # "pose" | "new" | "pending" | "reject"
    stamp_ns: int
    index: int = -1
    reason: str = ""
    chain_pos: int = -1  # insertion position for "new"
    odom_xyt: FloatArray | None = None
    travel: FloatArray | None = None
    map_xyt: FloatArray | None = None


def _as_stamp(value: Any) -> int | None:
    """Positive integer nanoseconds, else None."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        return None
    stamp = int(value)
    return stamp if stamp > 0 else None


def _stamp_reason(value: Any) -> str:
    """Why a stamp was refused by :func:`_as_stamp`: zero (unset clock) or otherwise invalid."""
    is_int = isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))
    return ZERO_STAMP if is_int and int(value) == 0 else INVALID_STAMP


def _as_pose(value: Any) -> tuple[FloatArray | None, str]:
    """``(3,)`` finite float pose, else ``(None, reason)``."""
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
    pose[2] = kf.wrap_scalar(float(pose[2]))
    return pose, ""


class Backend:
    """Online keyframe pose graph fed by odometry, loop closures and priors."""

    def __init__(
        self, config: Config, logger: logging.Logger | None = None, solver: Any | None = None
    ) -> None:
        """Create an empty back end.

        Args:
            config: parameters.
            logger: where warnings go; ``posegraph_ros.backend`` when None.
            solver: object with ``solve(graph, initial_xyt) -> SolveResult``;
                a ``posegraph_ros.solver.Solver`` built from ``config`` when None.
        """
        self._config = config
        self._log = logger if logger is not None else logging.getLogger("posegraph_ros.backend")
        self._own_solver = solver is None
        self._solver = solver
        self._lock = threading.RLock()
        self._solve_lock = threading.Lock()
        self._throttle: dict[str, tuple[float, int]] = {}
        self._generation = 0
        # Lifetime counters survive reset(): they describe the process, not the graph.
        self._received: Counter[str] = Counter()
        self._accepted: Counter[str] = Counter()
        self._rejected: dict[str, Counter[str]] = defaultdict(Counter)
        self._adjusted: dict[str, Counter[str]] = defaultdict(Counter)
        self._time_events: Counter[str] = Counter()
        self._solve_count = 0
        self._solve_failures = 0
        self._resets = 0
        self._last_clock_ns: int | None = None
        self._events: deque[LoopEvent] = deque(maxlen=_EVENTS_KEPT)
        self._solve_time_s = 0.0
        self._init_graph_state()
        _load_gating_if_on(config)

    # ================================================================ state
    def _init_graph_state(self) -> None:
        """Empty graph, buffer, queue and schedule (under the lock or in __init__)."""
        cfg = self._config
        self._graph = PoseGraph()
        self._odom_xyt = np.zeros((64, 3))  # odom pose of each graph pose
        self._travel = np.zeros((64, 2))  # running (distance_m, rotation_rad) at each pose
        self._chain = kf.KeyframeChain()
        self._buffer = OdomBuffer(cfg.odom_buffer_size, round(cfg.odom_buffer_sec * 1e9))
        self._latest_stamp_ns: int | None = None
        self._latest_odom_xyt = np.zeros(3)
        self._latest_travel = np.zeros(2)
        self._open_cov = np.zeros((3, 3))  # message mode: covariance since the last keyframe
        self._tail_cov = np.zeros((3, 3))  # map covariance of the newest keyframe
        self._queue = PendingQueue(cfg.loop_queue_size)
        self._rejected_log = RejectedLog(cfg.rejected_history_size)
        self._seen: dict[tuple[str, int, int], FloatArray] = {}
        self._structure_rev = 0
        self._solved_rev = 0
        self._version = 0
        self._loop_since_solve = False
        self._last_solve: SolveRecord | None = None
        self._last_tick_ns: int | None = None
        self._next_due_ns: int | None = None
        self._last_autosave_ns: int | None = None

    @property
    def config(self) -> Config:
        """The parameters in use."""
        return self._config

    def update_config(self, config: Config) -> None:
        """Use new parameters from now on (read-only ones should not change)."""
        _load_gating_if_on(config)
        with self._lock:
            self._config = config
            self._buffer.max_age_ns = round(config.odom_buffer_sec * 1e9)
            if self._own_solver:
                self._solver = None  # rebuilt with the new options at the next solve

    @property
    def graph_version(self) -> int:
        """Counter bumped by every change of poses, factors or the estimate."""
        return self._version

    @property
    def changed(self) -> bool:
        """True when factors or poses were added since the last solve snapshot."""
        return self._structure_rev != self._solved_rev

    @property
    def wants_immediate_solve(self) -> bool:
        """True when a loop closure arrived since the last solve and the config asks to solve."""
        return self._config.optimize_on_loop_closure and self._loop_since_solve

    @property
    def latest_odometry_stamp_ns(self) -> int | None:
        """Stamp of the newest accepted odometry message (ns), None before any."""
        return self._latest_stamp_ns

    @property
    def num_poses(self) -> int:
        """Poses in the graph."""
        return self._graph.num_poses

    @property
    def num_factors(self) -> int:
        """Factors in the graph."""
        return self._graph.num_factors

    def graph_snapshot(self) -> PoseGraph:
        """Deep copy of the graph with the current estimate (for reports and tests)."""
        with self._lock:
            return self._graph.copy()

    def odom_poses(self) -> FloatArray:
        """``(N, 3)`` odom-frame pose of every graph pose (copy, graph index order)."""
        with self._lock:
            return self._odom_xyt[: self._graph.num_poses].copy()

    # ============================================================ logging
    def _warn(self, key: str, message: str) -> None:
        """Warning at most once per ``log_throttle_sec`` per key, counting the suppressed ones."""
        now = time.monotonic()
        last, suppressed = self._throttle.get(key, (-math.inf, 0))
        if now - last >= self._config.log_throttle_sec:
            extra = f" ({suppressed} similar suppressed)" if suppressed else ""
            self._log.warning(message + extra)
            self._throttle[key] = (now, 0)
        else:
            self._throttle[key] = (last, suppressed + 1)

    def _reject(
        self,
        kind: str,
        reason: str,
        detail: str,
        stamps: tuple[int, int] | None = None,
        z_xyt: FloatArray | None = None,
        cov_xyt: FloatArray | None = None,
    ) -> Status:
        """Count, log (throttled) and record a rejected input."""
        with self._lock:
            self._rejected[kind][reason] += 1
            self._warn(f"{kind}:{reason}", f"dropped {kind} ({reason}): {detail}")
            if stamps is not None:
                z = np.full(3, np.nan) if z_xyt is None else z_xyt
                event = LoopEvent(kind, False, stamps[0], stamps[1], z, cov_xyt, reason)
                self._events.append(event)
                self._rejected_log.add(event, self._odom_at(stamps[0]), self._odom_at(stamps[1]))
        return Status(False, reason)

    # ====================================================== growable arrays
    def _reserve_poses(self, needed: int) -> None:
        if needed <= self._odom_xyt.shape[0]:
            return
        capacity = max(needed, 2 * self._odom_xyt.shape[0])
        for name in ("_odom_xyt", "_travel"):
            old = getattr(self, name)
            new = np.zeros((capacity, old.shape[1]))
            new[: old.shape[0]] = old
            setattr(self, name, new)

    def _new_pose(
        self, map_xyt: FloatArray, stamp_ns: int, odom_xyt: FloatArray, travel: FloatArray
    ) -> int:
        index = self._graph.add_pose(map_xyt, stamp_ns)
        self._reserve_poses(index + 1)
        self._odom_xyt[index] = odom_xyt
        self._travel[index] = travel
        return index

    def _touch_structure(self) -> None:
        self._structure_rev += 1
        self._version += 1

    # ============================================================ odometry
    def add_odometry(
        self,
        stamp_ns: int,
        pose_xyt: Any,
        cov_xyt: Any | None = None,
        *,
        frame_id: str | None = None,
        child_frame_id: str | None = None,
        quaternion_xyzw: Any | None = None,
    ) -> Status:
        """Ingest one odometry message.

        Args:
            stamp_ns: message stamp (ns), strictly increasing.
            pose_xyt: ``(3,)`` pose of the base in the odom frame.
            cov_xyt: ``(3, 3)`` covariance of the motion since the previous
                message in the previous pose's frame (used in ``message`` mode).
            frame_id: the message's ``header.frame_id``; checked against
                ``odom_frame`` when given ("" = not stated, accepted).
            child_frame_id: checked against ``base_frame`` the same way.
            quaternion_xyzw: ``(4,)`` orientation of the message; when given,
                checked for zero / non-unit norm and for tilt beyond ``max_tilt_rad``.

        Returns:
            Status; ``keyframe`` tells whether the message became a keyframe.
        """
        cfg = self._config
        stamp = _as_stamp(stamp_ns)
        pose, why_pose = _as_pose(pose_xyt)
        why, detail = "", ""
        if quaternion_xyzw is not None:
            why, detail = validation.quaternion_problem(quaternion_xyzw, cfg)
        if not why and (frame_id is not None or child_frame_id is not None):
            why, detail = validation.odometry_frames_problem(frame_id, child_frame_id, cfg)
        cov, why_cov, adjusted = None, "", ""
        if cfg.covariance_mode == "message":
            cov, why_cov, adjusted = kf.check_covariance(cov_xyt, cfg.min_covariance_eigenvalue)
        with self._lock:
            self._received[ODOMETRY] += 1
            if stamp is None:
                return self._reject(
                    ODOMETRY, _stamp_reason(stamp_ns), f"stamp {stamp_ns!r} is not a positive int"
                )
            if pose is None:
                return self._reject(ODOMETRY, why_pose, f"pose {pose_xyt!r} at stamp {stamp}")
            if why:
                return self._reject(ODOMETRY, why, f"{detail} at stamp {stamp}")
            if why_cov:
                return self._reject(ODOMETRY, why_cov, f"covariance at stamp {stamp}")
            latest = self._latest_stamp_ns
            if latest is not None and stamp <= latest:
                status = self._odometry_backwards(stamp, latest)
                if status is not None:
                    return status
            if adjusted:
                self._note_adjusted(ODOMETRY, adjusted, stamp)
            keyframe = self._ingest_odometry(stamp, pose, cov)
            self._process_queue()
            self._version += 1
            self._accepted[ODOMETRY] += 1
        return Status(True, OK, keyframe)

    def _note_adjusted(self, kind: str, adjustment: str, stamp: int) -> None:
        """Count and log (throttled) an input covariance the back end repaired."""
        self._adjusted[kind][adjustment] += 1
        what = {
            "covariance_default": "unknown (all zero or a diagonal entry <= 0): default used",
            "covariance_asymmetric": "not symmetric: its symmetric part used",
            "covariance_floored": "not positive definite: eigenvalues raised to "
            "min_covariance_eigenvalue",
        }.get(adjustment, adjustment)
        self._warn(f"adjusted:{kind}:{adjustment}", f"{kind} at {stamp}: covariance {what}")

    def _odometry_backwards(self, stamp: int, latest: int) -> Status | None:
        """Reject a non-increasing stamp, or reset on a large backwards jump (looping bag)."""
        jump_ns = self._config.clock_jump_threshold_sec * 1e9
        if latest - stamp > jump_ns and self._config.clock_jump_action == "reset":
            self._log.warning(
                f"odometry stamp jumped back {(latest - stamp) / 1e9:.3f} s "
                f"(> clock_jump_threshold_sec): resetting the graph"
            )
            self._time_events[ODOM_STAMP_RESET] += 1
            self._reset_locked()
            return None
        if stamp == latest:
            return self._reject(ODOMETRY, DUPLICATE_STAMP, f"stamp {stamp} seen already")
        return self._reject(
            ODOMETRY, STAMP_NOT_INCREASING, f"stamp {stamp} is before the latest {latest}"
        )

    def _is_gap(self, prev_stamp: int | None, stamp: int) -> bool:
        """True when the odometry was silent for longer than ``max_odom_gap_sec``."""
        max_gap_ns = self._config.max_odom_gap_sec * 1e9
        return prev_stamp is not None and max_gap_ns > 0.0 and stamp - prev_stamp > max_gap_ns

    def _start_gap(self, prev_stamp: int, stamp: int) -> None:
        """Report a gap and end the keyframe segment at the last message before it.

        The motion across the gap is not measured (the robot may have been
        carried, the driver restarted), so it must not become an ordinary
        odometry factor: the message after the gap becomes a keyframe whose
        factor gets ``odom_gap_sigma_*`` added (a weak link keeps the graph
        connected for the solver). Making the last message before the gap a
        keyframe keeps the measured motion up to it at its full weight.
        """
        self._time_events[ODOM_GAP] += 1
        self._warn(
            ODOM_GAP,
            f"odometry silent for {(stamp - prev_stamp) / 1e9:.3f} s (> max_odom_gap_sec) "
            f"between {prev_stamp} and {stamp}: weak odometry factor across the gap",
        )
        if len(self._chain) and prev_stamp > self._chain.tail_stamp_ns:
            self._add_keyframe(prev_stamp, self._latest_odom_xyt, self._latest_travel)

    def _ingest_odometry(self, stamp: int, pose: FloatArray, cov: FloatArray | None) -> bool:
        """Buffer a valid message and make it a keyframe when due; True if it became one."""
        gap = self._is_gap(self._latest_stamp_ns, stamp)
        if gap:
            self._start_gap(int(self._latest_stamp_ns), stamp)
        prev_odom = self._latest_odom_xyt
        prev_travel = self._latest_travel
        travel = np.asarray(self._buffer.append(stamp, pose))
        first_message = self._latest_stamp_ns is None
        self._latest_stamp_ns = stamp
        self._latest_odom_xyt = pose
        self._latest_travel = travel
        if not len(self._chain):
            self._add_first_keyframe(stamp, pose, travel)
            return True
        if self._config.covariance_mode == "message" and not first_message:
            self._accumulate_message_covariance(prev_odom, prev_travel, pose, travel, cov)
        tail = self._chain.tail_index
        rel = kf.between_scalar(self._odom_xyt[tail], pose)
        if not gap and not kf.is_keyframe_due(self._config, rel, stamp - self._chain.tail_stamp_ns):
            return False
        self._add_keyframe(stamp, pose, travel, across_gap=gap)
        return True

    def _accumulate_message_covariance(
        self,
        prev_odom: FloatArray,
        prev_travel: FloatArray,
        pose: FloatArray,
        travel: FloatArray,
        cov: FloatArray | None,
    ) -> None:
        """Propagate the open segment's covariance by one message (first order).

        The step covariance is in the previous message's frame; composing the
        segment so far (tail keyframe -> previous message) with the step gives
        the covariance of tail -> this message in the tail keyframe's frame.
        A message without a usable covariance contributes the motion-scaled one.
        """
        step = kf.between_scalar(prev_odom, pose)
        if cov is None:
            d_travel = travel - prev_travel
            cov = kf.motion_scaled_covariance(self._config, d_travel[0], d_travel[1])
        so_far = kf.between_scalar(self._odom_xyt[self._chain.tail_index], prev_odom)
        self._open_cov = kf.compound_covariance(so_far, self._open_cov, step, cov)

    def _add_first_keyframe(self, stamp: int, pose: FloatArray, travel: FloatArray) -> None:
        """First keyframe at its odom pose, with the prior that fixes the gauge."""
        cfg = self._config
        index = self._new_pose(pose, stamp, pose, travel)
        cov = kf.sigmas_covariance(
            cfg.first_pose_prior_sigma_xy_m,
            cfg.first_pose_prior_sigma_xy_m,
            cfg.first_pose_prior_sigma_yaw_rad,
        )
        self._graph.add_prior(index, pose, kf.information_from_covariance(cov, pose[2]))
        self._chain.append(stamp, index, -1)
        self._tail_cov = cov
        self._open_cov = np.zeros((3, 3))
        self._touch_structure()

    def _segment_covariance(
        self, tail: int, stamp: int, odom_xyt: FloatArray, travel: FloatArray
    ) -> FloatArray:
        """Covariance (frame of ``tail``) of the odometry from the tail keyframe to a new one.

        In ``message`` mode the open segment's accumulated covariance is used;
        a new keyframe before the latest message takes its motion fraction of
        it and the rest stays open, re-expressed in the new keyframe's frame.
        """
        cfg = self._config
        if cfg.covariance_mode == "fixed":
            return kf.fixed_covariance(cfg)
        if cfg.covariance_mode == "motion_scaled":
            d_travel = travel - self._travel[tail]
            return kf.motion_scaled_covariance(cfg, d_travel[0], d_travel[1])
        if stamp >= self._latest_stamp_ns:
            cov, self._open_cov = self._open_cov, np.zeros((3, 3))
            return cov
        fraction = kf.split_fraction(
            self._travel[tail],
            travel,
            self._latest_travel,
            self._chain.tail_stamp_ns,
            stamp,
            self._latest_stamp_ns,
        )
        z = se2.between(self._odom_xyt[tail], odom_xyt)
        cov, self._open_cov = kf.split_covariance(self._open_cov, z, fraction)
        return cov

    def _add_keyframe(
        self, stamp: int, odom_xyt: FloatArray, travel: FloatArray, across_gap: bool = False
    ) -> int:
        """Append a keyframe after the tail, linked by an odometry factor; returns its index.

        ``across_gap`` weakens the factor by the ``odom_gap_sigma_*`` covariance.
        """
        cfg = self._config
        tail = self._chain.tail_index
        z = kf.between_scalar(self._odom_xyt[tail], odom_xyt)
        cov = self._segment_covariance(tail, stamp, odom_xyt, travel)
        if cfg.covariance_mode == "message":
            # Accumulated message covariances can be singular (e.g. all-zero yaw).
            cov = self._floor_covariance(cov)
        if across_gap:
            cov = cov + kf.sigmas_covariance(
                cfg.odom_gap_sigma_xy_m, cfg.odom_gap_sigma_xy_m, cfg.odom_gap_sigma_yaw_rad
            )
        tail_map = self._graph.poses_xyt[tail].copy()
        index = self._new_pose(kf.compose_scalar(tail_map, z), stamp, odom_xyt, travel)
        factor = self._graph.add_factor(
            tail, index, z, kf.information_from_covariance(cov, z[2]), FactorKind.ODOMETRY
        )
        self._chain.append(stamp, index, factor)
        self._tail_cov = kf.compound_covariance(tail_map, self._tail_cov, z, cov)
        self._touch_structure()
        return index

    def _floor_covariance(self, cov: FloatArray) -> FloatArray:
        floor = self._config.min_covariance_eigenvalue
        values, vectors = np.linalg.eigh(0.5 * (cov + cov.T))
        if values.min() >= floor:
            return cov
        return (vectors * np.maximum(values, floor)) @ vectors.T

    # ====================================================== stamp lookup
    def _odom_at(self, stamp: int) -> FloatArray:
        """Odom pose at a stamp from the buffer or a keyframe within tolerance, else NaN."""
        found = self._buffer.lookup(stamp)
        if found is not None:
            return found[0]
        loc = self._nearest_keyframe(stamp)
        return self._odom_xyt[loc].copy() if loc is not None else _NAN3.copy()

    def _nearest_keyframe(self, stamp: int) -> int | None:
        """Graph index of the keyframe nearest to ``stamp`` within the tolerance."""
        n = len(self._chain)
        if not n:
            return None
        stamps = self._chain.stamps_ns
        k = int(np.searchsorted(stamps, stamp))
        tol_ns = self._config.stamp_tolerance_sec * 1e9
        best, best_gap = None, math.inf
        for pos in (k - 1, k):
            if 0 <= pos < n:
                gap = abs(int(stamps[pos]) - stamp)
                if gap <= tol_ns and gap < best_gap:
                    best, best_gap = pos, gap
        return None if best is None else int(self._chain.indices[best])

    def _locate(self, stamp: int) -> _Location:
        """Resolve a stamp: exact/nearest keyframe, a new interpolated pose, pending or rejected."""
        if not len(self._chain):
            return _Location("pending", stamp)
        index = self._nearest_keyframe(stamp)
        if index is not None:
            return _Location("pose", stamp, index=index)
        stamps = self._chain.stamps_ns
        if stamp < stamps[0]:
            return _Location("reject", stamp, reason=BEFORE_FIRST_POSE)
        if stamp > self._latest_stamp_ns:
            return _Location("pending", stamp)
        found = self._buffer.lookup(stamp)
        if found is None:
            return _Location("reject", stamp, reason=OUTSIDE_ODOM_BUFFER)
        max_gap_ns = self._config.max_odom_gap_sec * 1e9
        if max_gap_ns > 0.0 and self._buffer.spacing_around_ns(stamp) > max_gap_ns:
            # Interpolating across a silence of the odometry would invent the pose.
            return _Location("reject", stamp, reason=IN_ODOM_GAP)
        odom_p, travel_p = found
        pos = int(np.searchsorted(stamps, stamp))
        anchor = int(self._chain.indices[pos - 1])
        map_p = se2.compose(
            self._graph.poses_xyt[anchor], se2.between(self._odom_xyt[anchor], odom_p)
        )
        return _Location(
            "new", stamp, chain_pos=pos, odom_xyt=odom_p, travel=travel_p, map_xyt=map_p
        )

    def _map_pose_of(self, loc: _Location) -> FloatArray:
        return self._graph.poses_xyt[loc.index].copy() if loc.kind == "pose" else loc.map_xyt

    def _materialize(self, loc: _Location) -> int:
        """Graph index of a located stamp, inserting the interpolated pose if needed."""
        if loc.kind == "pose":
            return loc.index
        if loc.chain_pos >= len(self._chain):
            # After the newest keyframe but covered by odometry: an early keyframe.
            return self._add_keyframe(loc.stamp_ns, loc.odom_xyt, loc.travel)
        return self._split_odometry(loc)

    def _split_odometry(self, loc: _Location) -> int:
        """Insert an interpolated pose p between keyframes a and b, splitting factor a->b.

        Factor a->b becomes a->p and a new factor p->b is added; each gets its
        fraction of a->b's covariance by motion (see ``keyframes.split_covariance``),
        so the chain keeps the information it had.
        """
        pos = loc.chain_pos
        a = int(self._chain.indices[pos - 1])
        b = int(self._chain.indices[pos])
        factor = int(self._chain.next_factor[pos - 1])
        graph = self._graph
        z_ab = graph.factor_z_xyt[factor].copy()
        cov_ab = kf.covariance_from_information(graph.factor_info[factor], z_ab[2])
        p = self._new_pose(loc.map_xyt, loc.stamp_ns, loc.odom_xyt, loc.travel)
        z_ap = se2.between(self._odom_xyt[a], loc.odom_xyt)
        z_pb = se2.between(loc.odom_xyt, self._odom_xyt[b])
        fraction = kf.split_fraction(
            self._travel[a],
            loc.travel,
            self._travel[b],
            int(graph.stamps_ns[a]),
            loc.stamp_ns,
            int(graph.stamps_ns[b]),
        )
        cov_ap, cov_pb = kf.split_covariance(cov_ab, z_ap, fraction)
        # Rewrite a->b in place as a->p (the views are the graph's storage).
        graph.factor_j[factor] = p
        graph.factor_z_xyt[factor] = z_ap
        graph.factor_info[factor] = kf.information_from_covariance(cov_ap, z_ap[2])
        factor_pb = graph.add_factor(
            p, b, z_pb, kf.information_from_covariance(cov_pb, z_pb[2]), FactorKind.ODOMETRY
        )
        self._chain.insert(pos, loc.stamp_ns, p, factor_pb)
        self._touch_structure()
        return p

    # ================================================ loop closures, priors
    def add_loop_closure(
        self,
        stamp_i_ns: int,
        stamp_j_ns: int,
        z_xyt: Any,
        cov_xyt: Any | None = None,
        *,
        quaternion_xyzw: Any | None = None,
    ) -> Status:
        """Ingest a relative measurement between the states at two stamps.

        Args:
            stamp_i_ns: stamp of state i (the older one, by convention).
            stamp_j_ns: stamp of state j.
            z_xyt: ``(3,)`` pose of j in the frame of i.
            cov_xyt: ``(3, 3)`` covariance in frame i; None, all-zero or a
                non-positive diagonal means the configured default.
            quaternion_xyzw: ``(4,)`` orientation of the message, checked when given.

        Returns:
            Status: accepted, ``queued`` (odometry does not cover the stamps
            yet) or rejected with the reason.
        """
        why = ("", "")
        if quaternion_xyzw is not None:
            why = validation.quaternion_problem(quaternion_xyzw, self._config)
        return self._add_stamped(LOOP_CLOSURE, stamp_i_ns, stamp_j_ns, z_xyt, cov_xyt, why)

    def add_pose_prior(
        self,
        stamp_ns: int,
        pose_xyt: Any,
        cov_xyt: Any | None = None,
        *,
        frame_id: str | None = None,
        quaternion_xyzw: Any | None = None,
    ) -> Status:
        """Ingest an absolute pose of the state at a stamp (map frame).

        Args:
            stamp_ns: stamp of the state.
            pose_xyt: ``(3,)`` map pose.
            cov_xyt: ``(3, 3)`` covariance in the map frame; None/all-zero: default.
            frame_id: the message's frame; when given it must be ``map_frame``.
            quaternion_xyzw: ``(4,)`` orientation of the message, checked when given.
        """
        why = ("", "")
        if quaternion_xyzw is not None:
            why = validation.quaternion_problem(quaternion_xyzw, self._config)
        if not why[0] and frame_id is not None:
            why = validation.prior_frame_problem(frame_id, self._config)
        return self._add_stamped(POSE_PRIOR, stamp_ns, stamp_ns, pose_xyt, cov_xyt, why)

    # ====================================================== whole messages
    def add_odometry_msg(self, msg: Any) -> Status:
        """Ingest a ``nav_msgs/Odometry`` (rclpy or rosbags) with every input check.

        Decodes with msg_adapters, then checks the quaternion, the tilt and the
        frames (see ``validation``); anything refused is counted and logged
        like the array inputs.
        """
        return self._add_decoded(ODOMETRY, validation.decode_odometry(msg, self._config))

    def add_odometry_cdr(self, data: bytes) -> Status:
        """Ingest a serialized ``nav_msgs/Odometry`` (a raw subscription's bytes).

        The same checks as :meth:`add_odometry_msg`, without building a message
        object (what lets the node ingest thousands of messages per second).
        """
        return self._add_decoded(ODOMETRY, validation.decode_odometry_cdr(data, self._config))

    def add_loop_closure_msg(self, msg: Any) -> Status:
        """Ingest a loop closure in the ``nav_msgs/Odometry`` wire convention (DESIGN.md)."""
        return self._add_decoded(LOOP_CLOSURE, validation.decode_loop_closure(msg, self._config))

    def add_pose_prior_msg(self, msg: Any) -> Status:
        """Ingest a ``geometry_msgs/PoseWithCovarianceStamped`` prior (must be in ``map_frame``)."""
        return self._add_decoded(POSE_PRIOR, validation.decode_pose_prior(msg, self._config))

    def _add_decoded(self, kind: str, decoded: validation.Decoded) -> Status:
        if decoded.reason:
            with self._lock:
                self._received[kind] += 1
                status = self._reject(kind, decoded.reason, decoded.detail)
            return dataclasses.replace(status, decoded=False)
        method = {
            ODOMETRY: self.add_odometry,
            LOOP_CLOSURE: self.add_loop_closure,
            POSE_PRIOR: self.add_pose_prior,
        }[kind]
        return method(*decoded.args, **decoded.kwargs)

    def _default_covariance(self, kind: str) -> FloatArray:
        cfg = self._config
        if kind == LOOP_CLOSURE:
            return kf.sigmas_covariance(
                cfg.loop_sigma_x_m, cfg.loop_sigma_y_m, cfg.loop_sigma_yaw_rad
            )
        return kf.sigmas_covariance(
            cfg.prior_sigma_xy_m, cfg.prior_sigma_xy_m, cfg.prior_sigma_yaw_rad
        )

    def _add_stamped(
        self,
        kind: str,
        stamp_i_ns: Any,
        stamp_j_ns: Any,
        z_xyt: Any,
        cov_xyt: Any,
        problem: tuple[str, str] = ("", ""),
    ) -> Status:
        """Validate a loop closure or prior, then apply, queue or reject it.

        ``problem`` is ``(reason, detail)`` of a check the caller already ran
        on the message (quaternion, frame); a non-empty reason rejects it.
        """
        si, sj = _as_stamp(stamp_i_ns), _as_stamp(stamp_j_ns)
        raw_stamps = (
            si if si is not None else 0,
            sj if sj is not None else 0,
        )
        with self._lock:
            self._received[kind] += 1
            if si is None or sj is None:
                bad = stamp_i_ns if si is None else stamp_j_ns
                return self._reject(
                    kind,
                    _stamp_reason(bad),
                    f"stamps {stamp_i_ns!r}, {stamp_j_ns!r}",
                    raw_stamps,
                )
            z, why = _as_pose(z_xyt)
            if z is None:
                return self._reject(kind, why, f"measurement {z_xyt!r}", raw_stamps)
            if problem[0]:
                return self._reject(kind, problem[0], f"{problem[1]} ({si}->{sj})", raw_stamps, z)
            floor = self._config.min_covariance_eigenvalue
            cov, why, adjusted = kf.check_covariance(cov_xyt, floor)
            if why:
                return self._reject(kind, why, f"covariance of {kind} {si}->{sj}", raw_stamps, z)
            if adjusted:
                self._note_adjusted(kind, adjusted, sj)
            if cov is None:
                cov = self._default_covariance(kind)
            if kind == LOOP_CLOSURE and abs(si - sj) <= self._config.stamp_tolerance_sec * 1e9:
                return self._reject(kind, SELF_LOOP, f"stamps {si} and {sj}", raw_stamps, z, cov)
            key = (kind, si, sj)
            seen = self._seen.get(key)
            if seen is not None and np.array_equal(seen, z):
                return self._reject(kind, DUPLICATE, f"{si}->{sj} seen already", raw_stamps, z, cov)
            # Before any odometry there is no stamp-time "now": wait from the stamp itself.
            queued_at = self._time_ref_ns() or max(si, sj)
            return self._apply_stamped(PendingInput(kind, si, sj, z, cov, queued_at))

    def _time_ref_ns(self) -> int:
        """Stamp-time "now": the latest odometry stamp or tick time, 0 before either."""
        return max(self._latest_stamp_ns or 0, self._last_tick_ns or 0)

    def _apply_stamped(self, item: PendingInput) -> Status:
        """Resolve the stamps of a valid input; add its factor, queue it, or reject it."""
        kind, si, sj, z, cov = item.kind, item.stamp_i_ns, item.stamp_j_ns, item.z_xyt, item.cov_xyt
        stamps = (si, sj)
        loc_i = self._locate(si)
        loc_j = self._locate(sj) if kind == LOOP_CLOSURE else loc_i
        for loc in (loc_i, loc_j):
            if loc.kind == "reject":
                return self._reject(kind, loc.reason, f"stamp {loc.stamp_ns}", stamps, z, cov)
        if "pending" in (loc_i.kind, loc_j.kind):
            return self._enqueue(item)
        if (
            kind == LOOP_CLOSURE
            and loc_i.kind == loc_j.kind == "pose"
            and loc_i.index == loc_j.index
        ):
            return self._reject(kind, SELF_LOOP, f"{si} and {sj} are one keyframe", stamps, z, cov)
        info = kf.information_from_covariance(cov, z[2])
        gate = self._config.loop_chi2_gate
        if kind == LOOP_CLOSURE and gate > 0.0:
            chi2 = self._gate_chi2(loc_i, loc_j, z, info)
            if not chi2 <= gate:  # NaN fails too
                return self._reject(kind, CHI2_GATE, f"chi2 {chi2:.3g} > {gate}", stamps, z, cov)
        i = self._materialize(loc_i)
        if kind == LOOP_CLOSURE:
            # The chain may have changed when i was inserted: resolve j again.
            j = self._materialize(self._locate(sj))
            self._graph.add_factor(i, j, z, info, FactorKind.LOOP)
            self._loop_since_solve = True
        else:
            self._graph.add_prior(i, z, info)
        self._touch_structure()
        self._seen[(kind, si, sj)] = z
        self._accepted[kind] += 1
        self._events.append(LoopEvent(kind, True, si, sj, z, cov, OK))
        return Status(True, OK)

    def _gate_index(self, loc: _Location) -> int:
        """Graph pose whose uncertainty stands for a state: itself, or the keyframe before it."""
        if loc.kind == "pose":
            return loc.index
        return int(self._chain.indices[loc.chain_pos - 1])

    def _gate_chi2(
        self, loc_i: _Location, loc_j: _Location, z: FloatArray, info: FloatArray
    ) -> float:
        """Squared Mahalanobis distance of a candidate closure (``gating``), graph untouched.

        The residual is taken at the states' map poses (interpolated ones
        included); the pose uncertainty is the joint marginal of the graph
        poses at the states, or of the keyframe before a state not yet in the
        graph (its odometry since then is left out: a slightly stricter gate).
        Without a usable marginal (singular information) only the closure's own
        covariance counts, which is stricter as well.
        """
        # Imported here: gating pulls in scipy.stats, which only a gated back end needs.
        from posegraph_ros import gating

        poses_xyt = self._graph.poses_xyt
        pair = np.array([[self._gate_index(loc_i)], [self._gate_index(loc_j)]])
        try:
            joint = gating.joint_marginals(self._graph, poses_xyt, pair[0], pair[1])
        except (ArithmeticError, ValueError, RuntimeError):  # singular: see the docstring
            joint = np.zeros((1, 6, 6))
        states_xyt = np.stack([self._map_pose_of(loc_i), self._map_pose_of(loc_j)])
        e, cov = gating.relative_residual_covariance(
            states_xyt, np.array([0]), np.array([1]), z[None], joint
        )
        return float(gating.mahalanobis_chi2(e, info[None], cov)[0])

    def _enqueue(self, item: PendingInput) -> Status:
        """Queue an input whose stamps odometry has not reached yet."""
        kind, stamps = item.kind, (item.stamp_i_ns, item.stamp_j_ns)
        now = self._time_ref_ns()
        timeout_ns = self._config.loop_queue_timeout_sec * 1e9
        if now > 0 and item.needed_stamp_ns - now > timeout_ns:
            ahead = (item.needed_stamp_ns - now) / 1e9
            return self._reject(
                kind,
                FUTURE_STAMP,
                f"{ahead:.3f} s ahead of odometry",
                stamps,
                item.z_xyt,
                item.cov_xyt,
            )
        if not self._queue.push(item):
            return self._reject(
                kind, QUEUE_FULL, "waiting queue is full", stamps, item.z_xyt, item.cov_xyt
            )
        self._seen[(kind, *stamps)] = item.z_xyt
        return Status(False, QUEUED)

    def _process_queue(self) -> None:
        """Apply queued inputs odometry now covers; expire the ones waiting too long."""
        latest = self._latest_stamp_ns
        if latest is not None and self._queue.might_have_ready(latest):
            for item in self._queue.pop_ready(latest):
                self._seen.pop((item.kind, item.stamp_i_ns, item.stamp_j_ns), None)
                self._apply_stamped(item)
        self._expire_queue()

    def expire_queue(self, now_ns: int) -> int:
        """Drop queued inputs that waited longer than ``loop_queue_timeout_sec``.

        For a timer: without it, the queue only expires when odometry arrives.
        ``now_ns`` must be in the clock of the stamps (the node converts its
        clock); it also advances the stamp-time "now" used to queue new inputs.
        A time <= 0 (sim time before the first /clock) is ignored.

        Returns:
            How many inputs expired (each rejected with ``queue_timeout``).
        """
        if now_ns <= 0:
            return 0
        with self._lock:
            self._last_tick_ns = max(self._last_tick_ns or 0, int(now_ns))
            return self._expire_queue()

    def _expire_queue(self) -> int:
        if not len(self._queue):
            return 0
        timeout_ns = int(self._config.loop_queue_timeout_sec * 1e9)
        expired = self._queue.pop_expired(self._time_ref_ns(), timeout_ns)
        for item in expired:
            self._seen.pop((item.kind, item.stamp_i_ns, item.stamp_j_ns), None)
            self._reject(
                item.kind,
                QUEUE_TIMEOUT,
                f"odometry did not reach stamp {item.needed_stamp_ns} in time",
                (item.stamp_i_ns, item.stamp_j_ns),
                item.z_xyt,
                item.cov_xyt,
            )
        return len(expired)

    def pop_loop_events(self) -> list[LoopEvent]:
        """Decisions on loop closures and priors since the last call (for the echo topics)."""
        with self._lock:
            events = list(self._events)
            self._events.clear()
            return events

    # ========================================================== optimization
    def _get_solver(self) -> Any:
        if self._solver is None:
            from posegraph_ros.solver import Solver, SolverOptions

            cfg = self._config
            self._solver = Solver(
                SolverOptions(
                    max_iterations=cfg.max_iterations,
                    rel_chi2_tol=cfg.solver_rel_chi2_tol,
                    step_tol=cfg.solver_step_tol,
                    robust_kernel=cfg.robust_kernel,
                    robust_scale=cfg.robust_scale,
                )
            )
        return self._solver

    def optimize(self) -> Any | None:
        """Solve now if anything changed; apply the result when it is sound.

        Takes a snapshot under the lock, solves outside it (ingestion goes on),
        then applies: poses of the snapshot get the optimized values, poses
        added meanwhile are placed by composing their odometry onto their
        optimized predecessor. A failed, non-finite or chi2-raising result
        keeps the previous estimate. Returns None when nothing changed or a
        solve is already running, else the solver's SolveResult.
        """
        if not self._solve_lock.acquire(blocking=False):
            return None
        try:
            with self._lock:
                if not self.changed or not self._graph.num_poses:
                    return None
                snapshot = self._graph.copy()
                generation, revision = self._generation, self._structure_rev
                tail = self._chain.tail_index
                self._solved_rev = revision
                self._loop_since_solve = False
                solver = self._get_solver()
            result, problem = self._run_solver(solver, snapshot)
            tail_cov = None
            if not problem and self._config.compute_pose_covariance:
                tail_cov = marginals.pose_marginal(
                    snapshot,
                    np.asarray(result.poses_xyt),
                    tail,
                    getattr(result, "loop_weights", None),
                )
            with self._lock:
                if generation == self._generation:
                    self._apply_result(snapshot, result, problem)
                    # Keyframes added during the solve keep their propagated covariance.
                    if tail_cov is not None and self._chain.tail_index == tail:
                        self._tail_cov = tail_cov
            return result
        finally:
            self._solve_lock.release()

    def _run_solver(self, solver: Any, snapshot: PoseGraph) -> tuple[Any | None, str]:
        """Solve a snapshot; returns ``(result, problem)`` with problem "" when usable."""
        started = time.perf_counter()
        try:
            result = solver.solve(snapshot, initial_xyt=snapshot.poses_xyt.copy())
        except Exception as exc:  # a solver fault must not stop ingestion
            self._solve_time_s = time.perf_counter() - started
            return None, f"solver raised {type(exc).__name__}: {exc}"
        self._solve_time_s = time.perf_counter() - started
        return result, _result_problem(result, snapshot.num_poses)

    def _apply_result(self, snapshot: PoseGraph, result: Any, problem: str) -> None:
        """Install a sound result and place the poses added during the solve."""
        self._solve_count += 1
        n = snapshot.num_poses
        if problem:
            self._solve_failures += 1
            self._warn("solve", f"solve not applied, keeping the previous estimate: {problem}")
        else:
            poses = self._graph.poses_xyt
            poses[:n] = np.asarray(result.poses_xyt, dtype=np.float64)
            if self._graph.num_poses > n:
                self._place_new_poses(n)
            self._version += 1
        self._last_solve = SolveRecord(
            applied=not problem,
            reason=problem or str(getattr(result, "reason", "")),
            iterations=int(getattr(result, "iterations", 0) or 0),
            initial_chi2=float(getattr(result, "initial_chi2", math.nan)),
            final_chi2=float(getattr(result, "final_chi2", math.nan)),
            time_s=float(getattr(result, "time_s", self._solve_time_s) or self._solve_time_s),
            num_poses=n,
            num_factors=snapshot.num_factors,
        )

    def _place_new_poses(self, n_solved: int) -> None:
        """Place poses with index >= n_solved by odometry from their nearest older solved pose."""
        idx = self._chain.indices
        is_new = idx >= n_solved
        positions = np.arange(len(idx))
        anchor_pos = np.maximum.accumulate(np.where(is_new, -1, positions))
        sel = is_new & (anchor_pos >= 0)
        anchors = idx[anchor_pos[sel]]
        targets = idx[sel]
        poses = self._graph.poses_xyt
        rel = se2.between(self._odom_xyt[anchors], self._odom_xyt[targets])
        poses[targets] = se2.compose(poses[anchors], rel)

    # ================================================================ tick
    def tick(self, now_ns: int) -> Any | None:
        """Timer step in any clock (bag time in replay): optimize every ``optimize_period_sec``.

        The first tick starts the period; later ticks solve when a period
        boundary was crossed (missed periods are skipped, as a ROS timer does).
        Also expires the waiting queue and runs the autosave.

        A clock at 0 (sim time before the first /clock) is no time yet: ignored.

        Returns:
            The SolveResult when a solve ran, else None.
        """
        if now_ns <= 0:
            return None
        due = False
        with self._lock:
            period_ns = max(1, round(self._config.optimize_period_sec * 1e9))
            if self._next_due_ns is None or now_ns < self._next_due_ns - period_ns:
                # First tick, or the clock went back by more than a period: restart the phase.
                self._next_due_ns = now_ns + period_ns
            elif now_ns >= self._next_due_ns:
                due = True
                missed = (now_ns - self._next_due_ns) // period_ns
                self._next_due_ns += (missed + 1) * period_ns
            self._last_tick_ns = now_ns
            self._expire_queue()
        self.maybe_autosave(now_ns)
        return self.optimize() if due else None

    def maybe_autosave(self, now_ns: int) -> bool:
        """Save to ``save_path`` when ``autosave_period_sec`` passed; True when it saved."""
        cfg = self._config
        if cfg.autosave_period_sec <= 0.0 or not cfg.save_path or now_ns <= 0:
            return False  # off, or sim time before the first /clock
        with self._lock:
            last = self._last_autosave_ns
            if (
                last is not None
                and now_ns - last < cfg.autosave_period_sec * 1e9
                and now_ns >= last
            ):
                return False
            self._last_autosave_ns = now_ns
            if not self._graph.num_poses:
                return False
        try:
            self.save(cfg.save_path)
        except OSError as exc:
            self._warn("autosave", f"autosave to {cfg.save_path} failed: {exc}")
            return False
        return True

    def handle_clock(self, now_ns: int) -> bool:
        """Watch a clock for backward jumps; True when a jump reset the graph.

        Stamps of 0 (sim time before the first /clock) are ignored.
        """
        if now_ns <= 0:
            return False
        with self._lock:
            last = self._last_clock_ns
            self._last_clock_ns = now_ns
            if last is None or last - now_ns <= self._config.clock_jump_threshold_sec * 1e9:
                return False
            jump = (last - now_ns) / 1e9
            if self._config.clock_jump_action != "reset":
                self._time_events[CLOCK_JUMP_IGNORED] += 1
                self._warn("clock_jump", f"clock jumped back {jump:.3f} s; ignored")
                return False
            self._time_events[CLOCK_JUMP_RESET] += 1
            self._log.warning(f"clock jumped back {jump:.3f} s: resetting the graph")
            self._reset_locked()
            self._last_clock_ns = now_ns
            return True

    def reset(self) -> None:
        """Drop the graph, buffer and queue (lifetime counters are kept)."""
        with self._lock:
            self._reset_locked()

    def _reset_locked(self) -> None:
        self._generation += 1
        self._resets += 1
        version = self._version
        self._init_graph_state()
        self._version = version + 1

    # ============================================================== outputs
    def path(self) -> tuple[NDArray[np.int64], FloatArray]:
        """Keyframes at their estimates plus the latest pose, in stamp order.

        Returns:
            ``(stamps_ns (K,), poses_xyt (K, 3))`` in the map frame.
        """
        with self._lock:
            stamps = self._chain.stamps_ns.copy()
            poses = self._graph.poses_xyt[self._chain.indices]
            latest = self.latest_pose()
            if latest is not None and latest[0] > (stamps[-1] if len(stamps) else 0):
                stamps = np.append(stamps, latest[0])
                poses = np.vstack([poses, latest[1]])
            return stamps, poses

    def latest_pose(self) -> tuple[int, FloatArray, FloatArray] | None:
        """Newest odometry stamp, its map pose and an approximate covariance.

        The pose is the newest keyframe's estimate composed with the odometry
        since. The covariance is the newest keyframe's covariance compounded
        (first order) with the covariance of the odometry since it. The
        keyframe's covariance is its marginal from the last solve
        (``compute_pose_covariance``); keyframes added after that solve, or
        with the option off, carry the covariance propagated along the
        odometry factors from the last known one.

        Returns:
            ``(stamp_ns, pose_xyt (3,), cov_xyt (3, 3))`` or None when empty.
        """
        with self._lock:
            if not len(self._chain):
                return None
            tail = self._chain.tail_index
            tail_map = self._graph.poses_xyt[tail].copy()
            rel = se2.between(self._odom_xyt[tail], self._latest_odom_xyt)
            stamp = int(self._latest_stamp_ns)
            if stamp <= self._chain.tail_stamp_ns:
                return stamp, tail_map, self._tail_cov.copy()
            open_cov = self._open_covariance(tail)
            cov = kf.compound_covariance(tail_map, self._tail_cov, rel, open_cov)
            return stamp, se2.compose(tail_map, rel), cov

    def _open_covariance(self, tail: int) -> FloatArray:
        cfg = self._config
        if cfg.covariance_mode == "message":
            return self._open_cov.copy()
        if cfg.covariance_mode == "fixed":
            return kf.fixed_covariance(cfg)
        d_travel = self._latest_travel - self._travel[tail]
        return kf.motion_scaled_covariance(cfg, d_travel[0], d_travel[1])

    def map_to_odom(self) -> FloatArray:
        """``(3,)`` T_map_odom = X_map(newest keyframe) * X_odom(newest keyframe)^-1."""
        with self._lock:
            if not len(self._chain):
                return np.zeros(3)
            tail = self._chain.tail_index
            return se2.compose(self._graph.poses_xyt[tail], se2.inverse(self._odom_xyt[tail]))

    def loop_edges(self) -> LoopEdges:
        """Accepted loop factors and recent rejected closures, as arrays for markers."""
        with self._lock:
            graph = self._graph
            mask = graph.factor_kind == FactorKind.LOOP
            fi, fj = graph.factor_i[mask], graph.factor_j[mask]
            poses, stamps = graph.poses_xyt, graph.stamps_ns
            entries = [e for e in self._rejected_log.entries if e[0].kind == LOOP_CLOSURE]
            rej_stamps = np.array(
                [(e[0].stamp_i_ns, e[0].stamp_j_ns) for e in entries], dtype=np.int64
            ).reshape(-1, 2)
            odom_i = np.array([e[1] for e in entries]).reshape(-1, 3)
            odom_j = np.array([e[2] for e in entries]).reshape(-1, 3)
            return LoopEdges(
                accepted_ij=np.column_stack([fi, fj]).astype(np.int64),
                accepted_stamps_ns=np.column_stack([stamps[fi], stamps[fj]]).astype(np.int64),
                accepted_xyt_i=poses[fi].copy(),
                accepted_xyt_j=poses[fj].copy(),
                rejected_stamps_ns=rej_stamps,
                rejected_xyt_i=self._odom_to_map(rej_stamps[:, 0], odom_i),
                rejected_xyt_j=self._odom_to_map(rej_stamps[:, 1], odom_j),
                rejected_reasons=[e[0].reason for e in entries],
            )

    def _odom_to_map(self, stamps: NDArray[np.int64], odom_xyt: FloatArray) -> FloatArray:
        """Map poses of odom poses at stamps, by the correction of the keyframe before each."""
        if not len(stamps) or not len(self._chain):
            return np.full((len(stamps), 3), np.nan)
        pos = np.clip(np.searchsorted(self._chain.stamps_ns, stamps, side="right") - 1, 0, None)
        anchors = self._chain.indices[pos]
        rel = se2.between(self._odom_xyt[anchors], odom_xyt)
        return se2.compose(self._graph.poses_xyt[anchors], rel)

    def diagnostics(self) -> dict[str, Any]:
        """Counts and the last solve, JSON-ready (the node flattens it to key/values)."""
        with self._lock:
            graph = self._graph
            kinds = np.bincount(graph.factor_kind, minlength=3) if graph.num_factors else [0, 0, 0]
            last = self._last_solve
            return {
                "poses": graph.num_poses,
                "factors": graph.num_factors,
                "odometry_factors": int(kinds[FactorKind.ODOMETRY]),
                "loop_factors": int(kinds[FactorKind.LOOP]),
                "prior_factors": int(kinds[FactorKind.PRIOR]),
                "keyframes": len(self._chain),
                "odom_buffer": len(self._buffer),
                "loop_queue": len(self._queue),
                "latest_stamp_ns": self._latest_stamp_ns or 0,
                "solves": self._solve_count,
                "solve_failures": self._solve_failures,
                "resets": self._resets,
                "changed": self.changed,
                "last_solve": None if last is None else dataclasses.asdict(last),
                "received": dict(self._received),
                "accepted": dict(self._accepted),
                "rejected": {k: dict(v) for k, v in self._rejected.items()},
                "rejected_total": sum(sum(v.values()) for v in self._rejected.values()),
                "adjusted": {k: dict(v) for k, v in self._adjusted.items()},
                "time_events": dict(self._time_events),
            }

    # =========================================================== persistence
    def save(self, path: str | Path) -> None:
        """Write ``path`` (.g2o) and ``path.json`` atomically (see ``persistence``)."""
        with self._lock:
            graph = self._graph.copy()
            state = self._state_dict()
        persistence.write_save(path, graph, state)

    def _state_dict(self) -> dict[str, Any]:
        n = self._graph.num_poses
        return {
            "odom_xyt": self._odom_xyt[:n].tolist(),
            "travel": self._travel[:n].tolist(),
            "chain_indices": self._chain.indices.tolist(),
            "chain_next_factor": self._chain.next_factor.tolist(),
            "latest": None
            if self._latest_stamp_ns is None
            else {
                "stamp_ns": self._latest_stamp_ns,
                "odom_xyt": self._latest_odom_xyt.tolist(),
                "travel": self._latest_travel.tolist(),
            },
            "odom_buffer": self._buffer.to_dict(),
            "open_cov": self._open_cov.tolist(),
            "tail_cov": self._tail_cov.tolist(),
            "pending": [item.to_dict() for item in self._queue.items()],
            "seen": [[k[0], k[1], k[2], v.tolist()] for k, v in self._seen.items()],
            "counters": {
                "received": dict(self._received),
                "accepted": dict(self._accepted),
                "rejected": {k: dict(v) for k, v in self._rejected.items()},
                "adjusted": {k: dict(v) for k, v in self._adjusted.items()},
                "time_events": dict(self._time_events),
            },
            "parameters": self._config.to_dict(),
        }

    def load(self, path: str | Path) -> None:
        """Replace the state by a save; later odometry continues the chain.

        Raises:
            PersistenceError: missing, truncated, corrupted or inconsistent file;
                the current state is left unchanged.
        """
        graph, state = persistence.read_save(path)
        try:
            restored = _restore_state(graph, state, self._config)
        except _RESTORE_ERRORS as exc:
            raise PersistenceError(
                f"save {path} is inconsistent: {type(exc).__name__}: {exc}"
            ) from exc
        with self._lock:
            self._reset_locked()
            self._resets -= 1  # a load is not a reset
            self._graph = graph
            n = graph.num_poses
            self._reserve_poses(n)
            self._odom_xyt[:n] = restored["odom_xyt"]
            self._travel[:n] = restored["travel"]
            self._chain = restored["chain"]
            self._open_cov = restored["open_cov"]
            self._tail_cov = restored["tail_cov"]
            latest = restored["latest"]
            if latest is not None:
                stamp, odom, travel = latest
                self._latest_stamp_ns = stamp
                self._latest_odom_xyt = odom
                self._latest_travel = travel
            self._buffer = restored["odom_buffer"]
            for item in restored["pending"]:
                self._queue.push(item)
            self._seen = restored["seen"]
            counters = restored["counters"]
            self._received = Counter(counters["received"])
            self._accepted = Counter(counters["accepted"])
            self._rejected = defaultdict(
                Counter, {k: Counter(v) for k, v in counters["rejected"].items()}
            )
            self._adjusted = defaultdict(
                Counter, {k: Counter(v) for k, v in counters["adjusted"].items()}
            )
            self._time_events = Counter(counters["time_events"])
            # The loaded estimate is not known to be optimal: solve once.
            self._touch_structure()

    @classmethod
    def from_file(
        cls,
        path: str | Path,
        config: Config,
        logger: logging.Logger | None = None,
        solver: Any | None = None,
    ) -> Backend:
        """A back end resumed from a save (raises PersistenceError on a bad file)."""
        backend = cls(config, logger, solver)
        backend.load(path)
        return backend

    def resume_from_load_path(self) -> bool:
        """Load ``config.load_path`` if set; a bad file is logged and the start is clean.

        Returns:
            True when a save was loaded.
        """
        path = self._config.load_path
        if not path:
            return False
        try:
            self.load(path)
        except PersistenceError as exc:
            self._log.error(f"cannot resume from load_path: {exc}; starting with an empty graph")
            return False
        self._log.info(f"resumed {self.num_poses} poses from {path}")
        return True


def _load_gating_if_on(config: Config) -> None:
    """Import ``gating`` (and scipy.stats, ~0.5 s) up front when the gate is on.

    Otherwise the first gated closure would pay for the import under the lock.
    """
    if config.loop_chi2_gate > 0.0:
        from posegraph_ros import gating  # noqa: F401


def _result_problem(result: Any, num_poses: int) -> str:
    """Why a SolveResult must not replace the estimate ("" when it is sound)."""
    if result is None:
        return "solver returned nothing"
    if not getattr(result, "success", False):
        return f"solver failed ({getattr(result, 'reason', 'no reason')})"
    poses = np.asarray(getattr(result, "poses_xyt", None), dtype=np.float64)
    if poses.shape != (num_poses, 3):
        return f"solver returned poses of shape {poses.shape}, expected ({num_poses}, 3)"
    if not np.all(np.isfinite(poses)):
        return "solver returned non-finite poses"
    initial = float(getattr(result, "initial_chi2", math.nan))
    final = float(getattr(result, "final_chi2", math.nan))
    if not math.isfinite(final):
        return "solver returned a non-finite chi2"
    if math.isfinite(initial) and final > initial + 1e-9 * max(1.0, abs(initial)):
        return f"chi2 rose from {initial:.6g} to {final:.6g}"
    return ""


# What a well-formed JSON document of the wrong shape raises while it is restored.
_RESTORE_ERRORS = (KeyError, TypeError, ValueError, IndexError, AttributeError, OverflowError)


def _finite(name: str, values: Any, shape: tuple[int, ...]) -> FloatArray:
    """A float array of a save, reshaped; ValueError when it holds NaN or inf."""
    arr = np.asarray(values, dtype=np.float64).reshape(shape)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"'{name}' holds non-finite values")
    return arr


def _counters(d: Any) -> dict[str, Any]:
    """Saved counters (``received``, ``accepted``, ``rejected``, ...) of str -> int."""
    if d is None:
        d = {}

    def flat(m: Any) -> dict[str, int]:
        return {str(k): int(v) for k, v in dict(m).items()}

    return {
        "received": flat(d.get("received", {})),
        "accepted": flat(d.get("accepted", {})),
        "rejected": {str(k): flat(v) for k, v in dict(d.get("rejected", {})).items()},
        "adjusted": {str(k): flat(v) for k, v in dict(d.get("adjusted", {})).items()},
        "time_events": flat(d.get("time_events", {})),
    }


def _check_chain_links(graph: PoseGraph, indices: NDArray[np.int64], next_factor: Any) -> None:
    """Each chain entry's factor must be the odometry factor to the next entry."""
    n = len(indices)
    if not n:
        return
    if next_factor[-1] != -1:
        raise ValueError("the last chain entry has a next factor")
    links = next_factor[:-1]
    if np.any(links < 0) or np.any(links >= graph.num_factors):
        raise ValueError("chain refers to unknown factors")
    ok = (
        (graph.factor_kind[links] == FactorKind.ODOMETRY)
        & (graph.factor_i[links] == indices[:-1])
        & (graph.factor_j[links] == indices[1:])
    )
    if not np.all(ok):
        raise ValueError("chain factors do not link consecutive keyframes")


def _restore_state(graph: PoseGraph, state: dict[str, Any], config: Config) -> dict[str, Any]:
    """Arrays of a saved state, checked against the graph (ValueError & co. when broken)."""
    n = graph.num_poses
    odom = _finite("odom_xyt", state["odom_xyt"], (n, 3))
    travel = _finite("travel", state["travel"], (n, 2))
    indices = np.asarray(state["chain_indices"], dtype=np.int64).reshape(-1)
    next_factor = np.asarray(state["chain_next_factor"], dtype=np.int64).reshape(-1)
    if len(indices) != n or len(next_factor) != n:
        raise ValueError("chain length differs from the number of poses")
    if n and (indices.min() < 0 or indices.max() >= n or len(np.unique(indices)) != n):
        raise ValueError("chain refers to unknown or repeated poses")
    _check_chain_links(graph, indices, next_factor)
    stamps = graph.stamps_ns[indices]
    if np.any(np.diff(stamps) <= 0) or (n and stamps[0] <= 0):
        raise ValueError("chain stamps are not positive and increasing")
    buffer = OdomBuffer(config.odom_buffer_size, round(config.odom_buffer_sec * 1e9))
    buffer.restore(state["odom_buffer"])
    if not (math.isfinite(buffer.total_distance_m) and math.isfinite(buffer.total_rotation_rad)):
        raise ValueError("odometry buffer totals are not finite")
    latest = state.get("latest")
    if latest is not None:
        latest = (
            int(latest["stamp_ns"]),
            _finite("latest.odom_xyt", latest["odom_xyt"], (3,)),
            _finite("latest.travel", latest["travel"], (2,)),
        )
        if n and latest[0] < stamps[-1]:
            raise ValueError("latest odometry stamp is older than the newest keyframe")
    pending = [PendingInput.from_dict(d) for d in state.get("pending", [])]
    for item in pending:
        _finite("pending.z_xyt", item.z_xyt, (3,))
        if item.cov_xyt is not None:
            _finite("pending.cov_xyt", item.cov_xyt, (3, 3))
    return {
        "odom_xyt": odom,
        "travel": travel,
        "chain": kf.KeyframeChain.from_arrays(stamps, indices, next_factor),
        "open_cov": _finite("open_cov", state["open_cov"], (3, 3)),
        "tail_cov": _finite("tail_cov", state["tail_cov"], (3, 3)),
        "latest": latest,
        "odom_buffer": buffer,
        "counters": _counters(state.get("counters")),
        "pending": pending,
        "seen": {
            (str(k), int(si), int(sj)): _finite("seen", z, (3,))
            for k, si, sj, z in state.get("seen", [])
        },
    }

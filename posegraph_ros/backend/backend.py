"""The ROS-free back end: keyframes, stamp association, solving, persistence.

One :class:`Backend` is driven the same way by the live node and by offline
replay, through one :class:`~posegraph_ros.driver.session.Session` (the schedule and
the clock policy). Inputs are plain values: integer-nanosecond stamps, poses,
covariances, and the message's frame ids and quaternion, checked here
(``validation``: frames, tilt, quaternion norm; ``keyframes``: covariance
repair) for every driver alike; ``msg_adapters`` turns messages into these
values outside the back end (``ingest``). Every input method returns a :class:`Status` and
never raises on bad data: a refused input is counted per reason
(``diagnostics()["rejected"]``), logged (throttled) and leaves the graph as it was. All methods are
thread-safe: one re-entrant lock guards the state, and :meth:`Backend.optimize`
solves a snapshot outside it, so ingestion continues during a solve.

Frames (REP-105): odometry poses are in ``odom``; the graph's estimates, the
path and priors are in ``map``. The first keyframe gets a prior at its odom
pose, so ``map`` and ``odom`` coincide until loop closures or priors pull the
estimate away; :meth:`Backend.map_to_odom` is the correction.

The state lives in collaborators without locks of their own: a
:class:`~posegraph_ros.backend.trajectory.Trajectory` (keyframes, odometry,
stamp location), :class:`~posegraph_ros.backend.inputs.StampedInputs` (loop
closures and priors, their queue) and a :class:`~posegraph_ros.backend.inputs.Ledger`
(counters, events, throttled warnings). ``Backend`` holds the lock, the order
of operations, solving, resets and persistence.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from posegraph_ros.backend import checks as validation
from posegraph_ros.backend import covariance as cv
from posegraph_ros.backend import input_frames, maps, persistence, prior_frames
from posegraph_ros.backend.config import BackendConfig
from posegraph_ros.backend.inputs import Ledger, StampedInputs
from posegraph_ros.backend.outputs import Estimate, frozen
from posegraph_ros.backend.persistence import PersistenceError
from posegraph_ros.backend.solve import (
    PoseGraphSolver,
    SolveRecord,
    build_solver,
    load_gating_if_on,
    run_solver,
    solve_record,
    tail_marginal,
)
from posegraph_ros.backend.status import (
    CLOCK_JUMP_IGNORED,
    CLOCK_JUMP_RESET,
    DUPLICATE_STAMP,
    LOOP_CLOSURE,
    MALFORMED_ID,
    ODOM_GAP,
    ODOM_STAMP_RESET,
    ODOMETRY,
    OK,
    POSE_PRIOR,
    STAMP_NOT_INCREASING,
    WRONG_CHILD_FRAME,
    WRONG_FRAME,
    Counters,
    LoopEdges,
    LoopEvent,
    Status,
    as_pose,
    as_stamp,
    stamp_reason,
)
from posegraph_ros.backend.trajectory import Trajectory
from posegraph_ros.core.graph import FactorKind, PoseGraph

if TYPE_CHECKING:  # the solver (and CHOLMOD) loads only when a solve is first needed
    from posegraph_ros.core.solver import SolveResult

__all__ = [
    "Backend",
    "Estimate",
    "LoopEdges",
    "LoopEvent",
    "PersistenceError",
    "SolveRecord",
    "Status",
]

FloatArray = NDArray[np.float64]
# Solver stop reasons after which the returned estimate is the optimum (to tolerance).
_CONVERGED_REASONS = ("rel_chi2", "step", "zero_chi2")


class Backend:
    """Online keyframe pose graph fed by odometry, loop closures and priors."""

    def __init__(
        self,
        config: BackendConfig,
        logger: logging.Logger | None = None,
        solver: PoseGraphSolver | None = None,
    ) -> None:
        """Create an empty back end.

        Args:
            config: parameters.
            logger: where warnings go; ``posegraph_ros.backend`` when None.
            solver: object with ``solve(graph, initial_xyt) -> SolveResult``;
                a ``posegraph_ros.core.solver.Solver`` built from ``config`` when None.
        """
        self._config = config
        self._log = logger if logger is not None else logging.getLogger("posegraph_ros.backend")
        self._own_solver = solver is None
        self._solver = solver
        self._lock = threading.RLock()
        self._solve_lock = threading.Lock()
        self._generation = 0
        # Lifetime counters survive reset(): they describe the process, not the graph.
        self._ledger = Ledger(self._log, config.log_throttle_sec)
        self._base_frame = input_frames.BaseFrameChoice()  # base_frame '' adopts one
        self._solve_count = 0
        self._skipped_solves = 0
        self._solve_failures = 0
        self._resets = 0
        self._solver_stale = False
        self._retired_fallbacks = 0  # batch fallbacks of replaced incremental solvers
        self._last_clock_ns: int | None = None
        # Set by an owner that wants the full-rate trajectory (replay): every accepted
        # odometry message of the current graph (full_rate.OdometryLog), cleared on reset.
        self.odometry_log: Any | None = None
        # A setting, not graph state: it survives resets and loads.
        self._mode = maps.MAPPING
        self._init_graph_state()
        load_gating_if_on(config)

    # ================================================================ state
    def _init_graph_state(self) -> None:
        """Empty graph, buffer, queue and schedule (under the lock or in __init__)."""
        cfg = self._config
        if self.odometry_log is not None:
            self.odometry_log.clear()
        self._trajectory = Trajectory(cfg, self._touch_structure)
        self._inputs = StampedInputs(cfg, self._trajectory, self._ledger, self._touch_structure)
        self._structure_rev = 0
        self._solved_rev = 0
        # Structure changes other than appending a keyframe to the chain; the
        # estimate is the optimum while _settled_rev equals it (see optimize).
        self._non_extension_rev = 0
        self._settled_rev = -1
        self._version = 0
        self._last_solve: SolveRecord | None = None
        # False after an online tick of the incremental solver (see optimize).
        self._estimate_exact = True
        self._last_autosave_ns: int | None = None

    @property
    def config(self) -> BackendConfig:
        """The parameters in use."""
        return self._config

    def update_config(self, config: BackendConfig) -> None:
        """Use new parameters from now on (read-only ones should not change)."""
        load_gating_if_on(config)
        with self._lock:
            self._config = config
            self._ledger.throttle_sec = config.log_throttle_sec
            self._trajectory.set_config(config)
            self._inputs.config = config
            self._non_extension_rev += 1  # the optimum may differ under new parameters
            if self._own_solver:
                if self._solver is not None:  # None until the first solve builds it
                    self._retired_fallbacks += self._solver.fallbacks
                self._solver = None  # rebuilt with the new options at the next solve

    @property
    def graph_version(self) -> int:
        """Counter bumped by every change of poses, factors or the estimate."""
        return self._version

    @property
    def generation(self) -> int:
        """Bumped by every reset, load and mode switch (a schedule kept outside restarts on it)."""
        return self._generation

    @property
    def changed(self) -> bool:
        """True when factors or poses were added since the last solve snapshot."""
        return self._structure_rev != self._solved_rev

    @property
    def wants_immediate_solve(self) -> bool:
        """True when a loop closure arrived since the last solve and the config asks to solve."""
        return self._config.optimize_on_loop_closure and self._inputs.loop_since_solve

    @property
    def latest_odometry_stamp_ns(self) -> int | None:
        """Stamp of the newest accepted odometry message (ns), None before any."""
        return self._trajectory.latest_stamp_ns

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
            return self._trajectory.odom_poses()

    @property
    def _graph(self) -> PoseGraph:
        """The trajectory's graph (tests reach in through this name, under the lock)."""
        return self._trajectory.graph

    # ============================================================ revisions
    def _touch_structure(self, extension: bool = False) -> None:
        """Count a structure change; ``extension``: a keyframe appended to the chain."""
        self._structure_rev += 1
        self._version += 1
        if not extension:
            self._non_extension_rev += 1

    @property
    def last_solve(self) -> SolveRecord | None:
        """Record of the last solve attempt, None before any."""
        return self._last_solve

    @property
    def skipped_solves(self) -> int:
        """Timer solves skipped because the estimate was settled (lifetime count)."""
        return self._skipped_solves

    @property
    def settled(self) -> bool:
        """True when the estimate is known to be the optimum of the current graph.

        After a converged, applied solve, appending keyframes to the chain
        keeps it optimal: each new pose is its predecessor's estimate composed
        with the odometry of its new factor, so that factor's residual is zero
        and nothing else changes. Any other change (a closure, a prior, an
        inserted pose, new parameters, a reset or load) unsettles it.
        """
        return self._settled_rev == self._non_extension_rev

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
        stamp = as_stamp(stamp_ns)
        pose, why_pose = as_pose(pose_xyt)
        why, detail = "", ""
        if quaternion_xyzw is not None:
            why, detail = validation.quaternion_problem(quaternion_xyzw, cfg)
        base_frame = self._base_frame.expected(cfg)
        if not why and (frame_id is not None or child_frame_id is not None):
            why, detail = validation.odometry_frames_problem(
                frame_id, child_frame_id, cfg, base_frame
            )
        cov, why_cov, adjusted = None, "", ""
        if cfg.covariance_mode == "message":
            cov, why_cov, adjusted = cv.check_covariance(cov_xyt, cfg.min_covariance_eigenvalue)
        with self._lock:
            self._ledger.counts.received[ODOMETRY] += 1
            if stamp is None:
                return self._ledger.reject(
                    ODOMETRY, stamp_reason(stamp_ns), f"stamp {stamp_ns!r} is not a positive int"
                )
            if pose is None:
                return self._ledger.reject(
                    ODOMETRY, why_pose, f"pose {pose_xyt!r} at stamp {stamp}"
                )
            if why:
                status = self._ledger.reject(ODOMETRY, why, f"{detail} at stamp {stamp}")
                if why in (WRONG_FRAME, WRONG_CHILD_FRAME):
                    self._advise_odometry_frames(frame_id, child_frame_id, base_frame, why)
                return status
            if why_cov:
                return self._ledger.reject(ODOMETRY, why_cov, f"covariance at stamp {stamp}")
            latest = self._trajectory.latest_stamp_ns
            if latest is not None and stamp <= latest:
                status = self._odometry_backwards(stamp, latest)
                if status is not None:
                    return status
            if adjusted:
                self._ledger.note_adjusted(ODOMETRY, adjusted, stamp)
            keyframe = self._ingest_odometry(stamp, pose, cov)
            if self.odometry_log is not None:
                self.odometry_log.append(stamp, pose)
            self._inputs.process_queue()
            self._version += 1
            self._ledger.counts.accepted[ODOMETRY] += 1
            self._base_frame.note_accepted(child_frame_id, cfg, self._log)
        return Status(True, OK, keyframe)

    def _advise_odometry_frames(
        self, frame_id: Any, child_frame_id: Any, base_frame: str | None, reason: str
    ) -> None:
        """ERROR once per parameter while no odometry was taken: which frame to set to what."""
        found = input_frames.odometry_mismatches(frame_id, child_frame_id, self._config, base_frame)
        if found:
            key = "odometry:" + ",".join(m.parameter for m in found)
            self._ledger.advise(
                key, ODOMETRY, lambda n: input_frames.odometry_advice(found, n, reason)
            )

    def _odometry_backwards(self, stamp: int, latest: int) -> Status | None:
        """Reject a non-increasing stamp, or reset on a large backwards jump (looping bag)."""
        jump_ns = self._config.clock_jump_threshold_sec * 1e9
        if latest - stamp > jump_ns and self._config.clock_jump_action == "reset":
            self._log.warning(
                f"odometry stamp jumped back {(latest - stamp) / 1e9:.3f} s "
                f"(> clock_jump_threshold_sec): resetting the graph"
            )
            self._ledger.counts.time_events[ODOM_STAMP_RESET] += 1
            self._reset_locked()
            return None
        if stamp == latest:
            return self._ledger.reject(ODOMETRY, DUPLICATE_STAMP, f"stamp {stamp} seen already")
        return self._ledger.reject(
            ODOMETRY, STAMP_NOT_INCREASING, f"stamp {stamp} is before the latest {latest}"
        )

    def _ingest_odometry(self, stamp: int, pose: FloatArray, cov: FloatArray | None) -> bool:
        """Buffer a valid message and make it a keyframe when due; True if it became one."""
        trajectory = self._trajectory
        gap = trajectory.is_gap(stamp)
        if gap:
            self._report_gap(int(trajectory.latest_stamp_ns), stamp)
        return trajectory.ingest(stamp, pose, cov, across_gap=gap)

    def _report_gap(self, prev_stamp: int, stamp: int) -> None:
        """Count and log (throttled) an odometry silence (weak factor: ``Trajectory.ingest``)."""
        self._ledger.counts.time_events[ODOM_GAP] += 1
        self._ledger.warn(
            ODOM_GAP,
            f"odometry silent for {(stamp - prev_stamp) / 1e9:.3f} s (> max_odom_gap_sec) "
            f"between {prev_stamp} and {stamp}: weak odometry factor across the gap",
        )

    # ================================================ loop closures, priors
    def add_loop_closure(
        self,
        stamp_i_ns: int,
        stamp_j_ns: int,
        z_xyt: Any,
        cov_xyt: Any | None = None,
        *,
        quaternion_xyzw: Any | None = None,
        score: float | None = None,
        source: str = "",
    ) -> Status:
        """Ingest a relative measurement between the states at two stamps.

        Args:
            stamp_i_ns: stamp of state i (either order is taken as given here; the
                wire convention requires i older and is checked by the decoder).
            stamp_j_ns: stamp of state j.
            z_xyt: ``(3,)`` pose of j in the frame of i.
            cov_xyt: ``(3, 3)`` covariance in frame i; None, all-zero or a
                non-positive diagonal means the configured default.
            quaternion_xyzw: ``(4,)`` orientation of the message, checked when given.
            score: the front end's confidence; carried to the decision event only.
            source: what produced the closure; carried to the decision event only.

        Returns:
            Status: accepted, ``queued`` (odometry does not cover the stamps
            yet) or rejected with the reason.
        """
        why = ("", "")
        if quaternion_xyzw is not None:
            why = validation.quaternion_problem(quaternion_xyzw, self._config)
        with self._lock:
            return self._inputs.add(
                LOOP_CLOSURE, stamp_i_ns, stamp_j_ns, z_xyt, cov_xyt, why, score, source
            )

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
            if why[0]:
                pose_xyt, cov_xyt, why = self._prior_to_map(frame_id, pose_xyt, cov_xyt, why)
        with self._lock:
            status = self._inputs.add(POSE_PRIOR, stamp_ns, stamp_ns, pose_xyt, cov_xyt, why)
        if status.reason == WRONG_FRAME and why[0] == WRONG_FRAME:
            seen = input_frames.prior_mismatch(frame_id, self._config)
            with self._lock:
                self._ledger.advise(
                    "pose_prior:map_frame",
                    POSE_PRIOR,
                    lambda n: input_frames.prior_advice(seen, n, WRONG_FRAME),
                )
        return status

    def _prior_to_map(
        self, frame_id: Any, pose_xyt: Any, cov_xyt: Any, why: tuple[str, str]
    ) -> tuple[Any, Any, tuple[str, str]]:
        """A prior not in ``map_frame``: moved by its ``prior_frames`` entry, else refused.

        The refusal names the parameters that would take it (``prior_frames``).
        """
        cfg = self._config
        t_map = None
        if isinstance(frame_id, str):
            t_map = prior_frames.lookup(frame_id, cfg.prior_frames, cfg.map_frame)
        if t_map is None:
            name = str(frame_id).strip()
            hint = (
                f"; publish priors in '{cfg.map_frame}' (map_frame) or give the static pose of "
                f"that frame in prior_frames, e.g. prior_frames: ['{name} X Y YAW']"
            )
            return pose_xyt, cov_xyt, (why[0], why[1] + hint)
        pose, _ = as_pose(pose_xyt)
        if pose is None:
            return pose_xyt, cov_xyt, ("", "")  # the usual pose checks reject it
        cov = None if cov_xyt is None else np.asarray(cov_xyt, dtype=np.float64)
        if cov is not None and cov.shape != (3, 3):
            return pose, cov_xyt, ("", "")  # rejected by the covariance check
        moved, moved_cov = prior_frames.to_map(pose, cov, t_map)
        return moved, moved_cov, ("", "")

    # ================================================== unreadable messages
    def refuse(self, kind: str, reason: str, detail: str) -> Status:
        """Count and log (throttled) an input its transport could not read into values.

        For a message ``msg_adapters`` refused (``msg_adapters.Refused``): it is
        received and rejected by ``reason`` like any input, and its Status has
        ``decoded=False`` (no stamps to echo it by).

        Args:
            kind: ``odometry``, ``loop_closure`` or ``pose_prior``.
            reason: the rejection reason.
            detail: what was wrong, for the log.
        """
        with self._lock:
            self._ledger.counts.received[kind] += 1
            status = self._ledger.reject(kind, reason, detail)
            if kind == LOOP_CLOSURE and reason == MALFORMED_ID:
                self._ledger.advise(
                    "loop_closure:ids",
                    kind,
                    lambda n: input_frames.closure_id_advice(detail, n, reason),
                )
        return dataclasses.replace(status, decoded=False)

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
            self._inputs.advance_time(now_ns)
            return self._inputs.expire()

    @property
    def frame_advice(self) -> list[tuple[str, str]]:
        """``(kind, error)`` logged once each for inputs that never matched their frames."""
        with self._lock:
            return list(self._ledger.advice)

    def pop_loop_events(self) -> list[LoopEvent]:
        """Decisions on loop closures and priors since the last call (for the echo topics)."""
        with self._lock:
            return self._ledger.pop_events()

    # ========================================================== optimization
    def _get_solver(self) -> PoseGraphSolver:
        if self._solver is None:
            self._solver = build_solver(self._config)
        return self._solver

    def optimize(
        self, skip_if_settled: bool = False, online: bool | None = None
    ) -> SolveResult | None:
        """Solve now if anything changed; apply the result when it is sound.

        Takes a snapshot under the lock, solves outside it (ingestion goes on),
        then applies: poses of the snapshot get the optimized values, poses
        added meanwhile are placed by composing their odometry onto their
        optimized predecessor. A failed, non-finite or chi2-raising result
        keeps the previous estimate. With ``skip_if_settled`` (the timer's
        solves), a graph that only grew along the chain since a converged solve
        is not re-solved (:attr:`settled`: its estimate is already the optimum);
        ``skipped_solves`` counts those. Returns None when nothing changed, the
        solve was skipped or one is already running, else the SolveResult.

        ``online``: an online tick of the incremental solver (``solver_mode``)
        instead of a batch solve to the optimum; by default the timer's solves
        (``skip_if_settled``) are online and any other call (``~/optimize``, a
        replay's final solve) is exact; the session passes True for the solves
        a loop closure asks for.
        """
        if not self._solve_lock.acquire(blocking=False):
            return None
        try:
            with self._lock:
                if online is None:
                    online = skip_if_settled
                # An exact request after online ticks solves even if nothing changed:
                # their estimate is within the tick tolerance, not the optimum.
                stale = not online and not self._estimate_exact
                if not (self.changed or stale) or not self._graph.num_poses:
                    return None
                if skip_if_settled and self.settled:
                    self._solved_rev = self._structure_rev
                    self._skipped_solves += 1
                    return None
                snapshot = self._graph.copy()
                generation, revision = self._generation, self._structure_rev
                non_extension_rev = self._non_extension_rev
                tail = self._trajectory.chain.tail_index
                self._solved_rev = revision
                self._inputs.loop_since_solve = False
                solver = self._get_solver()
                if self._solver_stale:
                    # A reset, load or clock jump: the incremental state restarts from
                    # the graph (here, under the solve lock, not while a solve runs).
                    solver.invalidate()
                    self._solver_stale = False
            result, problem, time_s = run_solver(solver, snapshot, exact=not online)
            tail_cov = None
            if not problem and self._config.compute_pose_covariance:
                tail_cov = tail_marginal(solver, snapshot, result, tail)
            with self._lock:
                if generation == self._generation:
                    self._apply_result(snapshot, result, problem, time_s)
                    if not problem:
                        self._estimate_exact = result.linear_solver != "incremental"
                    if not problem and result.reason in _CONVERGED_REASONS:
                        # Settled unless something other than chain growth came in meanwhile.
                        self._settled_rev = non_extension_rev
                    # Keyframes added during the solve keep their propagated covariance.
                    if tail_cov is not None:
                        self._trajectory.adopt_tail_marginal(tail, tail_cov)
                    if not problem and self._mode == maps.LOCALIZATION:
                        self._prune_window()
            return result
        finally:
            self._solve_lock.release()

    def _apply_result(
        self, snapshot: PoseGraph, result: SolveResult | None, problem: str, time_s: float
    ) -> None:
        """Install a sound result and place the poses added during the solve (``time_s``: wall)."""
        self._solve_count += 1
        n = snapshot.num_poses
        if problem:
            self._solve_failures += 1
            self._ledger.warn(
                "solve", f"solve not applied, keeping the previous estimate: {problem}"
            )
        else:
            self._trajectory.install_estimate(n, result.poses_xyt)
            self._version += 1
        self._last_solve = solve_record(result, problem, n, snapshot.num_factors, time_s)

    # ============================================================ autosave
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
            self._ledger.warn("autosave", f"autosave to {cfg.save_path} failed: {exc}")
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
                self._ledger.counts.time_events[CLOCK_JUMP_IGNORED] += 1
                self._ledger.warn("clock_jump", f"clock jumped back {jump:.3f} s; ignored")
                return False
            self._ledger.counts.time_events[CLOCK_JUMP_RESET] += 1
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
        self._solver_stale = True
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
            return self._trajectory.path()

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
            return self._trajectory.latest_pose()

    def map_to_odom(self) -> FloatArray:
        """``(3,)`` T_map_odom = X_map(newest keyframe) * X_odom(newest keyframe)^-1."""
        with self._lock:
            return self._trajectory.map_to_odom()

    def estimate(self, loop_edges: bool = False) -> Estimate:
        """Path, latest pose, map->odom (and loop edges) of one state, under one lock.

        Args:
            loop_edges: also take the loop edges (markers); they cost a pass over the factors.
        """
        with self._lock:
            trajectory = self._trajectory
            latest = trajectory.latest_pose()
            stamps_ns, poses_xyt = trajectory.path(latest)
            if latest is not None:
                latest = (latest[0], frozen(latest[1]), frozen(latest[2]))
            return Estimate(
                version=self._version,
                path_stamps_ns=frozen(stamps_ns),
                path_xyt=frozen(poses_xyt),
                latest=latest,
                map_to_odom_xyt=frozen(trajectory.map_to_odom()),
                loop_edges=trajectory.loop_edges(self._inputs.rejected_log) if loop_edges else None,
            )

    def loop_edges(self) -> LoopEdges:
        """Accepted loop factors and recent rejected closures, as arrays for markers."""
        with self._lock:
            return self._trajectory.loop_edges(self._inputs.rejected_log)

    def diagnostics(self) -> dict[str, Any]:
        """Counts and the last solve, JSON-ready (the node flattens it to key/values)."""
        with self._lock:
            trajectory = self._trajectory
            graph = trajectory.graph
            kinds = np.bincount(graph.factor_kind, minlength=3) if graph.num_factors else [0, 0, 0]
            last = self._last_solve
            counters = self._ledger.counts.to_dict()
            return {
                "poses": graph.num_poses,
                "factors": graph.num_factors,
                "odometry_factors": int(kinds[FactorKind.ODOMETRY]),
                "loop_factors": int(kinds[FactorKind.LOOP]),
                "prior_factors": int(kinds[FactorKind.PRIOR]),
                "keyframes": len(trajectory.chain),
                "odom_buffer": len(trajectory.buffer),
                "odom_buffer_capacity": trajectory.buffer.max_count,
                "loop_queue": len(self._inputs.queue),
                "loop_queue_capacity": self._config.loop_queue_size,
                "latest_stamp_ns": trajectory.latest_stamp_ns or 0,
                "solves": self._solve_count,
                "skipped_solves": self._skipped_solves,
                "solve_failures": self._solve_failures,
                "solver_fallbacks": self._retired_fallbacks
                + (0 if self._solver is None else self._solver.fallbacks),
                "resets": self._resets,
                "changed": self.changed,
                "last_solve": None if last is None else dataclasses.asdict(last),
                "received": counters["received"],
                "accepted": counters["accepted"],
                "rejected": counters["rejected"],
                "rejected_total": self._ledger.counts.rejected_total,
                "mode": self._mode,
                "map_poses": len(trajectory.map),
                "adjusted": counters["adjusted"],
                "time_events": counters["time_events"],
            }

    # =========================================================== persistence
    def save(self, path: str | Path) -> None:
        """Write ``path`` (.g2o) and ``path.json`` atomically (see ``persistence``)."""
        with self._lock:
            graph = self._graph.copy()
            state = self._state_dict()
        persistence.write_save(path, graph, state)

    def _state_dict(self) -> dict[str, Any]:
        return persistence.state_to_dict(
            **self._trajectory.state_fields(),
            pending=self._inputs.queue.items(),
            seen=self._inputs.seen,
            counters=self._ledger.counts.to_dict(),
            config=self._config,
        )

    def load(
        self,
        path: str | Path,
        mode: str = maps.LOAD_REPLACE,
        initial_pose: Any | None = None,
        initial_cov: Any | None = None,
    ) -> int:
        """Load a save: replace the state by it, or append it as a map.

        ``replace`` before any odometry and without an initial pose resumes the
        save (its chain, odometry and queue; later odometry continues the
        chain), as ``load_path`` does. Otherwise it drops the current state and
        takes the save as a map, with the robot's newest odometry message made
        the first keyframe at ``initial_pose`` (without one: where the current
        estimate puts it, so map->odom is kept); before any odometry, the next
        message becomes that keyframe.
        ``append`` adds the save's poses and factors as a map next to the
        current graph (its queue, odometry and counters are not taken). Without
        an initial pose the two share the map frame as they are (each keeps its
        own first-pose prior) until closures relate them; with one, the current
        chain is moved so the robot's newest odometry is at ``initial_pose`` and
        gets a prior there instead of its first-keyframe prior. In localization
        the loaded map poses are held fixed.

        Args:
            path: the .g2o path of the save (its ``.json`` sidecar is read).
            mode: ``"replace"`` or ``"append"``.
            initial_pose: ``(3,)`` map pose of the robot's base now, or None.
            initial_cov: ``(3, 3)`` covariance of ``initial_pose`` (map frame);
                None or all-zero: the ``prior_sigma_*`` defaults.

        Returns:
            Poses in the graph afterwards.

        Raises:
            ValueError: an unknown mode or an unusable initial pose/covariance.
            PersistenceError: missing, truncated, corrupted or inconsistent file.
            On either the current state is left unchanged.
        """
        placement = self._check_load_request(mode, initial_pose, initial_cov)
        graph, state = persistence.read_save(path)
        try:
            restored = persistence.restore_state(graph, state, self._config)
        except persistence.RESTORE_ERRORS as exc:
            # Named by its sidecar: the file that holds the inconsistent record.
            raise PersistenceError(
                f"save {persistence.sidecar_path(path)} is inconsistent: "
                f"{type(exc).__name__}: {exc}"
            ) from exc
        with self._lock:
            live = self._trajectory.latest_odometry()
            if mode == maps.LOAD_REPLACE:
                if placement is None and live is not None:
                    # A robot is running: it stays where the current estimate puts it.
                    placement = self._current_placement()
                self._reset_locked()
                self._resets -= 1  # a load is not a reset
            if mode == maps.LOAD_REPLACE and placement is None:
                self._trajectory.restore(graph, restored)
                self._inputs.restore(restored["pending"], restored["seen"])
                self._ledger.counts = Counters.from_dict(restored["counters"])
                if self._mode == maps.LOCALIZATION:
                    self._trajectory.freeze_chain()
            else:
                self._trajectory.append_map(graph, restored["odom_xyt"], restored["travel"])
                if placement is not None:
                    maps.place_live_chain(self._trajectory, *placement)
                if mode == maps.LOAD_REPLACE and live is not None:
                    # The newest message again: the first keyframe, at the placement, now.
                    self._trajectory.ingest(live[0], live[1], None)
            maps.hold_map(self._trajectory, self._mode == maps.LOCALIZATION)
            # A solve in flight would write back poses as they were before: drop its result.
            self._generation += 1
            self._solver_stale = True
            # The loaded estimate is not known to be optimal: solve once.
            self._touch_structure()
            return self._graph.num_poses

    def _current_placement(self) -> tuple[FloatArray, FloatArray]:
        """``(pose, cov)`` of the newest odometry in the current estimate (under the lock)."""
        _, pose, cov = self._trajectory.latest_pose()
        cov, why, _ = cv.check_covariance(cov, self._config.min_covariance_eigenvalue)
        return pose, (cov if not why and cov is not None else self._default_prior_cov())

    def _default_prior_cov(self) -> FloatArray:
        """``(3, 3)`` the ``prior_sigma_*`` covariance (a prior stated without one)."""
        cfg = self._config
        return cv.sigmas_covariance(
            cfg.prior_sigma_xy_m, cfg.prior_sigma_xy_m, cfg.prior_sigma_yaw_rad
        )

    def _check_load_request(
        self, mode: str, initial_pose: Any, initial_cov: Any
    ) -> tuple[FloatArray, FloatArray] | None:
        """``(pose, cov)`` of a valid initial pose, None without one; ValueError when unusable."""
        if mode not in maps.LOAD_MODES:
            raise ValueError(f"load mode {mode!r} is not one of {', '.join(maps.LOAD_MODES)}")
        if initial_pose is None:
            return None
        pose, why = as_pose(initial_pose)
        if pose is None:
            raise ValueError(f"initial pose {initial_pose!r} is unusable ({why})")
        cov, why, _ = cv.check_covariance(initial_cov, self._config.min_covariance_eigenvalue)
        if why:
            raise ValueError(f"initial pose covariance is unusable ({why})")
        return pose, (self._default_prior_cov() if cov is None else cov)

    # ========================================================= localization
    @property
    def mode(self) -> str:
        """``"mapping"`` or ``"localization"``."""
        return self._mode

    def set_mode(self, mode: str) -> str:
        """Switch between mapping and localization; returns what changed.

        Entering localization makes every live keyframe but the newest a map
        pose, and holds all map poses fixed; from then on the live chain is kept
        to ``localization_window_keyframes`` after each solve (``backend_maps``).
        Back in mapping the map poses are released; the graph stays as it is.

        Raises:
            ValueError: an unknown mode (the mode is unchanged).
        """
        if mode not in maps.MODES:
            raise ValueError(f"mode {mode!r} is not one of {', '.join(maps.MODES)}")
        with self._lock:
            if mode == self._mode:
                return f"already in {mode}"
            self._mode = mode
            frozen = self._trajectory.freeze_chain() if mode == maps.LOCALIZATION else 0
            maps.hold_map(self._trajectory, mode == maps.LOCALIZATION)
            self._generation += 1  # a solve in flight had them free: it must not move the map
            self._solver_stale = True
            self._touch_structure()
            held = "fixed" if mode == maps.LOCALIZATION else "free"
            return (
                f"{mode}: {len(self._trajectory.map)} map poses {held} "
                f"({frozen} taken from the live chain)"
            )

    def _prune_window(self) -> None:
        """Keep the live chain to ``localization_window_keyframes`` (under the lock)."""
        dropped, head_stamp = maps.prune_window(
            self._trajectory, self._config.localization_window_keyframes
        )
        if dropped:
            # Inputs wholly before the window can no longer be placed: forget them.
            seen = self._inputs.seen
            for key in [k for k in seen if max(k[1], k[2]) < head_stamp]:
                del seen[key]
            self._touch_structure()

    @classmethod
    def from_file(
        cls,
        path: str | Path,
        config: BackendConfig,
        logger: logging.Logger | None = None,
        solver: PoseGraphSolver | None = None,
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

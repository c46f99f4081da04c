"""Solving for the back end: the solver it builds, result checks and the solve record.

Plain functions on the state they are given; :class:`~posegraph_ros.backend.Backend`
keeps the locking and decides when to solve.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from posegraph_ros.backend.config import BackendConfig
from posegraph_ros.core import factors, marginals, se2
from posegraph_ros.core.graph import PoseGraph

if TYPE_CHECKING:  # the solver (and CHOLMOD) loads only when a solve is first needed
    from posegraph_ros.core.solver import SolveResult

FloatArray = NDArray[np.float64]


@runtime_checkable
class PoseGraphSolver(Protocol):
    """What the back end solves with: the batch or the incremental solver, or any of this shape.

    ``core.solver.Solver`` and ``core.incremental.IncrementalSolver`` match it by
    shape (the core does not import the back end); a solver written for the back
    end (a test's fake) may subclass it and inherit the defaults: no online mode,
    no counts, no state to drop.

    Attributes:
        supports_exact: ``solve`` takes ``exact`` (False: one online tick); the
            incremental solver's, read by :func:`run_solver`.
        fallbacks: online ticks that fell back to a batch solve (0 for a batch solver).
        rebuilds: refactorizations of the incremental state (0 for a batch solver).
    """

    supports_exact: bool = False
    fallbacks: int = 0
    rebuilds: int = 0

    def solve(self, graph: PoseGraph, initial_xyt: FloatArray | None = None) -> SolveResult:
        """Optimize ``graph`` from ``initial_xyt`` (``(N, 3)``)."""
        ...

    def invalidate(self) -> None:
        """Drop state kept between solves (a reset, load or clock jump); by default none is kept."""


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


def build_solver(cfg: BackendConfig) -> PoseGraphSolver:
    """The solver of ``cfg.solver_mode``, with the options of ``cfg``.

    ``incremental``: a ``posegraph_ros.core.incremental.IncrementalSolver`` (its
    exact solves are the batch solver with these options); ``batch``: a
    ``posegraph_ros.core.solver.Solver``.
    """
    # Imported here: the solver (and CHOLMOD) loads only when a solve is first needed.
    from posegraph_ros.core import linear
    from posegraph_ros.core.solver import Solver, SolverOptions

    options = SolverOptions(
        max_iterations=cfg.max_iterations,
        max_time_s=cfg.max_solve_time_sec,
        rel_chi2_tol=cfg.solver_rel_chi2_tol,
        step_tol=cfg.solver_step_tol,
        robust_kernel=cfg.robust_kernel,
        robust_scale=cfg.robust_scale,
    )
    solver: PoseGraphSolver
    if cfg.solver_mode == "incremental":
        from posegraph_ros.core.incremental import IncrementalSolver

        solver = IncrementalSolver(options)
    else:
        solver = Solver(options)
    # One BLAS thread (unless OPENBLAS_NUM_THREADS / OMP_NUM_THREADS say otherwise): the
    # batch path sets it when it first factorizes, but online ticks never do; small
    # products then wait on spinning OpenBLAS workers (a 135-row front's covariance with
    # np.dot: 0.45 ms with one thread, 13-56 ms with two on 2 loaded cores). Here, after
    # the solver's libraries are loaded.
    linear.limit_blas_threads()
    return solver


def load_gating_if_on(config: BackendConfig) -> None:
    """Import ``gating`` (and scipy.stats, ~0.5 s) up front when the gate is on.

    Otherwise the first gated closure would pay for the import under the lock.
    """
    if config.loop_chi2_gate > 0.0:
        from posegraph_ros.core import gating  # noqa: F401


def result_problem(result: SolveResult | None, num_poses: int) -> str:
    """Why a SolveResult must not replace the estimate ("" when it is sound).

    Raises:
        AttributeError, TypeError, ValueError: ``result`` is not shaped like a
            SolveResult (:func:`run_solver` turns that into a problem).
    """
    if result is None:
        return "solver returned nothing"
    if not result.success:
        return f"solver failed ({result.reason})"
    poses = np.asarray(result.poses_xyt, dtype=np.float64)
    if poses.shape != (num_poses, 3):
        return f"solver returned poses of shape {poses.shape}, expected ({num_poses}, 3)"
    if not factors.all_finite(poses):
        return "solver returned non-finite poses"
    initial, final = float(result.initial_chi2), float(result.final_chi2)
    if not math.isfinite(final):
        return "solver returned a non-finite chi2"
    if math.isfinite(initial) and final > initial + 1e-9 * max(1.0, abs(initial)):
        return f"chi2 rose from {initial:.6g} to {final:.6g}"
    return ""


def run_solver(
    solver: PoseGraphSolver, snapshot: PoseGraph, exact: bool = True
) -> tuple[SolveResult | None, str, float]:
    """Solve a snapshot from its own estimate.

    ``exact=False`` asks a solver that has an online mode
    (:attr:`PoseGraphSolver.supports_exact`: the incremental one) for one online
    tick; other solvers are not asked.

    Returns:
        ``(result, problem, time_s)``: problem is "" when the result is usable
        (:func:`result_problem`); result is None when the solver raised or
        returned something not shaped like a SolveResult; time_s is the wall
        time of the call (s).
    """
    started = time.perf_counter()
    try:
        if solver.supports_exact:
            result = solver.solve(  # type: ignore[call-arg]
                snapshot, initial_xyt=snapshot.poses_xyt.copy(), exact=exact
            )
        else:
            result = solver.solve(snapshot, initial_xyt=snapshot.poses_xyt.copy())
    except Exception as exc:  # a solver fault must not stop ingestion
        time_s = time.perf_counter() - started
        return None, f"solver raised {type(exc).__name__}: {exc}", time_s
    time_s = time.perf_counter() - started
    try:
        return result, result_problem(result, snapshot.num_poses), time_s
    except (AttributeError, TypeError, ValueError) as exc:
        return None, f"solver returned an unusable result ({type(exc).__name__}: {exc})", time_s


def tail_marginal(
    solver: PoseGraphSolver, snapshot: PoseGraph, result: SolveResult, tail: int
) -> FloatArray | None:
    """``(3, 3)`` marginal of the newest keyframe at the solve's result, or None.

    The solver's own (its pattern, symbolic analysis and final evaluation:
    2.5x cheaper at 10,000 poses); :mod:`marginals` for a solver without it.
    """
    if hasattr(solver, "pose_marginal"):
        return solver.pose_marginal(tail)
    return marginals.pose_marginal(
        snapshot, np.asarray(result.poses_xyt), tail, result.loop_weights
    )


def solve_record(
    result: SolveResult | None,
    problem: str,
    num_poses: int,
    num_factors: int,
    solve_time_s: float,
) -> SolveRecord:
    """The :class:`SolveRecord` of one attempt (``problem`` "" when it was applied).

    ``result`` None (the solver raised or gave no usable result): no iterations,
    chi2 unknown, the wall time of the call.
    """
    if result is None:
        return SolveRecord(
            False, problem, 0, math.nan, math.nan, solve_time_s, num_poses, num_factors
        )
    return SolveRecord(
        applied=not problem,
        reason=problem or str(result.reason),
        iterations=int(result.iterations or 0),
        initial_chi2=float(result.initial_chi2),
        final_chi2=float(result.final_chi2),
        time_s=float(result.timers.total_s or solve_time_s),
        num_poses=num_poses,
        num_factors=num_factors,
    )


def place_new_poses(
    chain_indices: NDArray[np.int64], poses_xyt: FloatArray, odom_xyt: FloatArray, n_solved: int
) -> None:
    """Place poses with index >= n_solved by odometry from their nearest older solved pose.

    Args:
        chain_indices: ``(K,)`` graph index of each keyframe, in stamp order.
        poses_xyt: ``(N, 3)`` map poses, updated in place.
        odom_xyt: ``(>= N, 3)`` odom pose of each graph pose.
        n_solved: poses the solve covered.
    """
    is_new = chain_indices >= n_solved
    positions = np.arange(len(chain_indices))
    anchor_pos = np.maximum.accumulate(np.where(is_new, -1, positions))
    sel = is_new & (anchor_pos >= 0)
    anchors = chain_indices[anchor_pos[sel]]
    targets = chain_indices[sel]
    rel = se2.between(odom_xyt[anchors], odom_xyt[targets])
    poses_xyt[targets] = se2.compose(poses_xyt[anchors], rel)

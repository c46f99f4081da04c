"""Solving for the back end: the solver it builds, result checks and the solve record.

Plain functions on the state they are given; :class:`~posegraph_ros.backend.Backend`
keeps the locking and decides when to solve.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from posegraph_ros import marginals, se2
from posegraph_ros.config import Config
from posegraph_ros.graph import PoseGraph

FloatArray = NDArray[np.float64]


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


def build_solver(cfg: Config) -> Any:
    """A ``posegraph_ros.solver.Solver`` with the options of ``cfg``."""
    # Imported here: the solver (and CHOLMOD) loads only when a solve is first needed.
    from posegraph_ros.solver import Solver, SolverOptions

    return Solver(
        SolverOptions(
            max_iterations=cfg.max_iterations,
            max_time_s=cfg.max_solve_time_sec,
            rel_chi2_tol=cfg.solver_rel_chi2_tol,
            step_tol=cfg.solver_step_tol,
            robust_kernel=cfg.robust_kernel,
            robust_scale=cfg.robust_scale,
        )
    )


def load_gating_if_on(config: Config) -> None:
    """Import ``gating`` (and scipy.stats, ~0.5 s) up front when the gate is on.

    Otherwise the first gated closure would pay for the import under the lock.
    """
    if config.loop_chi2_gate > 0.0:
        from posegraph_ros import gating  # noqa: F401


def result_problem(result: Any, num_poses: int) -> str:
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


def run_solver(solver: Any, snapshot: PoseGraph) -> tuple[Any | None, str, float]:
    """Solve a snapshot from its own estimate.

    Returns:
        ``(result, problem, time_s)``: problem is "" when the result is usable
        (:func:`result_problem`); time_s is the wall time of the call (s).
    """
    started = time.perf_counter()
    try:
        result = solver.solve(snapshot, initial_xyt=snapshot.poses_xyt.copy())
    except Exception as exc:  # a solver fault must not stop ingestion
        time_s = time.perf_counter() - started
        return None, f"solver raised {type(exc).__name__}: {exc}", time_s
    time_s = time.perf_counter() - started
    return result, result_problem(result, snapshot.num_poses), time_s


def tail_marginal(solver: Any, snapshot: PoseGraph, result: Any, tail: int) -> FloatArray | None:
    """``(3, 3)`` marginal of the newest keyframe at the solve's result, or None.

    The solver's own (its pattern, symbolic analysis and final evaluation:
    2.5x cheaper at 10,000 poses); :mod:`marginals` for a solver without it.
    """
    from_solver = getattr(solver, "pose_marginal", None)
    if from_solver is not None:
        return from_solver(tail)
    return marginals.pose_marginal(
        snapshot, np.asarray(result.poses_xyt), tail, getattr(result, "loop_weights", None)
    )


def solve_record(
    result: Any, problem: str, num_poses: int, num_factors: int, solve_time_s: float
) -> SolveRecord:
    """The :class:`SolveRecord` of one attempt (``problem`` "" when it was applied)."""
    return SolveRecord(
        applied=not problem,
        reason=problem or str(getattr(result, "reason", "")),
        iterations=int(getattr(result, "iterations", 0) or 0),
        initial_chi2=float(getattr(result, "initial_chi2", math.nan)),
        final_chi2=float(getattr(result, "final_chi2", math.nan)),
        time_s=float(getattr(result, "time_s", solve_time_s) or solve_time_s),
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

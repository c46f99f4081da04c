"""The public sparse pose-graph solver: Gauss-Newton with a Levenberg-Marquardt safeguard.

:class:`Solver` keeps the structure of the last graph it solved (pattern,
scatter map, symbolic factorization) and reuses it while the graph's structure
is unchanged. The work is done in three modules, split the way jaxls splits
it: :mod:`posegraph_ros.core.factors` (residuals, edge Jacobians, per-factor
blocks), :mod:`posegraph_ros.core.sparsity` (pattern, scatter map, symbolic
analysis) and :mod:`posegraph_ros.core.gauss_newton` (the iteration loop,
damping, stop rules and the typed :class:`SolveResult`). This module re-exports
the names callers use.
"""

from __future__ import annotations

import logging
import math
import time

import numpy as np
from numpy.typing import NDArray

from posegraph_ros.core import linear
from posegraph_ros.core.factors import (
    ROBUST_KERNELS,
    Linearization,
    all_finite,
    chi2,
    factor_chi2,
    measurements_of,
    robust_weights,
)
from posegraph_ros.core.gauss_newton import (
    LINEAR_SOLVERS,
    GaussNewton,
    SolveResult,
    SolverOptions,
    SolveTimers,
    Timers,
)
from posegraph_ros.core.graph import PoseGraph
from posegraph_ros.core.sparsity import (
    DisconnectedGraphError,
    SolverError,
    Structure,
    anchor_mask,
    assemble_both,
    build_structure,
    check_connected,
)

__all__ = [
    "LINEAR_SOLVERS",
    "ROBUST_KERNELS",
    "DisconnectedGraphError",
    "SolveResult",
    "SolveTimers",
    "Solver",
    "SolverError",
    "SolverOptions",
    "anchor_mask",
    "check_connected",
    "chi2",
    "factor_chi2",
    "robust_weights",
]

_LOG = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]


class Solver:
    """Sparse Gauss-Newton / Levenberg-Marquardt with a cached structure.

    One instance keeps the last structure (pattern, scatter map, symbolic
    factorization) and reuses it while the graph's structure is unchanged.
    It has the shape of the back end's ``PoseGraphSolver`` (the core does not
    import the back end): no online mode, nothing to fall back from or rebuild.
    """

    supports_exact = False  # solve() takes no ``exact``: every solve is a batch solve
    fallbacks = 0
    rebuilds = 0

    def __init__(self, options: SolverOptions | None = None) -> None:
        self.options = options if options is not None else SolverOptions()
        self._structure: Structure | None = None
        self._warned_anchor = False
        # The linearization at the returned poses of the last solve (for
        # pose_marginal); None before a solve or after one that returned early.
        self._final_linearization: Linearization | None = None
        # True while the back end holds an undamped factorization from a
        # converged solve (reusable by pose_marginal).
        self._converged_undamped_factor = False

    def _structure_for(self, graph: PoseGraph, timers: Timers) -> Structure:
        """The cached structure if ``graph`` still has it, else a new one (timed as setup)."""
        kind = self.options.linear_solver
        if kind == "auto":
            kind = linear.available_backends()[0]
        if self._structure is None or not self._structure.matches(graph, kind):
            start = time.perf_counter()
            self._structure = None  # never keep a stale one if building fails
            self._structure = build_structure(graph, kind)
            timers.setup += time.perf_counter() - start
        st = self._structure
        if st.anchored_pose0 and not self._warned_anchor:
            _LOG.warning("graph has no prior and no fixed pose: holding pose 0 constant")
            self._warned_anchor = True
        return st

    def invalidate(self) -> None:
        """Nothing to drop: the cached structure is checked against each graph it solves."""

    def pose_marginal(self, index: int, relinearize: bool = False) -> FloatArray | None:
        """``(3, 3)`` marginal covariance of pose ``index`` at the last solve's result.

        The Laplace approximation: the pose's block of ``H^-1``, ``H`` the
        undamped Gauss-Newton information (robust weights included),
        conditioned on the held poses, from the solve's own pattern and
        symbolic analysis. After a converged solve whose last factorization
        was undamped, that factorization is used as it is: ``H`` at the
        iterate before the final, converged step (as iSAM2's marginals use
        its linearization point), three triangular solves in all. Otherwise,
        or with ``relinearize``, ``H`` is rebuilt at the returned poses from
        the final evaluation and factorized: then it equals
        :func:`posegraph_ros.core.marginals.pose_marginal` there.

        Args:
            index: pose index in the solved graph.
            relinearize: always factorize ``H`` at the returned poses.

        Returns:
            The covariance (symmetric positive definite), or None when the
            pose is held, out of range, the last solve returned early or
            ``H`` is not positive definite there.
        """
        st, lin = self._structure, self._final_linearization
        if st is None or lin is None or st.backend is None:
            return None
        if not 0 <= index < st.block_of_pose.shape[0] - 1 or st.block_of_pose[index] < 0:
            return None
        if relinearize or not self._converged_undamped_factor:
            lin.ensure_blocks()
            st.backend.set_values(assemble_both(st, lin)[0])
            self._converged_undamped_factor = False
            try:
                st.backend.factorize()
            except linear.NotPositiveDefiniteError:
                return None
            self._converged_undamped_factor = True  # at the result itself now
        first = 3 * int(st.block_of_pose[index])
        units = np.zeros((st.n, 3))
        units[first : first + 3] = np.eye(3)
        columns = st.backend.solve_columns(units)[first : first + 3]
        block = 0.5 * (columns + columns.T)
        if not all_finite(block) or np.linalg.eigvalsh(block).min() <= 0.0:
            return None
        return block

    def solve(self, graph: PoseGraph, initial_xyt: FloatArray | None = None) -> SolveResult:
        """Optimize the graph's poses; the graph is not modified.

        Args:
            graph: the pose graph.
            initial_xyt: ``(N, 3)`` starting poses; the graph's current ones
                when omitted. Fixed poses keep these values.

        Returns:
            The result record.

        Raises:
            DisconnectedGraphError: some poses are not linked to an anchor.
            ValueError: ``initial_xyt`` has the wrong shape.
        """
        t_start = time.perf_counter()
        timers = Timers()
        self._final_linearization = None
        self._converged_undamped_factor = False
        n_poses = graph.num_poses
        initial = graph.poses_xyt if initial_xyt is None else initial_xyt
        initial = np.asarray(initial, dtype=np.float64)
        if initial.shape != (n_poses, 3):
            raise ValueError(f"initial_xyt must have shape ({n_poses}, 3), got {initial.shape}")
        if graph.num_factors == 0:
            return SolveResult(initial.copy(), 0, 0.0, 0.0, "no_factors", True)
        start = time.perf_counter()
        # The measurement columns first: they read every measurement and the
        # six information entries the solver uses (a cold pass over the
        # graph's arrays); the finiteness test then runs on them, contiguous
        # and warm, instead of on the graph's arrays a second time.
        with np.errstate(invalid="ignore"):  # cos/sin of inf: caught just below
            meas = measurements_of(graph)
        timers.linearize += time.perf_counter() - start
        if not (all_finite(initial) and meas.all_finite()):
            return SolveResult(
                initial.copy(),
                0,
                float("nan"),
                float("nan"),
                "error: non-finite poses or factors",
                False,
                timers=SolveTimers(total_s=time.perf_counter() - t_start),
            )
        st = self._structure_for(graph, timers)
        poses_ext = np.empty((n_poses + 1, 3))  # the poses, then the world row
        poses_ext[:n_poses] = initial
        poses_ext[n_poses] = 0.0
        budget = self.options.max_time_s
        deadline = t_start + budget if budget > 0.0 else math.inf
        outcome = GaussNewton(self.options).run(st, meas, poses_ext, timers, t_start, deadline)
        self._final_linearization = outcome.final
        self._converged_undamped_factor = outcome.converged_undamped_factor
        return outcome.result

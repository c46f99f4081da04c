"""Incremental online solver: a Bayes tree updated where the graph changed (iSAM2-style).

Method (:mod:`posegraph_ros.core.bayes_tree` holds the linear algebra):

* Every pose has a linearization point ``ref`` and a delta ``d`` from it
  (the estimate is ``ref + d``); every factor is linearized at the ``ref`` of
  its poses and kept in the tree as its ``J^T W J`` and ``J^T W e`` blocks.
* A tick adds its new poses (``ref`` = their starting values) and factors
  and, in the same tree update (iSAM2's order), **relinearizes** what the
  last tick left stale: the poses of factors whose frozen quadratic model is
  off from their true chi2 (their signed sum over ``model_tol`` of the
  cost, each over 0.3 of that); poses whose delta exceeds
  ``relinearize_threshold`` only every ``relinearize_skip``-th tick (never by
  default). Their ``ref`` moves to the estimate and their factors are
  linearized anew. With a robust kernel: poses whose delta exceeds
  ``robust_relinearize_threshold`` and the ends of loop factors whose weight
  changed by more than ``weight_change``.
* The tree re-eliminates only the cliques of the variables of new and
  relinearized factors and their ancestors, ordered anew (AMD, the newest
  pose's variables last: in the root); the subtrees below keep their cached Schur
  complements. Back-substitution enters an old subtree only where its
  separator moved by more than ``wildfire`` ("wildfire" updates). A tick's
  later rounds add nothing, so they refactor the same cliques in place
  (``refactor_rounds``): no new ordering, a third of an update's time on M3500.
* **When a tick is done.** The step ``x`` minimizes the tree's model
  ``q`` (the sum of the factors' frozen models), so ``q(x) <= q(x*)`` at the
  tick's optimum ``x*`` and the gap is
  ``f(x) - f(x*) <= S(x) - S(x*)`` with ``S = f - q`` (``f`` the true
  chi2). ``S(x)`` is the signed sum of the model errors, known after each
  step; ``S(x*)`` is not, but ``x*`` lies about as far from the
  linearization points as ``x`` (the errors are smooth, cubic in the
  distance), so ``|S(x*)| ~ |S(x)|`` and the gap is within about
  ``2 |S(x)|``. Another round (relinearize, update, solve) runs only when
  ``|S(x)|`` exceeds ``model_accept_tol`` (2.5e-4) of the cost: about 0.05 %,
  half the 0.1 % the tests allow (measured worst 0.028 % with every tick
  of the four datasets checked). What is still stale joins the next tick's
  update. The signed sum, not the sum of absolute errors (ten times and more
  larger on M3500 at convergence, and that was relinearized round after
  round to no gain in cost): the errors of a rotated chain cancel. After a
  step that lowered the cost by more than ``far_decrease`` the assumption is
  weakest (a large move, the step of a still-linearized region), so then
  the moved poses get a round when the absolute error exceeds
  ``far_model_tol``. With a robust kernel a round runs while anything is
  stale (the weights change the model beyond this test).
* A step that raises the cost: when the models (relinearized where they
  were off) hold at the rejected point to ``model_accept_tol`` of the last
  point's cost, the rejected point is within the tolerance and the last
  point is lower: the tick stops there. Else the step is redone with more
  relinearized (``max_retries``), then shortened. A tick still moving after
  ``max_tick_iterations`` rounds (a long loop closed) is finished by the
  batch solver.
* The cost after a step and the model errors are kept per factor and
  recomputed only for factors on poses that moved
  (:mod:`posegraph_ros.core.incremental_costs`).
* A **rebuild** (every factor linearized at the estimate, one AMD ordering of
  the whole graph; nested dissection from ``top_ordering.ND_MIN_VARS``
  variables) happens at the first tick, when the structure changed other than
  by appending (reset, load, removed factors, new fixed poses), when the
  estimate handed in is not the one returned, once the updates since the last
  rebuild cost ``reorder_factor`` rebuilds (a fresh ordering pays: the tops
  CAMD orders one at a time degrade; at the latest after ``max_new_poses`` new
  poses) or when a tick's re-eliminated top would hold more than
  ``max_touched_poses`` poses (then a fresh ordering is cheaper). The first
  ones build a new tree; the reorderings (the rule's and the new-poses limit)
  are made on the kept state (:meth:`IncrementalSolver._reorder`: the same
  linearization and ordering, without building the state anew).
* Safety: a non-positive-definite front, a non-finite value or a step that
  raises the cost falls back to the batch :class:`~posegraph_ros.core.solver.Solver`
  on the whole graph (a warning and ``fallbacks`` counted); the state is
  rebuilt at the next tick. ``exact`` solves (``optimize()``, the final solve
  of a replay) are the batch solve.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from posegraph_ros.core import (
    factors,
    incremental_costs,
    incremental_kernels,
    linear,
    sparsity,
)
from posegraph_ros.core import solver as batch
from posegraph_ros.core import tree_symbolic as sym
from posegraph_ros.core.bayes_tree import BayesTree, NotPositiveDefiniteFrontError, warm_up
from posegraph_ros.core.graph import FactorKind, PoseGraph
from posegraph_ros.core.graph import warm_up as graph_warm_up
from posegraph_ros.core.growable import grow
from posegraph_ros.core.incremental_blocks import measurement_columns, subset_chi2
from posegraph_ros.core.incremental_costs import (
    LISTED_MAX_FRACTION,
    FactorCosts,
    ModelErrors,
    TreeLinks,
)

_LOG = logging.getLogger(__name__)
# No robust weights: every factor's is 1 (incremental_kernels.linearize_into).
_NO_WEIGHTS = np.zeros(0)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass(frozen=True)
class IncrementalOptions:
    """Limits and thresholds of the incremental solver.

    Attributes:
        relinearize_threshold: poses whose delta from their linearization
            point exceeds this (m and rad, per component; iSAM2's default is
            0.1) are relinearized after a large decrease (``far_decrease``),
            ten times tighter on a retried step, and at the start of every
            ``relinearize_skip``-th tick.
        relinearize_skip: the period (ticks) of the relinearization of the
            poses that moved past ``relinearize_threshold`` at a tick's start
            (iSAM2's ``relinearizeSkip``, 10 there); 0, the default: never at
            the start, the model test alone picks what went nonlinear. The
            moved poses were mostly the last tick's new ones, and their paths
            made the top a third larger: the 100,000-pose stream's last-10 %
            median tick 32.4 -> 26.2 ms, sim10k's 7.1 -> 6.4 ms (every 10th
            tick: 7.5 ms), the ticks' gaps as before (worst sampled 0.035 %).
        model_tol: without a robust kernel, the factors' frozen quadratic
            models may be off from their true chi2 by this fraction of the
            cost in sum (absolute errors); beyond it their poses are
            relinearized at the next update (fluid relinearization by what
            went nonlinear, not by how far a pose moved: a translation keeps
            the model exact).
        model_accept_tol: a tick takes another round only while the signed
            sum of the model errors exceeds this fraction of the cost (the
            gap is within about twice it; module docstring). On the four
            datasets' streams: 2.57 / 1.73 / 1.73 / 1.57 tree updates per tick
            with ``model_tol`` as the test on absolute errors, 1.71 / 1.17 /
            1.44 / 1.30 with this.
        far_model_tol: after a far step (``far_decrease``), the moved poses
            take a round only when the absolute model errors exceed this
            fraction of the cost (a round after every far step took 1.89
            updates per tick on the M3500 stream, 1e-3 1.67, 3e-3 1.46 but
            left a tick 0.053 % above its optimum).
        robust_relinearize_threshold: the same with a robust kernel (its
            weights make a stale linearization go wrong sooner: on a
            simulation with 10 % false closures under DCS, 0.03 and 0.01 left
            a tick 0.5 % above its optimum, 0.005 none).
        weight_change: a loop factor's poses are relinearized once its robust
            weight changed by more than this (absolute, weights are in [0, 1]).
        wildfire: back-substitution enters an old subtree only when a
            separator value moved by more than this (m, rad; iSAM2 uses
            0.001, which left INTEL ticks 0.14 % above their optimum here).
            A retried step back-substitutes everything.
        max_new_poses: rebuild (a fresh ordering of the whole graph) at the
            latest once this many poses were added since the last rebuild
            (``reorder_factor`` mostly rebuilds sooner).
        max_touched_poses: rebuild when a tick changes the factors of more
            than this many poses already in the tree (closures to old poses,
            relinearized poses): their paths to the root make the top.
        max_tick_iterations: cap on the relinearize-update-solve rounds of a
            tick; a tick still moving then is finished by the batch solver.
        far_decrease: after a step that lowered the cost by more than this
            fraction (far from the optimum), the poses that moved more than
            ``relinearize_threshold`` are relinearized too (Gauss-Newton on
            the moving part).
        max_retries: a step that raised the cost is redone this many times,
            each with a ten times tighter relinearization threshold, before
            a shorter step is tried.
        reorder_factor: rebuild (a fresh AMD ordering of the whole graph) once
            the tree updates since the last rebuild cost this many times that
            rebuild, both in the cost model below. The tops that CAMD orders
            one update at a time degrade fast: on the 10,000-pose stream a
            late update eliminated 14 M multiply-adds right after a rebuild and
            50 M ten ticks later, when the rebuild itself took 90 M (46 ms).
            A rebuild that did not pay (the median work of the first
            ``reorder_min_ticks`` ticks after it not below that of the last
            ones before it) doubles the factor until one pays again: where a
            fresh ordering lowers nothing (M3500, whose updates are overhead;
            100,000 poses, where the ticks after a rebuild cost what those
            before it did) it stops rebuilding. Measured against a rebuild
            every 1000 poses (doc/incremental.md): sim10k last 10 % median
            tick 15.5 -> 9.8-10.3 ms, total 5.8-6.1 -> 4.6-5.0 s; M3500 and
            INTEL unchanged (0.64 / 0.16 s).
        refactor_rounds: a round that adds nothing (a tick's later rounds, which
            relinearize) refactors the cliques of the relinearized poses and their
            ancestors in place (:meth:`BayesTree.refactor`) instead of a tree
            update: the structure is the one the tick's first update ordered.
        reorder_min_ticks: ticks on a tree before the rule may rebuild it.
        clique_work, update_work, pose_work: the cost model, in multiply-adds:
            an update costs its dense eliminations' multiply-adds, plus
            ``clique_work`` per clique and ``update_work``; a rebuild that
            plus ``pose_work`` per pose (its set-up). Fitted on the sim10k and
            M3500 streams (4.8 G multiply-adds/s, 4.4 us a clique, 0.32 ms an
            update, 0.66 us a pose); a rebuild tick took 1.0-1.3x the model.
    """

    relinearize_threshold: float = 0.1
    relinearize_skip: int = 0
    model_tol: float = 1e-4
    model_accept_tol: float = 2.5e-4
    far_model_tol: float = 1e-3
    robust_relinearize_threshold: float = 0.005
    weight_change: float = 0.01
    wildfire: float = 1e-4
    max_new_poses: int = 1000
    max_touched_poses: int = 1_000_000
    max_tick_iterations: int = 8
    far_decrease: float = 0.01
    max_retries: int = 2
    refactor_rounds: bool = True
    reorder_factor: float = 3.0
    reorder_min_ticks: int = 5
    clique_work: float = 21_000.0
    update_work: float = 1.5e6
    pose_work: float = 3_200.0


@dataclass
class _State:
    """The tree and everything indexed by it (kept between ticks until a rebuild)."""

    tree: BayesTree
    ref: FloatArray  # (N + 1, 3) linearization points, world row last (zero)
    delta: FloatArray  # (N + 1, 3) estimate minus ref (world row 0)
    var_of: IntArray  # (N + 1,) tree variable of each pose, -1 held (and the world row)
    pose_of_var: IntArray  # (V,) pose of each tree variable
    tree_factor: IntArray  # (M,) tree factor of each graph factor, -1 none
    graph_factor: IntArray  # (T,) graph factor of each tree factor
    lin_weights: FloatArray  # (M,) robust weight each factor was linearized with
    lin_chi2: FloatArray  # (M,) chi2 of each factor at its linearization point
    model: ModelErrors  # per tree factor |chi2 - model|, kept between checks
    key_fi: IntArray  # (M,) structure seen so far (to detect edits)
    key_fj: IntArray
    key_kind: NDArray[np.int8]
    key_fixed: NDArray[np.bool_]
    anchored_pose0: bool
    fixed: NDArray[np.bool_]  # (N,) held poses
    poses_at_rebuild: int
    returned: FloatArray | None = None  # (N, 3) poses of the last result
    # pose_of_var as a slice when it is a run of consecutive poses (always, unless a
    # held pose sits between free ones): a slice's gathers and scatters are copies.
    var_rows: slice | IntArray = field(default_factory=lambda: slice(0, 0))
    # The growable buffers behind the per-pose and per-factor arrays above (views of
    # their first rows; doubling, so a tick's appends copy no whole array).
    buffers: dict[str, np.ndarray] = field(default_factory=dict)
    # The reordering rule's account (IncrementalOptions.reorder_factor), in modelled
    # multiply-adds: the rebuild that made this tree, the updates since.
    fresh: bool = True  # the next update is the rebuild's elimination of everything
    rebuild_work: float = 0.0
    work_since: float = 0.0  # the updates after the rebuild's own
    # Each finished tick's update work: the first ticks and the latest (at least 2n kept).
    tick_work: list[float] = field(default_factory=list)
    reordered: bool = False  # this tree came from the reordering rule
    # The newest pose's variables, with the tick they were found in (a tick's rounds
    # reuse them). Kept here, not on the solver: a reference there kept a dropped
    # tree alive through the next rebuild (at 100,000 poses, 800 MB held twice).
    newest: tuple[int, IntArray] | None = None

    def extend(self, name: str, lo: int, values: np.ndarray) -> None:
        """Set array ``name`` to its first ``lo`` rows then ``values`` (a view of its buffer)."""
        hi = lo + values.shape[0]
        buf = grow(self.buffers.get(name, getattr(self, name)), hi, 64)
        buf[lo:hi] = values
        self.buffers[name] = buf
        setattr(self, name, buf[:hi])


class IncrementalSolver:
    """Online solver with the batch :class:`~posegraph_ros.core.solver.Solver`'s interface.

    ``solve(graph, initial_xyt, exact=False)`` is one online tick;
    ``exact=True`` is a batch solve. ``fallbacks`` counts the ticks that
    fell back to the batch solver, ``rebuilds`` the rebuilt trees.
    """

    supports_exact = True  # solve() takes ``exact`` (the back end's run_solver asks)

    def __init__(
        self,
        options: batch.SolverOptions | None = None,
        incremental: IncrementalOptions | None = None,
    ) -> None:
        self.options = options if options is not None else batch.SolverOptions()
        self.incremental = incremental if incremental is not None else IncrementalOptions()
        self.batch = batch.Solver(self.options)
        self.fallbacks = 0
        self.rebuilds = 0
        self.refactors = 0  # tree updates that refactored in place (IncrementalOptions)
        self.ticks = 0
        self.rebuild_reasons: dict[str, int] = {}
        self.last_top = 0  # cliques re-eliminated in the last tick (all rounds)
        self._state: _State | None = None
        self._marginal_from_batch = False
        self._fi_ext = np.zeros(0, dtype=np.int64)
        # _fi_ext's and the loop mask's buffers (_fi_ext's length: the factors they hold) and
        # the priors among those factors.
        self._fi_buf = np.zeros(0, dtype=np.int64)
        self._loop_buf = np.zeros(0, dtype=np.bool_)
        self._priors = np.zeros(0, dtype=np.int64)
        self._meas: factors.Measurements | None = None
        self._meas_cols = np.zeros((10, 0))  # z2, zr0, zr1, neg_zr0, omega6 rows of _meas
        self._meas_factors = 0
        self._wildfire_now = self.incremental.wildfire
        self._far = False  # the last step lowered the cost by more than far_decrease
        self._costs = FactorCosts(self.options)
        self.updates = 0  # tree updates (lifetime; one per round)
        # The reordering rule's factor now, and the median tick work before its last rebuild.
        self._reorder_factor = self.incremental.reorder_factor
        self._work_before = 0.0
        # At the last model check: summed signed and absolute model errors / cost.
        self.last_model_error = 0.0
        self.last_model_abs = 0.0
        # Why a tick took more than one round or step: "model", "moved", "robust"
        # (another round), "retry" (a step redone), "short" (a shortened step tried).
        self.round_causes: dict[str, int] = {}
        warm_up()  # the compiled kernels' load belongs to start-up, not a tick
        graph_warm_up()  # the back end's snapshot of the graph before each tick
        incremental_costs.warm_up()
        # Called from Python here only (the tree's kernels inline it): its own load
        # took 10 ms of the first tick, a quarter of the MIT stream's solve time.
        _sorted_unique(np.zeros(2, dtype=np.int64))
        # The connectivity check every rebuild makes (the first tick is one).
        sparsity.component_roots(2, np.zeros(1, dtype=np.int64), np.ones(1, dtype=np.int64))

    # ------------------------------------------------------------ public
    def invalidate(self) -> None:
        """Drop the incremental state: the next tick rebuilds it from the graph."""
        self._state = None

    def solve(
        self, graph: PoseGraph, initial_xyt: FloatArray | None = None, exact: bool = False
    ) -> batch.SolveResult:
        """One online tick (``exact``: a batch solve to the solver's tolerance).

        Args:
            graph: the pose graph (not modified).
            initial_xyt: ``(N, 3)`` starting poses; the graph's own when omitted.
            exact: solve to the batch optimum (and rebuild at the next tick).

        Returns:
            The result record, as :meth:`Solver.solve`.
        """
        initial = graph.poses_xyt if initial_xyt is None else initial_xyt
        initial = np.asarray(initial, dtype=np.float64)
        if exact or graph.num_factors == 0:
            return self._batch_solve(graph, initial)
        t_start = time.perf_counter()
        try:
            return self._tick(graph, initial, t_start)  # its timers cover the whole tick
        except batch.SolverError:
            raise  # a graph error (disconnected): the batch solver says the same
        except (
            linear.NotPositiveDefiniteError,
            NotPositiveDefiniteFrontError,
            np.linalg.LinAlgError,
            _BadUpdateError,
        ) as err:
            result = self._fallback(graph, initial, str(err))
        timers = replace(result.timers, total_s=time.perf_counter() - t_start)
        return replace(result, timers=timers)

    def pose_marginal(self, index: int, relinearize: bool = False) -> FloatArray | None:
        """``(3, 3)`` marginal covariance of pose ``index`` at the last solve, or None.

        After a tick: the pose's block of the inverse of the tree's
        information (each factor at its linearization point), down the
        tree's path from the root to the pose's clique. After a batch solve:
        the batch solver's marginal.
        """
        if self._marginal_from_batch:
            return self.batch.pose_marginal(index, relinearize)
        state = self._state
        if state is None or not 0 <= index < state.var_of.shape[0] - 1:
            return None
        var = int(state.var_of[index])
        if var < 0:
            return None
        block = state.tree.marginal(var)
        if block is None or not _positive_definite(block):
            return None
        return block

    # ----------------------------------------------------------- batch paths
    def _batch_solve(self, graph: PoseGraph, initial: FloatArray) -> batch.SolveResult:
        self.invalidate()
        self._marginal_from_batch = True
        return self.batch.solve(graph, initial)

    def _fallback(self, graph: PoseGraph, initial: FloatArray, why: str) -> batch.SolveResult:
        self.fallbacks += 1
        _LOG.warning(
            "incremental update rejected (%s): batch solve of the whole graph instead "
            "(%d fallbacks so far)",
            why,
            self.fallbacks,
        )
        result = self._batch_solve(graph, initial)
        reason = f"{result.reason} (batch fallback)" if result.success else result.reason
        return replace(result, reason=reason)

    # -------------------------------------------------------------- helpers
    def _measurements(self, graph: PoseGraph, extends: bool) -> tuple[factors.Measurements, bool]:
        """Measurement columns of all factors, and whether the ones computed now are finite.

        When ``extends``, only the appended factors' columns are computed (the
        others were checked finite by an earlier tick: a non-finite one drops
        the state, so the next tick computes all). The columns live in one
        growable ``(10, capacity)`` buffer (no concatenation per tick).
        """
        m = graph.num_factors
        lo = self._meas_factors
        if self._meas is None or lo > m or not extends:
            lo = 0
        finite = True
        if lo < m or self._meas is None:
            cols = self._meas_cols
            if m > cols.shape[1]:
                grown = np.zeros((cols.shape[0], max(m, 2 * cols.shape[1], 64)))
                grown[:, :lo] = cols[:, :lo]
                self._meas_cols = cols = grown
            # One compiled pass over the new factors (factors.measurements_from's bits).
            finite = bool(
                incremental_kernels.measurements_into(
                    graph.factor_z_xyt, graph.factor_info, lo, cols
                )
            )
            self._meas = factors.Measurements(
                cols[0, :m], cols[1, :m], cols[2, :m], cols[3, :m], cols[4:10, :m]
            )
        self._meas_factors = m
        return self._meas, finite

    def _factor_ends(self, graph: PoseGraph, extends: bool) -> NDArray[np.bool_]:
        """Set ``_fi_ext`` (``(M,)`` first ends, priors at the world row ``N``); the loop mask.

        When ``extends``, only the appended factors' entries are computed (and
        the priors' world row moved to the new ``N``): two whole passes over the
        factors were 0.4 ms a tick at 100,000 poses.
        """
        m, n_poses = graph.num_factors, graph.num_poses
        held = self._fi_ext.shape[0]
        lo = held if extends and held <= m else 0
        if m > self._fi_buf.shape[0]:
            self._fi_buf = grow(self._fi_buf, m, 64)
            self._loop_buf = grow(self._loop_buf, m, 64)
        kept = self._priors if lo else self._priors[:0]
        new_priors = incremental_kernels.factor_ends_into(
            graph.factor_i, graph.factor_kind, lo, n_poses, int(FactorKind.PRIOR),
            int(FactorKind.LOOP), self._fi_buf, self._loop_buf, kept,
        )  # fmt: skip
        self._priors = np.concatenate([kept, new_priors]) if new_priors.size else kept
        self._fi_ext = self._fi_buf[:m]
        return self._loop_buf[:m]

    def _extends_state(self, graph: PoseGraph, initial: FloatArray) -> bool:
        """True when ``graph`` is the state's graph with poses/factors appended.

        Also false when the estimate handed in is not the one returned (then it
        is all re-linearized) or when the gauge changed (a prior or a held pose
        arrived while pose 0 was held for it).
        """
        state = self._state
        if state is None or state.returned is None:
            return False
        return bool(
            incremental_kernels.appended_to(
                graph.factor_i,
                graph.factor_j,
                graph.factor_kind,
                graph.fixed,
                initial,
                state.key_fi,
                state.key_fj,
                state.key_kind,
                state.key_fixed,
                state.returned,
                state.anchored_pose0,
                int(FactorKind.PRIOR),
            )
        )

    def _cost(
        self, meas: factors.Measurements, state: _State, loop_mask: NDArray[np.bool_]
    ) -> tuple[float, FloatArray | None]:
        """Robust cost and ``(M,)`` weights (None without a kernel) at the state's estimate.

        Only the factors on poses that changed since the last evaluation are
        evaluated (:class:`~posegraph_ros.core.incremental_costs.FactorCosts`;
        ``ref + delta`` is summed there, row by row, not formed here).
        """
        costs = self._costs
        links = TreeLinks(state.var_of, *state.tree.incidence(), state.graph_factor)
        cost = costs.at(
            state.ref, state.delta, self._fi_ext, self._fj_graph, loop_mask, meas, links
        )
        weights = costs.weights.copy() if self.options.robust_kernel != "none" else None
        return cost, weights

    def _model_check(self, state: _State, cost: float) -> IntArray:
        """The variables to relinearize where the factors' frozen models are off.

        A factor's model ``c + 2 g^T d + d^T H d`` (at its linearization
        point, in the deltas of its poses) against its true chi2 now. When
        the errors sum to more than ``model_tol`` of the cost (signed: at
        convergence the absolute errors stay ten times that, scattered over
        the whole tree, and relinearizing them made every top large on the
        10,000-pose stream), the variables of the factors whose errors exceed
        0.3 of that are returned. Translation-only moves leave the model exact, so
        only what went nonlinear is redone. Sets :attr:`last_model_error`
        (the signed sum over the cost) and :attr:`last_model_abs`.
        """
        tree = state.tree
        if not tree.n_factors:
            self.last_model_error = self.last_model_abs = 0.0
            return np.zeros(0, dtype=np.int64)
        err = state.model.check(
            tree, state.graph_factor, state.delta, state.lin_chi2, self._costs.chi2, state.var_of
        )
        signed, size = incremental_kernels.error_sums(err)
        self.last_model_error = signed / max(cost, 1e-300)
        self.last_model_abs = size / max(cost, 1e-300)
        allowed = self.incremental.model_tol * cost + 1e-9
        if abs(signed) <= allowed:
            return np.zeros(0, dtype=np.int64)
        return tree.factor_variables(np.flatnonzero(np.abs(err) > 0.3 * allowed))

    def _threshold(self) -> float:
        opts = self.incremental
        if self.options.robust_kernel == "none":
            return opts.relinearize_threshold
        return opts.robust_relinearize_threshold

    # ------------------------------------------------------------ structure
    def _new_state(self, graph: PoseGraph, initial: FloatArray) -> _State:
        """An empty tree for ``graph``'s gauge; poses and factors come from :meth:`_append`."""
        fixed, anchored = sparsity.anchor_mask(graph)
        return _State(
            tree=BayesTree(),
            ref=np.zeros((1, 3)),
            delta=np.zeros((1, 3)),
            var_of=np.full(1, -1, dtype=np.int64),
            pose_of_var=np.zeros(0, dtype=np.int64),
            tree_factor=np.zeros(0, dtype=np.int64),
            graph_factor=np.zeros(0, dtype=np.int64),
            lin_weights=np.zeros(0),
            lin_chi2=np.zeros(0),
            model=ModelErrors(),
            key_fi=np.zeros(0, dtype=np.int64),
            key_fj=np.zeros(0, dtype=np.int64),
            key_kind=np.zeros(0, dtype=np.int8),
            key_fixed=graph.fixed.copy(),
            anchored_pose0=anchored,
            fixed=fixed,
            poses_at_rebuild=graph.num_poses,
        )

    def _append(self, graph: PoseGraph, initial: FloatArray, state: _State) -> IntArray:
        """Add the graph's new poses (``ref`` = their start) and factors; the new factors."""
        n_old = state.ref.shape[0] - 1
        n_poses, m = graph.num_poses, graph.num_factors
        if n_poses > n_old:
            # Rows n_old (the old world row) .. n_poses: the new poses and the world row.
            ref_new = np.zeros((n_poses + 1 - n_old, 3))
            ref_new[:-1] = initial[n_old:]
            state.extend("ref", n_old, ref_new)
            state.extend("delta", n_old, np.zeros((n_poses + 1 - n_old, 3)))
            if state.fixed.shape[0] < n_poses:
                grown = np.zeros(n_poses, dtype=bool)
                grown[: state.fixed.shape[0]] = state.fixed
                state.fixed = grown
            free_new = np.flatnonzero(~state.fixed[n_old:n_poses]) + n_old
            var_new = np.full(n_poses + 1 - n_old, -1, dtype=np.int64)
            var_new[free_new - n_old] = state.tree.add_variables(free_new.shape[0])
            state.extend("var_of", n_old, var_new)
            state.extend("pose_of_var", state.pose_of_var.shape[0], free_new)
            # Appended poses are newer than all before: pose_of_var ascends.
            pv = state.pose_of_var
            consecutive = pv.size and int(pv[-1]) - int(pv[0]) == pv.size - 1
            state.var_rows = slice(int(pv[0]), int(pv[-1]) + 1) if consecutive else pv
        m_old = state.key_fi.shape[0]
        new = np.arange(m_old, m, dtype=np.int64)
        if new.size:
            tree = state.tree
            k_new = new.shape[0]
            a, b, pose_a, pose_b, tree_factor, graph_factor = (
                np.empty(k_new, dtype=np.int64) for _ in range(6)
            )
            k = incremental_kernels.tree_ends_into(
                self._fi_ext, graph.factor_j, m_old, state.var_of, state.pose_of_var,
                tree.n_factors, a, b, pose_a, pose_b, tree_factor, graph_factor,
            )  # fmt: skip
            tree.add_factors(a[:k], b[:k])  # ids tree.n_factors on, as tree_factor holds
            state.model.add(pose_a[:k], pose_b[:k])
            state.extend("tree_factor", m_old, tree_factor)
            state.extend("graph_factor", state.graph_factor.shape[0], graph_factor[:k])
            state.extend("lin_weights", m_old, np.ones(new.shape[0]))
            state.extend("lin_chi2", m_old, np.zeros(new.shape[0]))
            # The rows before m_old are the graph's already (_extends_state compared them).
            state.extend("key_fi", m_old, graph.factor_i[m_old:])
            state.extend("key_fj", m_old, graph.factor_j[m_old:])
            state.extend("key_kind", m_old, graph.factor_kind[m_old:])
        state.key_fixed = graph.fixed.copy()
        return new

    def _linearize(
        self,
        graph: PoseGraph,
        meas: factors.Measurements,
        loop_mask: NDArray[np.bool_],
        fs: IntArray,
        state: _State,
    ) -> IntArray:
        """Linearize graph factors ``fs`` at their poses' ``ref``; their tree variables."""
        if not fs.size:
            return np.zeros(0, dtype=np.int64)
        # Chi2 at the linearization point, the robust weights from it, then the chi2 and
        # the blocks in the tree's orientation written in place, in one compiled pass
        # (incremental_kernels.linearize_into: factors.evaluate's arithmetic; a factor
        # with no tree factor, on held poses only, is skipped there).
        fi_all, fj_all = self._fi_ext, graph.factor_j
        weights = _NO_WEIGHTS
        if self.options.robust_kernel != "none":
            subset_chi2(fs, fi_all, fj_all, meas, state.ref, state.lin_chi2)
            weights = np.ones(fs.shape[0])
            loops = loop_mask[fs]
            weights[loops] = factors.robust_weights(
                state.lin_chi2[fs[loops]],
                self.options.robust_kernel,
                self.options.robust_scale,
            )[0]
        tree = state.tree
        tf = np.empty(fs.shape[0], dtype=np.int64)
        k, finite = incremental_kernels.linearize_into(
            fs, state.tree_factor, fi_all, fj_all, state.var_of, tree.fa, state.ref,
            *measurement_columns(meas), weights, state.lin_chi2, state.lin_weights,
            *tree.factor_values(), tf,
        )  # fmt: skip
        if not finite:
            raise _BadUpdateError("non-finite linearization")
        tf = tf[:k]
        state.model.relinearized(tf)
        return tree.factor_variables(tf)

    def _relinearize_poses(
        self,
        graph: PoseGraph,
        meas: factors.Measurements,
        loop_mask: NDArray[np.bool_],
        variables: IntArray,
        state: _State,
    ) -> IntArray:
        """Move the ``ref`` of ``variables``' poses to the estimate; relinearize their factors."""
        if not variables.size:
            return np.zeros(0, dtype=np.int64)
        poses = state.pose_of_var[variables]
        incremental_kernels.move_refs(poses, state.ref, state.delta)
        self._written(state, poses)
        tree_factors = state.tree.factors_of(variables)
        return self._linearize(graph, meas, loop_mask, state.graph_factor[tree_factors], state)

    def _stale_variables(
        self,
        state: _State,
        weights: FloatArray | None,
        threshold: float,
        cost: float,
        start: bool = False,
    ) -> tuple[IntArray, str]:
        """Variables to relinearize, and why a round must take them now ("": it need not).

        Without a robust kernel the model test (:meth:`_model_check`) picks
        them; a round is needed only when the signed model error exceeds
        ``model_accept_tol`` of ``cost`` (else the next tick's first update
        takes them with its new factors; module docstring). Poses whose delta
        exceeds ``threshold`` are added at the ``start`` of every
        ``relinearize_skip``-th tick (none by default), on a retry (a tighter
        threshold) and after a far step whose absolute model error exceeds
        ``far_model_tol`` (then they need the round). With a kernel: poses
        whose delta exceeds ``threshold`` and the ends of loop factors whose
        weight moved, always now.
        """
        poses = state.pose_of_var
        opts = self.incremental
        if self.options.robust_kernel == "none":
            stale = self._model_check(state, cost)
            why = "model" if abs(self.last_model_error) > opts.model_accept_tol else ""
            far = self._far and self.last_model_abs > opts.far_model_tol
            skip = opts.relinearize_skip
            start = start and skip > 0 and self.ticks % skip == 0
            if start or far or threshold < opts.relinearize_threshold:
                moved = incremental_kernels.moved_variables(state.delta, poses, threshold)
                if moved.size:
                    stale = _sorted_unique(np.concatenate([stale, moved]))
                    why = why or ("moved" if far else "")
            return stale, why
        stale = incremental_kernels.moved_variables(state.delta, poses, threshold)
        if weights is not None:
            changed = np.flatnonzero(np.abs(weights - state.lin_weights) > opts.weight_change)
            if changed.size:
                ends = np.concatenate([self._fi_ext[changed], state.key_fj[changed]])
                ends = state.var_of[ends]
                stale = _sorted_unique(np.concatenate([stale, ends[ends >= 0]]))
        return stale, "robust" if stale.size else ""

    def _reordering_pays(self, state: _State) -> bool:
        """Whether the updates since the last rebuild cost ``reorder_factor`` rebuilds.

        The factor doubles after each reordering that did not pay (see
        :meth:`_account_tick`) and is back at ``reorder_factor`` after one that did.
        A yes is acted on at once (a rebuild follows): it keeps the median work
        of the last ticks, which the verdict on that rebuild compares with.
        """
        n, ticks = self.incremental.reorder_min_ticks, state.tick_work
        if len(ticks) < n or state.work_since <= self._reorder_factor * state.rebuild_work:
            return False
        self._work_before = float(np.median(ticks[-n:]))
        return True

    def _account_tick(self, state: _State, work: float) -> None:
        """Keep a tick's update work; judge the last reordering once its first ticks are in.

        A reordering paid when the median of the first ``reorder_min_ticks``
        ticks on the new tree is under the median of the last ones before it
        (at 100,000 poses the ticks after a rebuild cost what those before it
        did, 220 ms either way; on the 10,000-pose stream a third).
        """
        n = self.incremental.reorder_min_ticks
        ticks = state.tick_work
        ticks.append(work)
        if len(ticks) == n and state.reordered and self._work_before > 0.0:
            paid = float(np.median(ticks)) < self._work_before
            base = self.incremental.reorder_factor
            self._reorder_factor = base if paid else 2.0 * self._reorder_factor
        if len(ticks) > 3 * n:  # the first n and the latest n are all the rule reads
            del ticks[n : len(ticks) - n]

    def _newest_variables(self, graph: PoseGraph) -> IntArray:
        """Tree variables of the newest pose and its factors' poses (ordered last at a rebuild).

        The next tick's factors attach to the newest pose: near the root, its
        update re-eliminates a small top.
        """
        state = self._state
        assert state is not None
        cached = state.newest
        # Within a tick the graph is fixed and so is the state's var_of (a rebuild
        # makes a new state): later rounds reuse the first answer.
        if cached is not None and cached[0] == self.ticks:
            return cached[1]
        newest = graph.num_poses - 1
        v = int(state.var_of[newest])
        if v >= 0:
            # Its factors from the tree's variable -> factor chain (every factor on a free
            # pose is in the tree but a self-loop, which adds no pose): a scan of all
            # factors was 0.3 ms a tick at 100,000 poses.
            touching = state.graph_factor[state.tree.factors_of(np.array([v]))]
        else:
            touching = np.flatnonzero((graph.factor_j == newest) | (self._fi_ext == newest))
        poses = np.concatenate([[newest], graph.factor_j[touching], self._fi_ext[touching]])
        variables = state.var_of[poses]
        variables = _sorted_unique(variables[variables >= 0])
        state.newest = (self.ticks, variables)
        return variables

    # ---------------------------------------------------------------- rebuild
    def _reorder(
        self,
        graph: PoseGraph,
        meas: factors.Measurements,
        loop_mask: NDArray[np.bool_],
        state: _State,
        why: str,
    ) -> IntArray:
        """A rebuild's relinearization and fresh ordering on the kept state; all variables.

        Every pose's ``ref`` moves to the estimate and every factor is linearized
        there, as a rebuild from the returned estimate would; marking every
        variable makes the next update's top the whole tree, ordered anew (AMD,
        nested dissection from ``top_ordering.ND_MIN_VARS``: the pattern is the
        rebuild's). The tree's variables, factors and pools stay, and the kept
        costs too (``ref + 0`` is the estimate's bits): on the M3500 stream its 19
        rebuild ticks took 4.8 ms each from scratch, 3.6 ms so (two runs each).
        """
        self._count_rebuild(why)
        sparsity.check_connected(graph)  # as a rebuild checks (the new poses' factors)
        n = state.ref.shape[0] - 1  # the world row stays zero
        state.ref[:n] += state.delta[:n]
        state.delta[:n] = 0.0
        self._written(state)
        self._linearize(graph, meas, loop_mask, np.arange(graph.num_factors), state)
        state.fresh, state.work_since, state.tick_work = True, 0.0, []
        state.reordered = why == "reordering pays"
        state.poses_at_rebuild = graph.num_poses
        return np.arange(state.tree.n_vars, dtype=np.int64)

    def _rebuild(
        self,
        graph: PoseGraph,
        initial: FloatArray,
        meas: factors.Measurements,
        loop_mask: NDArray[np.bool_],
        why: str,
    ) -> IntArray:
        """A new tree with every pose and factor (linearized at ``initial``); all variables."""
        self._count_rebuild(why)
        self._state = None  # the old tree goes before the new one is built (peak memory)
        state = self._new_state(graph, initial)
        self._state = state
        self._costs.note_all()  # a new ref and delta everywhere
        self._append(graph, initial, state)
        return self._linearize(graph, meas, loop_mask, np.arange(graph.num_factors), state)

    # ------------------------------------------------------------------ tick
    def _tick(self, graph: PoseGraph, initial: FloatArray, t_start: float) -> batch.SolveResult:
        self.ticks += 1
        self._marginal_from_batch = False
        self.last_top = 0
        n_poses = graph.num_poses
        if not (factors.all_finite(initial) and initial.shape == (n_poses, 3)):
            raise _BadUpdateError("non-finite or misshaped starting poses")
        extends = self._extends_state(graph, initial)
        why = "no state" if self._state is None else "structure or estimate changed"
        meas, finite = self._measurements(graph, extends)
        if not finite:
            raise _BadUpdateError("non-finite factor values")
        self._fj_graph = graph.factor_j
        loop_mask = self._factor_ends(graph, extends)
        opts = self.incremental
        marked = constrained = np.zeros(0, dtype=np.int64)
        if extends:
            state = self._state
            assert state is not None
            why = ""
            if n_poses - state.poses_at_rebuild > opts.max_new_poses:
                why = "new poses limit"
            elif self._reordering_pays(state):
                why = "reordering pays"
            new = self._append(graph, initial, state)
            if why:  # a fresh ordering of the whole tree, on the kept state
                marked = self._reorder(graph, meas, loop_mask, state, why)
            else:
                marked = self._linearize(graph, meas, loop_mask, new, state)
            # The newest pose's variables last (in the root): the next tick's
            # factors attach there and the tail's marginal is read from there.
            constrained = self._newest_variables(graph)
        if not extends:
            self._costs = FactorCosts(self.options)  # the factors' indices may have changed
            sparsity.check_connected(graph)
            state = None  # no reference to the old tree while the new one is built
            marked = self._rebuild(graph, initial, meas, loop_mask, why)
            constrained = self._newest_variables(graph)
        state = self._state
        assert state is not None
        # The start is the state's own estimate (``initial`` wraps its angles): the
        # kept per-factor costs stay valid and only the new factors are evaluated.
        initial_cost, weights = self._cost(meas, state, loop_mask)
        prev_cost, reason, iterations = initial_cost, "max_iterations", 0
        rebuilds_at_start, work_at_start = self.rebuilds, state.work_since
        threshold, accepted, retries = self._threshold(), 0, 0
        self._far = False
        # iSAM2's order: what the last tick left stale is relinearized in this
        # tick's first update, with the new factors.
        stale, _ = self._stale_variables(state, weights, threshold, prev_cost, start=True)
        while True:
            if stale.size:
                relinearized = self._relinearize_poses(graph, meas, loop_mask, stale, state)
                marked = _sorted_unique(np.concatenate([marked, relinearized]))
            if not marked.size:
                reason = "rel_chi2"
                break
            if iterations >= opts.max_tick_iterations:
                break
            touched = int((state.tree.clique_of[marked] >= 0).sum())
            if touched > opts.max_touched_poses:
                # A fresh ordering of everything is cheaper than this top.
                current = (state.ref + state.delta)[:n_poses]
                state = None
                marked = self._rebuild(graph, current, meas, loop_mask, "touched poses limit")
                constrained = self._newest_variables(graph)
                state = self._state
                assert state is not None
            before = state.delta.copy()
            self._wildfire_now = 0.0 if retries else opts.wildfire
            self._reduced_step(marked, constrained)
            # Later rounds keep the newest pose near the root too (the next tick's
            # factors attach there; its marginal is the tail's covariance).
            marked, constrained = np.zeros(0, dtype=np.int64), self._newest_variables(graph)
            iterations += 1
            cost, weights = self._cost(meas, state, loop_mask)
            if not math.isfinite(cost):
                raise _BadUpdateError("non-finite cost after the step")
            if cost <= prev_cost + 1e-12 * prev_cost:
                # Far from the optimum (a large decrease): relinearize what moved too.
                self._far = prev_cost - cost > opts.far_decrease * prev_cost
                prev_cost, accepted, threshold = cost, accepted + 1, self._threshold()
                stale, why_now = self._stale_variables(state, weights, threshold, cost)
                if why_now:
                    self._count(why_now)
                    continue
                reason = "rel_chi2"  # what is still stale goes into the next tick's update
                break
            # The step raised the cost. Without a kernel: when the models (just
            # relinearized where they were off) hold at the rejected point to
            # the tolerance of the last point's cost, the rejected point is
            # within the tick tolerance and the last point lower still: stop
            # there (module docstring).
            if self.options.robust_kernel == "none":
                _, why_now = self._stale_variables(state, weights, threshold, prev_cost)
                if not why_now:
                    self._count("rise_stop")
                    state.delta[:] = before
                    self._written(state)
                    cost, weights = self._cost(meas, state, loop_mask)
                    prev_cost, reason = cost, "rel_chi2"
                    break
            # Else the frozen linearizations are too stale somewhere. Back to
            # the last point, relinearize more of it (a tighter threshold) and
            # step again; after that a shorter step.
            if retries < opts.max_retries:
                rejected, cost_r, weights_r = state.delta.copy(), cost, weights
                state.delta[:] = before
                self._written(state)
                cost, weights = self._cost(meas, state, loop_mask)
                stale, _ = self._stale_variables(state, weights, 0.1 * threshold, cost)
                if stale.size:
                    retries += 1
                    self._count("retry")
                    threshold *= 0.1
                    continue
                # Nothing to relinearize (every model exact at the last point, as right
                # after a rebuild): the same step would come back. Shorten it instead.
                state.delta[:] = rejected
                self._written(state)
                cost, weights = cost_r, weights_r
            full = state.delta.copy()
            for fraction in (0.5, 0.25):
                self._count("short")
                state.delta[:] = before + fraction * (full - before)
                self._written(state)
                cost, weights = self._cost(meas, state, loop_mask)
                if cost <= prev_cost:
                    break
            if cost <= prev_cost:  # a shorter step went down: go on from there
                self._far = False
                prev_cost, accepted = cost, accepted + 1
                stale, why_now = self._stale_variables(state, weights, threshold, cost)
                if why_now:
                    self._count(why_now)
                    continue
                reason = "rel_chi2"
                break
            if not accepted and cost > prev_cost * (1.0 + 1e-4) + 1e-9:
                raise _BadUpdateError(f"the step raised chi2 from {prev_cost:.6g} to {cost:.6g}")
            state.delta[:] = before  # keep the last good point; the next tick goes on
            self._written(state)
            cost, weights = self._cost(meas, state, loop_mask)
            prev_cost, reason = cost, "rel_chi2"
            break
        if reason != "rel_chi2":
            # Still moving after the round cap (a long loop closed): the batch
            # solver finishes from here; the state is rebuilt at the next tick.
            start = (state.ref + state.delta)[:n_poses]
            # The tree goes first: its fronts need not be held while the batch factor is made.
            self.invalidate()
            del state
            result = self.batch.solve(graph, start)
            result = replace(
                result,
                initial_chi2=initial_cost,
                iterations=result.iterations + iterations,
                timers=replace(result.timers, total_s=time.perf_counter() - t_start),
            )
            self._marginal_from_batch = True
            return result
        # The estimate with the free poses' angles wrapped, and the copy the next tick
        # compares its start with, in one pass.
        poses, state.returned = np.empty((n_poses, 3)), np.empty((n_poses, 3))
        incremental_kernels.estimate_into(
            state.ref, state.delta, state.fixed[:n_poses], poses, state.returned
        )
        own = state.work_since - (work_at_start if self.rebuilds == rebuilds_at_start else 0.0)
        self._account_tick(state, own)
        return batch.SolveResult(
            poses_xyt=poses,
            iterations=iterations,
            initial_chi2=initial_cost,
            final_chi2=prev_cost,
            reason=reason,
            success=True,
            timers=batch.SolveTimers(total_s=time.perf_counter() - t_start),
            loop_weights=weights if self.options.robust_kernel != "none" else None,
            linear_solver="incremental",
            anchored_pose0=state.anchored_pose0,
        )

    def _written(self, state: _State, rows: IntArray | None = None) -> None:
        """Rows of ``state.ref``/``state.delta`` just written (None: any of them).

        The cost and model sweeps then compare only those rows (every write
        must be reported here: a row written and not noted keeps a stale value).
        """
        for keeper in (self._costs, state.model):
            if rows is None:
                keeper.note_all()
            else:
                keeper.note(rows)

    def _count(self, cause: str) -> None:
        self.round_causes[cause] = self.round_causes.get(cause, 0) + 1

    def _count_rebuild(self, why: str) -> None:
        self.rebuilds += 1
        self.rebuild_reasons[why] = self.rebuild_reasons.get(why, 0) + 1

    def _reduced_step(self, marked: IntArray, constrained: IntArray) -> None:
        """One update of the tree (marked variables re-eliminated) and its back-substitution."""
        state = self._state
        assert state is not None
        tree = state.tree
        poses = state.var_rows
        tree.delta[:] = state.delta[poses]
        opts = self.incremental
        # A round that only relinearized (no pose or factor added since the last
        # update) refactors the same cliques in place: no top to gather, order
        # and lay out. Its modelled cost stays an update's: without the update
        # constant the rule rebuilt less often and the sim10k stream's late ticks
        # took 12.2 ms against 11.0.
        refactor = opts.refactor_rounds and not tree.structure_changed
        if refactor:
            tree.refactor(marked)
            self.refactors += 1
        else:
            tree.update(marked, constrained)
        self.updates += 1
        self.last_top += tree.last_top
        # The update's modelled cost (IncrementalOptions.clique_work).
        work = tree.last_flops + opts.clique_work * tree.last_top + opts.update_work
        if state.fresh:  # the rebuild's elimination of everything, and its set-up
            state.fresh = False
            state.rebuild_work = work + opts.pose_work * tree.n_vars
        else:
            state.work_since += work
        tree.solve(self._wildfire_now)
        changed = tree.changed
        if changed.shape[0] > LISTED_MAX_FRACTION * tree.n_vars:
            # Most moved (a closure shifts the whole map): whole-array passes are cheaper.
            if not factors.all_finite(tree.delta):
                raise _BadUpdateError("non-finite step")
            state.delta[poses] = tree.delta
            self._written(state)
            return
        if not factors.all_finite(tree.delta[changed]):
            raise _BadUpdateError("non-finite step")
        # Only the variables the solve changed are written (the others equal state.delta).
        rows = state.pose_of_var[changed]
        state.delta[rows] = tree.delta[changed]
        self._written(state, rows)


def _positive_definite(block: FloatArray) -> bool:
    """Whether the symmetric ``(3, 3)`` ``block`` (its lower triangle) is finite and PD.

    Sylvester's criterion on the leading minors: a tick asks it of every tail
    marginal, where ``eigvalsh`` cost 50 us (2 % of an M3500 stream).
    """
    a, b, c = float(block[0, 0]), float(block[1, 0]), float(block[2, 0])
    d, e, f = float(block[1, 1]), float(block[2, 1]), float(block[2, 2])
    if not all(map(math.isfinite, (a, b, c, d, e, f))):
        return False
    minor = a * d - b * b
    det = a * (d * f - e * e) - b * (b * f - e * c) + c * (b * e - d * c)
    return a > 0.0 and minor > 0.0 and det > 0.0


def _sorted_unique(ids: IntArray) -> IntArray:
    """``np.unique`` of a small int array (the tree's kernel; numpy's hashing costs more here)."""
    return sym.sorted_distinct(np.array(ids, dtype=np.int64))


class _BadUpdateError(ArithmeticError):
    """The incremental update is not usable; the batch solver takes over."""

"""Incremental online solver: a frozen base factorization plus a small active system.

Method (a Schur-complement / bordered update of one kept factorization):

* A **rebuild** linearizes every factor at the current estimate ``theta0``,
  factorizes ``H0`` (CHOLMOD, the batch solver's pattern and analysis) and
  keeps that factor and ``u0 = -H0^-1 g0``. The unknowns from then on are the
  deltas ``d`` from a reference point: ``theta0`` for the poses of the
  rebuild (set V0), each new pose's starting value for the poses added since
  (set W).
* A tick adds its new poses to W and its new factors to the **active**
  factors; old factors become active when one of their poses moved more than
  ``relinearize_threshold`` from ``theta0`` or their robust weight changed
  (iSAM2's fluid relinearization). Active factors are relinearized at the
  current estimate every tick; the frozen ones keep their ``theta0``
  linearization inside ``H0`` (an activated old factor's frozen part is
  subtracted again).
* With T0 the V0 poses touched by active factors and ``E`` their selection,
  the full system is ``H0 + E D E^T`` on V0 bordered by W. Eliminating
  V0 minus T0 through the kept factor leaves the reduced system
  ``K = [G^-1 + D, B; B^T, H_WW]`` over T0 and W, ``G = E^T H0^-1 E`` (the
  T0 block of ``H0^-1``, grown by a few columns ``H0^-1 E_new`` per tick).
  K is small (hundreds of unknowns): it is factorized anew each tick. The V0
  deltas follow from one solve with the kept factor:
  ``d0 = u0 + H0^-1 E (b_T - D y - B d_W)``.
* So a tick costs two triangular solves with the kept factor, the small
  factorization and the linearization of the active factors, not a
  factorization of the whole graph. A rebuild happens when W, T0 or the
  active set outgrow their limits, when the structure changed in a way other
  than appending (reset, load, removed factors, new fixed poses), or when the
  estimate handed in is not the one returned.
* Safety: a non-positive-definite or non-finite system, an inconsistent
  reduced solve or a step that raises the cost falls back to the batch
  :class:`~posegraph_ros.core.solver.Solver` on the whole graph (a warning and
  ``fallbacks`` counted); the state is rebuilt at the next tick. ``exact``
  solves (``optimize()``, the final solve of a replay) are the batch solve.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
from numpy.typing import NDArray

from posegraph_ros.core import factors, linear, se2, sparsity
from posegraph_ros.core import solver as batch
from posegraph_ros.core.graph import FactorKind, PoseGraph
from posegraph_ros.core.incremental_blocks import linearize_subset, subset_measurements

_LOG = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass(frozen=True)
class IncrementalOptions:
    """Limits and thresholds of the incremental solver.

    Attributes:
        relinearize_threshold: an old factor is relinearized once one of its
            poses moved more than this from its linearization point (m and
            rad, per component; iSAM2's default is 0.1).
        robust_relinearize_threshold: the same with a robust kernel (its
            weights make a frozen linearization go stale sooner: on a
            simulation with 10 % false closures under DCS, 0.03 and 0.01 left
            a tick 0.5 % above its optimum, 0.005 none).
        weight_change: an old loop factor is relinearized once its robust
            weight changed by more than this (absolute, weights are in [0, 1]).
        max_new_poses: rebuild once this many poses were added since the last one.
        max_touched_poses: rebuild once this many old poses are in the reduced system.
        max_touched_per_tick: rebuild when a tick would add more old poses
            than this to the reduced system: each costs three columns of
            ``H0^-1`` (three solves with the kept factor, no cheaper together),
            and a rebuild costs about 25 such solves (10,000 poses, loaded
            machine: structure 87-94 ms + numeric 77 ms against 6.6 ms per
            solve). A count, not a timing, so that replays stay deterministic.
        max_active_factors: rebuild once this many factors are relinearized per tick.
        tick_rel_chi2_tol: a tick iterates (relinearizing the active factors)
            until a step lowers the cost by less than this fraction.
        tick_model_tol: a tick also stops after a step whose cost decrease
            matches the quadratic model's prediction to this fraction of the
            cost (the model is then accurate: its minimum is the optimum).
        robust_rel_chi2_tol: with a robust kernel, a tick stops when a step
            lowers the cost by less than this fraction (the model test does
            not apply: the weights change with the step).
        max_tick_iterations: cap on those iterations; a tick still moving
            then (a long loop closed) is finished by the batch solver.
    """

    relinearize_threshold: float = 0.1
    robust_relinearize_threshold: float = 0.005
    weight_change: float = 0.01
    max_new_poses: int = 300
    max_touched_poses: int = 120
    max_touched_per_tick: int = 8
    max_active_factors: int = 1500
    tick_rel_chi2_tol: float = 1e-5
    tick_model_tol: float = 1e-4
    robust_rel_chi2_tol: float = 1e-7
    max_tick_iterations: int = 4


@dataclass
class _Base:
    """The kept factorization and everything indexed by it."""

    n_poses: int  # poses at the rebuild (V0 = 0..n_poses-1)
    n_factors: int  # factors at the rebuild (frozen unless activated)
    key_fi: IntArray
    key_fj: IntArray
    key_kind: NDArray[np.int8]
    key_fixed: NDArray[np.bool_]
    anchored_pose0: bool
    fixed: NDArray[np.bool_]  # (n_poses,) held poses (pose 0 when anchored)
    col0: IntArray  # (n_poses,) block column in H0, -1 held
    n0: int  # scalar unknowns of H0
    backend: linear.SparseCholesky | None
    h0: sp.csc_matrix  # (n0, n0) lower triangle of H0
    u0: FloatArray  # (n0,) -H0^-1 g0
    weights0: FloatArray  # (n_factors,) robust weights at theta0
    theta0: FloatArray  # (n_poses, 3)


@dataclass
class _State:
    """What changes from tick to tick between rebuilds."""

    ref: FloatArray  # (N + 1, 3) reference poses (theta0, W starts), world row last
    delta: FloatArray  # (N + 1, 3) current deltas (world row 0)
    active: IntArray  # factor indices relinearized every tick
    active_mask: NDArray[np.bool_]  # (M,) membership, grows with the graph
    touched: list[int] = field(default_factory=list)  # T0 pose indices, in K order
    touched_pos: dict[int, int] = field(default_factory=dict)
    g_inv: FloatArray = field(default_factory=lambda: np.zeros((0, 0)))  # (3t, 3t) (E^T H0^-1 E)^-1
    t_rows: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # H0 rows of T0
    returned: FloatArray | None = None  # (N, 3) poses of the last result
    weights: FloatArray | None = None  # (M,) robust weights at the last result


class IncrementalSolver:
    """Online solver with the batch :class:`~posegraph_ros.core.solver.Solver`'s interface.

    ``solve(graph, initial_xyt, exact=False)`` is one online tick;
    ``exact=True`` is a batch solve. ``fallbacks`` counts the ticks that
    fell back to the batch solver, ``rebuilds`` the base refactorizations.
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
        self.ticks = 0
        self.rebuild_reasons: dict[str, int] = {}
        self._base: _Base | None = None
        self._state: _State | None = None
        self._reduced: _Reduced | None = None
        self._marginal_from_batch = False
        self._fi_ext = np.zeros(0, dtype=np.int64)
        self._meas: factors.Measurements | None = None
        self._meas_factors = 0
        self._predicted = 0.0  # the quadratic model's decrease for the last step

    # ------------------------------------------------------------ public
    def invalidate(self) -> None:
        """Drop the incremental state: the next tick rebuilds it from the graph."""
        self._base = None
        self._state = None
        self._reduced = None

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
            result = self._tick(graph, initial, t_start)
        except batch.SolverError:
            raise  # a graph error (disconnected): the batch solver says the same
        except (linear.NotPositiveDefiniteError, np.linalg.LinAlgError, _BadUpdateError) as err:
            result = self._fallback(graph, initial, str(err))
        timers = replace(result.timers, total_s=time.perf_counter() - t_start)
        return replace(result, timers=timers)

    def pose_marginal(self, index: int, relinearize: bool = False) -> FloatArray | None:
        """``(3, 3)`` marginal covariance of pose ``index`` at the last solve, or None.

        After a tick: the pose's block of the inverse of the tick's Gauss-Newton
        information (active factors at the previous estimate, frozen ones at
        their linearization point), from the reduced system when the pose is
        in it, else from the kept factor. After a batch solve: the batch
        solver's marginal.
        """
        if self._marginal_from_batch:
            return self.batch.pose_marginal(index, relinearize)
        reduced, base = self._reduced, self._base
        if reduced is None or base is None:
            return None
        if index in reduced.index_of_pose:
            first = 3 * reduced.index_of_pose[index]
            size = reduced.t + (0 if reduced.c_backend is None else reduced.c_backend.n)  # type: ignore[attr-defined]
            units = np.zeros((size, 3))
            units[first : first + 3] = np.eye(3)
            block = reduced.solve_columns(units)[first : first + 3]
        elif (
            not reduced.index_of_pose
            and base.backend is not None
            and 0 <= index < base.n_poses
            and base.col0[index] >= 0
        ):
            first = 3 * int(base.col0[index])
            units = np.zeros((base.n0, 3))
            units[first : first + 3] = np.eye(3)
            block = base.backend.solve_columns(units)[first : first + 3]
        else:
            return None
        block = 0.5 * (block + block.T)
        if not np.all(np.isfinite(block)) or np.linalg.eigvalsh(block).min() <= 0.0:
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
    def _measurements(self, graph: PoseGraph, extends: bool) -> factors.Measurements:
        """Measurement columns of all factors; only the appended ones when ``extends``."""
        m = graph.num_factors
        meas = self._meas
        if meas is None or self._meas_factors > m or not extends:
            meas = factors.measurements_of(graph)
        elif self._meas_factors < m:
            sub = PoseGraph()
            sub.add_poses(np.zeros((graph.num_poses, 3)))
            lo = self._meas_factors
            sub.add_factors(
                graph.factor_i[lo:],
                graph.factor_j[lo:],
                graph.factor_z_xyt[lo:],
                graph.factor_info[lo:],
                graph.factor_kind[lo:],
            )
            new = factors.measurements_of(sub)
            meas = factors.Measurements(
                np.concatenate([meas.z2, new.z2]),
                np.concatenate([meas.zr0, new.zr0]),
                np.concatenate([meas.zr1, new.zr1]),
                np.concatenate([meas.neg_zr0, new.neg_zr0]),
                np.concatenate([meas.omega6, new.omega6], axis=1),
            )
        self._meas, self._meas_factors = meas, m
        return meas

    def _extends_base(self, graph: PoseGraph, initial: FloatArray) -> bool:
        """True when ``graph`` is the rebuilt graph with poses/factors appended."""
        base, state = self._base, self._state
        if base is None or state is None or state.returned is None:
            return False
        n, m = base.n_poses, base.n_factors
        prev_n = state.returned.shape[0]
        if graph.num_poses < prev_n or graph.num_factors < state.active_mask.shape[0]:
            return False
        if graph.fixed[base.n_poses :].any() or not np.array_equal(graph.fixed[:n], base.key_fixed):
            return False
        has_prior = bool((graph.factor_kind == FactorKind.PRIOR).any())
        if base.anchored_pose0 and (has_prior or graph.fixed.any()):
            return False  # the gauge changed: pose 0 no longer needs holding
        prev_m = state.active_mask.shape[0]
        return (
            np.array_equal(graph.factor_i[:m], base.key_fi)
            and np.array_equal(graph.factor_j[:m], base.key_fj)
            and np.array_equal(graph.factor_kind[:m], base.key_kind)
            and np.array_equal(graph.factor_i[m:prev_m], self._fi_graph[m:prev_m])
            and np.array_equal(graph.factor_j[m:prev_m], self._fj_graph[m:prev_m])
            # The estimate handed in must be the one returned (else re-linearize it all).
            and np.array_equal(initial[:prev_n], state.returned)
        )

    def _cost(
        self, meas: factors.Measurements, poses_ext: FloatArray, loop_mask: NDArray[np.bool_]
    ) -> tuple[float, FloatArray | None]:
        """Robust cost and per-factor weights of the whole graph at ``poses_ext``."""
        st = _FactorIndex(self._fi_ext, self._fj_graph, loop_mask)
        lin = factors.evaluate(st, meas, poses_ext, self.options)
        return lin.cost, lin.weights

    # ---------------------------------------------------------------- rebuild
    def _rebuild(self, graph: PoseGraph, initial: FloatArray, meas: factors.Measurements) -> None:
        """Linearize everything at ``initial`` and factorize H0 (the batch pattern)."""
        self.invalidate()
        self.rebuilds += 1
        n_poses, m = graph.num_poses, graph.num_factors
        fixed, anchored = sparsity.anchor_mask(graph)
        st = sparsity.build_structure(graph, "cholmod" if linear.HAVE_CHOLMOD else "scipy")
        poses_ext = np.zeros((n_poses + 1, 3))
        poses_ext[:n_poses] = initial
        lin = factors.evaluate(st, meas, poses_ext, self.options)
        lin.ensure_blocks()
        data, grad = sparsity.assemble_both(st, lin)
        u0 = np.zeros(st.n)
        if st.backend is not None:
            st.backend.set_values(data)
            st.backend.factorize()  # NotPositiveDefiniteError: caller falls back
            u0 = st.backend.solve(-grad)
            if not np.all(np.isfinite(u0)):
                raise _BadUpdateError("non-finite base step")
        bi, bj = st.block_of_pose[st.fi], st.block_of_pose[st.fj]
        self_loop = (st.fi == st.fj) & (graph.factor_kind != FactorKind.PRIOR)
        pattern = sparsity.block_pattern(
            st.free_rows.shape[0], np.where(self_loop, -1, bi), np.where(self_loop, -1, bj)
        )
        h0 = sp.csc_matrix((data, pattern.indices, pattern.indptr), shape=(st.n, st.n))
        self._predicted = _quad_lower(h0, u0)
        self._base = _Base(
            n_poses=n_poses,
            n_factors=m,
            key_fi=graph.factor_i.copy(),
            key_fj=graph.factor_j.copy(),
            key_kind=graph.factor_kind.copy(),
            key_fixed=graph.fixed.copy(),
            anchored_pose0=anchored,
            fixed=fixed,
            col0=st.block_of_pose[:n_poses].copy(),
            n0=st.n,
            backend=st.backend,
            h0=h0,
            u0=u0,
            weights0=np.ones(m) if lin.weights is None else lin.weights.copy(),
            theta0=initial.copy(),
        )
        delta = np.zeros((n_poses + 1, 3))
        free = st.free_rows
        delta[free] = u0.reshape(-1, 3)
        self._state = _State(
            ref=poses_ext,
            delta=delta,
            active=np.zeros(0, dtype=np.int64),
            active_mask=np.zeros(m, dtype=bool),
        )

    # ------------------------------------------------------------------ tick
    def _tick(self, graph: PoseGraph, initial: FloatArray, t_start: float) -> batch.SolveResult:
        self.ticks += 1
        self._marginal_from_batch = False
        self._reduced = None
        n_poses = graph.num_poses
        if not (np.all(np.isfinite(initial)) and initial.shape == (n_poses, 3)):
            raise _BadUpdateError("non-finite or misshaped starting poses")
        extends = self._extends_base(graph, initial)
        why = "no state" if self._base is None else "structure or estimate changed"
        meas = self._measurements(graph, extends)
        if not meas.all_finite():
            raise _BadUpdateError("non-finite factor values")
        self._fi_graph = graph.factor_i.copy()
        self._fj_graph = graph.factor_j.copy()
        prior = graph.factor_kind == FactorKind.PRIOR
        self._fi_ext = np.where(prior, n_poses, graph.factor_i).astype(np.int64)
        loop_mask = graph.factor_kind == FactorKind.LOOP
        start_ext = np.zeros((n_poses + 1, 3))
        start_ext[:n_poses] = initial
        initial_cost, _ = self._cost(meas, start_ext, loop_mask)
        opts = self.incremental
        if extends:
            self._extend(graph, initial)
            base, state = self._base, self._state
            assert base is not None and state is not None
            self._select_active(graph, state, base)
            limits = {
                "relinearized poses": self._touches_cost_more(graph, state, base),
                "new poses": n_poses - base.n_poses > opts.max_new_poses,
                "touched poses": len(state.touched) > opts.max_touched_poses,
                "active factors": state.active.shape[0] > opts.max_active_factors,
            }
            for name, hit in limits.items():
                if hit:
                    extends, why = False, f"{name} limit"
                    break
        iterations, stepped = 0, False
        if not extends:
            self.rebuild_reasons[why] = self.rebuild_reasons.get(why, 0) + 1
            sparsity.check_connected(graph)
            self._rebuild(graph, initial, meas)  # its base step is the first iteration
            iterations, stepped = 1, True
        base, state = self._base, self._state
        assert base is not None and state is not None
        prev_cost, reason = initial_cost, "max_iterations"
        # With a robust kernel the weights make the iteration converge linearly
        # (IRLS): small steps do not mean the optimum is near.
        robust = self.options.robust_kernel != "none"
        before = np.zeros_like(state.delta) if stepped else state.delta.copy()
        while True:
            if not stepped:
                before = state.delta.copy()
                self._select_active(graph, state, base)
                if self._touches_cost_more(graph, state, base) or (
                    len(state.touched) > opts.max_touched_poses
                ):
                    # Many poses moved within the tick: relinearize everything here.
                    current = (state.ref + state.delta)[:n_poses]
                    self._rebuild(graph, current, meas)
                    self.rebuild_reasons["within a tick"] = (
                        self.rebuild_reasons.get("within a tick", 0) + 1
                    )
                    base, state = self._base, self._state
                    assert base is not None and state is not None
                    before = np.zeros_like(state.delta)
                else:
                    self._reduced_step(graph, meas, loop_mask)
                iterations += 1
            stepped = False
            poses_ext = state.ref + state.delta
            poses_ext[n_poses] = 0.0
            cost, weights = self._cost(meas, poses_ext, loop_mask)
            if not math.isfinite(cost):
                raise _BadUpdateError("non-finite cost after the step")
            tol = opts.tick_rel_chi2_tol * prev_cost + 1e-9  # absolute part: chi2 near 0
            for _ in range(2):  # an overshooting Gauss-Newton step: try it shorter
                if cost <= prev_cost + tol:
                    break
                state.delta = before + 0.5 * (state.delta - before)
                poses_ext = state.ref + state.delta
                poses_ext[n_poses] = 0.0
                cost, weights = self._cost(meas, poses_ext, loop_mask)
            if cost > prev_cost + tol and iterations > 1:
                state.delta = before  # keep the last good point; the next tick goes on
                cost, weights = prev_cost, state.weights
            elif cost > prev_cost + tol:
                raise _BadUpdateError(f"the step raised chi2 from {prev_cost:.6g} to {cost:.6g}")
            if cost > prev_cost:  # round-off at the minimum: keep the previous point
                state.delta = before
                kept = state.ref + before
                kept[n_poses] = 0.0
                cost, weights = self._cost(meas, kept, loop_mask)
                state.weights = weights
                reason = "rel_chi2"
                break
            # Converged, or the step did what the quadratic model predicted (so
            # the model's minimum, just reached, is the optimum to that order)
            # and no robust weight moved (else the model had stale weights).
            model_gap = abs((prev_cost - cost) - self._predicted)
            moved = self._weights_moved(state.weights, weights)
            state.weights = weights
            # The frozen model must still hold at the new point, too.
            settled = not moved and not self._stale_frozen(graph, state, base).size
            decrease = prev_cost - cost
            if robust:
                # IRLS converges linearly and can crawl along a valley in small,
                # steady steps (then drop into another basin): stop only on tiny
                # steps; a tick still crawling at the cap is finished by the batch.
                done = decrease < opts.robust_rel_chi2_tol * prev_cost + 1e-9
            else:
                done = decrease < tol or model_gap < opts.tick_model_tol * cost
            if settled and done:
                reason = "rel_chi2"
                break
            if iterations >= opts.max_tick_iterations:
                break
            prev_cost = cost
        if reason != "rel_chi2":
            # Still moving after the iteration cap (a long loop closed): the batch
            # solver finishes from here; the state is rebuilt at the next tick.
            result = self.batch.solve(graph, (state.ref + state.delta)[:n_poses])
            result = replace(
                result, initial_chi2=initial_cost, iterations=result.iterations + iterations
            )
            self.invalidate()
            self._marginal_from_batch = True
            return result
        poses = (state.ref + state.delta)[:n_poses].copy()
        free = ~base.fixed if n_poses == base.n_poses else None
        if free is None:
            free = np.ones(n_poses, dtype=bool)
            free[: base.n_poses] = ~base.fixed
        poses[free, 2] = se2.wrap_angle(poses[free, 2])
        state.returned = poses.copy()
        return batch.SolveResult(
            poses_xyt=poses,
            iterations=iterations,
            initial_chi2=initial_cost,
            final_chi2=cost,
            reason=reason,
            success=True,
            timers=batch.SolveTimers(total_s=time.perf_counter() - t_start),
            loop_weights=weights if self.options.robust_kernel != "none" else None,
            linear_solver="incremental",
            anchored_pose0=base.anchored_pose0,
        )

    def _extend(self, graph: PoseGraph, initial: FloatArray) -> None:
        """Append the new poses (to W, reference = their start) and factors (active)."""
        state = self._state
        assert state is not None
        n_old = state.ref.shape[0] - 1
        n_poses, m = graph.num_poses, graph.num_factors
        ref = np.zeros((n_poses + 1, 3))
        ref[:n_old] = state.ref[:n_old]
        ref[n_old:n_poses] = initial[n_old:]
        delta = np.zeros((n_poses + 1, 3))
        delta[:n_old] = state.delta[:n_old]
        state.ref, state.delta = ref, delta
        m_old = state.active_mask.shape[0]
        if m > m_old:
            new = np.arange(m_old, m, dtype=np.int64)
            state.active_mask = np.concatenate([state.active_mask, np.ones(m - m_old, bool)])
            state.active = np.concatenate([state.active, new])

    def _stale_frozen(self, graph: PoseGraph, state: _State, base: _Base) -> IntArray:
        """Frozen factors whose linearization is stale: a pose moved, or the weight changed.

        The weights compared are those of the last evaluation (``state.weights``).
        """
        n0, m0 = base.n_poses, base.n_factors
        opts = self.incremental
        threshold = (
            opts.relinearize_threshold
            if self.options.robust_kernel == "none"
            else opts.robust_relinearize_threshold
        )
        moved = np.abs(state.delta[:n0]).max(axis=1) > threshold
        candidates = np.zeros(m0, dtype=bool)
        if moved.any():
            candidates |= moved[graph.factor_i[:m0]] | moved[graph.factor_j[:m0]]
        if state.weights is not None and self.options.robust_kernel != "none":
            change = np.abs(state.weights[:m0] - base.weights0)
            candidates |= change > self.incremental.weight_change
        return np.flatnonzero(candidates & ~state.active_mask[:m0])

    def _select_active(self, graph: PoseGraph, state: _State, base: _Base) -> None:
        """Activate the frozen factors whose linearization is stale (fluid relinearization)."""
        new = self._stale_frozen(graph, state, base)
        if new.size:
            state.active_mask[new] = True
            state.active = np.concatenate([state.active, new])

    def _weights_moved(self, before: FloatArray | None, after: FloatArray | None) -> bool:
        """True when a robust weight changed by more than ``weight_change`` in a step."""
        if after is None or before is None:
            return after is not None
        m = min(before.shape[0], after.shape[0])
        return bool(
            np.abs(after[:m] - before[:m]).max(initial=0.0) > self.incremental.weight_change
        )

    def _pending_touches(self, graph: PoseGraph, state: _State, base: _Base) -> int:
        """Old poses the active factors would add to T0 at the next step."""
        act = state.active
        ends = np.concatenate([self._fi_ext[act], graph.factor_j[act]])
        ends = ends[ends < base.n_poses]
        ends = np.unique(ends[base.col0[ends] >= 0])
        if state.touched:
            ends = ends[~np.isin(ends, np.asarray(state.touched))]
        return int(ends.shape[0])

    def _touches_cost_more(self, graph: PoseGraph, state: _State, base: _Base) -> bool:
        """True when the poses to add to T0 cost more than a rebuild (``max_touched_per_tick``)."""
        return self._pending_touches(graph, state, base) > self.incremental.max_touched_per_tick

    def _touch(self, poses: IntArray, base: _Base, state: _State) -> None:
        """Add V0 poses to T0 and grow ``G^-1`` (``G = E^T H0^-1 E``) by bordering.

        The new columns ``H0^-1 E_new`` are one multi-column solve with the
        kept factor; ``G^-1`` grows through the Schur complement of the new
        block, ``O(t^2 k)`` instead of a fresh ``O(t^3)`` inversion.
        """
        new = [
            int(p)
            for p in np.unique(poses)
            if p < base.n_poses and base.col0[p] >= 0 and int(p) not in state.touched_pos
        ]
        if not new or base.backend is None:
            return
        t_old = 3 * len(state.touched)
        for p in new:
            state.touched_pos[p] = len(state.touched)
            state.touched.append(p)
        t = 3 * len(state.touched)
        cols = _unit_columns(base.backend, base.n0, _scalar_rows(base.col0[np.asarray(new)]))
        rows = _scalar_rows(base.col0[np.asarray(state.touched)])
        c_old = cols[rows[:t_old]]  # G[old, new]
        d_new = cols[rows[t_old:]]
        d_new = 0.5 * (d_new + d_new.T)  # G[new, new]
        g_inv_old = state.g_inv
        gc = g_inv_old @ c_old  # (t_old, k)
        schur = d_new - c_old.T @ gc
        s_factor = sla.cho_factor(schur, lower=True, check_finite=False)  # LinAlgError: fallback
        s_inv = sla.cho_solve(s_factor, np.eye(t - t_old), check_finite=False)
        g_inv = np.empty((t, t))
        tmp = gc @ s_inv
        g_inv[:t_old, :t_old] = g_inv_old + tmp @ gc.T
        g_inv[:t_old, t_old:] = -tmp
        g_inv[t_old:, :t_old] = -tmp.T
        g_inv[t_old:, t_old:] = s_inv
        state.g_inv = 0.5 * (g_inv + g_inv.T)
        state.t_rows = rows

    def _reduced_step(
        self, graph: PoseGraph, meas: factors.Measurements, loop_mask: NDArray[np.bool_]
    ) -> None:
        """One Gauss-Newton step: active factors relinearized, the base kept."""
        base, state = self._base, self._state
        assert base is not None and state is not None
        n_poses = graph.num_poses
        n0 = base.n_poses
        act = state.active
        fi_ext, fj = self._fi_ext[act], graph.factor_j[act]
        world = n_poses
        # T0: old poses of active factors, and the newest pose (for its marginal).
        endpoints = np.concatenate([fi_ext, fj, [n_poses - 1]])
        endpoints = endpoints[(endpoints < n0) & (endpoints != world)]
        self._touch(endpoints, base, state)
        t_blocks = len(state.touched)
        free_new = np.arange(n0, n_poses)
        block_of = np.full(n_poses + 1, -1, dtype=np.int64)
        if t_blocks:
            block_of[np.asarray(state.touched)] = np.arange(t_blocks)
        block_of[free_new] = t_blocks + np.arange(free_new.shape[0])
        size = 3 * (t_blocks + free_new.shape[0])
        t = 3 * t_blocks
        poses_ext = state.ref + state.delta
        poses_ext[world] = 0.0
        cur = linearize_subset(
            fi_ext, fj, loop_mask[act], subset_measurements(meas, act), poses_ext, self.options
        )
        # Gradient in delta coordinates at d = 0: g - H d_p (d_p: deltas at the point).
        d_i, d_j = state.delta[fi_ext], state.delta[fj]
        gi = cur.gi - _mv(cur.hii, d_i) - _mv(cur.hij, d_j)
        gj = cur.gj - _mv(cur.hij.transpose(0, 2, 1), d_i) - _mv(cur.hjj, d_j)
        hii, hjj, hij = cur.hii, cur.hjj, cur.hij
        from_base = np.flatnonzero(act < base.n_factors)
        if from_base.size:
            # Activated old factors: remove their frozen (theta0) part from H0.
            src = act[from_base]
            ref_ext = state.ref.copy()
            ref_ext[world] = 0.0
            old = linearize_subset(
                self._fi_ext[src],
                graph.factor_j[src],
                loop_mask[src],
                subset_measurements(meas, src),
                ref_ext,
                self.options,
            )
            hii[from_base] -= old.hii
            hjj[from_base] -= old.hjj
            hij[from_base] -= old.hij
            gi[from_base] -= old.gi
            gj[from_base] -= old.gj
        self_loop = fi_ext == fj
        bi = np.where(self_loop, -1, block_of[fi_ext])
        bj = np.where(self_loop, -1, block_of[fj])
        rows, cols, vals = [], [], []
        for blocks, bl_r, bl_c in ((hii, bi, bi), (hjj, bj, bj), (hij, bi, bj), (hij, bi, bj)):
            ok = (bl_r >= 0) & (bl_c >= 0)
            r3, c3, v3 = _block_coo(blocks[ok], bl_r[ok], bl_c[ok])
            if len(rows) == 3:  # the transpose of Hij
                r3, c3 = c3, r3
            rows.append(r3)
            cols.append(c3)
            vals.append(v3)
        rhs = np.zeros(size)
        for g, bl in ((gi, bi), (gj, bj)):
            ok = bl >= 0
            np.add.at(rhs, _scalar_rows(bl[ok]), -g[ok].ravel())
        r_all, c_all, v_all = np.concatenate(rows), np.concatenate(cols), np.concatenate(vals)
        # K = [G^-1 + D, B; B^T, C]: D, B, C from the active factors.
        in_t, in_w = r_all < t, r_all >= t
        a_mat = state.g_inv.copy() if t else np.zeros((0, 0))
        sel = in_t & (c_all < t)
        np.add.at(a_mat, (r_all[sel], c_all[sel]), v_all[sel])
        sel = in_t & (c_all >= t)
        b_mat = sp.csr_matrix((v_all[sel], (r_all[sel], c_all[sel] - t)), shape=(t, size - t))
        sel = in_w & (c_all >= t)
        reduced = _Reduced(t, a_mat, b_mat, None, None, {})
        if size > t:
            c_lower = _lower_csc(r_all[sel] - t, c_all[sel] - t, v_all[sel], size - t)
            kind = "cholmod" if linear.HAVE_CHOLMOD else "scipy"
            reduced.c_backend = linear.make_cholesky(
                kind, size - t, c_lower.indptr.astype(np.int64), c_lower.indices.astype(np.int64)
            )
            reduced.c_lower = c_lower
            reduced.c_backend.set_values(c_lower.data)
            reduced.c_backend.factorize()  # NotPositiveDefiniteError: fallback
        reduced.factor_schur()
        r = rhs.copy()
        if t:
            r[:t] += state.g_inv @ base.u0[state.t_rows]
        z = reduced.solve_columns(r[:, None])[:, 0]
        if not np.all(np.isfinite(z)):
            raise _BadUpdateError("non-finite reduced step")
        y, d_w = z[:t], z[t:]
        # Back-substitution into V0: d0 = u0 + H0^-1 E (b_T - D y - B d_W).
        d0 = base.u0
        if t and base.backend is not None:
            coupling = (a_mat - state.g_inv) @ y + b_mat @ d_w
            corr = np.zeros(base.n0)
            corr[state.t_rows] = rhs[:t] - coupling
            d0 = base.u0 + base.backend.solve(corr)
            gap = float(np.abs(d0[state.t_rows] - y).max())
            scale = max(1.0, float(np.abs(y).max()))
            if not math.isfinite(gap) or gap > 1e-6 * scale:
                raise _BadUpdateError(f"reduced solve inconsistent by {gap:.3g}")
        delta = state.delta
        v0_free = np.flatnonzero(base.col0 >= 0)
        s0 = d0 - delta[v0_free].ravel()
        s_red = np.concatenate(
            [s0[state.t_rows] if t else np.zeros(0), d_w - delta[free_new].ravel()]
        )
        self._predicted = _quad_lower(base.h0, s0) + reduced.model_quad(s_red, state.g_inv)
        delta[v0_free] = d0.reshape(-1, 3)
        if free_new.size:
            delta[free_new] = d_w.reshape(-1, 3)
        index_of_pose = dict(state.touched_pos)
        for k, p in enumerate(free_new):
            index_of_pose[int(p)] = t_blocks + k
        reduced.index_of_pose = index_of_pose
        self._reduced = reduced


@dataclass
class _Reduced:
    """The factored reduced system ``K = [A, B; B^T, C]`` of the last step.

    ``A`` (T0 part, dense), ``B`` (sparse coupling), ``C`` (W part, sparse,
    CHOLMOD); solved through the dense Schur complement ``S = A - B C^-1 B^T``.
    """

    t: int
    a_mat: FloatArray
    b_mat: sp.csr_matrix
    c_backend: linear.SparseCholesky | None
    s_factor: tuple | None
    index_of_pose: dict[int, int]  # pose -> block of K
    c_lower: sp.csc_matrix | None = None

    def model_quad(self, x: FloatArray, g_inv: FloatArray) -> float:
        """``x^T (K - blockdiag(G^-1, 0)) x``: the active factors' part of ``x^T H x``."""
        t = self.t
        x_t, x_w = x[:t], x[t:]
        out = float(x_t @ ((self.a_mat - g_inv) @ x_t)) if t else 0.0
        if t and x_w.size:
            out += 2.0 * float(x_t @ (self.b_mat @ x_w))
        if self.c_lower is not None:
            out += _quad_lower(self.c_lower, x_w)
        return out

    def factor_schur(self) -> None:
        """Cholesky of ``S`` (LinAlgError when not positive definite)."""
        if not self.t:
            return
        s_mat = self.a_mat
        if self.c_backend is not None and self.b_mat.nnz:
            cb = self.c_backend.solve_columns(self.b_mat.T.toarray())  # C^-1 B^T
            s_mat = s_mat - self.b_mat @ cb
        self.s_factor = sla.cho_factor(0.5 * (s_mat + s_mat.T), lower=True, check_finite=False)

    def solve_columns(self, rhs: FloatArray) -> FloatArray:
        """``K^-1 rhs`` for ``(size, k)`` ``rhs``."""
        t = self.t
        r_t, r_w = rhs[:t], rhs[t:]
        c_inv_rw = self.c_backend.solve_columns(r_w) if self.c_backend is not None else r_w
        z_t = np.zeros((t, rhs.shape[1]))
        if t:
            assert self.s_factor is not None
            z_t = sla.cho_solve(self.s_factor, r_t - self.b_mat @ c_inv_rw, check_finite=False)
        z_w = c_inv_rw
        if self.c_backend is not None and t:
            z_w = c_inv_rw - self.c_backend.solve_columns(np.asarray(self.b_mat.T @ z_t))
        return np.vstack([z_t, z_w])


class _BadUpdateError(ArithmeticError):
    """The incremental update is not usable; the batch solver takes over."""


class _FactorIndex:
    """The three structure fields :func:`posegraph_ros.core.factors.evaluate` reads."""

    def __init__(self, fi: IntArray, fj: IntArray, loop_mask: NDArray[np.bool_]) -> None:
        self.fi, self.fj, self.loop_mask = fi, fj, loop_mask


def _mv(blocks: FloatArray, vectors: FloatArray) -> FloatArray:
    """``(K, 3)`` products of ``(K, 3, 3)`` blocks with ``(K, 3)`` vectors."""
    return np.einsum("kab,kb->ka", blocks, vectors)


def _scalar_rows(blocks: IntArray) -> IntArray:
    """Scalar indices ``3b + 0..2`` of block indices ``b``."""
    return (3 * np.asarray(blocks, dtype=np.int64)[:, None] + np.arange(3)).ravel()


def _block_coo(
    blocks: FloatArray, block_rows: IntArray, block_cols: IntArray
) -> tuple[IntArray, IntArray, FloatArray]:
    """Scalar COO triplets of ``(K, 3, 3)`` blocks at block positions."""
    r = (3 * block_rows[:, None, None] + np.arange(3)[None, :, None]).repeat(3, axis=2)
    c = (3 * block_cols[:, None, None] + np.arange(3)[None, None, :]).repeat(3, axis=1)
    return r.ravel(), c.ravel(), blocks.ravel()


def _unit_columns(backend: linear.SparseCholesky, n: int, index: IntArray) -> FloatArray:
    """``(n, k)`` columns ``index`` of ``A^-1`` from a factorization of ``A``.

    With CHOLMOD the unit right-hand sides are written straight into a
    column-major cvxopt buffer and solved in place (no transposed copies of
    the ``(n, k)`` block, which cost as much as the solve at 10,000 poses).
    """
    k = index.shape[0]
    if isinstance(backend, linear.CholmodCholesky):
        buffer = linear.cvxopt.matrix(0.0, (n, k))
        view = np.asarray(buffer)  # (n, k), column-major, shares the buffer
        view[index, np.arange(k)] = 1.0
        linear.cholmod.solve(backend._factor, buffer)
        return view
    units = np.zeros((n, k))
    units[index, np.arange(k)] = 1.0
    return backend.solve_columns(units)


def _quad_lower(lower: sp.csc_matrix, x: FloatArray) -> float:
    """``x^T A x`` for the symmetric ``A`` stored as its lower triangle."""
    return float(2.0 * (x @ (lower @ x)) - (lower.diagonal() * x) @ x)


def _lower_csc(rows: IntArray, cols: IntArray, vals: FloatArray, n: int) -> sp.csc_matrix:
    """Lower triangle of the symmetric matrix given by full COO triplets (duplicates summed).

    Every diagonal entry is present (zero if nothing lands there) and explicit
    zeros are kept: the Cholesky back ends want the diagonal in the pattern.
    """
    keep = rows >= cols
    diag = np.arange(n, dtype=np.int64)
    r = np.concatenate([rows[keep], diag])
    c = np.concatenate([cols[keep], diag])
    v = np.concatenate([vals[keep], np.zeros(n)])
    out = sp.coo_matrix((v, (r, c)), shape=(n, n)).tocsc()
    out.sum_duplicates()
    out.sort_indices()
    return out


def _sym_rows_times(lower: sp.csc_matrix, z: FloatArray, t: int) -> FloatArray:
    """Rows ``0..t-1`` of ``A z`` for the symmetric ``A`` stored as its lower triangle."""
    full = lower @ z + lower.T @ z - lower.diagonal() * z
    return full[:t]

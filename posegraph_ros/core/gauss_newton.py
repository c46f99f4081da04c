"""The Gauss-Newton iteration with a Levenberg-Marquardt safeguard, and its result.

Step control: the undamped (Gauss-Newton) step first; if it raises the cost,
the same step at half length; only then Levenberg-Marquardt damping. Once an
undamped step has nearly converged, the next step reuses its factorization (a
chord step). The loop works on a structure from :mod:`posegraph_ros.core.sparsity`
and the per-factor values of :mod:`posegraph_ros.core.factors`; its stop rules are
:class:`SolverOptions`, its outcome a :class:`SolveResult` with the wall time of
each phase in a nested :class:`SolveTimers`.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from posegraph_ros.core import linear, se2
from posegraph_ros.core.factors import (
    ROBUST_KERNELS,
    Linearization,
    Measurements,
    all_finite,
    evaluate,
)
from posegraph_ros.core.sparsity import Structure, assemble_both, assemble_gradient

_LOG = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

LINEAR_SOLVERS = ("auto", "cholmod", "scipy")


@dataclass(frozen=True)
class SolverOptions:
    """Stopping rules, linear back end, robust kernel and LM damping.

    Attributes:
        max_iterations: cap on outer iterations (one linear system each,
            plus re-solves of rejected steps).
        rel_chi2_tol: stop when an accepted step lowers the cost by less than
            this fraction.
        step_tol: stop when the step's Euclidean norm is below this.
        linear_solver: ``"cholmod"`` (cvxopt), ``"scipy"`` or ``"auto"``.
        robust_kernel: ``"none"``, ``"huber"``, ``"cauchy"`` or ``"dcs"``;
            applied to ``FactorKind.LOOP`` factors only.
        robust_scale: kernel width in sqrt(chi2) units (for DCS: Phi, chi2 units).
        initial_lambda: LM damping ``lambda`` (relative to ``diag(H)``) used
            after the first rejected step or failed factorization; 0 before
            that (pure Gauss-Newton).
        lambda_factor: damping multiplier on rejection, divisor on acceptance.
        max_lambda: give up raising the damping beyond this.
        max_factorization_retries: damping raises allowed for non-positive
            definite systems within one solve before failing.
        reuse_factorization: once an undamped step lowered the cost by less
            than ``chord_rel_decrease`` (relative), try the next step with
            that factorization before computing a new one (a chord step: one
            triangular solve instead of a factorization; with quadratic
            convergence it is usually the final, confirming step).
        chord_rel_decrease: threshold for the chord step.
        max_time_s: wall-time budget of one solve, checked after each outer
            iteration (at least one runs); 0 = none. A solve stopped by it
            returns reason ``time_limit`` with the last accepted poses.
        backtrack_factor: a rejected undamped (Gauss-Newton) step is tried
            once more at this fraction of its length, in the same direction,
            before the damping is raised: one cost evaluation instead of a
            damped factorization. 0 disables. Marquardt damping shortens the
            step most along the soft, long-chain directions a poor start has
            to move along, the shortened Gauss-Newton step keeps them (MIT
            from the file's values: chi2 878 after 100 iterations without
            it, the minimum 770.66 after 18 with 0.5).
    """

    max_iterations: int = 100
    rel_chi2_tol: float = 1e-6
    step_tol: float = 1e-9
    linear_solver: str = "auto"
    robust_kernel: str = "none"
    robust_scale: float = 1.0
    initial_lambda: float = 1e-5
    lambda_factor: float = 10.0
    max_lambda: float = 1e10
    max_factorization_retries: int = 20
    reuse_factorization: bool = True
    chord_rel_decrease: float = 1e-2
    backtrack_factor: float = 0.5
    max_time_s: float = 0.0

    def __post_init__(self) -> None:
        if self.robust_kernel not in ROBUST_KERNELS:
            raise ValueError(f"robust_kernel must be one of {ROBUST_KERNELS}")
        if self.linear_solver not in LINEAR_SOLVERS:
            raise ValueError(f"linear_solver must be one of {LINEAR_SOLVERS}")
        if self.max_iterations < 0 or not self.robust_scale > 0.0:
            raise ValueError("max_iterations must be >= 0 and robust_scale > 0")
        if not (self.initial_lambda > 0.0 and self.lambda_factor > 1.0):
            raise ValueError("initial_lambda must be > 0 and lambda_factor > 1")
        if not 0.0 <= self.backtrack_factor < 1.0:
            raise ValueError("backtrack_factor must be in [0, 1)")
        if not self.max_time_s >= 0.0:
            raise ValueError("max_time_s must be >= 0")


@dataclass(frozen=True)
class SolveTimers:
    """Wall time of one solve by phase, seconds.

    Attributes:
        total_s: the whole solve.
        setup_s: pattern, scatter map and symbolic analysis (0 when the
            cached structure was reused).
        linearize_s: residuals, Jacobians and block products.
        evaluate_s: the part of ``linearize_s`` spent on residuals and costs
            (every evaluation, rejected candidates included).
        gradient_s: the part spent on per-factor ``J^T Omega e``.
        blocks_s: the part spent on per-factor ``J^T Omega J``.
        assemble_s: scatter into the CSC data array, damping, refill.
        factorize_s: numeric factorizations.
        solve_s: triangular solves.
    """

    total_s: float = 0.0
    setup_s: float = 0.0
    linearize_s: float = 0.0
    evaluate_s: float = 0.0
    gradient_s: float = 0.0
    blocks_s: float = 0.0
    assemble_s: float = 0.0
    factorize_s: float = 0.0
    solve_s: float = 0.0


@dataclass(frozen=True)
class SolveResult:
    """Outcome of one solve.

    Attributes:
        poses_xyt: ``(N, 3)`` optimized poses (fixed poses unchanged).
        iterations: outer iterations run.
        initial_chi2: cost at the start (robust-weighted if a kernel is set).
        final_chi2: cost at the returned poses.
        reason: why it stopped: ``rel_chi2``, ``step``, ``max_iterations``,
            ``time_limit``, ``max_lambda``, ``zero_chi2``, ``no_factors``,
            ``no_free_poses`` or ``error: ...``.
        success: False only for ``error: ...`` (poses are then the last
            accepted ones).
        timers: wall time per phase.
        loop_weights: ``(M,)`` final robust weight per factor (1 for non-loop
            factors), or None without a kernel.
        rejected_steps: steps rejected by the LM safeguard.
        linear_solver: back end used (``incremental`` for an incremental tick).
        anchored_pose0: True when pose 0 was held to fix the gauge.
        factorizations: numeric factorizations run (failed ones included).
        linearizations: residual + Jacobian evaluations run.
        chord_steps: iterations that reused the previous factorization.
        gradient_products: per-factor gradient computations run.
        block_products: per-factor block computations run (one per linear
            system built).
    """

    poses_xyt: FloatArray
    iterations: int
    initial_chi2: float
    final_chi2: float
    reason: str
    success: bool
    timers: SolveTimers = field(default_factory=SolveTimers)
    loop_weights: FloatArray | None = None
    rejected_steps: int = 0
    linear_solver: str = ""
    anchored_pose0: bool = False
    factorizations: int = 0
    linearizations: int = 0
    chord_steps: int = 0
    gradient_products: int = 0
    block_products: int = 0

    def full_linearization_s(self) -> float:
        """Mean cost of one full linearization inside this solve, seconds.

        One evaluation (residuals, cost) plus one gradient and one block
        product, each averaged over the times it ran; 0 if none ran. The
        per-solve measurement columns are left out (a one-off, not an
        iteration cost).
        """
        t = self.timers
        parts = (
            (t.evaluate_s, self.linearizations),
            (t.gradient_s, self.gradient_products),
            (t.blocks_s, self.block_products),
        )
        return sum(s / n for s, n in parts if n)

    def to_dict(self, include_arrays: bool = False) -> dict:
        """JSON-ready flat dict; poses and weights only when ``include_arrays``.

        The keys and their order are those of the record ``posegraph-optimize``
        writes (a public format): the timers flattened as ``time_<phase>_s``,
        the total as ``time_s``.
        """
        t = self.timers
        out = {
            "iterations": self.iterations,
            "initial_chi2": self.initial_chi2,
            "final_chi2": self.final_chi2,
            "reason": self.reason,
            "success": self.success,
            "time_linearize_s": t.linearize_s,
            "time_assemble_s": t.assemble_s,
            "time_factorize_s": t.factorize_s,
            "time_solve_s": t.solve_s,
            "time_s": t.total_s,
            "time_setup_s": t.setup_s,
            "rejected_steps": self.rejected_steps,
            "linear_solver": self.linear_solver,
            "anchored_pose0": self.anchored_pose0,
            "factorizations": self.factorizations,
            "linearizations": self.linearizations,
            "chord_steps": self.chord_steps,
            "time_evaluate_s": t.evaluate_s,
            "time_gradient_s": t.gradient_s,
            "time_blocks_s": t.blocks_s,
            "gradient_products": self.gradient_products,
            "block_products": self.block_products,
        }
        if include_arrays:
            out["poses_xyt"] = np.asarray(self.poses_xyt).tolist()
            weights = self.loop_weights
            out["loop_weights"] = None if weights is None else np.asarray(weights).tolist()
        for key, value in out.items():
            if isinstance(value, np.generic):
                out[key] = value.item()
        return out


class Timers:
    """Wall time per phase and work counts, accumulated during one solve (seconds)."""

    def __init__(self) -> None:
        self.linearize = self.assemble = self.factorize = self.solve = self.setup = 0.0
        self.evaluate = self.gradient = self.blocks = 0.0
        self.n_linearize = self.n_factorize = self.n_gradient = self.n_blocks = 0

    def record(self, total_s: float) -> SolveTimers:
        """The frozen :class:`SolveTimers` of these totals and the whole solve's ``total_s``."""
        return SolveTimers(
            total_s=total_s,
            setup_s=self.setup,
            linearize_s=self.linearize,
            evaluate_s=self.evaluate,
            gradient_s=self.gradient,
            blocks_s=self.blocks,
            assemble_s=self.assemble,
            factorize_s=self.factorize,
            solve_s=self.solve,
        )


def _candidate(poses_ext: FloatArray, free_index: slice | IntArray, step: FloatArray) -> FloatArray:
    """A copy of ``poses_ext`` with ``step`` added to the free rows.

    The angles are not wrapped here: every use inside the solve goes through
    ``cos``/``sin`` or the wrapped residual, so a multiple of 2 pi changes
    nothing, and one :func:`_wrap_free_angles` at the end replaces a wrap per
    candidate (15-30 us each on MIT/CSAIL).

    Args:
        poses_ext: ``(N + 1, 3)`` poses with the world row.
        free_index: the free rows (a slice in the usual case).
        step: ``(3F,)`` increments of the free poses.

    Returns:
        The ``(N + 1, 3)`` candidate.
    """
    candidate = poses_ext.copy()
    if isinstance(free_index, slice):  # a view: add in place, no gather
        candidate[free_index] += step.reshape(-1, 3)
    else:
        candidate[free_index] = poses_ext[free_index] + step.reshape(-1, 3)
    return candidate


def _wrap_free_angles(poses_xyt: FloatArray, free_index: slice | IntArray) -> None:
    """Wrap the free poses' angles to (-pi, pi] in place, as ``se2.wrap_angle``.

    ``se2.wrap_angle``'s exact values (not those of the residuals' fast wrap,
    which can differ in the last bit): results saved and re-wrapped on loading
    must stay bit-identical, and ``wrap_angle`` is idempotent. Fixed poses keep their
    given values.
    """
    poses_xyt[free_index, 2] = se2.wrap_angle(poses_xyt[free_index, 2])


@dataclass(frozen=True)
class LoopOutcome:
    """What :meth:`GaussNewton.run` leaves behind.

    Attributes:
        result: the solve's result (``timers.total_s`` from the ``t_start`` given).
        final: the linearization at the returned poses.
        converged_undamped_factor: True when the back end holds an undamped
            factorization from this converged solve (reusable for marginals).
    """

    result: SolveResult
    final: Linearization
    converged_undamped_factor: bool


class GaussNewton:
    """The GN/LM iteration of one solve over a built :class:`Structure`."""

    def __init__(self, options: SolverOptions) -> None:
        self.options = options
        # True while the back end's last factorization is of the undamped system.
        self._last_factor_undamped = False

    def _load(self, st: Structure, data: FloatArray, lam: float) -> None:
        """Refill the factorization's values with ``H + lam * D``.

        ``D`` is ``diag(H)`` (Marquardt scaling keeps the damping invariant
        to the very different magnitudes of the information entries, csail:
        1 to 4e8) with a floor for an exactly zero diagonal.
        """
        assert st.backend is not None
        if lam > 0.0:
            data = data.copy()
            diag = data[st.diag_pos]
            floor = 1e-12 * max(float(diag.max()), 1e-300)
            data[st.diag_pos] = diag + lam * np.maximum(diag, floor)
        st.backend.set_values(data)

    def _evaluate_timed(
        self, st: Structure, meas: Measurements, poses_ext: FloatArray, timers: Timers
    ) -> Linearization:
        """Cost of ``poses_ext``; products follow in :meth:`_products_timed` if needed."""
        start = time.perf_counter()
        lin = evaluate(st, meas, poses_ext, self.options)
        elapsed = time.perf_counter() - start
        timers.linearize += elapsed
        timers.evaluate += elapsed
        timers.n_linearize += 1
        return lin

    @staticmethod
    def _products_timed(lin: Linearization, timers: Timers, blocks: bool) -> None:
        """Gradient (and block) values of a linearization, counted as linearization."""
        if lin.g_values is None:
            timers.gradient += GaussNewton._timed_linearization(lin.ensure_gradient, timers)
            timers.n_gradient += 1
        if blocks and lin.h_values is None:
            timers.blocks += GaussNewton._timed_linearization(lin.ensure_blocks, timers)
            timers.n_blocks += 1

    @staticmethod
    def _timed_linearization(compute: Callable[[], None], timers: Timers) -> float:
        """Run ``compute``, add its wall time to the linearization total and return it."""
        start = time.perf_counter()
        compute()
        elapsed = time.perf_counter() - start
        timers.linearize += elapsed
        return elapsed

    def run(
        self,
        st: Structure,
        meas: Measurements,
        poses_ext: FloatArray,
        timers: Timers,
        t_start: float,
        deadline: float = math.inf,
    ) -> LoopOutcome:
        """The GN/LM loop from ``poses_ext`` (``(N + 1, 3)``, left unchanged).

        Args:
            st: the structure (pattern, scatter map, factorization back end).
            meas: the factors' measurements.
            poses_ext: ``(N + 1, 3)`` starting poses with the world row.
            timers: the solve's totals so far (the structure's setup, the
                measurement columns); the loop adds to them.
            t_start: ``time.perf_counter()`` at the start of the solve, for
                ``timers.total_s``.
            deadline: ``time.perf_counter()`` value after which no new outer
                iteration starts (``SolverOptions.max_time_s``).

        Returns:
            The result, the final linearization and the factorization's state.
        """
        self._last_factor_undamped = False
        opts = self.options
        start_poses = poses_ext
        lin = self._evaluate_timed(st, meas, poses_ext, timers)
        initial_cost = lin.cost
        reason, success, iterations, rejected, retries = "max_iterations", True, 0, 0, 0
        damping = _Damping(opts)
        if st.n == 0:
            reason = "no_free_poses"
        elif lin.cost == 0.0:
            reason = "zero_chi2"
        # A factorization of the undamped system from the previous iteration,
        # reusable for one chord step once the iteration has nearly converged.
        chord_ready, last_rel_decrease, chord_steps = False, np.inf, 0
        while reason == "max_iterations" and iterations < opts.max_iterations:
            if iterations and time.perf_counter() > deadline:
                reason = "time_limit"
                break
            iterations += 1
            if chord_ready and last_rel_decrease < opts.chord_rel_decrease:
                chord_ready = False  # at most one chord step per factorization
                # A chord step needs the gradient only; H follows if it fails.
                self._products_timed(lin, timers, blocks=False)
                start = time.perf_counter()
                grad = assemble_gradient(st, lin)
                timers.assemble += time.perf_counter() - start
                outcome = self._try_chord_step(st, meas, poses_ext, lin, grad, timers)
                if outcome is not None:
                    poses_ext, lin, last_rel_decrease, reason = outcome
                    chord_steps += 1
                    continue
            self._products_timed(lin, timers, blocks=True)
            start = time.perf_counter()
            data, grad = assemble_both(st, lin)
            timers.assemble += time.perf_counter() - start
            while True:  # one outer iteration: retry with more damping until accepted
                lam_used = damping.lam
                step = self._damped_step(st, data, grad, lam_used, timers)
                if step is None:
                    retries += 1
                    if not damping.reject() or retries > opts.max_factorization_retries:
                        reason = (
                            f"error: system not positive definite after {retries} damping increases"
                        )
                        success = False
                        break
                    continue
                if math.sqrt(float(step @ step)) < opts.step_tol:
                    reason = "step"
                    break
                candidate = _candidate(poses_ext, st.free_index, step)
                new = self._evaluate_timed(st, meas, candidate, timers)
                if (
                    lam_used == 0.0
                    and opts.backtrack_factor > 0.0
                    and not (new.cost - lin.cost <= opts.rel_chi2_tol * lin.cost)
                ):
                    # The Gauss-Newton step overshot (or is not finite): try
                    # it shorter before damping.
                    rejected += 1
                    candidate = _candidate(poses_ext, st.free_index, opts.backtrack_factor * step)
                    new = self._evaluate_timed(st, meas, candidate, timers)
                if math.isfinite(new.cost) and new.cost < lin.cost:
                    last_rel_decrease = (lin.cost - new.cost) / lin.cost
                    damping.accept()
                    poses_ext, lin = candidate, new
                    chord_ready = lam_used == 0.0 and opts.reuse_factorization
                    if last_rel_decrease < opts.rel_chi2_tol:
                        reason = "rel_chi2"
                    break
                if math.isfinite(new.cost) and new.cost - lin.cost <= opts.rel_chi2_tol * lin.cost:
                    # No measurable change either way: converged to round-off.
                    reason = "rel_chi2"
                    break
                rejected += 1
                if not damping.reject():
                    reason = "max_lambda"
                    break
        weights = None
        if opts.robust_kernel != "none":
            weights = lin.weights
        converged_undamped = self._last_factor_undamped and reason in ("rel_chi2", "step")
        poses_xyt = poses_ext[:-1].copy()
        if poses_ext is not start_poses:  # a step was accepted
            _wrap_free_angles(poses_xyt, st.free_index)
        result = SolveResult(
            poses_xyt=poses_xyt,
            iterations=iterations,
            initial_chi2=initial_cost,
            final_chi2=lin.cost,
            reason=reason,
            success=success,
            timers=timers.record(total_s=time.perf_counter() - t_start),
            loop_weights=weights,
            rejected_steps=rejected,
            linear_solver=st.linear_solver,
            anchored_pose0=st.anchored_pose0,
            factorizations=timers.n_factorize,
            linearizations=timers.n_linearize,
            chord_steps=chord_steps,
            gradient_products=timers.n_gradient,
            block_products=timers.n_blocks,
        )
        return LoopOutcome(result, lin, converged_undamped)

    def _try_chord_step(
        self,
        st: Structure,
        meas: Measurements,
        poses_ext: FloatArray,
        lin: Linearization,
        grad: FloatArray,
        timers: Timers,
    ) -> tuple[FloatArray, Linearization, float, str] | None:
        """A step with the previous iteration's factorization (simplified Newton).

        Near the minimum the Hessian barely changes between iterations, so
        the last factorization gives almost the Gauss-Newton step for the
        new gradient at the cost of one triangular solve. Accepted only if
        it lowers the cost.

        Returns:
            ``(new poses, new linearization, relative decrease, reason)``, or
            None when the step is not usable (a fresh factorization follows).
        """
        assert st.backend is not None
        start = time.perf_counter()
        step = st.backend.solve(-grad)
        timers.solve += time.perf_counter() - start
        if not all_finite(step):
            return None
        candidate = _candidate(poses_ext, st.free_index, step)
        new = self._evaluate_timed(st, meas, candidate, timers)
        if not (math.isfinite(new.cost) and new.cost < lin.cost):
            return None
        rel_decrease = (lin.cost - new.cost) / lin.cost
        reason = "rel_chi2" if rel_decrease < self.options.rel_chi2_tol else "max_iterations"
        return candidate, new, rel_decrease, reason

    def _damped_step(
        self,
        st: Structure,
        data: FloatArray,
        grad: FloatArray,
        lam: float,
        timers: Timers,
    ) -> FloatArray | None:
        """Solve ``(H + lam D) dx = -g``; None when not positive definite or not finite."""
        assert st.backend is not None
        start = time.perf_counter()
        self._load(st, data, lam)
        timers.assemble += time.perf_counter() - start
        start = time.perf_counter()
        timers.n_factorize += 1
        self._last_factor_undamped = False
        try:
            st.backend.factorize()
        except linear.NotPositiveDefiniteError as err:
            timers.factorize += time.perf_counter() - start
            _LOG.debug("factorization failed at lambda=%g: %s", lam, err)
            return None
        timers.factorize += time.perf_counter() - start
        self._last_factor_undamped = lam == 0.0
        start = time.perf_counter()
        step = st.backend.solve(-grad)
        timers.solve += time.perf_counter() - start
        if not all_finite(step):
            return None
        return step


class _Damping:
    """Levenberg-Marquardt damping: 0 (pure Gauss-Newton) until a step fails.

    A rejected step (or a failed factorization) raises lambda to
    ``initial_lambda``, then by ``lambda_factor``; an accepted step lowers it
    by the same factor, back to 0 once it reaches ``initial_lambda``. An
    undamped step that raises the cost is first retried shorter
    (``SolverOptions.backtrack_factor``); lambda goes up only if that fails
    too. (Tried on the shared datasets: Nielsen's gain-ratio update needed 2x
    the iterations on MIT from the chordal start and did no better elsewhere;
    from MIT's file values neither it nor keeping lambda for k accepts, other
    factors, a floor on diag(H) or the relative tolerance 1e-5 reached the
    minimum within 100 iterations or 0.5x GTSAM's time.)
    """

    def __init__(self, options: SolverOptions) -> None:
        self.options = options
        self.lam = 0.0

    def accept(self) -> None:
        """Lower the damping after an accepted step."""
        if self.lam > self.options.initial_lambda:
            self.lam /= self.options.lambda_factor
        else:
            self.lam = 0.0

    def reject(self) -> bool:
        """Raise the damping; False once it exceeds ``max_lambda``."""
        self.lam = max(self.lam * self.options.lambda_factor, self.options.initial_lambda)
        return self.lam <= self.options.max_lambda

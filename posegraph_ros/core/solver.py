"""Sparse Gauss-Newton with a Levenberg-Marquardt safeguard over a PoseGraph.

Residual of a relative factor (the g2o one): ``e = t2v(Z^-1 Xi^-1 Xj)``; a prior
is the same residual from a fixed "world" pose at the origin, ``t2v(Z^-1 X)``.
Poses are updated additively (``x + dx``), as g2o's VertexSE2, and the
Jacobians below are exact for that retraction; the free headings are wrapped
to (-pi, pi] once, on the returned poses.

Per structure change (new poses/factors, changed fixed set) the solver builds
the lower-triangular CSC pattern of ``H = J^T Omega J`` over the free poses, a
scatter map from every per-factor 3x3 block entry to its slot in the CSC data
array, and the symbolic factorization. Each iteration then only computes the
per-factor blocks in closed form (vectorized over factors), sums them into the
data array with one ``np.bincount``, and reruns the numeric factorization.

Step control: the undamped (Gauss-Newton) step first; if it raises the cost,
the same step at half length; only then Levenberg-Marquardt damping.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.sparse.csgraph import connected_components

from posegraph_ros.core import linear, se2
from posegraph_ros.core.graph import FactorKind, PoseGraph

_LOG = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

ROBUST_KERNELS = ("none", "huber", "cauchy", "dcs")
LINEAR_SOLVERS = ("auto", "cholmod", "scipy")

# Lower-triangle entries (row, col) of a 3x3 diagonal block, in value-row order.
_LOWER_3X3 = ((0, 0), (1, 0), (1, 1), (2, 0), (2, 1), (2, 2))
# All entries (row, col) of an off-diagonal block, row-major.
_FULL_3X3 = tuple((r, c) for r in range(3) for c in range(3))
# Value rows per factor: Hii lower (6), Hjj lower (6), Hij full (9).
_N_BLOCK_VALUES = 21


class SolverError(RuntimeError):
    """The problem cannot be solved as posed."""


class DisconnectedGraphError(SolverError):
    """Some poses are not linked by factors to any fixed pose or prior."""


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


@dataclass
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
        time_linearize_s: residuals, Jacobians and block products.
        time_assemble_s: scatter into the CSC data array, damping, refill.
        time_factorize_s: numeric factorizations.
        time_solve_s: triangular solves.
        time_s: the whole solve, wall clock.
        loop_weights: ``(M,)`` final robust weight per factor (1 for non-loop
            factors), or None without a kernel.
        time_setup_s: pattern, scatter map and symbolic analysis (0 when the
            cached structure was reused).
        rejected_steps: steps rejected by the LM safeguard.
        linear_solver: back end used.
        anchored_pose0: True when pose 0 was held to fix the gauge.
        factorizations: numeric factorizations run (failed ones included).
        linearizations: residual + Jacobian evaluations run.
        chord_steps: iterations that reused the previous factorization.
        time_evaluate_s: the part of ``time_linearize_s`` spent on residuals
            and costs (every evaluation, rejected candidates included).
        time_gradient_s: the part spent on per-factor ``J^T Omega e``.
        time_blocks_s: the part spent on per-factor ``J^T Omega J``.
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
    time_linearize_s: float = 0.0
    time_assemble_s: float = 0.0
    time_factorize_s: float = 0.0
    time_solve_s: float = 0.0
    time_s: float = 0.0
    loop_weights: FloatArray | None = None
    time_setup_s: float = 0.0
    rejected_steps: int = 0
    linear_solver: str = ""
    anchored_pose0: bool = False
    factorizations: int = 0
    linearizations: int = 0
    chord_steps: int = 0
    time_evaluate_s: float = 0.0
    time_gradient_s: float = 0.0
    time_blocks_s: float = 0.0
    gradient_products: int = 0
    block_products: int = 0

    def full_linearization_s(self) -> float:
        """Mean cost of one full linearization inside this solve, seconds.

        One evaluation (residuals, cost) plus one gradient and one block
        product, each averaged over the times it ran; 0 if none ran. The
        per-solve measurement columns are left out (a one-off, not an
        iteration cost).
        """
        parts = (
            (self.time_evaluate_s, self.linearizations),
            (self.time_gradient_s, self.gradient_products),
            (self.time_blocks_s, self.block_products),
        )
        return sum(t / n for t, n in parts if n)

    def to_dict(self, include_arrays: bool = False) -> dict:
        """JSON-ready dict; poses and weights only when ``include_arrays``."""
        out = asdict(self)
        poses, weights = out.pop("poses_xyt"), out.pop("loop_weights")
        if include_arrays:
            out["poses_xyt"] = np.asarray(poses).tolist()
            out["loop_weights"] = None if weights is None else np.asarray(weights).tolist()
        for key, value in out.items():
            if isinstance(value, np.generic):
                out[key] = value.item()
        return out


# --------------------------------------------------------------- evaluation
def _prior_mask(graph: PoseGraph) -> BoolArray:
    return graph.factor_kind == FactorKind.PRIOR


def factor_chi2(graph: PoseGraph, poses_xyt: FloatArray | None = None) -> FloatArray:
    """Per-factor ``e^T Omega e`` (no robust kernel).

    Args:
        graph: the graph.
        poses_xyt: ``(N, 3)`` poses; the graph's own when omitted.

    Returns:
        ``(M,)`` chi2 of every factor.
    """
    poses = graph.poses_xyt if poses_xyt is None else np.asarray(poses_xyt, dtype=np.float64)
    if graph.num_factors == 0:
        return np.zeros(0)
    # A prior is the residual of a relative factor from the origin.
    xi = np.where(_prior_mask(graph)[:, None], 0.0, poses[graph.factor_i])
    e = se2.edge_error(xi, poses[graph.factor_j], graph.factor_z_xyt)
    return np.einsum("mi,mij,mj->m", e, graph.factor_info, e)


def chi2(graph: PoseGraph, poses_xyt: FloatArray | None = None) -> float:
    """Plain ``sum e^T Omega e`` over all factors (see :func:`factor_chi2`)."""
    return float(factor_chi2(graph, poses_xyt).sum())


def robust_weights(
    chi2_per_factor: FloatArray, kernel: str, scale: float
) -> tuple[FloatArray, FloatArray]:
    """IRLS weights and robust costs of factors with the given chi2.

    Args:
        chi2_per_factor: ``(K,)`` plain chi2 values.
        kernel: ``"none"``, ``"huber"``, ``"cauchy"`` or ``"dcs"``.
        scale: width in sqrt(chi2) units (DCS: Phi in chi2 units).

    Returns:
        ``(weights, costs)``, both ``(K,)``; ``costs`` are the robust rho(chi2).
    """
    s = np.asarray(chi2_per_factor, dtype=np.float64)
    if kernel == "none":
        return np.ones_like(s), s.copy()
    if kernel == "huber":
        r = np.sqrt(s)
        inside = r <= scale
        weights = np.where(inside, 1.0, scale / np.maximum(r, 1e-300))
        return weights, np.where(inside, s, 2.0 * scale * r - scale * scale)
    if kernel == "cauchy":
        c2 = scale * scale
        return 1.0 / (1.0 + s / c2), c2 * np.log1p(s / c2)
    if kernel == "dcs":
        # Dynamic covariance scaling: the information is scaled by s^2 with
        # s = min(1, 2 Phi / (Phi + chi2)).
        weights = np.minimum(1.0, 2.0 * scale / (scale + s)) ** 2
        # The cost must be the integral of the weight, or LM's acceptance test
        # (which compares costs) rejects the steps IRLS proposes: w * chi2 falls
        # back to 0 for large chi2. rho = chi2 up to Phi, 3 Phi - 4 Phi^2/(Phi + chi2) beyond.
        costs = np.where(s <= scale, s, 3.0 * scale - 4.0 * scale**2 / (scale + s))
        return weights, costs
    raise ValueError(f"unknown robust kernel {kernel!r}")


# ---------------------------------------------------------------- structure
def anchor_mask(graph: PoseGraph) -> tuple[BoolArray, bool]:
    """Poses held constant and whether pose 0 was added to fix the gauge."""
    fixed = graph.fixed.copy()
    if fixed.any() or _prior_mask(graph).any() or graph.num_poses == 0:
        return fixed, False
    fixed[0] = True
    return fixed, True


def check_connected(graph: PoseGraph, fixed: BoolArray | None = None) -> None:
    """Raise DisconnectedGraphError if some pose cannot reach an anchor.

    Anchors are fixed poses and priors (a prior links its pose to the world).

    Args:
        graph: the graph.
        fixed: ``(N,)`` held poses; from :func:`anchor_mask` when omitted.
    """
    n = graph.num_poses
    if fixed is None:
        fixed, _ = anchor_mask(graph)
    world = n
    fi = np.where(_prior_mask(graph), world, graph.factor_i)
    adjacency = sp.coo_matrix(
        (np.ones(fi.shape[0]), (fi, graph.factor_j)), shape=(n + 1, n + 1)
    ).tocsr()
    _, labels = connected_components(adjacency, directed=False)
    anchored_labels = np.zeros(labels.max() + 1, dtype=bool)
    anchored_labels[labels[np.flatnonzero(fixed)]] = True
    if _prior_mask(graph).any():
        anchored_labels[labels[world]] = True
    loose = np.flatnonzero(~anchored_labels[labels[:n]])
    if loose.size:
        components = np.unique(labels[loose]).size
        raise DisconnectedGraphError(
            f"{loose.size} of {n} poses in {components} component(s) are not connected by "
            f"factors to any fixed pose or prior (e.g. poses {loose[:5].tolist()}); "
            "add factors linking them or a prior on each component"
        )


@dataclass
class _Structure:
    """Everything that depends only on which poses/factors exist."""

    key_version: int
    key_fi: IntArray
    key_fj: IntArray
    key_kind: NDArray[np.int8]
    key_fixed: BoolArray
    linear_solver: str
    fi: IntArray  # (M,) older pose; priors point at the world row N
    fj: IntArray  # (M,)
    free_rows: IntArray  # (F,) pose indices that are optimized
    block_of_pose: IntArray  # (N + 1,) block column of each pose, -1 if held (and the world row)
    n: int  # 3F unknowns
    nnz: int
    g_scatter: IntArray  # (6 * M,) slot in the gradient, n = dropped (chord steps)
    # (27 * M,) H and gradient values in one output: CSC data at 0..nnz-1, gradient at nnz..nnz+n-1,
    # nnz + n = dropped (the layout of _Linearization.values).
    hg_scatter: IntArray
    diag_pos: IntArray  # (n,) slots of the diagonal entries
    free_index: slice | IntArray  # free_rows, as a slice when contiguous (views, no gathers)
    backend: linear.SparseCholesky | None
    loop_mask: BoolArray
    anchored_pose0: bool

    def matches(self, graph: PoseGraph, linear_solver: str) -> bool:
        """True when ``graph`` has exactly the structure this was built for."""
        return (
            self.key_version == graph.structure_version
            and self.linear_solver == linear_solver
            and self.key_fi.shape[0] == graph.num_factors
            and self.key_fixed.shape[0] == graph.num_poses
            and np.array_equal(self.key_fi, graph.factor_i)
            and np.array_equal(self.key_fj, graph.factor_j)
            and np.array_equal(self.key_kind, graph.factor_kind)
            and np.array_equal(self.key_fixed, graph.fixed)
        )


@dataclass
class _Pattern:
    """Lower-triangular CSC pattern of a 3x3-block matrix and the scatter map."""

    indptr: IntArray  # (n + 1,)
    indices: IntArray  # (nnz,)
    h_scatter: IntArray  # (21, M) slot of every per-factor block value, nnz = dropped


def _block_pattern(n_blocks: int, bi: IntArray, bj: IntArray) -> _Pattern:
    """Scalar CSC pattern and scatter map built at block level (no scalar sort).

    Block column ``c`` holds its diagonal block (lower part) and the dense 3x3
    blocks below it, sorted by block row. Scalar column ``3c + t`` therefore
    lists rows ``3c + t .. 3c + 2`` first (so its first entry is the
    diagonal), then rows ``3r + 0..2`` of each off-diagonal block ``r``.

    Args:
        n_blocks: number of free poses F.
        bi: ``(M,)`` block index of each factor's first pose, -1 if not free.
        bj: ``(M,)`` same for the second pose.

    Returns:
        The pattern over ``n = 3F`` unknowns.
    """
    m = bi.shape[0]
    if n_blocks == 0:
        empty = np.zeros(0, dtype=np.int64)
        return _Pattern(np.zeros(1, np.int64), empty, np.zeros((_N_BLOCK_VALUES, m), np.int64))
    coupled = (bi >= 0) & (bj >= 0) & (bi != bj)
    lo, hi = np.minimum(bi, bj), np.maximum(bi, bj)
    block_keys, block_of_factor = np.unique(
        lo[coupled] * n_blocks + hi[coupled], return_inverse=True
    )
    block_col, block_row = block_keys // max(n_blocks, 1), block_keys % max(n_blocks, 1)
    per_col = np.bincount(block_col, minlength=n_blocks)
    col_start = np.concatenate([[0], np.cumsum(per_col)[:-1]])
    rank = np.arange(block_keys.shape[0]) - col_start[block_col]  # position within its column

    offset_in_col = np.array([3, 2, 1])  # lower part of the diagonal block per scalar column
    lengths = (offset_in_col[None, :] + 3 * per_col[:, None]).ravel()
    indptr = np.zeros(3 * n_blocks + 1, dtype=np.int64)
    np.cumsum(lengths, out=indptr[1:])
    nnz = int(indptr[-1])
    indices = np.empty(nnz, dtype=np.int64)
    blocks = np.arange(n_blocks)
    for t in range(3):
        for r in range(t, 3):
            indices[indptr[3 * blocks + t] + r - t] = 3 * blocks + r
        for a in range(3):
            slot = indptr[3 * block_col + t] + offset_in_col[t] + 3 * rank + a
            indices[slot] = 3 * block_row + a

    h_scatter = np.full((_N_BLOCK_VALUES, m), nnz, dtype=np.int64)
    for k, (r, t) in enumerate(_LOWER_3X3):
        h_scatter[k] = np.where(bi >= 0, indptr[3 * bi + t] + r - t, nnz)
        h_scatter[6 + k] = np.where(bj >= 0, indptr[3 * bj + t] + r - t, nnz)
    factor_rank = np.zeros(m, dtype=np.int64)
    factor_rank[coupled] = rank[block_of_factor]
    i_below = bi > bj
    for k, (a, c) in enumerate(_FULL_3X3):
        # Hij[a, c] sits at (3bi + a, 3bj + c) when block i is below j, else
        # transposed at (3bj + c, 3bi + a).
        below = indptr[3 * bj + c] + offset_in_col[c] + 3 * factor_rank + a
        above = indptr[3 * bi + a] + offset_in_col[a] + 3 * factor_rank + c
        h_scatter[12 + k] = np.where(coupled, np.where(i_below, below, above), nnz)
    return _Pattern(indptr, indices, h_scatter)


def _as_slice(rows: IntArray) -> slice | IntArray:
    """``rows`` as a slice when they are consecutive (the usual case: all but pose 0)."""
    if rows.shape[0] and int(rows[-1]) - int(rows[0]) == rows.shape[0] - 1:
        return slice(int(rows[0]), int(rows[-1]) + 1)
    return rows


def _build_structure(graph: PoseGraph, linear_solver: str) -> _Structure:
    """Pattern, scatter maps and symbolic factorization for ``graph``."""
    n_poses = graph.num_poses
    fixed, anchored_pose0 = anchor_mask(graph)
    check_connected(graph, fixed)
    prior = _prior_mask(graph)
    fi = np.where(prior, n_poses, graph.factor_i).astype(np.int64)
    fj = graph.factor_j.astype(np.int64)
    free_rows = np.flatnonzero(~fixed)
    col = np.full(n_poses + 1, -1, dtype=np.int64)  # the world row stays -1
    col[free_rows] = np.arange(free_rows.shape[0])
    n = 3 * free_rows.shape[0]
    bi, bj = col[fi], col[fj]
    # A relative factor from a pose to itself has a constant residual.
    self_loop = (fi == fj) & ~prior
    bi, bj = np.where(self_loop, -1, bi), np.where(self_loop, -1, bj)

    pattern = _block_pattern(free_rows.shape[0], bi, bj)
    nnz = pattern.indices.shape[0]
    diag_pos = pattern.indptr[:-1]  # each scalar column starts at its diagonal

    g_scatter = np.full((6, fi.shape[0]), n, dtype=np.int64)
    for r in range(3):
        g_scatter[r] = np.where(bi >= 0, 3 * bi + r, n)
        g_scatter[3 + r] = np.where(bj >= 0, 3 * bj + r, n)

    h_scatter = pattern.h_scatter[list(_VALUE_ROW_ORDER)].ravel()
    backend = linear.make_cholesky(linear_solver, n, pattern.indptr, pattern.indices) if n else None
    return _Structure(
        key_version=graph.structure_version,
        key_fi=graph.factor_i.copy(),
        key_fj=graph.factor_j.copy(),
        key_kind=graph.factor_kind.copy(),
        key_fixed=graph.fixed.copy(),
        linear_solver=linear_solver,
        fi=fi,
        fj=fj,
        free_rows=free_rows,
        block_of_pose=col,
        free_index=_as_slice(free_rows),
        n=n,
        nnz=nnz,
        g_scatter=g_scatter.ravel(),
        hg_scatter=np.concatenate(
            [np.where(h_scatter == nnz, nnz + n, h_scatter), g_scatter.ravel() + nnz]
        ),
        diag_pos=diag_pos,
        backend=backend,
        loop_mask=graph.factor_kind == FactorKind.LOOP,
        anchored_pose0=anchored_pose0,
    )


def _all_finite(values: FloatArray) -> bool:
    """True when every entry of ``values`` is finite.

    A sum is finite only if every term is (NaN and inf propagate), and it
    costs one pass without a boolean temporary; only when it is not finite
    (a non-finite entry, or an overflowing sum of huge ones) is the exact
    elementwise test run.
    """
    if math.isfinite(float(values.sum())):
        return True
    return bool(np.isfinite(values).all())


# ------------------------------------------------------------ linearization
_TWO_PI = 2.0 * np.pi


def _wrap(theta: FloatArray) -> FloatArray:
    """Angles wrapped to (-pi, pi] like ``se2.wrap_angle``, for residuals.

    ``rint`` instead of ``mod``: 3-4x faster on ``(M,)`` arrays (16.7 vs
    3.8 us for 1172 angles), the same values on the shared datasets.

    Args:
        theta: ``(K,)`` angles, radians; a new array is returned.
    """
    wrapped = theta - _TWO_PI * np.rint(theta * (1.0 / _TWO_PI))
    # Rounding can leave a value a hair outside (-pi, pi]; two reductions
    # check that without the boolean temporaries of the masked fixes.
    if wrapped.size and not (wrapped.min() > -np.pi and wrapped.max() <= np.pi):
        wrapped[wrapped <= -np.pi] += _TWO_PI
        wrapped[wrapped > np.pi] -= _TWO_PI
    return wrapped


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

    ``se2.wrap_angle``'s exact values (not :func:`_wrap`'s, which can differ
    in the last bit): results saved and re-wrapped on loading must stay
    bit-identical, and ``wrap_angle`` is idempotent. Fixed poses keep their
    given values.
    """
    poses_xyt[free_index, 2] = se2.wrap_angle(poses_xyt[free_index, 2])


# Value rows of the per-factor blocks, in the order :func:`_hessian_values`
# fills them (grouped so that copies and negations are one call each), as
# indices into the (Hii lower, Hjj lower, Hij row-major) rows of the pattern.
_VALUE_ROW_ORDER = (6, 7, 8, 9, 10, 11, 12, 13, 16, 14, 17, 15, 18, 19, 20, 0, 1, 2, 3, 4, 5)


@dataclass(frozen=True)
class _Measurements:
    """Per-solve constants of the factors as contiguous ``(M,)`` rows.

    Computed once per solve so that every evaluation skips the strided
    ``(M, 3)`` / ``(M, 3, 3)`` reads and the trigonometry of the measurements.
    """

    z2: FloatArray  # measured angle, rad
    zr0: FloatArray  # Rz^T z_xy: the measured translation in the measurement frame
    zr1: FloatArray
    neg_zr0: FloatArray  # -zr0 (Ji's column-2 term b = -zr0 - e0 in one call)
    omega6: FloatArray  # (6, M) distinct information entries 00, 01, 02, 11, 12, 22

    def all_finite(self) -> bool:
        """True when every measurement and used information entry is finite.

        A non-finite ``z`` always shows here: ``cos``/``sin`` of a non-finite
        angle are NaN, and a non-finite translation makes ``zr0`` or ``zr1``
        non-finite (``cos`` is never exactly 0, ``0 * inf`` is NaN). The
        information's lower triangle is not used by the solver, so not checked.
        """
        return (
            _all_finite(self.z2)
            and _all_finite(self.zr0)
            and _all_finite(self.zr1)
            and _all_finite(self.omega6)
        )


def _measurements(graph: PoseGraph) -> _Measurements:
    """Contiguous copies of the measurements and information of ``graph``."""
    z = np.ascontiguousarray(graph.factor_z_xyt.T)
    cz, sz = np.cos(z[2]), np.sin(z[2])
    zr0, zr1 = cz * z[0] + sz * z[1], cz * z[1] - sz * z[0]
    info = graph.factor_info
    omega6 = np.empty((6, info.shape[0]))
    for k, (r, c) in enumerate(((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))):
        omega6[k] = info[:, r, c]
    return _Measurements(z[2].copy(), zr0, zr1, -zr0, omega6)


@dataclass
class _Linearization:
    """Cost, per-factor chi2 and robust weights; gradient and blocks on demand.

    Evaluating a candidate needs only the cost, and a chord step only the
    gradient, so the per-factor products (``J^T Omega e``, then
    ``J^T Omega J``) are computed from the kept partial results only when
    the solver needs them (a rejected or final step never pays for them).
    """

    cost: float
    factor_chi2: FloatArray
    weights: FloatArray | None
    partials: dict | None = None
    # (27, M): rows 0-20 the block values (h_values), rows 21-26 the gradient
    # values (g_values), one buffer so that both are summed in one bincount.
    values: FloatArray | None = None
    h_values: FloatArray | None = None  # (21, M) view, rows in _VALUE_ROW_ORDER
    g_values: FloatArray | None = None  # (6, M) view

    def ensure_gradient(self) -> None:
        """Compute ``g_values`` if not done yet."""
        if self.g_values is None:
            assert self.partials is not None
            m = self.factor_chi2.shape[0]
            self.values = np.empty((_N_BLOCK_VALUES + 6, m))
            self.g_values = self.values[_N_BLOCK_VALUES:]
            _gradient_values(self.partials, out=self.g_values)

    def ensure_blocks(self) -> None:
        """Compute ``g_values`` and ``h_values`` if not done yet."""
        self.ensure_gradient()
        if self.h_values is None:
            assert self.partials is not None and self.values is not None
            self.h_values = self.values[:_N_BLOCK_VALUES]
            _hessian_values(self.partials, out=self.h_values)
            self.partials = None


def _evaluate(
    st: _Structure,
    meas: _Measurements,
    poses_ext: FloatArray,
    options: SolverOptions,
) -> _Linearization:
    """Residuals, chi2 and robust weights; keeps what :func:`_blocks` needs.

    With ``phi = theta_i + theta_z`` the translation residual is
    ``R(phi)^T (t_j - t_i) - Rz^T z_xy``: one rotation per factor instead of
    two. Results go into ``(3, M)`` rows with ``out=``/in-place ufuncs (no
    temporaries to copy). 1-D gathers of the pose columns are kept: a
    transposed copy plus ``np.take`` was faster in a tight loop but not
    inside loaded, fresh solves.

    Args:
        st: the structure.
        meas: the factors' measurements (:func:`_measurements`).
        poses_ext: ``(N + 1, 3)`` poses with the world origin as the last row.
        options: kernel settings.

    Returns:
        The linearization with its blocks still to compute.
    """
    x, y, theta = poses_ext[:, 0], poses_ext[:, 1], poses_ext[:, 2]
    theta_i = theta[st.fi]
    phi = theta_i + meas.z2
    c, s = np.cos(phi), np.sin(phi)
    dx, dy = x[st.fj] - x[st.fi], y[st.fj] - y[st.fi]
    e = np.empty((3, phi.shape[0]))
    np.multiply(c, dx, out=e[0])
    e[0] += s * dy
    e[0] -= meas.zr0
    np.multiply(c, dy, out=e[1])
    e[1] -= s * dx
    e[1] -= meas.zr1
    e[2] = _wrap(theta[st.fj] - phi)
    o00, o01, o02, o11, o12, o22 = meas.omega6
    e0, e1, e2 = e
    v = np.empty_like(e)  # Omega e
    np.multiply(o00, e0, out=v[0])
    v[0] += o01 * e1
    v[0] += o02 * e2
    np.multiply(o01, e0, out=v[1])
    v[1] += o11 * e1
    v[1] += o12 * e2
    np.multiply(o02, e0, out=v[2])
    v[2] += o12 * e1
    v[2] += o22 * e2
    chi2_k = e[0] * v[0]
    chi2_k += e[1] * v[1]
    chi2_k += e[2] * v[2]

    weights = None
    cost_k = chi2_k
    if options.robust_kernel != "none":
        loop_w, loop_cost = robust_weights(
            chi2_k[st.loop_mask], options.robust_kernel, options.robust_scale
        )
        weights = np.ones_like(chi2_k)
        weights[st.loop_mask] = loop_w
        cost_k = chi2_k.copy()
        cost_k[st.loop_mask] = loop_cost
    partials = {"c": c, "s": s, "e": e, "v": v, "meas": meas, "weights": weights}
    return _Linearization(float(cost_k.sum()), chi2_k, weights, partials)


def _column2_terms(partials: dict) -> tuple[FloatArray, FloatArray]:
    """``a, b``: the entries (0, 2), (1, 2) of ``Ji``'s added term ``E``.

    ``a = (Rz^T t)_1 = e1 + zr1`` and ``b = -(Rz^T t)_0 = -zr0 - e0``, where
    ``t = Ri^T (t_j - t_i)``.
    """
    if "ab" not in partials:
        e, meas = partials["e"], partials["meas"]
        partials["ab"] = (e[1] + meas.zr1, meas.neg_zr0 - e[0])
    return partials["ab"]


def _gradient_values(partials: dict, out: FloatArray | None = None) -> FloatArray:
    """``(6, M)`` per-factor ``J^T Omega e``: pose i rows 0-2, pose j rows 3-5.

    With ``phi = theta_i + theta_z``, ``R = R(phi)``: ``Jj = blockdiag(R^T, 1)``
    and ``Ji = -Jj + E`` where ``E`` has only ``(0,2) = a`` and ``(1,2) = b``;
    ``v = Omega e`` (times the robust weight).
    """
    c, s = partials["c"], partials["s"]
    a, b = _column2_terms(partials)
    v, weights = partials["v"], partials["weights"]
    if weights is not None:
        v = v * weights
    v0, v1, v2 = v
    g = np.empty((6, c.shape[0])) if out is None else out
    np.multiply(c, v0, out=g[3])
    g[3] -= s * v1
    np.multiply(s, v0, out=g[4])
    g[4] += c * v1
    g[5] = v2
    np.negative(g[3:5], out=g[0:2])
    np.multiply(a, v0, out=g[2])
    g[2] += b * v1
    g[2] -= v2
    return g


def _hessian_values(partials: dict, out: FloatArray | None = None) -> FloatArray:
    """``(21, M)`` per-factor ``J^T Omega J`` values, rows in ``_VALUE_ROW_ORDER``.

    With the Jacobians of :func:`_gradient_values`: ``Hjj = W = Jj^T Omega Jj``,
    ``Hij = -W + e3 r^T`` and ``Hii = W - r e3^T - e3 r^T + (a q0 + b q1) e3 e3^T``
    with ``q = a Omega[0] + b Omega[1]`` and ``r = Jj^T q`` (``Omega`` times
    the robust weight).

    Rows: 0-5 Hjj lower (00, 10, 11, 20, 21, 22); 6-10 Hij 00, 01, 11, 02, 12
    (= -Hjj rows 0-4); 11 Hij 10; 12-14 Hij 20, 21, 22; 15-20 Hii lower.
    """
    c, s = partials["c"], partials["s"]
    a, b = _column2_terms(partials)
    omega, weights = partials["meas"].omega6, partials["weights"]
    if weights is not None:
        omega = omega * weights
    o00, o01, o02, o11, o12, o22 = omega
    cc, ss, cs = c * c, s * s, c * s
    h = np.empty((_N_BLOCK_VALUES, c.shape[0])) if out is None else out
    cs2_o01 = 2.0 * cs
    cs2_o01 *= o01
    # Hjj = W, lower: 00, 10, 11, 20, 21, 22.
    np.multiply(cc, o00, out=h[0])
    h[0] -= cs2_o01
    h[0] += ss * o11
    diff = o00 - o11
    diff *= cs
    np.subtract(cc, ss, out=h[1])
    h[1] *= o01
    h[1] += diff
    np.multiply(ss, o00, out=h[2])
    h[2] += cs2_o01
    h[2] += cc * o11
    np.multiply(c, o02, out=h[3])
    h[3] -= s * o12
    np.multiply(s, o02, out=h[4])
    h[4] += c * o12
    h[5] = o22
    # r0, r1 and q2 (q0, q1 kept for Hii 22).
    q0 = a * o00
    q0 += b * o01
    q1 = a * o01
    q1 += b * o11
    rq = np.empty((3, c.shape[0]))
    np.multiply(a, o02, out=rq[2])
    rq[2] += b * o12
    np.multiply(c, q0, out=rq[0])
    rq[0] -= s * q1
    np.multiply(s, q0, out=rq[1])
    rq[1] += c * q1
    # Hij = -W + e3 r^T; Hii = W with r subtracted from row/column 2.
    np.negative(h[0:5], out=h[6:11])
    h[11] = h[7]
    np.subtract(rq, h[3:6], out=h[12:15])
    h[15:18] = h[0:3]
    np.subtract(h[3:5], rq[0:2], out=h[18:20])
    np.multiply(-2.0, rq[2], out=h[20])
    h[20] += o22
    h[20] += a * q0
    h[20] += b * q1
    return h


def _linearize(
    st: _Structure,
    graph: PoseGraph,
    poses_ext: FloatArray,
    options: SolverOptions,
    meas: _Measurements | None = None,
) -> _Linearization:
    """Full linearization: :func:`_evaluate`, then gradient and block values.

    Args:
        st: the structure.
        graph: the graph (measurements and information).
        poses_ext: ``(N + 1, 3)`` poses with the world origin as the last row.
        options: kernel settings.
        meas: precomputed :func:`_measurements` of ``graph``, if at hand.

    Returns:
        The linearization with its blocks.
    """
    lin = _evaluate(st, _measurements(graph) if meas is None else meas, poses_ext, options)
    lin.ensure_blocks()
    return lin


# -------------------------------------------------------------------- solver
class _Timers:
    """Accumulated wall time per phase, seconds."""

    def __init__(self) -> None:
        self.linearize = self.assemble = self.factorize = self.solve = self.setup = 0.0
        self.evaluate = self.gradient = self.blocks = 0.0
        self.n_linearize = self.n_factorize = self.n_gradient = self.n_blocks = 0


class Solver:
    """Sparse Gauss-Newton / Levenberg-Marquardt with a cached structure.

    One instance keeps the last structure (pattern, scatter map, symbolic
    factorization) and reuses it while the graph's structure is unchanged.
    """

    def __init__(self, options: SolverOptions | None = None) -> None:
        self.options = options if options is not None else SolverOptions()
        self._structure: _Structure | None = None
        self._warned_anchor = False
        # The linearization at the returned poses of the last solve (for
        # pose_marginal); None before a solve or after one that returned early.
        self._final_linearization: _Linearization | None = None
        # True while the back end holds an undamped factorization from a
        # converged solve (reusable by pose_marginal).
        self._converged_undamped_factor = False
        self._last_factor_undamped = False

    # ------------------------------------------------------------- helpers
    def _structure_for(self, graph: PoseGraph, timers: _Timers) -> _Structure:
        kind = self.options.linear_solver
        if kind == "auto":
            kind = linear.available_backends()[0]
        if self._structure is None or not self._structure.matches(graph, kind):
            start = time.perf_counter()
            self._structure = None  # never keep a stale one if building fails
            self._structure = _build_structure(graph, kind)
            timers.setup += time.perf_counter() - start
        st = self._structure
        if st.anchored_pose0 and not self._warned_anchor:
            _LOG.warning("graph has no prior and no fixed pose: holding pose 0 constant")
            self._warned_anchor = True
        return st

    def _assemble(self, st: _Structure, lin: _Linearization) -> tuple[FloatArray, FloatArray]:
        """CSC data of H (lower) and the gradient from per-factor values."""
        lin.ensure_blocks()
        return self._assemble_both(st, lin)

    @staticmethod
    def _assemble_gradient(st: _Structure, lin: _Linearization) -> FloatArray:
        """``(n,)`` gradient ``J^T Omega e`` from the per-factor values."""
        assert lin.g_values is not None
        return np.bincount(st.g_scatter, weights=lin.g_values.ravel(), minlength=st.n + 1)[: st.n]

    @staticmethod
    def _assemble_both(st: _Structure, lin: _Linearization) -> tuple[FloatArray, FloatArray]:
        """``(nnz,)`` CSC data of the lower triangle of ``H`` and the ``(n,)`` gradient.

        One ``np.bincount`` over both value sets; each slot sums its values in
        factor order, so the gradient has the same bits as from
        :meth:`_assemble_gradient`. A bincount, not a 0/1 CSR product: the
        product is 2x faster on warm caches but not inside a fresh solve (MIT
        per iteration 0.60-0.65 vs 0.58-0.61 ms), and its setup costs 0.6 ms.
        """
        assert lin.values is not None and lin.h_values is not None
        both = np.bincount(st.hg_scatter, weights=lin.values.ravel(), minlength=st.nnz + st.n + 1)
        return both[: st.nnz], both[st.nnz : st.nnz + st.n]

    def _load(self, st: _Structure, data: FloatArray, lam: float) -> None:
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

    # --------------------------------------------------------------- solve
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
            st.backend.set_values(self._assemble_both(st, lin)[0])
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
        if not _all_finite(block) or np.linalg.eigvalsh(block).min() <= 0.0:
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
        timers = _Timers()
        self._final_linearization = None
        self._converged_undamped_factor = self._last_factor_undamped = False
        n_poses = graph.num_poses
        initial = graph.poses_xyt if initial_xyt is None else initial_xyt
        initial = np.asarray(initial, dtype=np.float64)
        if initial.shape != (n_poses, 3):
            raise ValueError(f"initial_xyt must have shape ({n_poses}, 3), got {initial.shape}")
        if graph.num_factors == 0:
            return SolveResult(initial.copy(), 0, 0.0, 0.0, "no_factors", True, time_s=0.0)
        start = time.perf_counter()
        # The measurement columns first: they read every measurement and the
        # six information entries the solver uses (a cold pass over the
        # graph's arrays); the finiteness test then runs on them, contiguous
        # and warm, instead of on the graph's arrays a second time.
        with np.errstate(invalid="ignore"):  # cos/sin of inf: caught just below
            meas = _measurements(graph)
        timers.linearize += time.perf_counter() - start
        if not (_all_finite(initial) and meas.all_finite()):
            return SolveResult(
                initial.copy(),
                0,
                float("nan"),
                float("nan"),
                "error: non-finite poses or factors",
                False,
                time_s=time.perf_counter() - t_start,
            )
        st = self._structure_for(graph, timers)
        poses_ext = np.empty((n_poses + 1, 3))  # the poses, then the world row
        poses_ext[:n_poses] = initial
        poses_ext[n_poses] = 0.0
        budget = self.options.max_time_s
        deadline = t_start + budget if budget > 0.0 else math.inf
        result = self._iterate(st, meas, poses_ext, timers, deadline)
        result.time_s = time.perf_counter() - t_start
        return result

    def _evaluate_timed(
        self, st: _Structure, meas: _Measurements, poses_ext: FloatArray, timers: _Timers
    ) -> _Linearization:
        """Cost of ``poses_ext``; products follow in :meth:`_products_timed` if needed."""
        start = time.perf_counter()
        lin = _evaluate(st, meas, poses_ext, self.options)
        elapsed = time.perf_counter() - start
        timers.linearize += elapsed
        timers.evaluate += elapsed
        timers.n_linearize += 1
        return lin

    @staticmethod
    def _products_timed(lin: _Linearization, timers: _Timers, blocks: bool) -> None:
        """Gradient (and block) values of a linearization, counted as linearization."""
        if lin.g_values is None:
            timers.gradient += Solver._timed_linearization(lin.ensure_gradient, timers)
            timers.n_gradient += 1
        if blocks and lin.h_values is None:
            timers.blocks += Solver._timed_linearization(lin.ensure_blocks, timers)
            timers.n_blocks += 1

    @staticmethod
    def _timed_linearization(compute: Callable[[], None], timers: _Timers) -> float:
        """Run ``compute``, add its wall time to the linearization total and return it."""
        start = time.perf_counter()
        compute()
        elapsed = time.perf_counter() - start
        timers.linearize += elapsed
        return elapsed

    def _iterate(
        self,
        st: _Structure,
        meas: _Measurements,
        poses_ext: FloatArray,
        timers: _Timers,
        deadline: float = math.inf,
    ) -> SolveResult:
        """The GN/LM loop from ``poses_ext`` (``(N + 1, 3)``, left unchanged).

        ``deadline``: ``time.perf_counter()`` value after which no new outer
        iteration starts (``SolverOptions.max_time_s``).
        """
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
                grad = self._assemble_gradient(st, lin)
                timers.assemble += time.perf_counter() - start
                outcome = self._try_chord_step(st, meas, poses_ext, lin, grad, timers)
                if outcome is not None:
                    poses_ext, lin, last_rel_decrease, reason = outcome
                    chord_steps += 1
                    continue
            self._products_timed(lin, timers, blocks=True)
            start = time.perf_counter()
            data, grad = self._assemble_both(st, lin)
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
        self._final_linearization = lin
        self._converged_undamped_factor = self._last_factor_undamped and reason in (
            "rel_chi2",
            "step",
        )
        poses_xyt = poses_ext[:-1].copy()
        if poses_ext is not start_poses:  # a step was accepted
            _wrap_free_angles(poses_xyt, st.free_index)
        return SolveResult(
            poses_xyt=poses_xyt,
            iterations=iterations,
            initial_chi2=initial_cost,
            final_chi2=lin.cost,
            reason=reason,
            success=success,
            time_linearize_s=timers.linearize,
            time_assemble_s=timers.assemble,
            time_factorize_s=timers.factorize,
            time_solve_s=timers.solve,
            loop_weights=weights,
            time_setup_s=timers.setup,
            rejected_steps=rejected,
            linear_solver=st.linear_solver,
            anchored_pose0=st.anchored_pose0,
            factorizations=timers.n_factorize,
            linearizations=timers.n_linearize,
            chord_steps=chord_steps,
            time_evaluate_s=timers.evaluate,
            time_gradient_s=timers.gradient,
            time_blocks_s=timers.blocks,
            gradient_products=timers.n_gradient,
            block_products=timers.n_blocks,
        )

    def _try_chord_step(
        self,
        st: _Structure,
        meas: _Measurements,
        poses_ext: FloatArray,
        lin: _Linearization,
        grad: FloatArray,
        timers: _Timers,
    ) -> tuple[FloatArray, _Linearization, float, str] | None:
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
        if not _all_finite(step):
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
        st: _Structure,
        data: FloatArray,
        grad: FloatArray,
        lam: float,
        timers: _Timers,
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
        if not _all_finite(step):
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

"""Sparsity of ``H = J^T Omega J``: pattern, scatter map and symbolic analysis.

Per structure change (new poses/factors, changed fixed set) the solver builds
the lower-triangular CSC pattern of ``H`` over the free poses, a scatter map
from every per-factor 3x3 block entry (the rows :mod:`posegraph_ros.core.factors`
computes) to its slot in the CSC data array, and the symbolic factorization.
Each iteration then only sums the per-factor values into the data array with
one ``np.bincount`` (:func:`assemble_both`) and reruns the numeric
factorization.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import NDArray

from posegraph_ros.core import linear
from posegraph_ros.core.factors import (
    FULL_3X3,
    LOWER_3X3,
    N_BLOCK_VALUES,
    VALUE_ROW_ORDER,
    Linearization,
    prior_mask,
)
from posegraph_ros.core.graph import FactorKind, PoseGraph

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]


class SolverError(RuntimeError):
    """The problem cannot be solved as posed."""


class DisconnectedGraphError(SolverError):
    """Some poses are not linked by factors to any fixed pose or prior."""


def anchor_mask(graph: PoseGraph) -> tuple[BoolArray, bool]:
    """Poses held constant and whether pose 0 was added to fix the gauge."""
    fixed = graph.fixed.copy()
    if fixed.any() or prior_mask(graph).any() or graph.num_poses == 0:
        return fixed, False
    fixed[0] = True
    return fixed, True


@numba.njit(cache=True, nogil=True)
def component_roots(n, a, b):
    """``(n,)`` a representative of each node's component, nodes joined by edges ``(a, b)``."""
    root = np.arange(n)
    for e in range(a.shape[0]):
        x, y = a[e], b[e]
        while root[x] != x:  # path halving
            root[x] = root[root[x]]
            x = root[x]
        while root[y] != y:
            root[y] = root[root[y]]
            y = root[y]
        if x != y:
            root[max(x, y)] = min(x, y)
    for v in range(n):  # every node straight to its representative
        r = v
        while root[r] != r:
            r = root[r]
        root[v] = r
    return root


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
    fi = np.where(prior_mask(graph), world, graph.factor_i).astype(np.int64)
    # Union-find in one compiled pass: scipy's sparse adjacency and connected_components
    # took 0.2-0.5 ms here, at every rebuild of the incremental solver.
    labels = component_roots(n + 1, fi, graph.factor_j.astype(np.int64))
    anchored_labels = np.zeros(n + 1, dtype=bool)
    anchored_labels[labels[np.flatnonzero(fixed)]] = True
    if prior_mask(graph).any():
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
class Structure:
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
    # nnz + n = dropped (the layout of Linearization.values).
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
class BlockPattern:
    """Lower-triangular CSC pattern of a 3x3-block matrix and the scatter map."""

    indptr: IntArray  # (n + 1,)
    indices: IntArray  # (nnz,)
    h_scatter: IntArray  # (21, M) slot of every per-factor block value, nnz = dropped


def block_pattern(n_blocks: int, bi: IntArray, bj: IntArray) -> BlockPattern:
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
        return BlockPattern(np.zeros(1, np.int64), empty, np.zeros((N_BLOCK_VALUES, m), np.int64))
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

    h_scatter = np.full((N_BLOCK_VALUES, m), nnz, dtype=np.int64)
    for k, (r, t) in enumerate(LOWER_3X3):
        h_scatter[k] = np.where(bi >= 0, indptr[3 * bi + t] + r - t, nnz)
        h_scatter[6 + k] = np.where(bj >= 0, indptr[3 * bj + t] + r - t, nnz)
    factor_rank = np.zeros(m, dtype=np.int64)
    factor_rank[coupled] = rank[block_of_factor]
    i_below = bi > bj
    for k, (a, c) in enumerate(FULL_3X3):
        # Hij[a, c] sits at (3bi + a, 3bj + c) when block i is below j, else
        # transposed at (3bj + c, 3bi + a).
        below = indptr[3 * bj + c] + offset_in_col[c] + 3 * factor_rank + a
        above = indptr[3 * bi + a] + offset_in_col[a] + 3 * factor_rank + c
        h_scatter[12 + k] = np.where(coupled, np.where(i_below, below, above), nnz)
    return BlockPattern(indptr, indices, h_scatter)


def _as_slice(rows: IntArray) -> slice | IntArray:
    """``rows`` as a slice when they are consecutive (the usual case: all but pose 0)."""
    if rows.shape[0] and int(rows[-1]) - int(rows[0]) == rows.shape[0] - 1:
        return slice(int(rows[0]), int(rows[-1]) + 1)
    return rows


def build_structure(graph: PoseGraph, linear_solver: str) -> Structure:
    """Pattern, scatter maps and symbolic factorization for ``graph``."""
    n_poses = graph.num_poses
    fixed, anchored_pose0 = anchor_mask(graph)
    check_connected(graph, fixed)
    prior = prior_mask(graph)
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

    pattern = block_pattern(free_rows.shape[0], bi, bj)
    nnz = pattern.indices.shape[0]
    diag_pos = pattern.indptr[:-1]  # each scalar column starts at its diagonal

    g_scatter = np.full((6, fi.shape[0]), n, dtype=np.int64)
    for r in range(3):
        g_scatter[r] = np.where(bi >= 0, 3 * bi + r, n)
        g_scatter[3 + r] = np.where(bj >= 0, 3 * bj + r, n)

    h_scatter = pattern.h_scatter[list(VALUE_ROW_ORDER)].ravel()
    backend = linear.make_cholesky(linear_solver, n, pattern.indptr, pattern.indices) if n else None
    return Structure(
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


def assemble_gradient(st: Structure, lin: Linearization) -> FloatArray:
    """``(n,)`` gradient ``J^T Omega e`` from the per-factor values."""
    assert lin.g_values is not None
    return np.bincount(st.g_scatter, weights=lin.g_values.ravel(), minlength=st.n + 1)[: st.n]


def assemble_both(st: Structure, lin: Linearization) -> tuple[FloatArray, FloatArray]:
    """``(nnz,)`` CSC data of the lower triangle of ``H`` and the ``(n,)`` gradient.

    One ``np.bincount`` over both value sets; each slot sums its values in
    factor order, so the gradient has the same bits as from
    :func:`assemble_gradient`. A bincount, not a 0/1 CSR product: the
    product is 2x faster on warm caches but not inside a fresh solve (MIT
    per iteration 0.60-0.65 vs 0.58-0.61 ms), and its setup costs 0.6 ms.
    """
    assert lin.values is not None and lin.h_values is not None
    both = np.bincount(st.hg_scatter, weights=lin.values.ravel(), minlength=st.nnz + st.n + 1)
    return both[: st.nnz], both[st.nnz : st.nnz + st.n]


def assemble(st: Structure, lin: Linearization) -> tuple[FloatArray, FloatArray]:
    """CSC data of ``H`` (lower) and the gradient, the blocks computed first if needed."""
    lin.ensure_blocks()
    return assemble_both(st, lin)

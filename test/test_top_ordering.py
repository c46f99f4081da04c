"""The top's ordering: CAMD called directly, its pattern, the constraint, the fallback."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from posegraph_ros.core import top_ordering


def _random_pattern(rng: np.random.Generator, n: int, m: int) -> tuple[np.ndarray, np.ndarray]:
    """``m`` random entries (repeats, both triangles and the diagonal among them) plus a chain."""
    r = np.concatenate([rng.integers(0, n, m), np.arange(1, n), np.arange(n)])
    c = np.concatenate([rng.integers(0, n, m), np.arange(n - 1), np.arange(n)])
    return r.astype(np.int32), c.astype(np.int32)


def _fill(n: int, r: np.ndarray, c: np.ndarray, order: np.ndarray) -> int:
    """Entries of the Cholesky factor's strict lower triangle (the elimination game)."""
    adj = [set() for _ in range(n)]
    for a, b in zip(r.tolist(), c.tolist(), strict=True):
        if a != b:
            adj[a].add(b)
            adj[b].add(a)
    done = np.zeros(n, dtype=bool)
    total = 0
    for v in order.tolist():
        nbrs = [u for u in adj[v] if not done[u]]
        total += len(nbrs)
        for i, a in enumerate(nbrs):
            adj[a].update(nbrs[i + 1 :])
            for b in nbrs[i + 1 :]:
                adj[b].add(a)
        done[v] = True
    return total


@pytest.mark.parametrize("seed", range(3))
def test_pattern_columns_match_scipy(seed):
    rng = np.random.default_rng(seed)
    n = 40
    r, c = _random_pattern(rng, n, 300)
    colptr, rowind = top_ordering.pattern_columns(n, r, c)
    off = r != c
    lo, hi = np.minimum(r, c)[off], np.maximum(r, c)[off]
    ref = sp.csc_matrix((np.ones(lo.shape[0]), (hi, lo)), shape=(n, n))
    ref.sum_duplicates()
    ref.sort_indices()
    np.testing.assert_array_equal(colptr, ref.indptr)
    np.testing.assert_array_equal(rowind, ref.indices)


def test_the_shipped_camd_is_found():
    # The pinned cvxopt wheel ships libcamd: without it every update pays the slow path.
    assert top_ordering.camd_available()


@pytest.mark.parametrize("seed", range(4))
def test_order_is_a_permutation_with_the_constrained_last(seed):
    rng = np.random.default_rng(10 + seed)
    n = 60
    r, c = _random_pattern(rng, n, 120)
    last = np.zeros(n, dtype=bool)
    last[rng.choice(n, 5, replace=False)] = True
    order = top_ordering.order_top(n, r, c, last)
    np.testing.assert_array_equal(np.sort(order), np.arange(n))
    assert last[order[-5:]].all()


def test_constrained_order_fills_no_more_than_amd_with_the_constrained_moved_last():
    # A 12 x 12 grid with its last row constrained: ordering with the constraint must
    # not be worse than AMD's order with those variables moved to the end afterwards.
    side = 12
    idx = np.arange(side * side).reshape(side, side)
    r = np.concatenate([idx[:, 1:].ravel(), idx[1:, :].ravel()]).astype(np.int32)
    c = np.concatenate([idx[:, :-1].ravel(), idx[:-1, :].ravel()]).astype(np.int32)
    n = side * side
    last = np.zeros(n, dtype=bool)
    last[idx[-1]] = True
    camd = top_ordering.order_top(n, r, c, last)
    amd = top_ordering._cvxopt_amd(n, r, c)
    moved = np.concatenate([amd[~last[amd]], amd[last[amd]]])
    assert _fill(n, r, c, camd) <= _fill(n, r, c, moved)


def test_fallback_without_the_library_is_cvxopt_amd(monkeypatch):
    rng = np.random.default_rng(5)
    n = 30
    r, c = _random_pattern(rng, n, 60)
    last = np.zeros(n, dtype=bool)
    monkeypatch.setattr(top_ordering, "_CAMD", None)
    order = top_ordering.order_top(n, r, c, last)
    np.testing.assert_array_equal(order, top_ordering._cvxopt_amd(n, r, c))

"""The Bayes tree's symbolic kernels (core/tree_symbolic) against plain-Python references.

Every expected value here is computed independently of the kernels: ancestors walked in
Python, factors found by scanning all of them, column structures by eliminating a dense
boolean pattern, and the tree's solution and marginals by a dense solve of the same H.
"""

from __future__ import annotations

import numpy as np
import pytest

from posegraph_ros.core import bayes_tree
from posegraph_ros.core import tree_symbolic as sym
from posegraph_ros.core.bayes_tree import BayesTree


def _factor_values(rng: np.random.Generator, k: int) -> tuple[np.ndarray, ...]:
    """``(haa, hbb, hab, ga, gb)`` of ``k`` factors ``J^T J`` with random ``J = [A B]``."""
    a = rng.normal(size=(k, 3, 3)) + 2.0 * np.eye(3)
    b = rng.normal(size=(k, 3, 3)) - 2.0 * np.eye(3)
    at = a.transpose(0, 2, 1)
    haa, hbb, hab = at @ a, b.transpose(0, 2, 1) @ b, at @ b
    return haa, hbb, hab, rng.normal(size=(k, 3)), rng.normal(size=(k, 3))


class _Graph:
    """A random graph kept as a BayesTree and as plain factor lists (the reference)."""

    def __init__(self, rng: np.random.Generator, n: int, extra: int) -> None:
        self.rng = rng
        self.tree = BayesTree()
        self.fa: list[int] = []
        self.fb: list[int] = []
        self.tree.add_variables(n)
        a = [0, *range(n - 1), *rng.integers(0, n, extra).tolist()]
        b = [-1, *range(1, n), *rng.integers(0, n, extra).tolist()]
        self.add(np.array(a), np.array(b))

    def add(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        ids = self.tree.add_factors(a.astype(np.int64), b.astype(np.int64))
        self.fa += a.tolist()
        self.fb += b.tolist()
        self.tree.set_factors(ids, *_factor_values(self.rng, ids.shape[0]))
        return ids

    def dense(self) -> tuple[np.ndarray, np.ndarray]:
        """``H`` and ``g`` summed factor by factor in Python."""
        n = self.tree.n_vars
        h = np.zeros((3 * n, 3 * n))
        g = np.zeros(3 * n)
        t = self.tree
        for f, (a, b) in enumerate(zip(self.fa, self.fb, strict=True)):
            sa = slice(3 * a, 3 * a + 3)
            h[sa, sa] += t.haa[f]
            g[sa] += t.ga[f]
            if b >= 0:
                sb = slice(3 * b, 3 * b + 3)
                h[sb, sb] += t.hbb[f]
                h[sa, sb] += t.hab[f]
                h[sb, sa] += t.hab[f].T
                g[sb] += t.gb[f]
        return h, g


def _ancestors_walk(tree: BayesTree, marked: np.ndarray) -> list[int]:
    """Cliques of the distinct marked variables and their ancestors, in walk order."""
    seen: list[int] = []
    for v in sorted(set(marked.tolist())):
        c = int(tree.clique_of[v])
        while c >= 0 and c not in seen:
            seen.append(c)
            c = int(tree._parent.data[c])
    return seen


def _clique_vars(tree: BayesTree, c: int) -> tuple[list[int], list[int]]:
    vo, nf, ns = (int(x.data[c]) for x in (tree._voff, tree._nf, tree._ns))
    pool = tree._vpool.data
    return pool[vo : vo + nf].tolist(), pool[vo + nf : vo + nf + ns].tolist()


def _gather(tree: BayesTree, marked: np.ndarray, constrained: np.ndarray) -> tuple:
    return sym.gather_top(
        marked,
        constrained,
        tree.n_cl,
        tree.clique_of,
        tree._parent.data,
        tree._alive.data,
        tree._nf.data,
        tree._ns.data,
        tree._voff.data,
        tree._vpool.data,
        tree._head,
        tree._nxt.data,
        tree._fac.data,
        tree.fa,
        tree.fb,
        tree._scratch,
    )


@pytest.mark.parametrize("seed", range(6))
def test_gather_top_matches_a_walk_and_a_scan_of_every_factor(seed):
    rng = np.random.default_rng(seed)
    graph = _Graph(rng, 40, 15)
    tree = graph.tree
    tree.update(np.arange(tree.n_vars), np.array([tree.n_vars - 1]))
    new = tree.add_variables(3)
    graph.add(np.array([39, 40, 41, 5]), np.array([40, 41, 42, 42]))
    marked = np.concatenate([rng.integers(0, 40, 4), new, [new[0]]])  # a repeat on purpose
    constrained = np.array([5, 42])
    affected, top_vars, orphans, sep_ptr, sep_idx, fids, la, lb, r, c, last = _gather(
        tree, marked, constrained
    )
    walk = _ancestors_walk(tree, marked)
    assert affected.tolist() == walk
    expected_vars = [v for a in walk for v in _clique_vars(tree, a)[0]] + new.tolist()
    assert top_vars.tolist() == expected_vars
    local = {v: k for k, v in enumerate(expected_vars)}
    live = [q for q in range(tree.n_cl) if tree._alive.data[q]]
    expected_orphans = [
        q for q in live if q not in walk and int(tree._parent.data[q]) in walk
    ]  # fmt: skip
    assert orphans.tolist() == expected_orphans
    seps = [[local[v] for v in _clique_vars(tree, q)[1]] for q in expected_orphans]
    assert [sep_idx[sep_ptr[k] : sep_ptr[k + 1]].tolist() for k in range(len(seps))] == seps
    inside = [
        f for f in range(len(graph.fa))
        if graph.fa[f] in local and (graph.fb[f] < 0 or graph.fb[f] in local)
    ]  # fmt: skip
    assert fids.tolist() == inside
    assert la.tolist() == [local[graph.fa[f]] for f in inside]
    assert lb.tolist() == [local[graph.fb[f]] if graph.fb[f] >= 0 else -1 for f in inside]
    pairs = zip(la.tolist(), lb.tolist(), strict=True)
    edges = {(max(a, b), min(a, b)) for a, b in pairs if b >= 0 and a != b}
    for s in seps:
        edges |= {(max(x, y), min(x, y)) for x in s for y in s if x != y}
    n = len(expected_vars)
    assert set(zip(r[:-n].tolist(), c[:-n].tolist(), strict=True)) == edges
    assert r[-n:].tolist() == list(range(n)) and c[-n:].tolist() == list(range(n))
    assert np.flatnonzero(last).tolist() == sorted(local[v] for v in (5, 42) if v in local)
    assert np.all(tree._scratch == -1)  # the scratch is handed back clean


def _structures(n: int, edges: set[tuple[int, int]]) -> list[set[int]]:
    """Column structure (positions below the diagonal) of each position after elimination."""
    pattern = np.zeros((n, n), dtype=bool)
    for a, b in edges:
        pattern[a, b] = pattern[b, a] = True
    cols = []
    for k in range(n):
        below = set(np.flatnonzero(pattern[k + 1 :, k]) + k + 1)
        cols.append(below)
        for x in below:  # fill: the remaining neighbours of k become a clique
            for y in below:
                if x != y:
                    pattern[x, y] = True
    return cols


@pytest.mark.parametrize("seed", range(8))
def test_symbolic_cliques_agree_with_dense_symbolic_elimination(seed):
    rng = np.random.default_rng(100 + seed)
    n = 30
    edges = {(i + 1, i) for i in range(n - 1)}
    for a, b in rng.integers(0, n, (12, 2)).tolist():
        if a != b:
            edges.add((max(a, b), min(a, b)))
    hi = np.array([e[0] for e in sorted(edges)])
    lo = np.array([e[1] for e in sorted(edges)])
    low_ptr = np.searchsorted(hi, np.arange(n + 1))
    relax, max_frontal = 2, 4
    clique_of, nf, _, cparent, vptr, vlist = sym.symbolic_cliques(
        n, low_ptr, lo, relax, max_frontal
    )
    cols = _structures(n, edges)
    covered = []
    for q in range(nf.shape[0]):
        vars_q = vlist[vptr[q] : vptr[q + 1]].tolist()
        frontal, sep = vars_q[: nf[q]], vars_q[nf[q] :]
        assert frontal == list(range(frontal[0], frontal[0] + nf[q]))  # consecutive positions
        assert sep == sorted(cols[frontal[-1]])  # the separator: the last frontal's column
        for k in frontal:  # every frontal column is inside the clique (explicit zeros allowed)
            assert cols[k] <= set(frontal[frontal.index(k) + 1 :]) | set(sep)
        assert all(clique_of[k] == q for k in frontal)
        if sep:
            parent = cparent[q]
            assert parent > q and clique_of[sep[0]] == parent  # children before parents
            pv = vlist[vptr[parent] : vptr[parent + 1]].tolist()
            assert set(sep) <= set(pv)
        else:
            assert cparent[q] == -1
        covered += frontal
    assert sorted(covered) == list(range(n))


@pytest.mark.parametrize("seed", range(4))
def test_incremental_updates_solve_and_marginals_equal_a_dense_solve(seed):
    rng = np.random.default_rng(200 + seed)
    graph = _Graph(rng, 25, 8)
    graph.add(np.array([5]), np.array([5]))  # one variable twice: no edge (was a self-parent)
    tree = graph.tree
    tree.update(np.arange(tree.n_vars), np.array([tree.n_vars - 1]))
    for step in range(12):
        if step % 3 == 2:  # new values of some old factors (a relinearization)
            ids = rng.choice(len(graph.fa), 4, replace=False)
            tree.set_factors(ids, *_factor_values(rng, 4))
            marked, constrained = tree.factor_variables(ids), np.zeros(0, dtype=np.int64)
        else:  # a new variable, its odometry and a closure to an old one
            v = int(tree.add_variables(1)[0])
            ids = graph.add(np.array([v - 1, int(rng.integers(0, v - 1))]), np.array([v, v]))
            marked = constrained = tree.factor_variables(ids)
        expect_top = sum(int(tree._nf.data[c]) for c in _ancestors_walk(tree, marked))
        assert tree.top_poses(marked) == expect_top
        tree.update(marked, constrained)
        tree.solve(0.0)
        h, g = graph.dense()
        np.testing.assert_allclose(tree.delta.ravel(), np.linalg.solve(h, -g), rtol=1e-8, atol=1e-8)
        cov = np.linalg.inv(h)
        for u in (0, tree.n_vars // 2, tree.n_vars - 1):
            block = cov[3 * u : 3 * u + 3, 3 * u : 3 * u + 3]
            np.testing.assert_allclose(tree.marginal(u), block, rtol=1e-8, atol=1e-10)
        assert np.all(tree._scratch == -1)


def test_factor_lists_against_a_scan():
    rng = np.random.default_rng(7)
    graph = _Graph(rng, 20, 10)
    graph.add(np.array([3, 4, 4]), np.array([3, -1, 9]))  # a factor on one variable twice
    tree = graph.tree
    for _ in range(10):
        variables = rng.integers(0, 20, 4)
        expect = [
            f for f in range(len(graph.fa))
            if graph.fa[f] in variables.tolist() or graph.fb[f] in variables.tolist()
        ]  # fmt: skip
        assert tree.factors_of(variables).tolist() == expect
        ids = rng.integers(0, len(graph.fa), 5)
        expect_vars = sorted({graph.fa[f] for f in ids} | {graph.fb[f] for f in ids} - {-1})
        assert tree.factor_variables(ids).tolist() == expect_vars
    for v in range(20):  # each factor on a variable's list once
        found = []
        e = int(tree._head[v])
        while e >= 0:
            found.append(int(tree._fac.data[e]))
            e = int(tree._nxt.data[e])
        assert sorted(found) == [f for f in range(len(graph.fa)) if v in (graph.fa[f], graph.fb[f])]


def test_separator_covariance_and_root_path():
    rng = np.random.default_rng(3)
    cov = rng.normal(size=(12, 12))
    parent_vars = np.array([7, 2, 9, 4])
    sep = np.array([9, 7])
    scratch = np.full(10, -1, dtype=np.int64)
    rows = np.array([3 * 2 + r for r in range(3)] + [3 * 0 + r for r in range(3)])
    np.testing.assert_array_equal(
        sym.separator_covariance(cov, parent_vars, sep, scratch), cov[np.ix_(rows, rows)]
    )
    assert np.all(scratch == -1)
    parent = np.array([2, 2, 4, -1, -1])
    assert sym.root_path(0, parent).tolist() == [4, 2, 0]
    assert sym.root_path(3, parent).tolist() == [3]


@pytest.mark.parametrize("copying", [False, True])
def test_long_run_with_compactions_equals_a_dense_solve_with_either_pool(copying, monkeypatch):
    # Many updates with compactions (the floor lowered), on the reserved front pool and on the
    # copying one it falls back to: the pools' bookkeeping must keep every front in place.
    if copying:
        monkeypatch.setattr(bayes_tree._ReservedPool, "create", classmethod(lambda cls: None))
    monkeypatch.setattr(BayesTree, "compact_floor", 64)
    compactions = []
    original = BayesTree._compact
    monkeypatch.setattr(
        BayesTree, "_compact", lambda self, keep=0: compactions.append(1) or original(self, keep)
    )
    rng = np.random.default_rng(31)
    graph = _Graph(rng, 40, 10)
    tree = graph.tree
    assert tree._pool.reserved is (not copying)
    tree.update(np.arange(tree.n_vars), np.array([tree.n_vars - 1]))
    for step in range(60):
        if step % 4 == 3:
            ids = rng.choice(len(graph.fa), 6, replace=False)
            tree.set_factors(ids, *_factor_values(rng, 6))
            marked, constrained = tree.factor_variables(ids), np.zeros(0, dtype=np.int64)
        else:
            v = int(tree.add_variables(1)[0])
            ids = graph.add(np.array([v - 1, int(rng.integers(0, v - 1))]), np.array([v, v]))
            marked = constrained = tree.factor_variables(ids)
        tree.update(marked, constrained)
        tree.solve(0.0)
        if tree._pool.reserved:
            assert tree._pool.touched >= tree._pool.size  # written pages are accounted for
    h, g = graph.dense()
    np.testing.assert_allclose(tree.delta.ravel(), np.linalg.solve(h, -g), rtol=1e-8, atol=1e-8)
    assert len(compactions) >= 3


def _factored_with_limits(monkeypatch, seed: int, slack: int):
    """A factored 40-variable tree on the reserved pool, compaction floor 16 and ``slack``."""
    monkeypatch.setattr(BayesTree, "compact_floor", 16)
    monkeypatch.setattr(BayesTree, "compact_slack", slack)
    rng = np.random.default_rng(seed)
    graph = _Graph(rng, 40, 10)
    tree = graph.tree
    assert tree._pool.reserved
    tree.update(np.arange(tree.n_vars), np.array([tree.n_vars - 1]))
    return rng, graph, tree


def test_a_reserved_pool_holds_at_most_compact_slack_dead_values(monkeypatch):
    # The dead space a reserved pool keeps between compactions is a quarter of the live
    # fronts or compact_slack, whichever is less (at 100,000 poses a quarter was 200 MB).
    rng, graph, tree = _factored_with_limits(monkeypatch, 32, slack=300)
    most_dead, quarter_above_slack = 0, False
    for _ in range(40):
        v = int(tree.add_variables(1)[0])
        ids = graph.add(np.array([v - 1, int(rng.integers(0, v - 1))]), np.array([v, v]))
        marked = tree.factor_variables(ids)
        tree.update(marked, marked)
        live = tree._pool.size - tree._dead_values
        quarter_above_slack |= 0.25 * live > 300
        most_dead = max(most_dead, tree._dead_values)
    assert quarter_above_slack  # the cap, not the quarter, was the limit
    assert 0 < most_dead <= 300


def test_refactor_in_place_equals_a_dense_solve_and_an_update():
    # New values on an unchanged structure: refactor() re-eliminates the cliques of the
    # changed factors' variables and their ancestors where they are; solve() then gives
    # the dense solution, and the same fronts as an update() of a twin tree would.
    rng = np.random.default_rng(41)
    graph = _Graph(rng, 60, 25)
    tree = graph.tree
    tree.update(np.arange(tree.n_vars), np.array([tree.n_vars - 1]))
    tree.solve(0.0)
    cliques_before = tree.clique_count()
    dead_before = tree._dead_values
    for step in range(8):
        ids = rng.choice(len(graph.fa), 3 + step, replace=False)
        tree.set_factors(ids, *_factor_values(rng, ids.shape[0]))
        marked = tree.factor_variables(ids)
        tree.refactor(marked)
        assert 0 < tree.last_top <= tree.clique_count()
        assert tree.last_solved >= 0 and tree.solve(1e-4) >= tree.last_top
        h, g = graph.dense()
        exact = np.linalg.solve(h, -g)
        # The wildfire (1e-4) may leave a clique whose separator barely moved.
        np.testing.assert_allclose(tree.delta.ravel(), exact, rtol=0, atol=1e-3)
        tree.solve(0.0)
        np.testing.assert_allclose(tree.delta.ravel(), exact, rtol=1e-9, atol=1e-9)
        # In place: no clique made, none retired, no dead front space.
        assert tree.clique_count() == cliques_before and tree._dead_values == dead_before
        v = int(rng.integers(0, tree.n_vars))
        cov = np.linalg.inv(h)[3 * v : 3 * v + 3, 3 * v : 3 * v + 3]
        np.testing.assert_allclose(tree.marginal(v), cov, rtol=1e-8, atol=1e-10)


def test_refactor_refuses_a_changed_structure():
    rng = np.random.default_rng(42)
    graph = _Graph(rng, 10, 3)
    tree = graph.tree
    with pytest.raises(ValueError, match="update"):
        tree.refactor(np.arange(3))  # nothing factored yet
    tree.update(np.arange(tree.n_vars), np.array([tree.n_vars - 1]))
    tree.refactor(np.arange(3))
    graph.add(np.array([2]), np.array([7]))
    with pytest.raises(ValueError, match="update"):
        tree.refactor(np.arange(3))
    tree.update(np.array([2, 7]), np.zeros(0, dtype=np.int64))
    tree.refactor(np.array([2, 7]))
    tree.add_variables(1)
    with pytest.raises(ValueError, match="update"):
        tree.refactor(np.array([2]))


def test_a_reserved_pool_compacts_before_a_top_that_would_need_it_after(monkeypatch):
    # When an update's retired fronts push the dead space past the limit, the compaction
    # runs before the new top is written (its pages then replace the retired ones): after
    # the update no more than the limit is dead and the pool holds live + limit at most.
    rng, graph, tree = _factored_with_limits(monkeypatch, 33, slack=200)
    compactions_before_elimination = []
    original = BayesTree._compact
    eliminated = [False]

    def compact(self, keep=0):
        compactions_before_elimination.append(not eliminated[0])
        return original(self, keep)

    monkeypatch.setattr(BayesTree, "_compact", compact)
    real_eliminate = bayes_tree.kern.eliminate_cliques

    def eliminate(*args):
        eliminated[0] = True
        return real_eliminate(*args)

    monkeypatch.setattr(bayes_tree.kern, "eliminate_cliques", eliminate)
    for _ in range(30):
        eliminated[0] = False
        ids = rng.choice(len(graph.fa), 4, replace=False)
        tree.set_factors(ids, *_factor_values(rng, 4))
        marked = tree.factor_variables(ids)
        tree.update(marked, marked[-1:])
        assert tree._dead_values <= 200
        assert tree._pool.touched <= tree._pool.size + 200 + 16
    assert compactions_before_elimination and all(compactions_before_elimination)
    tree.solve(0.0)
    h, g = graph.dense()
    np.testing.assert_allclose(tree.delta.ravel(), np.linalg.solve(h, -g), rtol=1e-8, atol=1e-8)


def test_a_whole_tree_of_nd_min_vars_is_ordered_by_nested_dissection(monkeypatch):
    # A rebuild's ordering from ND_MIN_VARS variables on: METIS's nested dissection with the
    # constrained variables moved last, the same order every time (replays stay reproducible),
    # and the tree solves as a dense solve does.
    from posegraph_ros.core import top_ordering

    rng = np.random.default_rng(44)
    n = 60
    a = np.concatenate([np.arange(n - 1), rng.integers(0, n, 30)]).astype(np.int32)
    b = np.concatenate([np.arange(1, n), rng.integers(0, n, 30)]).astype(np.int32)
    last = np.zeros(n, dtype=bool)
    last[[n - 1, 7]] = True
    order = top_ordering.nested_dissection(n, np.maximum(a, b), np.minimum(a, b), last)
    assert sorted(order.tolist()) == list(range(n))
    assert set(order[-2:].tolist()) == {7, n - 1}
    again = top_ordering.nested_dissection(n, np.maximum(a, b), np.minimum(a, b), last)
    assert np.array_equal(order, again)
    calls = []
    real = top_ordering.nested_dissection
    monkeypatch.setattr(top_ordering, "ND_MIN_VARS", 50)
    monkeypatch.setattr(
        top_ordering, "nested_dissection", lambda *args: calls.append(1) or real(*args)
    )
    graph = _Graph(rng, n, 30)
    tree = graph.tree
    tree.update(np.arange(n), np.array([n - 1]))
    assert calls == [1]  # the whole tree; a later top is CAMD's
    tree.set_factors(np.array([5]), *_factor_values(rng, 1))
    v = int(tree.add_variables(1)[0])
    graph.add(np.array([n - 1]), np.array([v]))
    marked = np.array([n - 1, v, *tree.factor_variables(np.array([5])).tolist()])
    tree.update(marked, np.array([v]))
    assert calls == [1]
    tree.solve(0.0)
    h, g = graph.dense()
    np.testing.assert_allclose(tree.delta.ravel(), np.linalg.solve(h, -g), rtol=1e-8, atol=1e-8)


def _structure(tree: BayesTree) -> set[tuple[tuple[int, ...], tuple[int, ...]]]:
    """Each live clique's frontal and separator variables, in their stored order."""
    out = set()
    for c in range(tree.n_cl):
        if tree._alive.data[c]:
            vs = tree._clique_vars(c).tolist()
            nf = int(tree._nf.data[c])
            out.add((tuple(vs[:nf]), tuple(vs[nf:])))
    return out


def test_an_update_of_the_whole_tree_orders_it_as_a_tree_built_anew():
    """Marking every variable re-eliminates the tree in a rebuild's order (same fronts)."""
    rng = np.random.default_rng(21)
    g = _Graph(rng, 120, 60)
    n = g.tree.n_vars
    g.tree.update(np.arange(n), np.array([n - 1]))
    for _ in range(12):  # updates of parts: the walk order drifts from the variable order
        ids = rng.choice(len(g.fa), 5, replace=False)
        g.tree.set_factors(ids, *_factor_values(rng, 5))
        g.tree.update(g.tree.factor_variables(ids), np.array([n - 1]))
    g.tree.update(np.arange(n), np.array([n - 1]))
    g.tree.solve(0.0)
    fresh = BayesTree()
    fresh.add_variables(n)
    ids = fresh.add_factors(np.array(g.fa, dtype=np.int64), np.array(g.fb, dtype=np.int64))
    fresh.set_factors(ids, *(v.copy() for v in (g.tree.haa, g.tree.hbb, g.tree.hab)),
                      g.tree.ga.copy(), g.tree.gb.copy())  # fmt: skip
    fresh.update(np.arange(n), np.array([n - 1]))
    fresh.solve(0.0)
    assert _structure(g.tree) == _structure(fresh)
    np.testing.assert_allclose(g.tree.delta, fresh.delta, rtol=1e-12, atol=1e-12)


def test_pool_sizes_are_the_packed_fronts_and_rhs_spans():
    from posegraph_ros.core import front_kernels

    rng = np.random.default_rng(5)
    nf = rng.integers(1, 9, 40).astype(np.int64)
    ns = rng.integers(0, 30, 40).astype(np.int64)
    d = 3 * (nf + ns)
    front, rhs = sym.pool_sizes(nf, ns)
    assert front == int((d * (d + 1) // 2).sum())
    assert rhs == sum(
        front_kernels.rhs_span(int(a), int(a + b)) for a, b in zip(nf, ns, strict=True)
    )
    ids = np.array([3, 0, 17, 39], dtype=np.int64)
    assert sym.front_scalars(ids, nf, ns) == int((d[ids] * (d[ids] + 1) // 2).sum())

"""A Bayes tree over 3-dof variables for incremental Gauss-Newton (iSAM2-style).

The normal equations ``H d = b`` (``H = sum J^T W J``, ``b = -sum J^T W e``)
are held as a tree of cliques. A clique has frontal variables ``F`` (in
elimination order) and a separator ``S`` (variables eliminated later, all in
the parent's front). Its stored front is the dense partial Cholesky of the
assembled ``[F; S]`` system::

    [L_FF   .  ]      L_FF L_FF^T = H_FF,  L_SF = H_SF L_FF^-T,
    [L_SF   U  ]      U = H_SS - L_SF L_SF^T  (the Schur complement),
    rhs = [y_F; u],   y_F = L_FF^-1 b_F,  u = b_S - L_SF y_F

``U, u`` is the clique's cached marginal factor on ``S``: the parent adds it
to its own front, so re-eliminating a clique needs only its own factors and
its children's cached ``U, u``.

:meth:`BayesTree.update` re-eliminates the cliques that hold a marked
variable and all their ancestors (the "top"); the subtrees below them
("orphans") keep their fronts and hand their cached ``U, u`` to the new top.
The top's variables are ordered anew by AMD with the constrained ones
(variables of new factors) last, so the newest variables stay near the root.
:meth:`BayesTree.solve` back-substitutes from the roots, entering an old
subtree only when its separator's solution moved by more than a threshold
("wildfire").

The dense per-clique kernels are :mod:`posegraph_ros.core.front_kernels`
(compiled with numba).
"""

from __future__ import annotations

import numpy as np
from cvxopt import amd, matrix, spmatrix
from numpy.typing import NDArray

from posegraph_ros.core import front_kernels as kern

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


class NotPositiveDefiniteFrontError(ArithmeticError):
    """A clique's frontal block is not positive definite."""


class _Grow:
    """A growable 1-D array (capacity doubles)."""

    def __init__(self, dtype: type, capacity: int = 16) -> None:
        self.data = np.zeros(capacity, dtype=dtype)
        self.size = 0

    def reserve(self, extra: int) -> None:
        need = self.size + extra
        if need > self.data.shape[0]:
            grown = np.empty(max(need, 2 * self.data.shape[0]), dtype=self.data.dtype)
            grown[: self.size] = self.data[: self.size]
            self.data = grown


class BayesTree:
    """The factorization of ``H d = b`` as a Bayes tree, updated incrementally.

    Variables are ``0..n_vars-1`` (3 scalars each). Factors are linear, in
    Hessian form on one or two variables (:meth:`set_factors`). ``delta`` is
    the ``(n_vars, 3)`` current solution.

    Cliques live in flat pools (numba kernels walk them): clique ``c`` has
    ``nf[c]`` frontal and ``ns[c]`` separator variables at
    ``vpool[voff[c]:]`` (frontal first, in elimination order), its factored
    ``(d, d)`` front at ``pool[off[c]:]`` and right-hand side at
    ``rpool[roff[c]:]`` (``d = 3 (nf + ns)``). Ids only grow and a parent's id
    is larger than its children's, so descending ids run top-down. Replaced
    cliques leave dead space; the pools are compacted when it exceeds the live.
    """

    def __init__(self, relax: int = 2, max_frontal: int = 8) -> None:
        # A variable joins its parent's clique when its column holds all of the
        # parent's but ``relax`` (explicit zeros), while that clique has fewer
        # than ``max_frontal`` frontal variables (big fronts make every update
        # that touches them expensive).
        self.relax = relax
        self.max_frontal = max_frontal
        self.n_vars = 0
        self.delta = np.zeros((0, 3))
        self.clique_of = np.zeros(0, dtype=np.int64)
        # Factors of each variable as linked lists: head[v] -> entry, nxt[entry].
        self._head = np.zeros(0, dtype=np.int64)
        self._nxt = _Grow(np.int64)
        self._fac = _Grow(np.int64)
        self.n_factors = 0
        # Factor arrays with spare capacity (views of the first n_factors rows below).
        self._fcap = {
            "fa": np.zeros(0, dtype=np.int64),
            "fb": np.zeros(0, dtype=np.int64),  # -1: a unary factor
            "haa": np.zeros((0, 3, 3)),
            "hbb": np.zeros((0, 3, 3)),
            "hab": np.zeros((0, 3, 3)),
            "ga": np.zeros((0, 3)),
            "gb": np.zeros((0, 3)),
        }
        self._views()
        self._clear_cliques()
        self.last_top = 0  # cliques re-eliminated by the last update
        self.last_solved = 0  # cliques back-substituted by the last solve
        self._first_new = 0  # cliques from here on were made by the last update

    def _clear_cliques(self, cliques: int = 16, values: int = 1024) -> None:
        self.n_cl = 0
        self._nf = _Grow(np.int64, cliques)
        self._ns = _Grow(np.int64, cliques)
        self._parent = _Grow(np.int64, cliques)
        self._voff = _Grow(np.int64, cliques)
        self._off = _Grow(np.int64, cliques)
        self._roff = _Grow(np.int64, cliques)
        self._alive = _Grow(np.bool_, cliques)
        self._vpool = _Grow(np.int64, values // 8)
        self._pool = _Grow(np.float64, values)
        self._rpool = _Grow(np.float64, values // 8)
        self._dead_values = 0
        self._dead_cliques = 0

    # ------------------------------------------------------------- growth
    def add_variables(self, count: int) -> IntArray:
        """Append ``count`` variables (solution 0, in no clique yet); their ids."""
        lo = self.n_vars
        self.n_vars += count
        self.delta = np.concatenate([self.delta, np.zeros((count, 3))])
        self.clique_of = np.concatenate([self.clique_of, np.full(count, -1, dtype=np.int64)])
        self._head = np.concatenate([self._head, np.full(count, -1, dtype=np.int64)])
        return np.arange(lo, self.n_vars, dtype=np.int64)

    def add_factors(self, fa: IntArray, fb: IntArray) -> IntArray:
        """Append factors on ``(fa, fb)`` (``fb`` -1: unary), values zero; their ids."""
        k = fa.shape[0]
        lo = self.n_factors
        self.n_factors += k
        cap = self._fcap
        if self.n_factors > cap["fa"].shape[0]:
            size = max(self.n_factors, 2 * cap["fa"].shape[0], 64)
            for name, arr in cap.items():
                grown = np.zeros((size, *arr.shape[1:]), dtype=arr.dtype)
                grown[:lo] = arr[:lo]
                cap[name] = grown
        cap["fa"][lo : self.n_factors] = fa
        cap["fb"][lo : self.n_factors] = fb
        self._views()
        ids = np.arange(lo, self.n_factors, dtype=np.int64)
        two = (fb >= 0) & (fb != fa)
        ends = np.concatenate([fa, fb[two]]).astype(np.int64)
        owners = np.concatenate([ids, ids[two]])
        for grow in (self._nxt, self._fac):
            grow.reserve(ends.shape[0])
        first = self._fac.size
        self._fac.data[first : first + ends.shape[0]] = owners
        self._fac.size = self._nxt.size = first + ends.shape[0]
        _link(self._head, self._nxt.data, ends, first)
        return np.arange(lo, self.n_factors, dtype=np.int64)

    def _views(self) -> None:
        n, cap = self.n_factors, self._fcap
        self.fa, self.fb = cap["fa"][:n], cap["fb"][:n]
        self.haa, self.hbb, self.hab = cap["haa"][:n], cap["hbb"][:n], cap["hab"][:n]
        self.ga, self.gb = cap["ga"][:n], cap["gb"][:n]

    def set_factors(
        self,
        ids: IntArray,
        haa: FloatArray,
        hbb: FloatArray,
        hab: FloatArray,
        ga: FloatArray,
        gb: FloatArray,
    ) -> None:
        """Replace the values of factors ``ids``: ``(K, 3, 3)`` blocks, ``(K, 3)`` gradients.

        The factor's cost is ``g^T d + d^T H d / 2`` in its variables' deltas
        (``hab``: the ``a`` rows, ``b`` columns; ignored for unary factors).
        The caller marks the factors' variables at the next :meth:`update`.
        """
        self.haa[ids], self.hbb[ids], self.hab[ids] = haa, hbb, hab
        self.ga[ids], self.gb[ids] = ga, gb

    def factor_variables(self, ids: IntArray) -> IntArray:
        """The distinct variables of factors ``ids``."""
        b = self.fb[ids]
        return np.unique(np.concatenate([self.fa[ids], b[b >= 0]]))

    def factors_of(self, variables: IntArray) -> IntArray:
        """The distinct factors on any of ``variables``."""
        flat = kern.gather_factors(
            np.asarray(variables, dtype=np.int64), self._head, self._nxt.data, self._fac.data
        )
        return np.unique(flat)

    def _frontal(self, c: int) -> IntArray:
        vo = int(self._voff.data[c])
        return self._vpool.data[vo : vo + int(self._nf.data[c])]

    def _sep(self, c: int) -> IntArray:
        vo = int(self._voff.data[c]) + int(self._nf.data[c])
        return self._vpool.data[vo : vo + int(self._ns.data[c])]

    def _affected(self, marked: IntArray) -> IntArray:
        """Cliques of ``marked`` variables and their ancestors."""
        start = self.clique_of[marked]
        flag = np.zeros(self.n_cl, dtype=np.bool_)
        return kern.mark_paths(start[start >= 0], self._parent.data[: self.n_cl], flag)

    # ------------------------------------------------------------- update
    def top_poses(self, marked: IntArray) -> int:
        """Variables already in the tree that :meth:`update` of ``marked`` would re-eliminate."""
        affected = self._affected(np.unique(marked))
        return int(self._nf.data[affected].sum())

    def update(self, marked: IntArray, constrained: IntArray) -> None:
        """Re-eliminate the cliques of ``marked`` variables and their ancestors.

        Args:
            marked: variables whose factors changed or were added.
            constrained: variables ordered last in the new top (those of new
                factors: the newest keep near the root).

        Raises:
            NotPositiveDefiniteFrontError: some front is not positive definite
                (the tree is then unusable: rebuild it).
        """
        marked = np.unique(marked)
        clique_of = self.clique_of
        affected = self._affected(marked)
        fresh = marked[clique_of[marked] < 0]
        parts = [self._frontal(int(c)) for c in affected.tolist()]
        parts.append(fresh)
        top_vars = np.concatenate(parts)
        n_top = top_vars.shape[0]
        self._first_new = self.n_cl
        if n_top == 0:
            self.last_top = 0
            return
        n_cl = self.n_cl
        parent_arr = self._parent.data[:n_cl]
        alive = self._alive.data[:n_cl]
        is_aff = np.zeros(n_cl, dtype=np.bool_)
        is_aff[affected] = True
        has_aff_parent = np.zeros(n_cl, dtype=np.bool_)
        ok_parent = parent_arr >= 0
        has_aff_parent[ok_parent] = is_aff[parent_arr[ok_parent]]
        orphans = np.flatnonzero(alive & has_aff_parent & ~is_aff)
        in_top = np.full(self.n_vars, -1, dtype=np.int64)
        in_top[top_vars] = np.arange(n_top)
        # Factors entirely inside the top (those with an orphan variable are in its U).
        fids = self.factors_of(top_vars)
        fa, fb = self.fa[fids], self.fb[fids]
        inside = (fb < 0) | (in_top[np.maximum(fb, 0)] >= 0)
        inside &= in_top[fa] >= 0
        fids, fa, fb = fids[inside], fa[inside], fb[inside]
        la = in_top[fa]
        lb = np.where(fb >= 0, in_top[np.maximum(fb, 0)], -1)
        seps = [self._sep(int(o)) for o in orphans.tolist()]
        sep_len = np.fromiter((x.shape[0] for x in seps), dtype=np.int64, count=len(seps))
        sep_ptr = np.zeros(len(seps) + 1, dtype=np.int64)
        np.cumsum(sep_len, out=sep_ptr[1:])
        sep_idx = in_top[np.concatenate(seps)] if seps else np.zeros(0, dtype=np.int64)
        oa, ob = kern.clique_pairs(sep_ptr, sep_idx)
        two = lb >= 0
        ea = np.concatenate([la[two], oa])
        eb = np.concatenate([lb[two], ob])
        order = self._order(n_top, ea, eb, in_top[np.asarray(constrained, np.int64)])
        pos = np.empty(n_top, dtype=np.int64)
        pos[order] = np.arange(n_top)
        # From here local ids are positions in the elimination order.
        pa, pb = pos[la], np.where(lb >= 0, pos[np.maximum(lb, 0)], -1)
        var_at = top_vars[order]
        hi, lo = np.maximum(pos[ea], pos[eb]), np.minimum(pos[ea], pos[eb])
        by_hi = np.argsort(hi, kind="stable")
        low_ptr = np.searchsorted(hi[by_hi], np.arange(n_top + 1))
        low_idx = lo[by_hi]
        clique_local, nf_new, ns_new, cparent, vptr, vlist = kern.symbolic_cliques(
            n_top, low_ptr, low_idx, self.relax, self.max_frontal
        )
        n_groups = nf_new.shape[0]
        # Retire the old top.
        alive[affected] = False
        self._dead_values += int(self._dead_size(affected))
        self._dead_cliques += affected.shape[0]
        base = n_cl
        gids = base + np.arange(n_groups, dtype=np.int64)
        self._reserve_cliques(n_groups)
        flat_vars = var_at[vlist]
        nv = nf_new + ns_new
        d2 = 9 * nv * nv
        sl = slice(base, base + n_groups)
        self._nf.data[sl], self._ns.data[sl] = nf_new, ns_new
        self._parent.data[sl] = np.where(cparent >= 0, base + cparent, -1)
        self._alive.data[sl] = True
        self._voff.data[sl] = self._vpool.size + vptr[:-1]
        self._off.data[sl] = self._pool.size + np.concatenate([[0], np.cumsum(d2)[:-1]])
        self._roff.data[sl] = self._rpool.size + np.concatenate([[0], np.cumsum(3 * nv)[:-1]])
        self._vpool.reserve(flat_vars.shape[0])
        self._vpool.data[self._vpool.size : self._vpool.size + flat_vars.shape[0]] = flat_vars
        self._vpool.size += flat_vars.shape[0]
        self._pool.reserve(int(d2.sum()))
        self._pool.size += int(d2.sum())
        self._rpool.reserve(int(3 * nv.sum()))
        self._rpool.size += int(3 * nv.sum())
        self.n_cl = base + n_groups
        clique_of[var_at] = gids[clique_local]
        # Orphans hang under the clique of their separator's first variable.
        if orphans.shape[0]:
            first = np.minimum.reduceat(pos[sep_idx], sep_ptr[:-1])
            self._parent.data[orphans] = gids[clique_local[first]]
        # Children of each new clique (CSR), factors by the clique of their first variable.
        parent_all = self._parent.data[: self.n_cl]
        kids = np.concatenate([orphans, np.arange(base, self.n_cl, dtype=np.int64)])
        kid_parent = parent_all[kids]
        kids, kid_parent = kids[kid_parent >= 0], kid_parent[kid_parent >= 0]
        order_k = np.argsort(kid_parent, kind="stable")
        child_ids = kids[order_k]
        child_ptr = np.searchsorted(kid_parent[order_k], np.arange(base, self.n_cl + 1))
        first_local = np.where(pb >= 0, np.minimum(pa, pb), pa)
        owner = clique_of[var_at[first_local]] - base
        order_f = np.argsort(owner, kind="stable")
        fac_ids = fids[order_f]
        fac_ptr = np.searchsorted(owner[order_f], np.arange(n_groups + 1))
        slot = np.full(self.n_vars, -1, dtype=np.int64)
        bad = kern.eliminate_cliques(
            base,
            n_groups,
            *self._clique_arrays(),
            child_ptr,
            child_ids,
            fac_ptr,
            fac_ids,
            self.fa,
            self.fb,
            self.haa,
            self.hbb,
            self.hab,
            self.ga,
            self.gb,
            slot,
        )
        if bad >= 0:
            raise NotPositiveDefiniteFrontError(f"front of {int(nf_new[bad])} variables")
        self.last_top = n_groups
        live = self.n_cl - self._dead_cliques
        # Compact (in place) once the dead space exceeds the live: the pools' touched
        # size stays within twice the live plus one update's new cliques, and each
        # cycle copies the live once.
        if self._dead_values > max(self._pool.size - self._dead_values, 1 << 16) or (
            self._dead_cliques > max(live, 1024)
        ):
            self._compact()

    def _clique_arrays(self) -> tuple[NDArray[np.generic], ...]:
        """The per-clique sizes and offsets and the three pools, in the kernels' argument order."""
        return (
            self._nf.data,
            self._ns.data,
            self._voff.data,
            self._off.data,
            self._roff.data,
            self._vpool.data,
            self._pool.data,
            self._rpool.data,
        )

    def _dead_size(self, cliques: IntArray) -> int:
        nv = self._nf.data[cliques] + self._ns.data[cliques]
        return int((9 * nv * nv).sum())

    def _reserve_cliques(self, count: int) -> None:
        for arr in (
            self._nf,
            self._ns,
            self._parent,
            self._voff,
            self._off,
            self._roff,
            self._alive,
        ):
            arr.reserve(count)
            arr.size = self.n_cl + count

    def _compact(self) -> None:
        """Copy the live cliques into fresh pools (ids renumbered, order kept)."""
        n = self.n_cl
        first_new = self._first_new
        live = np.flatnonzero(self._alive.data[:n])
        new_id = np.full(n, -1, dtype=np.int64)
        new_id[live] = np.arange(live.shape[0])
        nf, ns = self._nf.data[live], self._ns.data[live]
        parent = self._parent.data[live]
        parent = np.where(parent >= 0, new_id[np.maximum(parent, 0)], -1)
        voff, off, roff, tv, tp, tr = kern.compact_pools(
            live,
            *self._clique_arrays(),
        )
        m = live.shape[0]
        # The pools keep their buffers (compacted in place, their capacity kept for
        # the next cycle); only the per-clique arrays are made anew.
        pools = (self._vpool, self._pool, self._rpool)
        self._clear_cliques(2 * m + 16, 16)
        self._vpool, self._pool, self._rpool = pools
        self._reserve_cliques(m)
        self.n_cl = m
        self._nf.data[:m], self._ns.data[:m], self._parent.data[:m] = nf, ns, parent
        self._alive.data[:m] = True
        self._voff.data[:m], self._off.data[:m], self._roff.data[:m] = voff, off, roff
        self._vpool.size, self._pool.size, self._rpool.size = int(tv), int(tp), int(tr)
        has = self.clique_of >= 0
        self.clique_of[has] = new_id[self.clique_of[has]]
        self._first_new = int(np.searchsorted(live, first_new))

    @staticmethod
    def _order(n: int, ea: IntArray, eb: IntArray, constrained: IntArray) -> IntArray:
        """AMD order of the top's graph (edges ``ea``-``eb``), constrained ones last."""
        if n > 3:
            diag = np.arange(n, dtype=np.int64)
            r = np.concatenate([np.maximum(ea, eb), diag]).astype(np.int32)
            c = np.concatenate([np.minimum(ea, eb), diag]).astype(np.int32)
            pattern = spmatrix(1.0, matrix(r), matrix(c), (n, n))
            order = np.asarray(amd.order(pattern), dtype=np.int64).ravel()
        else:
            order = np.arange(n, dtype=np.int64)
        if constrained.shape[0]:
            last = np.zeros(n, dtype=bool)
            last[constrained[constrained >= 0]] = True
            order = np.concatenate([order[~last[order]], order[last[order]]])
        return order

    # -------------------------------------------------------------- solve
    def solve(self, wildfire: float) -> int:
        """Back-substitute into ``delta``; returns the cliques solved.

        The last update's cliques are always solved; an old clique only when
        a separator variable's solution changed by more than ``wildfire`` in
        this pass.
        """
        solved = kern.solve_tree(
            self.n_cl,
            self._first_new,
            self._alive.data,
            *self._clique_arrays(),
            self.delta,
            wildfire,
        )
        self._first_new = self.n_cl
        self.last_solved = int(solved)
        return self.last_solved

    # ---------------------------------------------------------- marginals
    def _front(self, c: int) -> FloatArray:
        d = 3 * int(self._nf.data[c] + self._ns.data[c])
        o = int(self._off.data[c])
        return self._pool.data[o : o + d * d].reshape(d, d)

    def marginal(self, v: int) -> FloatArray | None:
        """``(3, 3)`` block of ``H^-1`` of variable ``v`` (down the path from its root)."""
        c = int(self.clique_of[v]) if 0 <= v < self.n_vars else -1
        if c < 0:
            return None
        path = []
        while c >= 0:
            path.append(c)
            c = int(self._parent.data[c])
        cov = np.zeros((0, 0))
        parent_vars = np.zeros(0, dtype=np.int64)
        for c in reversed(path):
            frontal, sep = self._frontal(c), self._sep(c)
            nf = 3 * frontal.shape[0]
            if sep.shape[0]:
                slot = {int(u): k for k, u in enumerate(parent_vars.tolist())}
                rows = np.asarray([3 * slot[int(u)] + r for u in sep.tolist() for r in range(3)])
                s_ss = np.ascontiguousarray(cov[np.ix_(rows, rows)])
            else:
                s_ss = np.zeros((0, 0))
            cov = kern.front_covariance(self._front(c), nf, s_ss)
            parent_vars = np.concatenate([frontal, sep])
        k = int(np.flatnonzero(self._frontal(path[0]) == v)[0])
        block = cov[3 * k : 3 * k + 3, 3 * k : 3 * k + 3]
        return 0.5 * (block + block.T)

    def clique_count(self) -> int:
        """Live cliques."""
        return int(self._alive.data[: self.n_cl].sum())


def warm_up() -> None:
    """Load (or compile, the first time) every kernel on a tiny tree: a process pays it once.

    Called when an incremental solver is built, so that the first tick does not
    (loading the cached machine code takes about a second on a loaded machine).
    """
    tree = BayesTree()
    tree.add_variables(3)
    ids = tree.add_factors(np.array([0, 0, 1]), np.array([-1, 1, 2]))
    eye = np.broadcast_to(np.eye(3), (3, 3, 3)).copy()
    tree.set_factors(ids, eye, eye, -eye, np.zeros((3, 3)), np.zeros((3, 3)))
    tree.update(np.arange(3), np.array([2]))
    tree.solve(0.0)
    tree.marginal(0)
    tree._compact()
    t = tree.n_factors
    kern.model_errors(
        tree.fa, tree.fb, np.arange(t), np.arange(3), np.zeros((4, 3)), np.zeros(t),
        np.zeros(t), tree.ga, tree.gb, tree.haa, tree.hbb, tree.hab,
    )  # fmt: skip


def _link(head: IntArray, nxt: IntArray, ends: IntArray, first: int) -> None:
    """Push entries ``first..`` (one per element of ``ends``) onto the lists of ``ends``."""
    for e, v in enumerate(ends.tolist(), start=first):
        nxt[e] = head[v]
        head[v] = e

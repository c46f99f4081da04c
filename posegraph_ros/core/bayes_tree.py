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
The top's variables are ordered anew by CAMD (:mod:`top_ordering`) with the constrained ones
(variables of new factors) last, so the newest variables stay near the root.
:meth:`BayesTree.solve` back-substitutes from the roots, entering an old
subtree only when its separator's solution moved by more than a threshold
("wildfire").

The dense per-clique kernels are :mod:`posegraph_ros.core.front_kernels`,
the symbolic ones (the top, its graph and cliques, the pools' layout)
:mod:`posegraph_ros.core.tree_symbolic` (both compiled with numba).
"""

from __future__ import annotations

import mmap
import os
import sys

import numpy as np
from numpy.typing import NDArray

from posegraph_ros.core import front_kernels as kern
from posegraph_ros.core import growable, top_ordering
from posegraph_ros.core import tree_symbolic as sym

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

# Linux's MAP_NORESERVE (the mmap module does not export it).
_MAP_NORESERVE = getattr(mmap, "MAP_NORESERVE", 0x4000)


class NotPositiveDefiniteFrontError(ArithmeticError):
    """A clique's frontal block is not positive definite."""


class _Grow:
    """A growable 1-D array (capacity doubles unless told)."""

    reserved = False  # a copying pool (see _ReservedPool)

    def __init__(self, dtype: type, capacity: int = 16) -> None:
        self.data = np.zeros(capacity, dtype=dtype)
        self.size = 0

    def reserve(self, extra: int, capacity: int = 0) -> None:
        """Room for ``extra`` more; a growth takes ``capacity`` (default: double)."""
        need = self.size + extra
        if need > self.data.shape[0]:
            capacity = capacity or 2 * self.data.shape[0]
            grown = np.empty(max(need, capacity), dtype=self.data.dtype)
            grown[: self.size] = self.data[: self.size]
            self.data = grown

    def grow_to(self, capacity: int) -> None:
        """Make the capacity ``capacity`` if it is less (the first ``size`` kept)."""
        if capacity > self.data.shape[0]:
            grown = np.empty(capacity, dtype=self.data.dtype)
            grown[: self.size] = self.data[: self.size]
            self.data = grown


class _ReservedPool(_Grow):
    """A float64 pool on an anonymous mapping as large as the machine's RAM (Linux).

    The mapping reserves address space only (``MAP_NORESERVE``): a page takes
    memory when first written, so the pool never grows by copying (a growth
    copied the whole pool and held the old and the new buffer at once: on a
    100,000-pose stream that was the peak RSS, and 1.6 s a growth at 60,000
    poses). After a compaction the pages past the live are handed back
    (``MADV_DONTNEED``).
    """

    def __init__(self, mapping: mmap.mmap) -> None:
        self._mapping = mapping
        self.data = np.frombuffer(mapping, dtype=np.float64)
        self.size = 0
        self.touched = 0  # the highest size written since the last release
        self.reserved = True

    @classmethod
    def create(cls) -> _ReservedPool | None:
        """The pool, or None where the mapping is refused (then a copying pool is used)."""
        try:
            ram = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
            flags = mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS | _MAP_NORESERVE
            return cls(mmap.mmap(-1, int(ram) // 8 * 8, flags=flags))
        except (OSError, ValueError, AttributeError):
            return None

    def reserve(self, extra: int, capacity: int = 0) -> None:
        """Room for ``extra`` more (no copy); MemoryError past the machine's RAM."""
        if self.size + extra > self.data.shape[0]:
            raise MemoryError("the Bayes tree's fronts exceed the machine's memory")
        self.touched = max(self.touched, self.size + extra)

    def release(self, keep: int = 0) -> None:
        """Hand back the pages written past ``size + keep`` (zero when touched again)."""
        page = mmap.PAGESIZE
        start = -(-(self.size + keep) * 8 // page) * page
        end = self.touched * 8
        if end > start:
            self._mapping.madvise(mmap.MADV_DONTNEED, start, end - start)
        self.touched = min(self.touched, self.size + keep)


def _front_pool(values: int) -> _Grow:
    """The fronts' pool: reserved address space where the OS gives it, else a copying one."""
    if sys.platform.startswith("linux"):
        pool = _ReservedPool.create()
        if pool is not None:
            return pool
    return _Grow(np.float64, values)


class BayesTree:
    """The factorization of ``H d = b`` as a Bayes tree, updated incrementally.

    Variables are ``0..n_vars-1`` (3 scalars each). Factors are linear, in
    Hessian form on one or two variables (:meth:`set_factors`). ``delta`` is
    the ``(n_vars, 3)`` current solution.

    Cliques live in flat pools (numba kernels walk them): clique ``c`` has
    ``nf[c]`` frontal and ``ns[c]`` separator variables at
    ``vpool[voff[c]:]`` (frontal first, in elimination order), its factored
    ``(d, d)`` front's lower triangle, packed by rows (``d (d + 1) / 2``
    scalars), at ``pool[off[c]:]`` and right-hand side at
    ``rpool[roff[c]:]`` (``d = 3 (nf + ns)``), followed there by a copy of its
    conditional (the factored front's first ``3 nf`` columns, which
    back-substitution reads; ``front_kernels.rhs_span``). Ids only grow and a parent's id
    is larger than its children's, so descending ids run top-down. Replaced
    cliques leave dead space; the pools are compacted before they grow and when
    it exceeds the live.
    """

    # A growing front pool takes this times the space it needs: its capacity stays within
    # 1.25x the live fronts plus one update's; the headroom is what the dead space fills
    # between compactions (1.5 peaked at 1.54 GB RSS on a 100,000-pose stream, 1.25 at
    # 1.24 GB, sim10k's time the same within the noise).
    pool_growth = 1.25
    # Dead front scalars below which no compaction runs (a small tree never pays for one).
    compact_floor = 1 << 16
    # A reserved pool compacts once its dead space reaches a quarter of the live or this
    # many scalars (32 MiB), whichever is less: on the 100,000-pose stream a quarter of
    # the live fronts was 200 MB of dead pages held between compactions (peak RSS 1,527
    # MiB; a 64 MiB cap 1,431, 32 MiB 1,389, 16 MiB 1,388). Smaller trees keep the quarter.
    compact_slack = 4 << 20

    def __init__(self, relax: int = 2, max_frontal: int = 8) -> None:
        # A variable joins its parent's clique when its column holds all of the
        # parent's but ``relax`` (explicit zeros), while that clique has fewer
        # than ``max_frontal`` frontal variables (big fronts make every update
        # that touches them expensive).
        self.relax = relax
        self.max_frontal = max_frontal
        self.n_vars = 0
        # Per-variable arrays with spare capacity (views of their first n_vars rows below):
        # the solution, each variable's clique (-1: none yet), the head of its factor list
        # (head[v] -> entry, nxt[entry]) and the kernels' scratch (all -1 between calls,
        # each kernel restores it).
        self._vcap = {
            "delta": np.zeros((0, 3)),
            "clique_of": np.zeros(0, dtype=np.int64),
            "_head": np.zeros(0, dtype=np.int64),
            "_scratch": np.zeros(0, dtype=np.int64),
        }
        self._var_views()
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
        self.last_flops = 0.0  # multiply-adds of the last update's dense eliminations
        self.last_solved = 0  # cliques back-substituted by the last solve
        self.changed = np.zeros(0, dtype=np.int64)  # variables the last solve changed
        self._first_new = 0  # cliques from here on were made by the last update
        # Cliques refactored in place by the last refactor(), solved whatever moved.
        self._refactored = np.zeros(0, dtype=np.int64)
        # Variables and factors added since the last update: refactor() needs none.
        self.structure_changed = True

    def _clear_cliques(
        self, cliques: int = 16, values: int = 1024, pools: tuple[_Grow, ...] | None = None
    ) -> None:
        """Empty per-clique arrays; the ``pools`` (variables, fronts, right-hand sides) if given."""
        self.n_cl = 0
        self._nf = _Grow(np.int64, cliques)
        self._ns = _Grow(np.int64, cliques)
        self._parent = _Grow(np.int64, cliques)
        self._voff = _Grow(np.int64, cliques)
        self._off = _Grow(np.int64, cliques)
        self._roff = _Grow(np.int64, cliques)
        self._alive = _Grow(np.bool_, cliques)
        if pools is None:
            pools = (
                _Grow(np.int64, values // 8),
                _front_pool(values),
                _Grow(np.float64, values // 8),
            )
        self._vpool, self._pool, self._rpool = pools
        self._dead_values = 0
        self._dead_cliques = 0

    # ------------------------------------------------------------- growth
    def add_variables(self, count: int) -> IntArray:
        """Append ``count`` variables (solution 0, in no clique yet); their ids."""
        lo = self.n_vars
        self.n_vars += count
        # Capacity doubles: a tick's few new variables do not copy every variable's rows.
        for name, arr in self._vcap.items():
            self._vcap[name] = growable.grow(arr, self.n_vars, 64)
        self._var_views()
        self.structure_changed = True
        self.delta[lo:] = 0.0
        self.clique_of[lo:] = -1
        self._head[lo:] = -1
        self._scratch[lo:] = -1
        return np.arange(lo, self.n_vars, dtype=np.int64)

    def _var_views(self) -> None:
        n, cap = self.n_vars, self._vcap
        self.delta, self.clique_of = cap["delta"][:n], cap["clique_of"][:n]
        self._head, self._scratch = cap["_head"][:n], cap["_scratch"][:n]

    def add_factors(self, fa: IntArray, fb: IntArray) -> IntArray:
        """Append factors on ``(fa, fb)`` (``fb`` -1: unary), values zero; their ids."""
        self.structure_changed = True
        k = fa.shape[0]
        lo = self.n_factors
        self.n_factors += k
        cap = self._fcap
        for name, arr in cap.items():
            cap[name] = growable.grow(arr, self.n_factors, 64)
        cap["fa"][lo : self.n_factors] = fa
        cap["fb"][lo : self.n_factors] = fb
        self._views()
        ids = np.arange(lo, self.n_factors, dtype=np.int64)
        for grow in (self._nxt, self._fac):
            grow.reserve(2 * k)  # at most two entries a factor
        used = sym.link_factors(
            self._head,
            self._nxt.data,
            self._fac.data,
            self._fac.size,
            ids,
            self.fa[lo:],
            self.fb[lo:],
        )
        self._fac.size = self._nxt.size = int(used)
        return ids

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

    def factor_values(self) -> tuple[FloatArray, ...]:
        """The factors' values, writable in place: ``(haa, hbb, hab, ga, gb)``.

        ``(T, 3, 3)`` blocks and ``(T, 3)`` gradients as :meth:`set_factors` takes
        them (a kernel that linearizes factors writes their rows here directly).
        """
        return self.haa, self.hbb, self.hab, self.ga, self.gb

    def factor_variables(self, ids: IntArray) -> IntArray:
        """The distinct variables of factors ``ids``."""
        return sym.distinct_variables(np.ascontiguousarray(ids, dtype=np.int64), self.fa, self.fb)

    def incidence(self) -> tuple[IntArray, IntArray, IntArray]:
        """Each variable's factors as a chain: ``(head (V,), next, factor)`` (-1 ends one)."""
        return self._head, self._nxt.data, self._fac.data

    def factors_of(self, variables: IntArray) -> IntArray:
        """The distinct factors on any of ``variables``."""
        return sym.distinct_factors(
            np.ascontiguousarray(variables, dtype=np.int64),
            self._head,
            self._nxt.data,
            self._fac.data,
        )

    def _clique_vars(self, c: int) -> IntArray:
        """Clique ``c``'s frontal then separator variables."""
        vo = int(self._voff.data[c])
        return self._vpool.data[vo : vo + int(self._nf.data[c] + self._ns.data[c])]

    # ------------------------------------------------------------- update
    def top_poses(self, marked: IntArray) -> int:
        """Variables already in the tree that :meth:`update` of ``marked`` would re-eliminate."""
        return int(
            sym.top_size(
                np.ascontiguousarray(marked, dtype=np.int64),
                self.clique_of,
                self._parent.data,
                self._nf.data,
                self.n_cl,
            )
        )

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
        n_cl = self.n_cl
        self._first_new = n_cl
        # The top (local ids), its factors and the pattern CAMD orders (tree_symbolic).
        affected, top_vars, orphans, sep_ptr, sep_idx, fids, la, lb, r, c, last = sym.gather_top(
            np.ascontiguousarray(marked, dtype=np.int64),
            np.ascontiguousarray(constrained, dtype=np.int64),
            n_cl,
            self.clique_of,
            self._parent.data,
            self._alive.data,
            self._nf.data,
            self._ns.data,
            self._voff.data,
            self._vpool.data,
            self._head,
            self._nxt.data,
            self._fac.data,
            self.fa,
            self.fb,
            self._scratch,
        )
        n_top = top_vars.shape[0]
        if n_top == 0:
            self.last_top, self.last_flops = 0, 0.0
            return
        n_cl = self._reuse_suffix(affected)
        affected = affected[affected < n_cl]
        (
            var_at, clique_local, nf_new, ns_new, cparent, vptr, vlist, orphan_parent, child_ptr,
            child_ids, fac_ptr, fac_ids,
        ) = sym.layout_top(
            top_ordering.order_top(n_top, r, c, last, whole=n_top == self.n_vars), last, r, c,
            top_vars, orphans, sep_ptr,
            sep_idx, la, lb, fids, n_cl, self.relax, self.max_frontal,
        )  # fmt: skip
        n_groups = nf_new.shape[0]
        front_size, rhs_size = (int(x) for x in sym.pool_sizes(nf_new, ns_new))
        capacity = self._pool.data.shape[0]
        if self._pool.reserved:
            # Room already touched is free; beyond it, a top that would leave more than the
            # growth headroom over the fronts that stay (the rounds after a rebuild
            # re-eliminate most of the tree) makes room first, as a copying pool does: else it
            # lands past the fronts it replaces and the pages touched reach twice the live.
            retired = int(sym.front_scalars(affected, self._nf.data, self._ns.data))
            kept = self._pool.size - self._dead_values - retired
            capacity = max(self._pool.touched, int(self.pool_growth * (kept + front_size)))
            if self._dead_values + retired > self._compact_limit(kept + front_size):
                # A compaction follows this update anyway: make it first, so that the new
                # top's pages take the place of the retired fronts instead of adding to
                # them (at 100,000 poses a late top wrote 150 MiB past 830 MiB of live
                # fronts: the peak RSS, 1,436 MiB).
                capacity = 0
        if self._pool.size + front_size > capacity:
            # The fronts do not fit: retire the old top now, so that a compaction frees
            # its space too, and compact before growing (the ids renumber, so the top's
            # arrays are remapped; no new clique id is in use yet).
            affected, orphans, orphan_parent, child_ids, n_cl = self._make_room(
                front_size, affected, orphans, orphan_parent, child_ids, n_cl
            )
        self._reserve_cliques(n_groups)
        self._vpool.reserve(vlist.shape[0])
        self._pool.reserve(front_size)
        self._rpool.reserve(rhs_size)
        self._dead_values += int(
            sym.install_top(
                n_cl,
                affected,
                orphans,
                orphan_parent,
                var_at,
                clique_local,
                nf_new,
                ns_new,
                cparent,
                vptr,
                vlist,
                self._nf.data,
                self._ns.data,
                self._parent.data,
                self._voff.data,
                self._off.data,
                self._roff.data,
                self._alive.data,
                self._vpool.data,
                self._vpool.size,
                self._pool.size,
                self._rpool.size,
                self.clique_of,
            )
        )
        self._dead_cliques += affected.shape[0]
        self._vpool.size += vlist.shape[0]
        self._pool.size += front_size
        self._rpool.size += rhs_size
        self.n_cl = n_cl + n_groups
        self._eliminate(
            np.arange(n_cl, n_cl + n_groups, dtype=np.int64), child_ptr, child_ids, fac_ptr, fac_ids
        )
        self.structure_changed = False
        self._refactored = self._refactored[:0]
        live = self.n_cl - self._dead_cliques
        # Compact (in place) once the dead space exceeds the live (a reserved pool: a
        # quarter of it): the pools' touched size stays within twice (1.25 times) the live
        # plus one update's new cliques, and each cycle copies the live once. (Two updates'
        # fronts as a floor let the rounds after a rebuild, whose fronts are most of the
        # tree, touch three times the live: 2.3 GB peak RSS on the 100,000-pose stream.)
        limit = self._compact_limit(self._pool.size - self._dead_values)
        if self._dead_values > limit or self._dead_cliques > max(live, 1024):
            self._compact()

    def _compact_limit(self, live_values: int) -> int:
        """Dead front scalars past which the pools are compacted, given the live ones."""
        if self._pool.reserved:
            limit = int((self.pool_growth - 1.0) * live_values)
            return max(min(limit, self.compact_slack), self.compact_floor)
        return max(live_values, self.compact_floor)

    def _reuse_suffix(self, affected: IntArray) -> int:
        """Give the new top the ids and pool space of the dead or re-eliminated cliques at the end.

        The last update's top lies at the pools' ends and this one re-eliminates most
        of it (the root and the cliques near it: about 80 % of its front space on a
        10,000-pose stream), so its space is taken again instead of turning dead (a
        compaction copies every live front). Returns the first id of the new cliques.
        """
        first, dead_values, dead_cliques = sym.reusable_suffix(
            self.n_cl, affected, self._alive.data, self._nf.data, self._ns.data
        )
        first = int(first)
        if first < self.n_cl:
            self._dead_values -= int(dead_values)
            self._dead_cliques -= int(dead_cliques)
            self._vpool.size = int(self._voff.data[first])
            self._pool.size = int(self._off.data[first])
            self._rpool.size = int(self._roff.data[first])
            self.n_cl = self._first_new = first
        return first

    def _make_room(
        self,
        front_size: int,
        affected: IntArray,
        orphans: IntArray,
        orphan_parent: IntArray,
        child_ids: IntArray,
        base: int,
    ) -> tuple[IntArray, IntArray, IntArray, IntArray, int]:
        """Retire ``affected`` and compact the pools if that saves a growth or much space.

        Called when the new top's ``front_size`` scalars exceed the pool's capacity.
        Returns the top's arrays in the (possibly renumbered) ids and the new cliques'
        first id; ``affected`` comes back empty (retired here).
        """
        self._alive.data[affected] = False
        self._dead_values += int(sym.front_scalars(affected, self._nf.data, self._ns.data))
        self._dead_cliques += affected.shape[0]
        used, dead = self._pool.size, self._dead_values
        capacity = self._pool.data.shape[0]
        # The capacity this needs: the live fronts and this update's with the growth
        # headroom, and room for two more such updates, up to the live (else, when the
        # fronts are large against the live, a compaction that only just makes room
        # comes back at the next update: every late sim10k update copied all live fronts;
        # a rebuild, whose fronts are all of the live, gets the growth headroom alone).
        live = used - dead
        headroom = max((self.pool_growth - 1.0) * (live + front_size), min(2 * front_size, live))
        want = live + front_size + int(headroom)
        if dead and (want <= capacity or 4 * dead >= used):
            new_id = self._compact(keep=front_size)
            m = self.n_cl
            orphans = new_id[orphans]
            orphan_parent = orphan_parent - base + m
            old = child_ids < base  # the orphans; the rest are new cliques
            child_ids = child_ids - base + m
            child_ids[old] = new_id[child_ids[old] + base - m]
            self._first_new = base = m
        need = self._pool.size + front_size
        if not self._pool.reserved and (want > capacity or need > capacity):
            # A quarter more than the need or the capacity, not a doubled capacity: the dead
            # space of the next updates is reclaimed by a compaction before the pool grows
            # again, and the growths stay geometric (each copies the used part).
            self._pool.grow_to(max(int(self.pool_growth * max(need, capacity)), want))
        return affected[:0], orphans, orphan_parent, child_ids, base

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

    def _compact(self, keep: int = 0) -> IntArray:
        """Slide the live cliques down in the pools (ids renumbered, order kept).

        Returns the new id of every old one (-1: dead).
        """
        n = self.n_cl
        first_new = self._first_new
        live = np.flatnonzero(self._alive.data[:n])
        new_id = np.full(n, -1, dtype=np.int64)
        new_id[live] = np.arange(live.shape[0])
        nf, ns = self._nf.data[live], self._ns.data[live]
        parent = self._parent.data[live]
        # An orphan's parent may be a retired clique, even one past ``n`` (its id taken
        # by the new top): -1 until the new top is installed.
        parent = np.where((parent >= 0) & (parent < n), new_id[np.clip(parent, 0, n - 1)], -1)
        voff, off, roff, tv, tp, tr = kern.compact_pools(
            live,
            *self._clique_arrays(),
        )
        m = live.shape[0]
        # The pools keep their buffers (compacted in place, their capacity kept for
        # the next cycle); only the per-clique arrays are made anew.
        self._clear_cliques(2 * m + 16, pools=(self._vpool, self._pool, self._rpool))
        self._reserve_cliques(m)
        self.n_cl = m
        self._nf.data[:m], self._ns.data[:m], self._parent.data[:m] = nf, ns, parent
        self._alive.data[:m] = True
        self._voff.data[:m], self._off.data[:m], self._roff.data[:m] = voff, off, roff
        self._vpool.size, self._pool.size, self._rpool.size = int(tv), int(tp), int(tr)
        if self._pool.reserved:
            self._pool.release(keep)
        # The top's variables may point past ``n`` too (retired ids); the new top sets them.
        has = (self.clique_of >= 0) & (self.clique_of < n)
        self.clique_of[has] = new_id[self.clique_of[has]]
        self.clique_of[self.clique_of >= n] = -1
        self._first_new = int(np.searchsorted(live, first_new))
        return new_id

    def refactor(self, marked: IntArray) -> None:
        """Re-eliminate the cliques of ``marked`` variables and their ancestors in place.

        For new factor values on an unchanged structure (a tick's later rounds
        relinearize; no variable or factor was added since the last
        :meth:`update`): the cliques keep their variables, order and pool space,
        so no top is gathered, ordered (CAMD) or laid out, and no front turns
        dead. The same fronts as an :meth:`update` of the same cliques in this
        order.

        Raises:
            ValueError: variables or factors were added since the last update.
            NotPositiveDefiniteFrontError: as :meth:`update`.
        """
        if self.structure_changed:
            raise ValueError("refactor() after added variables or factors: update() them first")
        ids, child_ptr, child_ids, fac_ptr, fac_ids = sym.refactor_plan(
            np.ascontiguousarray(marked, dtype=np.int64),
            self.n_cl,
            self.clique_of,
            self._parent.data,
            self._alive.data,
            self._nf.data,
            self._voff.data,
            self._vpool.data,
            self._head,
            self._nxt.data,
            self._fac.data,
            self.fa,
            self.fb,
        )
        self._first_new = self.n_cl
        self._refactored = ids
        if not ids.shape[0]:
            self.last_top, self.last_flops = 0, 0.0
            return
        self._eliminate(ids, child_ptr, child_ids, fac_ptr, fac_ids)

    def _eliminate(
        self,
        ids: IntArray,
        child_ptr: IntArray,
        child_ids: IntArray,
        fac_ptr: IntArray,
        fac_ids: IntArray,
    ) -> None:
        """Assemble and factor cliques ``ids`` (ascending; their children and factors in CSR)."""
        bad, flops = kern.eliminate_cliques(
            ids,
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
            self._scratch,
        )
        if bad >= 0:
            nf = int(self._nf.data[ids[bad]])
            raise NotPositiveDefiniteFrontError(f"front of {nf} variables")
        self.last_top = int(ids.shape[0])
        self.last_flops = float(flops)

    # -------------------------------------------------------------- solve
    def solve(self, wildfire: float) -> int:
        """Back-substitute into ``delta``; returns the cliques solved.

        The last update's (or refactor's) cliques are always solved; another only when
        a separator variable's solution changed by more than ``wildfire`` in
        this pass. :attr:`changed` lists the variables whose value changed.
        """
        forced = np.zeros(self.n_cl, dtype=np.bool_)
        forced[self._refactored] = True
        changed = np.empty(self.n_vars, dtype=np.int64)
        # The conditionals in rpool are what it reads (not the fronts).
        solved, n_changed = kern.solve_tree(
            self.n_cl,
            self._first_new,
            self._alive.data,
            self._nf.data,
            self._ns.data,
            self._voff.data,
            self._roff.data,
            self._vpool.data,
            self._rpool.data,
            self.delta,
            wildfire,
            forced,
            changed,
            self._parent.data,
        )
        self._first_new = self.n_cl
        self._refactored = self._refactored[:0]
        self.last_solved = int(solved)
        self.changed = changed[:n_changed]
        return self.last_solved

    # ---------------------------------------------------------- marginals
    def _front(self, c: int) -> FloatArray:
        """Clique ``c``'s packed front (a view)."""
        d = 3 * int(self._nf.data[c] + self._ns.data[c])
        o = int(self._off.data[c])
        return self._pool.data[o : o + kern.packed_size(d)]

    def marginal(self, v: int) -> FloatArray | None:
        """``(3, 3)`` block of ``H^-1`` of variable ``v`` (down the path from its root).

        In a root clique: from its trailing block alone (:func:`front_kernels.trailing_marginal`).
        """
        c = int(self.clique_of[v]) if 0 <= v < self.n_vars else -1
        if c < 0:
            return None
        if self._parent.data[c] < 0 and self._ns.data[c] == 0:
            # A root (the newest pose's clique): its trailing block from v on.
            d = 3 * int(self._nf.data[c])
            k = int(np.flatnonzero(self._clique_vars(c) == v)[0])
            block = kern.trailing_marginal(self._front(c), d, 3 * k)
            return 0.5 * (block + block.T)
        cov = np.zeros((0, 0))
        parent_vars = np.zeros(0, dtype=np.int64)
        for q in sym.root_path(c, self._parent.data).tolist():
            clique_vars = self._clique_vars(q)
            nf = int(self._nf.data[q])
            s_ss = sym.separator_covariance(cov, parent_vars, clique_vars[nf:], self._scratch)
            cov = kern.front_covariance(self._front(q), 3 * nf, s_ss)
            parent_vars = clique_vars
        k = int(np.flatnonzero(parent_vars == v)[0])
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
    tree.refactor(np.arange(3))
    tree.solve(0.0)
    tree.marginal(0)
    tree.marginal(2)
    kern.trailing_marginal(np.ones(kern.packed_size(3)), 3, 0)
    tree.top_poses(np.arange(3))
    tree.factor_variables(tree.factors_of(np.arange(3)))
    tree._compact()
    # Tops of up to three variables skip the ordering: order a four-variable chain.
    chain = np.array([1, 2, 3], dtype=np.int32)
    top_ordering.order_top(4, chain, chain - 1, np.array([False, False, False, True]))
    if top_ordering.pymetis is not None:
        top_ordering.nested_dissection(4, chain, chain - 1, np.array([False, False, False, True]))

"""Per-factor chi2, robust costs and model errors kept between evaluations.

The incremental solver evaluates the graph's cost after every step and checks
every factor's frozen quadratic model against its true chi2. A step moves only
the poses back-substitution reached (the wildfire leaves most of a large tree
untouched), so both are kept per factor and recomputed only for the factors
with an end pose whose value changed since the last evaluation; sums over the
kept arrays give the totals. A changed pose is found by comparing the
``(N + 1, 3)`` arrays exactly, so a kept value is always the one a full
evaluation would give.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from posegraph_ros.core import factors
from posegraph_ros.core import incremental_kernels as kern
from posegraph_ros.core.growable import grow
from posegraph_ros.core.incremental_blocks import measurement_columns

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]


class TreeLinks(NamedTuple):
    """The tree's variable -> factor chains, for the sweeps that visit only listed rows.

    ``var_of``: ``(N + 1,)`` tree variable of each pose row (-1 held or world);
    ``head``, ``nxt``, ``fac``: :meth:`BayesTree.incidence`; ``graph_factor``:
    ``(T,)`` graph factor of each tree factor.
    """

    var_of: IntArray
    head: IntArray
    nxt: IntArray
    fac: IntArray
    graph_factor: IntArray


# A sweep lists rows only while they are fewer than this fraction of all rows (beyond it
# comparing every row in order is as cheap as chasing the chains).
LISTED_MAX_FRACTION = 0.25


class _Seen:
    """The ``(R, 3)`` rows of an array as last seen (a growable copy the sweeps keep in sync).

    The owner of the array notes the rows it writes (:meth:`note`; :meth:`note_all`
    for a write it cannot list): the next sweep then compares only those. Until
    the first sweep every row counts as written.
    """

    def __init__(self) -> None:
        self.rows_buf = np.zeros((0, 3))
        self.flags = np.zeros(0, dtype=bool)  # per-row scratch of the sweeps
        self.idx = np.zeros(0, dtype=np.int64)  # per-factor scratch of the sweeps
        self.marks = np.zeros(0, dtype=bool)  # per-factor scratch of the listed sweeps
        self.rows = 0  # rows seen (0: nothing yet)
        self._noted = np.zeros(0, dtype=np.int64)  # rows written since the last sweep
        self._n_noted = 0
        self._all = True  # a write that was not listed: compare every row

    def note(self, rows: IntArray) -> None:
        """Rows (``(K,)`` indices) that may have changed since the last sweep."""
        if self._all:
            return
        lo, hi = self._n_noted, self._n_noted + rows.shape[0]
        self._noted = grow(self._noted, hi, 64)
        self._noted[lo:hi] = rows
        self._n_noted = hi

    def note_all(self) -> None:
        """Any row may have changed."""
        self._all = True

    def candidates(self) -> IntArray | None:
        """The rows the next sweep must compare (new rows apart), or None for all of them."""
        if self._all or self._n_noted > LISTED_MAX_FRACTION * self.rows:
            return None
        return self._noted[: self._n_noted]

    def swept(self) -> None:
        """A sweep compared what it had to: nothing is noted any more."""
        self._all = False
        self._n_noted = 0

    def prepare(self, rows: int, factors: int) -> int:
        """Room for ``rows`` rows and ``factors`` factors; the rows to compare (``k``).

        The last row seen is its world row: it and the rows past it count as
        changed (all of them the first time).
        """
        self.rows_buf = grow(self.rows_buf, rows, 64)
        self.flags = grow(self.flags, rows, 64)
        self.idx = grow(self.idx, factors, 64)
        self.marks = grow(self.marks, factors, 64)
        k = min(rows, self.rows) - 1
        self.rows = rows
        return k


class FactorCosts:
    """Chi2, robust cost and weight of every factor at the last poses evaluated.

    Valid while the factors only grow by appending (the solver drops it on
    any other structure change). ``evaluated`` counts the factors evaluated
    (lifetime).
    """

    def __init__(self, options: factors.KernelOptions) -> None:
        self.options = options
        self._robust = options.robust_kernel != "none"
        self.m = 0  # factors kept
        self._chi2 = np.zeros(0)
        self._cost = np.zeros(0)
        self._weights = np.ones(0)
        self._seen = _Seen()  # the (N + 1, 3) poses last evaluated
        self.evaluated = 0
        self.listed = 0  # evaluations that compared only the rows noted

    def note(self, rows: IntArray) -> None:
        """Pose rows whose ``ref`` or ``delta`` was written since the last evaluation."""
        self._seen.note(rows)

    def note_all(self) -> None:
        """Any row may have been written: the next evaluation compares every row."""
        self._seen.note_all()

    @property
    def chi2(self) -> FloatArray:
        """``(M,)`` plain chi2 of every factor."""
        return self._chi2[: self.m]

    @property
    def cost(self) -> FloatArray:
        """``(M,)`` robust rho(chi2) (chi2 without a kernel)."""
        return self._cost[: self.m] if self._robust else self.chi2

    @property
    def weights(self) -> FloatArray:
        """``(M,)`` robust weights (1 for non-loop factors and without a kernel)."""
        return self._weights[: self.m]

    def at(
        self,
        ref: FloatArray,
        delta: FloatArray,
        fi_ext: IntArray,
        fj: IntArray,
        loop_mask: BoolArray,
        meas: factors.Measurements,
        links: TreeLinks | None = None,
    ) -> float:
        """The total robust cost at the poses ``ref + delta``.

        ``ref``, ``delta``: ``(N + 1, 3)``, world row last (taken as zero);
        ``fi_ext``, ``fj``, ``loop_mask``: ``(M,)`` ends and kinds of all
        factors, ``meas`` their measurements; factors past the kept ones are new.
        With ``links``, only the rows noted since the last call (:meth:`note`)
        are compared, and their factors found through the tree's chains.
        """
        m, m_old = fi_ext.shape[0], self.m
        rows = ref.shape[0]
        seen = self._seen
        # The world row (priors' first end) moves when the pose count changes.
        world_changed = seen.rows != rows
        k = seen.prepare(rows, m)
        if m > m_old:
            self._chi2 = grow(self._chi2, m, 64)
            self._cost = grow(self._cost, m, 64)
            self._weights = grow(self._weights, m, 64)
            self._weights[m_old:m] = 1.0
            self.m = m
        z2, zr0, zr1, _, o00, o01, o02, o11, o12, o22 = measurement_columns(meas)
        cand = seen.candidates() if links is not None else None
        count = -1
        if cand is not None and links is not None:
            count = kern.cost_sweep_listed(
                ref, delta, seen.rows_buf, k, cand, links.var_of, links.head, links.nxt,
                links.fac, links.graph_factor, fi_ext, fj, m_old, seen.marks, seen.idx,
                z2, zr0, zr1, o00, o01, o02, o11, o12, o22, self._chi2,
            )  # fmt: skip
        self.listed += int(count >= 0)
        if count < 0:
            # Every row compared (a held row moved: every factor evaluated).
            first = m_old if cand is None else 0
            count = kern.cost_sweep(
                ref, delta, seen.rows_buf, k, world_changed, fi_ext, fj, first, seen.flags,
                seen.idx, z2, zr0, zr1, o00, o01, o02, o11, o12, o22, self._chi2,
            )  # fmt: skip
        seen.swept()
        if count:
            idx = seen.idx[:count]
            if self._robust:
                self._cost[idx] = self._chi2[idx]
                loops = idx[loop_mask[idx]]
                w, rho = factors.robust_weights(
                    self._chi2[loops], self.options.robust_kernel, self.options.robust_scale
                )
                self._cost[loops] = rho
                self._weights[loops] = w
            self.evaluated += count
        return float(self.cost.sum())


class ModelErrors:
    """``chi2 - model`` of every tree factor at the last deltas checked (signed).

    A tree factor's model is ``c + 2 g^T d + d^T H d`` (``c`` its chi2 at its
    linearization point, ``d`` the deltas of its poses). Its error changes
    when a delta of its poses changes or it is linearized anew
    (:meth:`relinearized`); only those are recomputed. ``evaluated`` counts
    the factors recomputed (lifetime).
    """

    def __init__(self) -> None:
        self.t = 0  # tree factors
        self._err = np.zeros(0)
        self._pose_a = np.zeros(0, dtype=np.int64)
        self._pose_b = np.zeros(0, dtype=np.int64)
        # Tree factors linearized since the last check (may repeat).
        self._dirty = np.zeros(0, dtype=np.int64)
        self._n_dirty = 0
        self._seen = _Seen()  # the (N + 1, 3) deltas last checked
        self.evaluated = 0
        self.checks = 0
        self.listed = 0  # checks that compared only the rows noted

    @property
    def err(self) -> FloatArray:
        """``(T,)`` chi2 now minus model, at the last check."""
        return self._err[: self.t]

    @property
    def pose_a(self) -> IntArray:
        """``(T,)`` pose of each tree factor's first end."""
        return self._pose_a[: self.t]

    @property
    def pose_b(self) -> IntArray:
        """``(T,)`` pose of the second end (the first for unary factors)."""
        return self._pose_b[: self.t]

    def add(self, pose_a: IntArray, pose_b: IntArray) -> None:
        """Append tree factors on poses ``pose_a``, ``pose_b`` (``(K,)``)."""
        lo, hi = self.t, self.t + pose_a.shape[0]
        for name in ("_err", "_pose_a", "_pose_b"):
            setattr(self, name, grow(getattr(self, name), hi, 64))
        self._pose_a[lo:hi] = pose_a
        self._pose_b[lo:hi] = pose_b
        self._err[lo:hi] = 0.0
        self.t = hi
        self.relinearized(np.arange(lo, hi, dtype=np.int64))

    def relinearized(self, tree_factors: IntArray) -> None:
        """Tree factors whose blocks were set anew (their errors are recomputed)."""
        lo, hi = self._n_dirty, self._n_dirty + tree_factors.shape[0]
        self._dirty = grow(self._dirty, hi, 64)
        self._dirty[lo:hi] = tree_factors
        self._n_dirty = hi

    def note(self, rows: IntArray) -> None:
        """Pose rows whose ``delta`` was written since the last check."""
        self._seen.note(rows)

    def note_all(self) -> None:
        """Any row may have been written: the next check compares every row."""
        self._seen.note_all()

    def check(
        self,
        tree,  # BayesTree (its factor arrays are read)
        graph_factor: IntArray,
        delta: FloatArray,
        lin_chi2: FloatArray,
        chi2_now: FloatArray,
        var_of: IntArray | None = None,
    ) -> FloatArray:
        """``(T,)`` signed errors at ``delta`` (``(N + 1, 3)``; ``chi2_now``: ``(M,)`` there).

        With ``var_of`` (``(N + 1,)`` tree variable of each row), only the rows
        noted since the last check are compared (:meth:`note`).
        """
        seen, t = self._seen, self.t
        k = seen.prepare(delta.shape[0], t)
        cand = seen.candidates() if var_of is not None else None
        dirty = self._dirty[: self._n_dirty]
        count, tried = -1, False
        if cand is not None and var_of is not None and self._n_dirty <= LISTED_MAX_FRACTION * t:
            tried = True
            head, nxt, fac = tree.incidence()
            count = kern.model_sweep_listed(
                delta, seen.rows_buf, k, cand, var_of, head, nxt, fac, dirty, seen.marks,
                seen.idx, self.pose_a, self.pose_b, graph_factor, lin_chi2, chi2_now,
                tree.ga, tree.gb, tree.haa, tree.hbb, tree.hab, self.err,
            )  # fmt: skip
            self.listed += int(count >= 0)
        if count < 0:
            # Every row compared; the linearized factors (all when a held row moved) as flags.
            flags = np.full(t, tried)
            flags[dirty] = True
            count = kern.model_sweep(
                delta, seen.rows_buf, k, seen.flags, seen.idx, self.pose_a, self.pose_b,
                flags, graph_factor, lin_chi2, chi2_now,
                tree.ga, tree.gb, tree.haa, tree.hbb, tree.hab, self.err,
            )  # fmt: skip
        self._n_dirty = 0
        seen.swept()
        if count:
            self.checks += 1
            self.evaluated += count
        return self.err


def warm_up() -> None:
    """Load (or compile, the first time) the kernels: start-up, not a tick."""
    kern.warm_up()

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

import numba
import numpy as np
from numpy.typing import NDArray

from posegraph_ros.core import factors
from posegraph_ros.core.incremental_blocks import subset_measurements

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]


@numba.njit(cache=True, nogil=True)
def _signed_model_errors(
    idx, pose_a, pose_b, gf, delta, lin_chi2, chi2_now, ga, gb, haa, hbb, hab, out
):
    """``out[k] = chi2_now - (c + 2 g^T d + d^T H d)`` for the tree factors ``k`` in ``idx``.

    ``pose_a``/``pose_b``: the poses of each tree factor's ends (a unary one's
    b blocks are zero); ``gf`` its graph factor (indexes ``lin_chi2``,
    ``chi2_now``); ``delta``: ``(N + 1, 3)``. In place: no gathered copies.
    """
    for q in range(idx.shape[0]):
        k = idx[q]
        pa, pb = pose_a[k], pose_b[k]
        m = lin_chi2[gf[k]]
        for r in range(3):
            da_r, db_r = delta[pa, r], delta[pb, r]
            m += 2.0 * (ga[k, r] * da_r + gb[k, r] * db_r)
            for c in range(3):
                da_c, db_c = delta[pa, c], delta[pb, c]
                m += da_r * haa[k, r, c] * da_c + db_r * hbb[k, r, c] * db_c
                m += 2.0 * da_r * hab[k, r, c] * db_c
        out[k] = chi2_now[gf[k]] - m


class _Ends:
    """The structure fields :func:`posegraph_ros.core.factors.evaluate` reads."""

    def __init__(self, fi: IntArray, fj: IntArray, loop_mask: BoolArray) -> None:
        self.fi, self.fj, self.loop_mask = fi, fj, loop_mask


def _changed_rows(now: FloatArray, seen: FloatArray | None) -> BoolArray:
    """``(N + 1,)`` True for rows of ``now`` that differ from ``seen`` (rows past it: True)."""
    changed = np.ones(now.shape[0], dtype=bool)
    if seen is not None:
        k = min(now.shape[0], seen.shape[0]) - 1  # the last row of ``seen`` is its world row
        if k > 0:
            changed[:k] = (now[:k] != seen[:k]).any(axis=1)
    return changed


class FactorCosts:
    """Chi2, robust cost and weight of every factor at the last poses evaluated.

    Valid while the factors only grow by appending (the solver drops it on
    any other structure change). ``evaluated`` counts the factors evaluated
    (lifetime).
    """

    def __init__(self, options: factors.KernelOptions) -> None:
        self.options = options
        self.chi2 = np.zeros(0)  # (M,) plain chi2
        self.cost = np.zeros(0)  # (M,) robust rho(chi2) (chi2 without a kernel)
        self.weights = np.ones(0)  # (M,) robust weights (1 for non-loop factors)
        self._poses: FloatArray | None = None  # (N + 1, 3) where they were evaluated
        self.evaluated = 0

    def at(
        self,
        poses_ext: FloatArray,
        fi_ext: IntArray,
        fj: IntArray,
        loop_mask: BoolArray,
        meas: factors.Measurements,
    ) -> float:
        """The total robust cost at ``poses_ext`` (``(N + 1, 3)``, world row last).

        ``fi_ext``, ``fj``, ``loop_mask``: ``(M,)`` ends and kinds of all
        factors, ``meas`` their measurements; factors past the kept ones are new.
        """
        m, m_old = fi_ext.shape[0], self.chi2.shape[0]
        changed = _changed_rows(poses_ext, self._poses)
        changed[-1] = self._poses is None or self._poses.shape[0] != poses_ext.shape[0]
        dirty = changed[fi_ext] | changed[fj]
        dirty[m_old:] = True
        if m > m_old:
            self.chi2 = np.concatenate([self.chi2, np.zeros(m - m_old)])
            self.cost = np.concatenate([self.cost, np.zeros(m - m_old)])
            self.weights = np.concatenate([self.weights, np.ones(m - m_old)])
        idx = np.flatnonzero(dirty)
        if idx.size:
            no_loops = np.zeros(idx.shape[0], dtype=bool)  # the kernel is applied below
            lin = factors.evaluate(
                _Ends(fi_ext[idx], fj[idx], no_loops),  # type: ignore[arg-type]
                subset_measurements(meas, idx),
                poses_ext,
                self.options,
            )
            chi2 = lin.factor_chi2
            self.chi2[idx] = chi2
            self.cost[idx] = chi2
            if self.options.robust_kernel != "none":
                loops = loop_mask[idx]
                w, rho = factors.robust_weights(
                    chi2[loops], self.options.robust_kernel, self.options.robust_scale
                )
                self.cost[idx[loops]] = rho
                self.weights[idx[loops]] = w
            self.evaluated += int(idx.size)
        self._poses = poses_ext.copy()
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
        self.err = np.zeros(0)  # (T,) chi2 now minus model
        self.pose_a = np.zeros(0, dtype=np.int64)  # (T,) pose of each tree factor's first end
        self.pose_b = np.zeros(0, dtype=np.int64)  # (T,) second end (the first for unary ones)
        self._dirty = np.zeros(0, dtype=bool)  # (T,) linearized since the last check
        self._delta: FloatArray | None = None
        self.evaluated = 0
        self.checks = 0

    def add(self, pose_a: IntArray, pose_b: IntArray) -> None:
        """Append tree factors on poses ``pose_a``, ``pose_b`` (``(K,)``)."""
        self.pose_a = np.concatenate([self.pose_a, pose_a])
        self.pose_b = np.concatenate([self.pose_b, pose_b])
        self.err = np.concatenate([self.err, np.zeros(pose_a.shape[0])])
        self._dirty = np.concatenate([self._dirty, np.ones(pose_a.shape[0], dtype=bool)])

    def relinearized(self, tree_factors: IntArray) -> None:
        """Tree factors whose blocks were set anew (their errors are recomputed)."""
        self._dirty[tree_factors] = True

    def check(
        self,
        tree,  # BayesTree (its factor arrays are read)
        graph_factor: IntArray,
        delta: FloatArray,
        lin_chi2: FloatArray,
        chi2_now: FloatArray,
    ) -> FloatArray:
        """``(T,)`` signed errors at ``delta`` (``(N + 1, 3)``; ``chi2_now``: ``(M,)`` there)."""
        changed = _changed_rows(delta, self._delta)
        dirty = self._dirty | changed[self.pose_a] | changed[self.pose_b]
        idx = np.flatnonzero(dirty)
        if idx.size:
            _signed_model_errors(
                idx, self.pose_a, self.pose_b, graph_factor, delta, lin_chi2, chi2_now,
                tree.ga, tree.gb, tree.haa, tree.hbb, tree.hab, self.err,
            )  # fmt: skip
            self.checks += 1
            self.evaluated += int(idx.size)
        self._dirty[:] = False
        self._delta = delta.copy()
        return self.err


def warm_up() -> None:
    """Load (or compile, the first time) this module's kernel: start-up, not a tick."""
    one = np.zeros(1, dtype=np.int64)
    z3, z33 = np.zeros((1, 3)), np.zeros((1, 3, 3))
    _signed_model_errors(
        one, one, one, one, z3, np.zeros(1), np.zeros(1), z3, z3, z33, z33, z33, np.zeros(1)
    )

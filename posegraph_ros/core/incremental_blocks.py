"""Per-factor 3x3 blocks and chi2 for a subset of factors, for the incremental solver.

The batch solver computes ``J^T Omega J`` and ``J^T Omega e`` of every factor
as rows of flat arrays (:mod:`posegraph_ros.core.factors`). The incremental solver
needs them only for the few factors it relinearizes in a tick, as dense
``(K, 3, 3)`` blocks in the tree's orientation, and the chi2 of the factors
whose poses moved. :func:`linearize_subset` runs the solver's vectorized
kernels on such a subset and reshapes them (the reference);
:func:`oriented_blocks` and :func:`subset_chi2` are numba kernels of the same
arithmetic, operation for operation (no fused multiply-adds, numba's sin/cos
and rint are libm's as numpy's here: the same bits, tested), one pass over
the subset instead of some sixty numpy calls (each a few microseconds on the
tens of factors of a tick).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import NDArray

from posegraph_ros.core import factors

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

# Value row k of the solver's block kernel holds pattern row VALUE_ROW_ORDER[k]:
# pattern rows 0-5 Hii lower, 6-11 Hjj lower, 12-20 Hij row-major.
_PATTERN_ROW_OF_VALUE = np.asarray(factors.VALUE_ROW_ORDER)


@dataclass
class SubsetLinearization:
    """Blocks of ``K`` factors at one set of poses.

    Attributes:
        hii: ``(K, 3, 3)`` ``Ji^T W Ji`` (W: information times robust weight).
        hjj: ``(K, 3, 3)`` ``Jj^T W Jj``.
        hij: ``(K, 3, 3)`` ``Ji^T W Jj``.
        gi: ``(K, 3)`` ``Ji^T W e``.
        gj: ``(K, 3)`` ``Jj^T W e``.
        weights: ``(K,)`` robust weights (1 without a kernel or for non-loop factors).
        chi2: ``(K,)`` ``e^T Omega e`` (unweighted) at the poses.
    """

    hii: FloatArray
    hjj: FloatArray
    hij: FloatArray
    gi: FloatArray
    gj: FloatArray
    weights: FloatArray
    chi2: FloatArray


@dataclass(frozen=True)
class _Ends:
    """The end points of a factor subset (:class:`posegraph_ros.core.factors.FactorEnds`)."""

    fi: IntArray
    fj: IntArray
    loop_mask: BoolArray


def subset_measurements(meas: factors.Measurements, idx: IntArray) -> factors.Measurements:
    """The measurement columns of factors ``idx`` (``(K,)`` indices)."""
    return factors.Measurements(
        meas.z2[idx], meas.zr0[idx], meas.zr1[idx], meas.neg_zr0[idx], meas.omega6[:, idx]
    )


def linearize_subset(
    fi_ext: IntArray,
    fj: IntArray,
    loop_mask: BoolArray,
    meas: factors.Measurements,
    poses_ext: FloatArray,
    options: factors.KernelOptions,
) -> SubsetLinearization:
    """Blocks and gradients of ``K`` factors at ``poses_ext``.

    Args:
        fi_ext: ``(K,)`` first pose of each factor, the world row ``N`` for priors.
        fj: ``(K,)`` second pose.
        loop_mask: ``(K,)`` True for loop factors (the robust kernel applies).
        meas: their measurements (:func:`subset_measurements`).
        poses_ext: ``(N + 1, 3)`` poses, world origin last.
        options: kernel settings.

    Returns:
        The blocks.
    """
    k = fi_ext.shape[0]
    ends = _Ends(fi_ext, fj, loop_mask)
    lin = factors.evaluate(ends, meas, poses_ext, options)
    lin.ensure_blocks()
    assert lin.h_values is not None and lin.g_values is not None
    rows = np.empty((factors.N_BLOCK_VALUES, k))
    rows[_PATTERN_ROW_OF_VALUE] = lin.h_values
    hii = np.empty((k, 3, 3))
    hjj = np.empty((k, 3, 3))
    for n, (r, c) in enumerate(factors.LOWER_3X3):
        hii[:, r, c] = hii[:, c, r] = rows[n]
        hjj[:, r, c] = hjj[:, c, r] = rows[6 + n]
    hij = np.empty((k, 3, 3))
    for n, (a, c) in enumerate(factors.FULL_3X3):
        hij[:, a, c] = rows[12 + n]
    g = lin.g_values
    weights = np.ones(k) if lin.weights is None else lin.weights
    return SubsetLinearization(
        hii, hjj, hij, g[0:3].T.copy(), g[3:6].T.copy(), weights, lin.factor_chi2
    )


_JIT = numba.njit(cache=True, nogil=True)
_TWO_PI = 2.0 * np.pi
_INV_TWO_PI = 1.0 / _TWO_PI


@_JIT
def _residual(f, fi, fj, poses, z2, zr0, zr1):  # pragma: no cover - compiled
    """``(e0, e1, e2, c, s)`` of factor ``f`` as :func:`factors.evaluate` computes them."""
    pi_, pj = fi[f], fj[f]
    phi = poses[pi_, 2] + z2[f]
    c, s = np.cos(phi), np.sin(phi)
    dx = poses[pj, 0] - poses[pi_, 0]
    dy = poses[pj, 1] - poses[pi_, 1]
    e0 = c * dx + s * dy - zr0[f]
    e1 = c * dy - s * dx - zr1[f]
    t = poses[pj, 2] - phi
    e2 = t - _TWO_PI * np.rint(t * _INV_TWO_PI)
    if e2 <= -np.pi:  # factors._wrap's fix-ups, in its order
        e2 += _TWO_PI
    if e2 > np.pi:
        e2 -= _TWO_PI
    return e0, e1, e2, c, s


@_JIT
def _chi2(idx, fi, fj, poses, z2, zr0, zr1, o00, o01, o02, o11, o12, o22, out):  # pragma: no cover
    """``out[f] = e^T Omega e`` for the factors ``f`` in ``idx``."""
    for q in range(idx.shape[0]):
        f = idx[q]
        e0, e1, e2, _, _ = _residual(f, fi, fj, poses, z2, zr0, zr1)
        v0 = o00[f] * e0 + o01[f] * e1 + o02[f] * e2
        v1 = o01[f] * e0 + o11[f] * e1 + o12[f] * e2
        v2 = o02[f] * e0 + o12[f] * e1 + o22[f] * e2
        out[f] = e0 * v0 + e1 * v1 + e2 * v2


@_JIT
def _blocks(
    fs, fi, fj, poses, z2, zr0, zr1, nzr0, o00_, o01_, o02_, o11_, o12_, o22_,
    weights, i_first, haa, hbb, hab, ga, gb,
):  # fmt: skip  # pragma: no cover - compiled
    """Oriented blocks of factors ``fs`` (row ``q`` of the outputs: factor ``fs[q]``).

    :func:`factors.evaluate`, ``_gradient_values`` and ``_hessian_values``
    for one factor, weighted by ``weights[q]`` (1: the same bits as none).
    ``i_first[q]``: pose i is the tree factor's first variable (``a``), else
    pose j is (a unary factor on j: the ``b`` blocks stay zero). Returns
    whether every ``Hii`` and ``gi`` entry is finite (the solver's check).
    """
    finite = True
    for q in range(fs.shape[0]):
        f = fs[q]
        e0, e1, e2, c, s = _residual(f, fi, fj, poses, z2, zr0, zr1)
        w = weights[q]
        o00, o01, o02 = o00_[f], o01_[f], o02_[f]
        o11, o12, o22 = o11_[f], o12_[f], o22_[f]
        v0 = (o00 * e0 + o01 * e1 + o02 * e2) * w
        v1 = (o01 * e0 + o11 * e1 + o12 * e2) * w
        v2 = (o02 * e0 + o12 * e1 + o22 * e2) * w
        a = e1 + zr1[f]
        b = nzr0[f] - e0
        # Gradient: pose j rows g3-g5, pose i rows g0-g2.
        g3 = c * v0 - s * v1
        g4 = s * v0 + c * v1
        g0, g1 = -g3, -g4
        g2 = a * v0 + b * v1 - v2
        o00, o01, o02 = o00 * w, o01 * w, o02 * w
        o11, o12, o22 = o11 * w, o12 * w, o22 * w
        cc, ss, cs = c * c, s * s, c * s
        cs2_o01 = 2.0 * cs * o01
        h0 = cc * o00 - cs2_o01 + ss * o11
        h1 = (cc - ss) * o01 + (o00 - o11) * cs
        h2 = ss * o00 + cs2_o01 + cc * o11
        h3 = c * o02 - s * o12
        h4 = s * o02 + c * o12
        h5 = o22
        q0 = a * o00 + b * o01
        q1 = a * o01 + b * o11
        rq2 = a * o02 + b * o12
        rq0 = c * q0 - s * q1
        rq1 = s * q0 + c * q1
        # Hjj lower (00, 10, 11, 20, 21, 22) = h0..h5; Hii lower = h0, h1, h2, i20, i21, i22.
        i20, i21 = h3 - rq0, h4 - rq1
        i22 = -2.0 * rq2 + o22 + a * q0 + b * q1
        for x in (h0, h1, h2, i20, i21, i22, g0, g1, g2):
            if not np.isfinite(x):
                finite = False
        if i_first[q]:
            _sym(haa, q, h0, h1, h2, i20, i21, i22)
            _sym(hbb, q, h0, h1, h2, h3, h4, h5)
            hab[q, 0, 0], hab[q, 0, 1], hab[q, 0, 2] = -h0, -h1, -h3
            hab[q, 1, 0], hab[q, 1, 1], hab[q, 1, 2] = -h1, -h2, -h4
            hab[q, 2, 0], hab[q, 2, 1], hab[q, 2, 2] = rq0 - h3, rq1 - h4, rq2 - h5
            ga[q, 0], ga[q, 1], ga[q, 2] = g0, g1, g2
            gb[q, 0], gb[q, 1], gb[q, 2] = g3, g4, v2
        else:
            _sym(haa, q, h0, h1, h2, h3, h4, h5)
            for r in range(3):
                gb[q, r] = 0.0
                for k in range(3):
                    hbb[q, r, k] = 0.0
                    hab[q, r, k] = 0.0
            ga[q, 0], ga[q, 1], ga[q, 2] = g3, g4, v2
    return finite


@_JIT
def _sym(h, q, l00, l10, l11, l20, l21, l22):  # pragma: no cover - compiled
    """``h[q]`` = the symmetric 3x3 matrix of lower triangle ``l``."""
    h[q, 0, 0], h[q, 1, 1], h[q, 2, 2] = l00, l11, l22
    h[q, 1, 0] = h[q, 0, 1] = l10
    h[q, 2, 0] = h[q, 0, 2] = l20
    h[q, 2, 1] = h[q, 1, 2] = l21


def _columns(meas: factors.Measurements) -> tuple[FloatArray, ...]:
    """The measurement rows the kernels read, each a contiguous ``(M,)`` array."""
    rows = (meas.z2, meas.zr0, meas.zr1, meas.neg_zr0, *meas.omega6)
    return tuple(np.ascontiguousarray(r) for r in rows)


def subset_chi2(
    idx: IntArray,
    fi_ext: IntArray,
    fj: IntArray,
    meas: factors.Measurements,
    poses_ext: FloatArray,
    out: FloatArray,
) -> None:
    """``out[idx]`` = the chi2 of factors ``idx`` at ``poses_ext`` (``(N + 1, 3)``).

    ``fi_ext``, ``fj``: ``(M,)`` ends of all factors (priors on the world row),
    ``meas`` their measurements, ``out`` ``(M,)``.
    """
    z2, zr0, zr1, _, o00, o01, o02, o11, o12, o22 = _columns(meas)
    _chi2(idx, fi_ext, fj, poses_ext, z2, zr0, zr1, o00, o01, o02, o11, o12, o22, out)


@dataclass
class OrientedBlocks:
    """Blocks of ``K`` factors in the tree's orientation (``a`` first, ``b`` second).

    Attributes:
        haa, hbb, hab: ``(K, 3, 3)`` (``hbb``, ``hab`` zero for unary factors).
        ga, gb: ``(K, 3)``.
        finite: every ``Hii`` and ``gi`` entry is finite.
    """

    haa: FloatArray
    hbb: FloatArray
    hab: FloatArray
    ga: FloatArray
    gb: FloatArray
    finite: bool


def oriented_blocks(
    fs: IntArray,
    fi_ext: IntArray,
    fj: IntArray,
    meas: factors.Measurements,
    poses_ext: FloatArray,
    weights: FloatArray,
    i_first: BoolArray,
) -> OrientedBlocks:
    """Blocks of factors ``fs`` (``(K,)``) at ``poses_ext``, weighted and oriented.

    Args:
        fs: the factors.
        fi_ext: ``(M,)`` first end of every factor (priors: the world row ``N``).
        fj: ``(M,)`` second end of every factor.
        meas: the measurements of all factors.
        poses_ext: ``(N + 1, 3)`` poses, world origin last.
        weights: ``(K,)`` robust weights (1 for none).
        i_first: ``(K,)`` pose i is the tree factor's ``a`` (else pose j, unary).
    """
    k = fs.shape[0]
    haa, hbb, hab = np.empty((k, 3, 3)), np.empty((k, 3, 3)), np.empty((k, 3, 3))
    ga, gb = np.empty((k, 3)), np.empty((k, 3))
    finite = _blocks(
        np.ascontiguousarray(fs, dtype=np.int64), fi_ext, fj, poses_ext, *_columns(meas),
        np.ascontiguousarray(weights, dtype=np.float64), np.ascontiguousarray(i_first),
        haa, hbb, hab, ga, gb,
    )  # fmt: skip
    return OrientedBlocks(haa, hbb, hab, ga, gb, bool(finite))


def warm_up() -> None:
    """Load (or compile, the first time) the kernels: start-up, not a tick."""
    one = np.zeros(1, dtype=np.int64)
    meas = factors.measurements_from(np.zeros((1, 3)), np.eye(3)[None])
    poses = np.zeros((2, 3))
    subset_chi2(one, one, one, meas, poses, np.zeros(1))
    oriented_blocks(one, one, one, meas, poses, np.ones(1), np.ones(1, dtype=bool))

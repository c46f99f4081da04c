"""Per-factor 3x3 blocks and chi2 for a subset of factors, for the incremental solver.

The batch solver computes ``J^T Omega J`` and ``J^T Omega e`` of every factor
as rows of flat arrays (:mod:`posegraph_ros.core.factors`). The incremental solver
needs them only for the few factors it relinearizes in a tick, as dense
``(K, 3, 3)`` blocks in the tree's orientation, and the chi2 of the factors
whose poses moved. :func:`linearize_subset` runs the solver's vectorized
kernels on such a subset and reshapes them (the reference);
:func:`subset_chi2` and ``incremental_kernels.linearize_into`` (the blocks,
written into the tree's rows) are the numba kernels of
:mod:`posegraph_ros.core.incremental_kernels` (the same arithmetic, the same
bits here; tested): one pass over the subset instead of some sixty numpy calls
(each a few microseconds on the tens of factors of a tick).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from posegraph_ros.core import factors, incremental_kernels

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


_LAST_COLUMNS: tuple[object, tuple[FloatArray, ...]] = (None, ())


def measurement_columns(meas: factors.Measurements) -> tuple[FloatArray, ...]:
    """The measurement rows the kernels read, each a contiguous ``(M,)`` array.

    The last answer is kept: a tick's calls all pass the same measurements.
    """
    global _LAST_COLUMNS
    last = _LAST_COLUMNS  # one read: another thread may replace it
    if last[0] is meas:
        return last[1]
    rows = (meas.z2, meas.zr0, meas.zr1, meas.neg_zr0, *meas.omega6)
    columns = tuple(np.ascontiguousarray(r) for r in rows)
    _LAST_COLUMNS = (meas, columns)
    return columns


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
    z2, zr0, zr1, _, o00, o01, o02, o11, o12, o22 = measurement_columns(meas)
    incremental_kernels.chi2_into(
        idx, fi_ext, fj, poses_ext, z2, zr0, zr1, o00, o01, o02, o11, o12, o22, out
    )

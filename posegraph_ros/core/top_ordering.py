"""Fill-reducing order of a Bayes-tree update's top, constrained variables last.

SuiteSparse's CAMD (constrained approximate minimum degree), which the
pinned cvxopt wheel ships as a shared library next to its AMD and CHOLMOD,
is called directly through ctypes on a column-compressed pattern built by
a numba kernel. Going through ``cvxopt.amd.order`` instead meant building a
cvxopt ``spmatrix`` from triplets first: 1.3-2.6 ms for the 20,000-26,000
entries of a late 10,000-pose top, ten times the ordering itself. CAMD also
orders with the constraint (the constrained variables last) instead of
moving them last after an unconstrained AMD order.

Where the library cannot be loaded (another platform's wheel), the order
falls back to ``cvxopt.amd.order``, the constrained variables moved last
afterwards by the caller's stable partition.
"""

from __future__ import annotations

import ctypes
import glob
import os

import numba
import numpy as np
from numpy.typing import NDArray

try:  # pip (requirements.txt); rosdep has no key for it: without it rebuilds use CAMD
    import pymetis
except ImportError:  # pragma: no cover - the pinned install has it
    pymetis = None

IntArray = NDArray[np.int64]

_I64P = ctypes.POINTER(ctypes.c_int64)


def _load_camd() -> ctypes._CFuncPtr | None:
    """``camd_l_order`` from cvxopt's bundled SuiteSparse, or None."""
    try:
        import cvxopt
    except ImportError:
        return None
    libs = os.path.join(os.path.dirname(os.path.dirname(cvxopt.__file__)), "cvxopt.libs")
    config = sorted(glob.glob(os.path.join(libs, "libsuitesparseconfig*.so*")))
    camd = sorted(glob.glob(os.path.join(libs, "libcamd*.so*")))
    if not camd:
        return None
    try:
        for path in config:  # CAMD's dependency, by its hashed name: load it first, global
            ctypes.CDLL(path, mode=ctypes.RTLD_GLOBAL)
        order = ctypes.CDLL(camd[0]).camd_l_order
    except (OSError, AttributeError):
        return None
    order.restype = ctypes.c_int64
    order.argtypes = [ctypes.c_int64, _I64P, _I64P, _I64P, ctypes.c_void_p, ctypes.c_void_p, _I64P]
    return order


_CAMD = _load_camd()


def camd_available() -> bool:
    """Whether the direct CAMD call is in use (else the cvxopt AMD fallback)."""
    return _CAMD is not None


@numba.njit(cache=True, nogil=True)
def pattern_columns(n, r, c):
    """Column-compressed pattern of the entries ``(r, c)`` (either triangle; the diagonal dropped).

    Each entry is stored once, in column ``min(r, c)`` at row ``max(r, c)``;
    rows come out ascending within a column and without repeats (as CAMD
    wants them, else it sorts a copy). Returns ``(colptr (n + 1,), rowind)``.
    """
    m = r.shape[0]
    # Bucket by row (counting sort), then deal the rows out to their columns in
    # ascending row order: every column's rows are sorted; a repeat is the last one.
    row_ptr = np.zeros(n + 1, dtype=np.int64)
    for e in range(m):
        if r[e] != c[e]:
            row_ptr[max(r[e], c[e]) + 1] += 1
    for i in range(n):
        row_ptr[i + 1] += row_ptr[i]
    col_of = np.empty(row_ptr[n], dtype=np.int64)
    put = row_ptr[:n].copy()
    for e in range(m):
        if r[e] != c[e]:
            hi = max(r[e], c[e])
            col_of[put[hi]] = min(r[e], c[e])
            put[hi] += 1
    last_row = np.full(n, -1, dtype=np.int64)
    count = np.zeros(n + 1, dtype=np.int64)
    for i in range(n):
        for q in range(row_ptr[i], row_ptr[i + 1]):
            j = col_of[q]
            if last_row[j] != i:
                last_row[j] = i
                count[j + 1] += 1
    for j in range(n):
        count[j + 1] += count[j]
    rowind = np.empty(count[n], dtype=np.int64)
    fill = count[:n].copy()
    last_row[:] = -1
    for i in range(n):
        for q in range(row_ptr[i], row_ptr[i + 1]):
            j = col_of[q]
            if last_row[j] != i:
                last_row[j] = i
                rowind[fill[j]] = i
                fill[j] += 1
    return count, rowind


# A whole tree's ordering (a rebuild) of this many variables or more is METIS's nested
# dissection, the constrained ones moved last. On the simulated Manhattan streams, against
# CAMD: 30,000 poses, last 10 % median tick 158 -> 36 ms (the root 426 -> 185 poses), peak RSS
# 565 -> 456 MB; 10,000 poses 10.9 -> 8.6-9.2 ms. The tops of updates stay CAMD's (small,
# constrained, ordered every tick: METIS everywhere made M3500 slower).
ND_MIN_VARS = 5000


def order_top(
    n: int,
    r: NDArray[np.int32],
    c: NDArray[np.int32],
    last: NDArray[np.bool_],
    whole: bool = False,
) -> IntArray:
    """A fill-reducing order of the ``(n, n)`` pattern ``(r, c)``, the ``last`` ones at its end.

    Returns ``(n,)`` positions: entry ``k`` is the variable eliminated ``k``-th.
    ``whole``: the pattern is a whole tree's (a rebuild); from ``ND_MIN_VARS``
    variables on it is ordered by nested dissection. With the CAMD library the
    constraint is part of the ordering; without it the order is AMD's and the
    caller moves the ``last`` ones to the end.
    """
    if n <= 3:
        return np.arange(n, dtype=np.int64)
    if whole and n >= ND_MIN_VARS and pymetis is not None:
        return nested_dissection(n, r, c, last)
    if _CAMD is None:
        return _cvxopt_amd(n, r, c)
    colptr, rowind = pattern_columns(n, r, c)
    perm = np.empty(n, dtype=np.int64)
    constraint = last.astype(np.int64)
    status = _CAMD(
        n,
        colptr.ctypes.data_as(_I64P),
        rowind.ctypes.data_as(_I64P),
        perm.ctypes.data_as(_I64P),
        None,
        None,
        constraint.ctypes.data_as(_I64P),
    )
    if status < 0:  # CAMD_OUT_OF_MEMORY / CAMD_INVALID: the fallback orders it
        return _cvxopt_amd(n, r, c)
    return perm


def nested_dissection(
    n: int, r: NDArray[np.int32], c: NDArray[np.int32], last: NDArray[np.bool_]
) -> IntArray:
    """METIS's nested-dissection order of the pattern ``(r, c)``, the ``last`` ones moved last.

    The top separators of a large map are what every tick re-eliminates (the root
    and the path cliques under it); nested dissection makes them the smallest
    cuts of the graph, where minimum degree leaves a large last clique. The move
    of the constrained variables keeps the others' order (a stable partition).
    """
    colptr, rowind = pattern_columns(n, r, c)
    xadj, adjncy = _symmetric_adjacency(n, colptr, rowind)
    perm, _ = pymetis.nested_dissection(adjacency=pymetis.CSRAdjacency(xadj, adjncy))
    order = np.asarray(perm, dtype=np.int64)
    at_end = last[order]
    return np.concatenate([order[~at_end], order[at_end]])


@numba.njit(cache=True, nogil=True)
def _symmetric_adjacency(n, colptr, rowind):
    """Both triangles of a column-compressed lower pattern, without the diagonal (CSR)."""
    xadj = np.zeros(n + 1, dtype=np.int64)
    for j in range(n):
        for q in range(colptr[j], colptr[j + 1]):
            xadj[j + 1] += 1
            xadj[rowind[q] + 1] += 1
    for i in range(n):
        xadj[i + 1] += xadj[i]
    adjncy = np.empty(xadj[n], dtype=np.int64)
    put = xadj[:n].copy()
    for j in range(n):
        for q in range(colptr[j], colptr[j + 1]):
            i = rowind[q]
            adjncy[put[j]] = i
            put[j] += 1
            adjncy[put[i]] = j
            put[i] += 1
    return xadj, adjncy


def _cvxopt_amd(n: int, r: NDArray[np.int32], c: NDArray[np.int32]) -> IntArray:
    """AMD order (cvxopt) of the ``(n, n)`` pattern with lower-triangle entries ``(r, c)``."""
    from cvxopt import amd, matrix, spmatrix

    pattern = spmatrix(1.0, matrix(r), matrix(c), (n, n))
    return np.asarray(amd.order(pattern), dtype=np.int64).ravel()

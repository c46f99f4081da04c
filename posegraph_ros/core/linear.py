"""Sparse Cholesky back ends for symmetric positive definite systems.

The solver hands over one fixed sparsity pattern (the lower triangle of the
matrix, compressed sparse column) and then, every iteration, only new values
in that pattern. Two back ends:

* ``"cholmod"``: CHOLMOD shipped inside the cvxopt wheel. ``cholmod.symbolic``
  runs once per pattern; each iteration refills the values of the kept
  ``spmatrix`` and reruns ``cholmod.numeric`` only. Simplicial or supernodal
  factor: CHOLMOD's own choice (by flops per nonzero of L) below
  ``SUPERNODAL_ALWAYS_FROM`` unknowns, supernodal above (see there).
* ``"scipy"``: pure-scipy fallback (SuperLU). A fill-reducing ordering is
  computed once per pattern; each iteration permutes the values with a
  precomputed index array and factorizes in that fixed order with diagonal
  pivoting, which for a positive definite matrix is a Cholesky-like LU.

BLAS threads: OpenBLAS worker threads busy-wait after every call, and on a
loaded machine with few cores they take the CPU from the factorization that
follows (measured on 2 loaded cores: M3500 from the file's values 245 ms with
the default thread count, 96 ms with one thread). These matrices are far too
small for threaded BLAS to pay, so :func:`limit_blas_threads` sets every
loaded OpenBLAS to one thread when the first back end is created, unless the
user chose a count with ``OPENBLAS_NUM_THREADS`` or ``OMP_NUM_THREADS``.
"""

from __future__ import annotations

import ctypes
import logging
import os
import sys
from typing import Protocol

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

_LOG = logging.getLogger(__name__)

try:  # cvxopt is a pinned dependency, but the fallback must work without it.
    import cvxopt
    from cvxopt import cholmod

    HAVE_CHOLMOD = True
except ImportError:  # pragma: no cover - exercised only where cvxopt is absent
    HAVE_CHOLMOD = False


class NotPositiveDefiniteError(ArithmeticError):
    """The numeric factorization met a non-positive pivot."""


class SparseCholesky(Protocol):
    """A factorization of a fixed-pattern SPD matrix given by its lower triangle."""

    name: str

    def set_values(self, lower_data: FloatArray) -> None:
        """Load ``(nnz,)`` values in the order of the lower CSC pattern."""

    def factorize(self) -> None:
        """Numeric factorization of the loaded values; raises NotPositiveDefiniteError."""

    def solve(self, rhs: FloatArray) -> FloatArray:
        """Solve ``A x = rhs`` for ``(n,)`` ``rhs`` with the last factorization."""

    def solve_columns(self, rhs: FloatArray) -> FloatArray:
        """Solve ``A X = rhs`` for ``(n, k)`` ``rhs`` in one pass over the factor."""


# Setter names of OpenBLAS builds: plain, numpy/scipy wheels (64-bit ints), scipy wheels.
_OPENBLAS_SETTERS = (
    "openblas_set_num_threads",
    "scipy_openblas_set_num_threads64_",
    "scipy_openblas_set_num_threads",
)
_THREAD_ENV_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")
_blas_threads_limited = False


def _loaded_openblas_paths() -> list[str]:
    """Paths of the OpenBLAS libraries mapped into this process (Linux only)."""
    try:
        with open("/proc/self/maps", encoding="utf-8") as maps:
            paths = {line.split()[-1] for line in maps if "openblas" in line.lower()}
    except OSError:  # not Linux: nothing to do
        return []
    return sorted(p for p in paths if p.startswith("/") and ".so" in p)


def limit_blas_threads(num_threads: int = 1, force: bool = False) -> list[str]:
    """Set every loaded OpenBLAS to ``num_threads`` threads.

    Without ``force`` it runs once per process and leaves the BLAS alone when
    ``OPENBLAS_NUM_THREADS`` or ``OMP_NUM_THREADS`` is set (the user's choice).

    Args:
        num_threads: threads per library.
        force: apply even if already done or an environment variable is set.

    Returns:
        The libraries changed.
    """
    global _blas_threads_limited
    if not force and (_blas_threads_limited or any(v in os.environ for v in _THREAD_ENV_VARS)):
        return []
    _blas_threads_limited = True
    if not sys.platform.startswith("linux"):
        return []
    changed = []
    for path in _loaded_openblas_paths():
        try:  # RTLD_NOLOAD: only a handle to the already loaded copy
            library = ctypes.CDLL(path, mode=os.RTLD_NOLOAD)
        except OSError:
            continue
        for name in _OPENBLAS_SETTERS:
            setter = getattr(library, name, None)
            if setter is not None:
                setter.argtypes = [ctypes.c_int]
                setter(int(num_threads))
                changed.append(path)
                break
    _LOG.debug("BLAS threads set to %d in %s", num_threads, changed)
    return changed


def available_backends() -> list[str]:
    """Names of the back ends importable here, preferred first."""
    return ["cholmod", "scipy"] if HAVE_CHOLMOD else ["scipy"]


def make_cholesky(kind: str, n: int, indptr: IntArray, indices: IntArray) -> SparseCholesky:
    """Create a back end for a lower-triangular CSC pattern.

    Args:
        kind: ``"cholmod"``, ``"scipy"`` or ``"auto"`` (cholmod when importable).
        n: matrix dimension.
        indptr: ``(n + 1,)`` column pointers of the lower triangle.
        indices: ``(nnz,)`` row indices, sorted within each column, every
            diagonal entry present.

    Returns:
        The back end, with its symbolic analysis done.

    Raises:
        ValueError: unknown ``kind``, or ``"cholmod"`` requested without cvxopt.
    """
    limit_blas_threads()
    if kind == "auto":
        kind = available_backends()[0]
    if kind == "cholmod":
        if not HAVE_CHOLMOD:
            raise ValueError("linear_solver 'cholmod' needs cvxopt, which is not importable")
        return CholmodCholesky(n, indptr, indices)
    if kind == "scipy":
        return ScipyCholesky(n, indptr, indices)
    raise ValueError(f"unknown linear_solver {kind!r} (expected cholmod, scipy or auto)")


def _column_of_entries(n: int, indptr: IntArray) -> IntArray:
    """``(nnz,)`` column index of every stored entry of a CSC pattern."""
    return np.repeat(np.arange(n, dtype=np.int64), np.diff(indptr))


# CHOLMOD's automatic choice picks the simplicial factor for all four shared
# datasets, which is right for INTEL (5181 unknowns: numeric 1.07 vs 1.25 ms),
# MIT and CSAIL (0.21 vs 0.38, 0.31 vs 0.55 ms) but not for M3500 (10497
# unknowns: 4.6 vs 3.6 ms supernodal); simulated graphs with long loops get the
# supernodal factor either way. Above this size the supernodal one is forced.
SUPERNODAL_ALWAYS_FROM = 8000
# cvxopt's cholmod.options["supernodal"] values (CHOLMOD's Common.supernodal).
_CHOLMOD_AUTO, _CHOLMOD_SUPERNODAL = 1, 2


class CholmodCholesky:
    """CHOLMOD (via cvxopt) with one symbolic analysis per pattern."""

    name = "cholmod"

    def __init__(self, n: int, indptr: IntArray, indices: IntArray) -> None:
        cols = _column_of_entries(n, indptr)
        # Placeholder values of 1 keep every pattern entry (explicit zeros could
        # be dropped); the analysis only looks at the pattern anyway.
        self._matrix = cvxopt.spmatrix(
            1.0,
            cvxopt.matrix(np.ascontiguousarray(indices, dtype=np.int64)),
            cvxopt.matrix(cols),
            (n, n),
        )
        if self._matrix.V.size[0] != indices.shape[0]:
            raise ValueError("pattern has duplicate entries")
        mode = _CHOLMOD_SUPERNODAL if n >= SUPERNODAL_ALWAYS_FROM else _CHOLMOD_AUTO
        # cvxopt reads its global options at each call: set the mode for the
        # analysis only (the factor keeps its kind), then restore.
        options = cholmod.options
        previous = options.get("supernodal")
        options["supernodal"] = mode
        try:
            self._factor = cholmod.symbolic(self._matrix, uplo="L")
        finally:
            if previous is None:
                options.pop("supernodal", None)
            else:
                options["supernodal"] = previous
        self.n = n
        # Kept cvxopt buffers with numpy views: refilling a view and handing
        # over the matrix costs 3.5 us on MIT instead of 8.8 us for building a
        # new cvxopt matrix from an array each time.
        self._values = cvxopt.matrix(0.0, (indices.shape[0], 1))
        self._values_view = np.frombuffer(self._values, dtype=np.float64)
        self._rhs = cvxopt.matrix(0.0, (n, 1))
        self._rhs_view = np.frombuffer(self._rhs, dtype=np.float64)

    def set_values(self, lower_data: FloatArray) -> None:
        """Refill the kept spmatrix (same pattern, CSC order)."""
        np.copyto(self._values_view, lower_data)
        self._matrix.V = self._values

    def factorize(self) -> None:
        """``cholmod.numeric`` on the kept symbolic factor."""
        try:
            cholmod.numeric(self._matrix, self._factor)
        except ArithmeticError as err:
            raise NotPositiveDefiniteError(f"CHOLMOD: not positive definite ({err})") from None

    def solve(self, rhs: FloatArray) -> FloatArray:
        """Forward/back substitution; returns a new ``(n,)`` array."""
        np.copyto(self._rhs_view, rhs)
        cholmod.solve(self._factor, self._rhs)  # in place, in the kept buffer
        return self._rhs_view.copy()

    def solve_columns(self, rhs: FloatArray) -> FloatArray:
        """All columns of ``(n, k)`` ``rhs`` in one CHOLMOD call.

        Not faster than ``k`` single solves (3 columns at 10,000 poses: 7.1 vs
        6.7 ms), just one call.
        """
        rhs = np.asarray(rhs, dtype=np.float64)
        # cvxopt matrices are column-major: hand over the transpose's rows.
        columns = cvxopt.matrix(np.ascontiguousarray(rhs.T).ravel(), (self.n, rhs.shape[1]))
        cholmod.solve(self._factor, columns)
        return np.array(columns, dtype=np.float64)  # (n, k), through its strides


class ScipyCholesky:
    """SuperLU in a fixed symmetric fill-reducing order, diagonal pivots only."""

    name = "scipy"

    def __init__(self, n: int, indptr: IntArray, indices: IntArray) -> None:
        self.n = n
        cols = _column_of_entries(n, indptr)
        rows = np.asarray(indices, dtype=np.int64)
        nnz = rows.shape[0]
        # Full symmetric pattern whose data are positions into the lower data
        # (+1 so that no entry is an explicit zero).
        strict = rows != cols
        full_rows = np.concatenate([rows, cols[strict]])
        full_cols = np.concatenate([cols, rows[strict]])
        source = np.concatenate([np.arange(nnz), np.arange(nnz)[strict]])
        self._order = self._fill_reducing_order(n, full_rows, full_cols)
        inverse_order = np.empty(n, dtype=np.int64)
        inverse_order[self._order] = np.arange(n)
        permuted = sp.csc_matrix(
            (source + 1.0, (inverse_order[full_rows], inverse_order[full_cols])), shape=(n, n)
        )
        permuted.sort_indices()
        self._indptr = permuted.indptr
        self._indices = permuted.indices
        # Gather map: permuted data = lower data[self._gather].
        self._gather = (permuted.data - 1.0).astype(np.int64)
        self._matrix: sp.csc_matrix | None = None
        self._lu: spla.SuperLU | None = None

    @staticmethod
    def _fill_reducing_order(n: int, rows: IntArray, cols: IntArray) -> IntArray:
        """Ordering SuperLU's minimum degree on A^T + A picks for this pattern."""
        # A strictly diagonally dominant stand-in with the same pattern: the
        # ordering only depends on the pattern.
        values = np.where(rows == cols, float(n) + 1.0, 1.0 / (1.0 + n))
        probe = sp.csc_matrix((values, (rows, cols)), shape=(n, n))
        lu = spla.splu(probe, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0)
        # perm_c maps an original column to its position; the order lists the
        # original index at each position.
        return np.argsort(np.asarray(lu.perm_c, dtype=np.int64))

    def set_values(self, lower_data: FloatArray) -> None:
        """Build the permuted full matrix from the lower values."""
        data = np.asarray(lower_data, dtype=np.float64)[self._gather]
        self._matrix = sp.csc_matrix((data, self._indices, self._indptr), shape=(self.n, self.n))

    def factorize(self) -> None:
        """LU in the natural (already permuted) order with diagonal pivoting."""
        if self._matrix is None:
            raise RuntimeError("set_values before factorize")
        try:
            lu = spla.splu(
                self._matrix,
                permc_spec="NATURAL",
                diag_pivot_thresh=0.0,
                options={"SymmetricMode": True},
            )
        except RuntimeError as err:  # exactly singular
            raise NotPositiveDefiniteError(f"SuperLU: {err}") from None
        pivots = lu.U.diagonal()
        # Positive diagonal pivots without row exchanges <=> positive definite.
        if not np.all(pivots > 0.0) or not np.array_equal(lu.perm_r, np.arange(self.n)):
            raise NotPositiveDefiniteError("SuperLU: matrix not positive definite")
        self._lu = lu

    def solve(self, rhs: FloatArray) -> FloatArray:
        """Solve in the permuted order and map back."""
        if self._lu is None:
            raise RuntimeError("factorize before solve")
        rhs = np.asarray(rhs, dtype=np.float64)
        out = np.empty(self.n)
        out[self._order] = self._lu.solve(rhs[self._order])
        return out

    def solve_columns(self, rhs: FloatArray) -> FloatArray:
        """All columns of ``(n, k)`` ``rhs`` in one call."""
        if self._lu is None:
            raise RuntimeError("factorize before solve")
        rhs = np.asarray(rhs, dtype=np.float64)
        out = np.empty_like(rhs)
        out[self._order] = self._lu.solve(np.ascontiguousarray(rhs[self._order]))
        return out


def solve_spd(matrix: sp.spmatrix, rhs: FloatArray, kind: str = "auto") -> FloatArray:
    """One-shot solve of a sparse SPD system (used by the initializations).

    Args:
        matrix: ``(n, n)`` symmetric positive definite (both triangles or lower).
        rhs: ``(n,)`` or ``(n, k)`` right-hand side.
        kind: back end name as in :func:`make_cholesky`.

    Returns:
        Solution with the shape of ``rhs``.

    Raises:
        NotPositiveDefiniteError: the matrix is not positive definite.
    """
    lower = sp.tril(sp.csc_matrix(matrix), format="csc")
    lower.sum_duplicates()
    lower.sort_indices()
    n = lower.shape[0]
    backend = make_cholesky(kind, n, lower.indptr.astype(np.int64), lower.indices.astype(np.int64))
    backend.set_values(lower.data)
    backend.factorize()
    rhs = np.asarray(rhs, dtype=np.float64)
    if rhs.ndim == 1:
        return backend.solve(rhs)
    return backend.solve_columns(rhs)

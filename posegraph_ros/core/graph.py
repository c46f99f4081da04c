"""PoseGraph: growable structure-of-arrays storage of poses, stamps and factors.

Poses and factors live in preallocated numpy arrays that double in capacity
when full, so appends are amortized O(1) and the solver reads contiguous
views. No Python object exists per pose or per factor.
"""

from __future__ import annotations

from enum import IntEnum

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from posegraph_ros.core import se2
from posegraph_ros.core.growable import grow_fields

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

_INITIAL_CAPACITY = 64


class FactorKind(IntEnum):
    """What a factor measures; stored per factor as int8."""

    ODOMETRY = 0
    LOOP = 1
    PRIOR = 2


class PoseGraph:
    """Poses ``[x, y, theta]`` with int64 stamps, and relative or unary factors.

    A factor row is ``(i, j, z_xyt, info, kind)``: for a relative factor, ``z``
    is the pose of j in the frame of i and ``info`` the 3x3 information of the
    g2o residual ``t2v(Z^-1 Xi^-1 Xj)``; for a prior (``kind == PRIOR``) ``j ==
    i`` and ``z`` is the absolute pose. ``structure_version`` changes whenever
    poses or factors are added or removed, so the solver knows when its cached
    sparsity pattern is stale; value changes do not touch it.
    """

    def __init__(self) -> None:
        self._n_poses = 0
        self._n_factors = 0
        self._poses = np.zeros((0, 3))
        self._stamps = np.zeros(0, dtype=np.int64)
        self._fixed = np.zeros(0, dtype=bool)
        self._fi = np.zeros(0, dtype=np.int64)
        self._fj = np.zeros(0, dtype=np.int64)
        self._z = np.zeros((0, 3))
        self._info = np.zeros((0, 3, 3))
        self._kind = np.zeros(0, dtype=np.int8)
        # The factor columns may be shared with copies (copy() hands out views): a
        # method that rewrites existing rows takes private ones first (_own_factors).
        self._factors_shared = False
        self.structure_version = 0

    # ----------------------------------------------------------------- sizes
    @property
    def num_poses(self) -> int:
        """Number of poses."""
        return self._n_poses

    @property
    def num_factors(self) -> int:
        """Number of factors (relative and priors)."""
        return self._n_factors

    def __len__(self) -> int:
        return self._n_poses

    # ----------------------------------------------------------------- views
    @property
    def poses_xyt(self) -> FloatArray:
        """``(N, 3)`` view of the current pose estimates."""
        return self._poses[: self._n_poses]

    @property
    def stamps_ns(self) -> IntArray:
        """``(N,)`` int64 view of pose stamps in nanoseconds (0 when unknown)."""
        return self._stamps[: self._n_poses]

    @property
    def fixed(self) -> NDArray[np.bool_]:
        """``(N,)`` view: True for poses the solver holds constant."""
        return self._fixed[: self._n_poses]

    @property
    def factor_i(self) -> IntArray:
        """``(M,)`` index of the older pose of each factor.

        The factor views are storage that copies may share (:meth:`copy`):
        do not write into them; :meth:`set_factor` rewrites a factor. (They are
        not marked read-only: numba compiles a separate kernel for read-only
        arrays, which loaded inside the first ticks.)
        """
        return self._fi[: self._n_factors]

    @property
    def factor_j(self) -> IntArray:
        """``(M,)`` index of the newer pose (equals ``factor_i`` for priors)."""
        return self._fj[: self._n_factors]

    @property
    def factor_z_xyt(self) -> FloatArray:
        """``(M, 3)`` measurements."""
        return self._z[: self._n_factors]

    @property
    def factor_info(self) -> FloatArray:
        """``(M, 3, 3)`` information matrices."""
        return self._info[: self._n_factors]

    @property
    def factor_kind(self) -> NDArray[np.int8]:
        """``(M,)`` FactorKind codes."""
        return self._kind[: self._n_factors]

    # --------------------------------------------------------------- appends
    def add_poses(self, poses_xyt: ArrayLike, stamps_ns: ArrayLike | None = None) -> IntArray:
        """Append poses.

        Args:
            poses_xyt: ``(K, 3)`` initial estimates.
            stamps_ns: ``(K,)`` int64 stamps in ns; zeros when omitted.

        Returns:
            ``(K,)`` indices of the new poses.
        """
        poses = np.asarray(poses_xyt, dtype=np.float64).reshape(-1, 3)
        k = poses.shape[0]
        stamps = np.zeros(k, np.int64) if stamps_ns is None else np.asarray(stamps_ns, np.int64)
        stamps = stamps.reshape(k)
        start, end = self._n_poses, self._n_poses + k
        grow_fields(self, ("_poses", "_stamps", "_fixed"), end, _INITIAL_CAPACITY)
        self._poses[start:end] = poses
        self._poses[start:end, 2] = se2.wrap_angle(poses[:, 2])
        self._stamps[start:end] = stamps
        self._fixed[start:end] = False
        self._n_poses = end
        self.structure_version += 1
        return np.arange(start, end, dtype=np.int64)

    def add_pose(self, pose_xyt: ArrayLike, stamp_ns: int = 0) -> int:
        """Append one pose and return its index."""
        return int(self.add_poses(np.reshape(pose_xyt, (1, 3)), [stamp_ns])[0])

    def add_factors(
        self,
        i: ArrayLike,
        j: ArrayLike,
        z_xyt: ArrayLike,
        info: ArrayLike,
        kind: int | ArrayLike = FactorKind.LOOP,
    ) -> IntArray:
        """Append factors.

        Args:
            i: ``(K,)`` older pose indices.
            j: ``(K,)`` newer pose indices (``j == i`` for priors).
            z_xyt: ``(K, 3)`` measurements.
            info: ``(K, 3, 3)`` information matrices (symmetric positive definite).
            kind: one FactorKind for all, or ``(K,)`` codes.

        Returns:
            ``(K,)`` indices of the new factors.

        Raises:
            IndexError: a pose index is out of range.
        """
        i_arr = np.asarray(i, dtype=np.int64).reshape(-1)
        j_arr = np.asarray(j, dtype=np.int64).reshape(-1)
        k = i_arr.shape[0]
        z = np.asarray(z_xyt, dtype=np.float64).reshape(k, 3)
        info_arr = np.asarray(info, dtype=np.float64).reshape(k, 3, 3)
        kinds = np.broadcast_to(np.asarray(kind, dtype=np.int8), (k,))
        if k and (
            min(i_arr.min(), j_arr.min()) < 0 or max(i_arr.max(), j_arr.max()) >= self._n_poses
        ):
            raise IndexError(f"factor pose index out of range [0, {self._n_poses})")
        start, end = self._n_factors, self._n_factors + k
        grow_fields(self, ("_fi", "_fj", "_z", "_info", "_kind"), end, _INITIAL_CAPACITY)
        self._fi[start:end] = i_arr
        self._fj[start:end] = j_arr
        self._z[start:end] = z
        self._info[start:end] = info_arr
        self._kind[start:end] = kinds
        self._n_factors = end
        self.structure_version += 1
        return np.arange(start, end, dtype=np.int64)

    def add_factor(
        self, i: int, j: int, z_xyt: ArrayLike, info: ArrayLike, kind: int = FactorKind.LOOP
    ) -> int:
        """Append one relative factor and return its index."""
        return int(
            self.add_factors(
                [i], [j], np.reshape(z_xyt, (1, 3)), np.reshape(info, (1, 3, 3)), kind
            )[0]
        )

    def add_prior(self, i: int, z_xyt: ArrayLike, info: ArrayLike) -> int:
        """Append a unary prior on pose ``i`` and return its factor index."""
        return self.add_factor(i, i, z_xyt, info, FactorKind.PRIOR)

    # ------------------------------------------------------------- mutations
    def set_factor(
        self,
        f: int,
        j: int | None = None,
        z_xyt: ArrayLike | None = None,
        info: ArrayLike | None = None,
    ) -> None:
        """Rewrite factor ``f``'s newer pose, measurement or information in place."""
        if not 0 <= f < self._n_factors:
            raise IndexError(f"factor index {f} out of range [0, {self._n_factors})")
        if j is not None and not 0 <= j < self._n_poses:
            raise IndexError(f"factor pose index out of range [0, {self._n_poses})")
        self._own_factors()
        if j is not None:
            self._fj[f] = j
            self.structure_version += 1
        if z_xyt is not None:
            self._z[f] = np.asarray(z_xyt, dtype=np.float64).reshape(3)
        if info is not None:
            self._info[f] = np.asarray(info, dtype=np.float64).reshape(3, 3)

    def set_poses(self, poses_xyt: ArrayLike) -> None:
        """Overwrite all pose estimates (shape ``(N, 3)``); structure unchanged."""
        poses = np.asarray(poses_xyt, dtype=np.float64).reshape(self._n_poses, 3)
        self._poses[: self._n_poses] = poses

    def set_fixed(self, indices: ArrayLike, fixed: bool = True) -> None:
        """Mark poses as held constant by the solver (or release them)."""
        self._fixed[np.asarray(indices, dtype=np.int64)] = fixed
        self.structure_version += 1

    def remove_factors(self, keep_mask: ArrayLike) -> None:
        """Keep only the factors where ``keep_mask`` (``(M,)`` bool) is True."""
        keep = np.asarray(keep_mask, dtype=bool).reshape(self._n_factors)
        self._own_factors()
        for name in ("_fi", "_fj", "_z", "_info", "_kind"):
            arr = getattr(self, name)
            kept = arr[: self._n_factors][keep]
            arr[: kept.shape[0]] = kept
        self._n_factors = int(keep.sum())
        self.structure_version += 1

    def remove_poses(self, keep_mask: ArrayLike) -> tuple[IntArray, NDArray[np.bool_]]:
        """Keep the poses where ``keep_mask`` (``(N,)`` bool) is True, and the factors between them.

        Factors touching a removed pose are removed; kept poses and factors
        keep their order and are renumbered.

        Returns:
            ``(new_index (N,), factor_kept (M,))``: the new index of every old
            pose (-1 when removed) and which old factors were kept.
        """
        keep = np.asarray(keep_mask, dtype=bool).reshape(self._n_poses)
        new_index = np.where(keep, np.cumsum(keep) - 1, -1).astype(np.int64)
        factor_kept = keep[self.factor_i] & keep[self.factor_j]
        self.remove_factors(factor_kept)  # takes private factor columns
        m = self._n_factors
        self._fi[:m] = new_index[self._fi[:m]]
        self._fj[:m] = new_index[self._fj[:m]]
        for name in ("_poses", "_stamps", "_fixed"):
            arr = getattr(self, name)
            kept = arr[: self._n_poses][keep]
            arr[: kept.shape[0]] = kept
        self._n_poses = int(keep.sum())
        self.structure_version += 1
        return new_index, factor_kept

    # ---------------------------------------------------------------- copies
    def copy(self) -> PoseGraph:
        """A copy trimmed to size (a snapshot the solver can work on).

        The poses are copied. The factor columns are shared until either graph
        rewrites an existing factor (copy on write): appends go past the rows a
        copy sees, and nothing writes into the views handed out. A snapshot per solve
        then costs O(N), not O(M): 113 bytes a factor were 4 ms at 200,000.
        """
        out = PoseGraph()
        n, m = self._n_poses, self._n_factors
        # Column by column into arrays of the size add_poses would grow.
        for name, rows in (("_stamps", n), ("_fixed", n)):
            setattr(out, name, _trimmed(getattr(self, name), rows))
        # As add_poses stores them: angles wrapped.
        out._poses = np.empty((max(n, _INITIAL_CAPACITY), 3))
        _copy_wrapped(self._poses, out._poses, n)
        out._poses[n:] = 0.0
        # Views of exactly m rows: an append to the copy grows (reallocates) them.
        for name in ("_fi", "_fj", "_z", "_info", "_kind"):
            setattr(out, name, getattr(self, name)[:m])
        self._factors_shared = out._factors_shared = True
        out._n_poses, out._n_factors = n, m
        out.structure_version = self.structure_version
        return out

    def _own_factors(self) -> None:
        """Private factor columns before existing rows are rewritten (see :meth:`copy`)."""
        if self._factors_shared:
            for name in ("_fi", "_fj", "_z", "_info", "_kind"):
                setattr(self, name, _trimmed(getattr(self, name), self._n_factors))
            self._factors_shared = False

    def relative_mask(self) -> NDArray[np.bool_]:
        """``(M,)`` True for relative (non-prior) factors."""
        return self.factor_kind != FactorKind.PRIOR


_TWO_PI = 2.0 * np.pi


@numba.njit(cache=True, nogil=True)
def _copy_wrapped(src: FloatArray, dst: FloatArray, n: int) -> None:
    """``dst[:n] = src[:n]`` (``(*, 3)`` poses) with the angles wrapped to (-pi, pi].

    :func:`se2.wrap_angle`'s arithmetic, the same bits: ``(a + pi) - pi``,
    ``np.mod`` first for an angle outside ``[-pi, pi)`` (numba's is numpy's),
    then ``-pi`` to ``+pi``. One pass: numpy's wrap of a strided column was
    0.6 ms of each snapshot at 100,000 poses.
    """
    for r in range(n):
        dst[r, 0], dst[r, 1] = src[r, 0], src[r, 1]
        shifted = src[r, 2] + np.pi
        if not (shifted >= 0.0 and shifted < _TWO_PI):
            shifted = np.mod(shifted, _TWO_PI)
        t = shifted - np.pi
        if t <= -np.pi:
            t += _TWO_PI
        dst[r, 2] = t


def warm_up() -> None:
    """Load (or compile, the first time) the copy's kernel: a solver's start-up, not a tick."""
    _copy_wrapped(np.zeros((1, 3)), np.zeros((1, 3)), 1)


def _trimmed(arr: np.ndarray, rows: int) -> np.ndarray:
    """A copy of ``arr``'s first ``rows`` rows with the capacity a table growing to them gets."""
    # empty, not zeros: calloc'd pages fault on the first write (2x the time of a copy).
    out = np.empty((max(rows, _INITIAL_CAPACITY), *arr.shape[1:]), dtype=arr.dtype)
    out[:rows] = arr[:rows]
    out[rows:] = 0  # rows beyond the count are zeros (growable's convention)
    return out

"""Per-tick bookkeeping over the incremental solver's pose rows (numba kernels).

A tick asks a few questions of ``(N + 1, 3)`` pose arrays (world row last):
which rows changed since they were last seen, which factors have a changed
end, which tree variables moved past a threshold. With numpy each is a chain
of whole-array passes (``(now != seen).any(axis=1)`` alone took 0.26 ms at
10,000 poses: a reduction over an axis of length 3); here each is one pass
that also keeps the copy of what was seen up to date in place (only the
changed and new rows are written), so a tick copies no whole pose array to
remember it.
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

from posegraph_ros.core.growable import grow

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

_JIT = numba.njit(cache=True, nogil=True)


@_JIT
def _sync_rows(now, seen, k, changed):  # pragma: no cover - compiled
    """``changed[r]`` for the rows of ``now``; ``seen`` becomes ``now`` (``seen`` has room).

    Rows ``r < k`` changed when a column differs (``!=``: a NaN always
    differs); rows from ``k`` on are new (True). Only changed and new rows are
    copied into ``seen``.
    """
    rows = now.shape[0]
    for r in range(min(k, rows)):
        c = now[r, 0] != seen[r, 0] or now[r, 1] != seen[r, 1] or now[r, 2] != seen[r, 2]
        changed[r] = c
        if c:
            seen[r, 0], seen[r, 1], seen[r, 2] = now[r, 0], now[r, 1], now[r, 2]
    for r in range(max(k, 0), rows):
        changed[r] = True
        seen[r, 0], seen[r, 1], seen[r, 2] = now[r, 0], now[r, 1], now[r, 2]


@_JIT
def _touching(changed, ends_a, ends_b, first_new, forced, out):  # pragma: no cover - compiled
    """Write the factors with a changed end, new or ``forced`` to ``out``; their count.

    Factor ``f`` is taken when ``changed[ends_a[f]] | changed[ends_b[f]]``, ``f >=
    first_new`` or ``forced[f]`` (``forced`` of length 0: none).
    """
    n = 0
    has_forced = forced.shape[0] > 0
    for f in range(ends_a.shape[0]):
        if f >= first_new or changed[ends_a[f]] or changed[ends_b[f]] or (has_forced and forced[f]):
            out[n] = f
            n += 1
    return n


@_JIT
def _moved(delta, pose_of_var, threshold, out):  # pragma: no cover - compiled
    """Write the variables whose pose's ``max |delta|`` exceeds ``threshold`` to ``out``.

    As ``np.abs(delta[pose_of_var]).max(axis=1) > threshold``: a row with a NaN
    (its maximum NaN) is not moved. Returns the count.
    """
    n = 0
    for v in range(pose_of_var.shape[0]):
        p = pose_of_var[v]
        a0, a1, a2 = abs(delta[p, 0]), abs(delta[p, 1]), abs(delta[p, 2])
        if a0 != a0 or a1 != a1 or a2 != a2:
            continue
        if a0 > threshold or a1 > threshold or a2 > threshold:
            out[n] = v
            n += 1
    return n


class SeenRows:
    """The ``(R, 3)`` rows of an array as last seen, and which changed since.

    :meth:`changed` compares the array given with the copy kept (exactly, as
    ``!=``), updates the copy where it differs and returns the per-row flags.
    The last row of the kept copy (the world row) is never compared: rows
    from there on count as changed, and so does every row the first time.
    """

    def __init__(self) -> None:
        self._seen = np.zeros((0, 3))
        self._flags = np.zeros(0, dtype=bool)
        self.rows = 0  # rows seen (0: nothing yet)

    def changed(self, now: FloatArray) -> BoolArray:
        """``(R,)`` True for the rows of ``now`` (``(R, 3)``) that differ from the kept copy.

        The returned array is scratch, valid until the next call.
        """
        rows = now.shape[0]
        self._seen = grow(self._seen, rows, 64)
        self._flags = grow(self._flags, rows, 64)
        flags = self._flags[:rows]
        # The last row seen is its world row: compared never, as new rows.
        _sync_rows(now, self._seen, min(rows, self.rows) - 1, flags)
        self.rows = rows
        return flags


def touching(
    changed: BoolArray,
    ends_a: IntArray,
    ends_b: IntArray,
    first_new: int,
    scratch: IntArray,
    forced: BoolArray | None = None,
) -> tuple[IntArray, IntArray]:
    """The factors with a changed end, from ``first_new`` on, or ``forced``; ascending.

    Args:
        changed: ``(R,)`` per-row flags.
        ends_a: ``(M,)`` row of each factor's first end.
        ends_b: ``(M,)`` row of its second end.
        first_new: factors from this index on are taken (new since last time).
        scratch: an int64 buffer (grown and returned for reuse).
        forced: ``(M,)`` flags of factors taken anyway, or None.

    Returns:
        ``(factors, scratch)``: the indices (a view of ``scratch``) and the buffer.
    """
    m = ends_a.shape[0]
    scratch = grow(scratch, m, 64)
    if forced is None:
        forced = np.zeros(0, dtype=bool)
    count = _touching(changed, ends_a, ends_b, first_new, forced, scratch)
    return scratch[:count], scratch


def moved_variables(delta: FloatArray, pose_of_var: IntArray, threshold: float) -> IntArray:
    """``(K,)`` ascending variables whose pose's ``max |delta|`` exceeds ``threshold``.

    ``delta``: ``(N + 1, 3)``; ``pose_of_var``: ``(V,)`` pose of each variable.
    """
    out = np.empty(pose_of_var.shape[0], dtype=np.int64)
    return out[: _moved(delta, pose_of_var, float(threshold), out)]


def warm_up() -> None:
    """Load (or compile, the first time) the kernels: start-up, not a tick."""
    seen = SeenRows()
    flags = seen.changed(np.zeros((2, 3)))
    seen.changed(np.zeros((2, 3)))
    ends = np.zeros(1, dtype=np.int64)
    touching(flags, ends, ends, 0, np.zeros(0, dtype=np.int64))
    touching(flags, ends, ends, 0, np.zeros(0, dtype=np.int64), np.zeros(1, dtype=bool))
    moved_variables(np.zeros((2, 3)), ends, 0.1)

"""The one growable-array helper: tables of rows that double their capacity.

A table is a set of parallel arrays (one row per pose or factor) with a count
of used rows kept by its owner; rows beyond the count are zeros. Doubling makes
appends amortized O(1).
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np


def grow(arr: np.ndarray, needed: int, min_rows: int = 0) -> np.ndarray:
    """``arr`` with room for at least ``needed`` rows.

    Args:
        arr: ``(R, ...)`` array of any dtype.
        needed: rows that must fit.
        min_rows: smallest capacity of a grown array (a table that starts empty).

    Returns:
        ``arr`` itself when ``needed <= R``, else a zero-filled copy of
        ``max(needed, 2 R, min_rows)`` rows with ``arr``'s rows on top.
    """
    if needed <= arr.shape[0]:
        return arr
    capacity = max(needed, 2 * arr.shape[0], min_rows)
    out = np.zeros((capacity, *arr.shape[1:]), dtype=arr.dtype)
    out[: arr.shape[0]] = arr
    return out


def grow_fields(owner: object, names: Iterable[str], needed: int, min_rows: int = 0) -> None:
    """:func:`grow` each array attribute ``names`` of ``owner`` (the columns of one table)."""
    for name in names:
        setattr(owner, name, grow(getattr(owner, name), needed, min_rows))

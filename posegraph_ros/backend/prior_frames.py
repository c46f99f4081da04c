"""Static frames pose priors may be stated in (``prior_frames``), and the move into ``map``.

A prior must be in ``map_frame`` unless its frame is listed in ``prior_frames``:
each entry is ``"FRAME X Y YAW"``, the pose of FRAME in ``map_frame`` (m, m,
rad), a fixed transform (e.g. a ``utm_local`` or ``gps`` frame the localization
source publishes in). A prior in FRAME is moved into the map as
``X_map = T_map_frame * X_frame``, its covariance rotated by YAW.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from posegraph_ros.backend import covariance as cv
from posegraph_ros.core import se2

FloatArray = NDArray[np.float64]


def _bare(frame_id: str) -> str:
    """Frame name without surrounding blanks or a leading ``/`` (as ``validation`` compares)."""
    return frame_id.strip().lstrip("/")


def parse_prior_frames(entries: tuple[str, ...], map_frame: str) -> dict[str, FloatArray]:
    """``{frame: (3,) pose of frame in map_frame}`` of the ``prior_frames`` entries.

    Raises:
        ValueError: an entry is not ``"FRAME X Y YAW"`` with finite numbers, names
            ``map_frame``, or repeats a frame (the message quotes the entry).
    """
    out: dict[str, FloatArray] = {}
    for entry in entries:
        parts = entry.split()
        try:
            if len(parts) != 4:
                raise ValueError
            values = np.array([float(v) for v in parts[1:]])
        except ValueError:
            raise ValueError(
                f"prior_frames entry {entry!r}: expected 'FRAME X Y YAW' "
                "(the pose of FRAME in map_frame: m, m, rad)"
            ) from None
        name = _bare(parts[0])
        if not np.all(np.isfinite(values)):
            raise ValueError(f"prior_frames entry {entry!r}: X, Y and YAW must be finite")
        if name == _bare(map_frame):
            raise ValueError(f"prior_frames entry {entry!r}: names map_frame {map_frame!r} itself")
        if name in out:
            raise ValueError(f"prior_frames entry {entry!r}: frame {name!r} listed twice")
        values[2] = se2.wrap_angle(values[2])
        out[name] = values
    return out


def lookup(frame_id: str, entries: tuple[str, ...], map_frame: str) -> FloatArray | None:
    """``(3,)`` pose of ``frame_id`` in the map when listed, else None (entries already valid)."""
    return parse_prior_frames(entries, map_frame).get(_bare(frame_id))


def to_map(
    pose_xyt: FloatArray, cov_xyt: FloatArray | None, t_map_frame: FloatArray
) -> tuple[FloatArray, FloatArray | None]:
    """A prior stated in a frame, moved into the map: ``(pose (3,), covariance (3, 3) or None)``.

    The covariance (x, y in the stating frame's axes) is rotated by the frame's
    yaw; yaw variance unchanged. Zero rows/columns (unknown axes) stay zero
    when x and y are both known or both unknown.
    """
    pose = se2.compose(np.asarray(t_map_frame, np.float64), np.asarray(pose_xyt, np.float64))
    if cov_xyt is None:
        return pose, None
    rot = cv.rotation_block(t_map_frame[2])
    cov = np.asarray(cov_xyt, np.float64)
    return pose, rot @ cov @ rot.T

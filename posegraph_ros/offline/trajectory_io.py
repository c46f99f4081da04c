"""Trajectory and relation files: TUM (read/write), KITTI (read), CARMEN ``.relations`` (read).

Formats:

* TUM: one pose a line, ``t x y z qx qy qz qw``; ``t`` in seconds, ``#`` starts a comment
  (the format `evo` reads with ``evo_ape tum``). Commas are accepted as separators too.
* KITTI: one pose a line, the 12 row-major entries of the upper 3x4 part of the 4x4 pose.
* CARMEN relations (Kümmerle et al. 2009): ``t1 t2 x y z roll pitch yaw`` = pose at ``t2``
  expressed in the frame of the pose at ``t1``; stamps in seconds.

Stamps are parsed from their decimal text straight into integer nanoseconds, so no digit of
a stamp is lost to float rounding. Files ending in ``.gz`` are read through gzip. A malformed
line is logged (the first few of each file, then a count) and dropped; it never aborts a read.
No rclpy here.
"""

from __future__ import annotations

import gzip
import logging
import math
from collections.abc import Iterator
from decimal import Decimal, InvalidOperation
from pathlib import Path
from typing import NamedTuple, TextIO

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

NS_PER_SEC = 1_000_000_000
# Enough lines to show the pattern of a broken file without flooding the log.
MAX_LOGGED_BAD_LINES = 5

_log = logging.getLogger(__name__)


class TumTrajectory(NamedTuple):
    """Poses of a TUM file.

    Attributes:
        stamps_ns: ``(N,)`` int64 stamps in nanoseconds.
        positions_xyz: ``(N, 3)`` positions in metres.
        quats_xyzw: ``(N, 4)`` orientation quaternions in file order ``qx qy qz qw``.
    """

    stamps_ns: IntArray
    positions_xyz: FloatArray
    quats_xyzw: FloatArray


class KittiPoses(NamedTuple):
    """Poses of a KITTI file.

    Attributes:
        positions_xyz: ``(N, 3)`` positions in metres.
        rotations: ``(N, 3, 3)`` rotation matrices.
    """

    positions_xyz: FloatArray
    rotations: FloatArray


class Relations(NamedTuple):
    """Relative-pose relations of a CARMEN ``.relations`` file.

    Attributes:
        stamps1_ns: ``(M,)`` int64 stamps of the reference poses, nanoseconds.
        stamps2_ns: ``(M,)`` int64 stamps of the related poses, nanoseconds.
        rel_xyz: ``(M, 3)`` translation of pose 2 in the frame of pose 1, metres.
        rel_rpy: ``(M, 3)`` roll, pitch, yaw of pose 2 in the frame of pose 1, radians.
    """

    stamps1_ns: IntArray
    stamps2_ns: IntArray
    rel_xyz: FloatArray
    rel_rpy: FloatArray

    @property
    def rel_xyt(self) -> FloatArray:
        """``(M, 3)`` planar part ``[x, y, yaw]`` of the relations."""
        return np.column_stack([self.rel_xyz[:, 0], self.rel_xyz[:, 1], self.rel_rpy[:, 2]])


def seconds_text_to_ns(text: str) -> int:
    """Parse a decimal number of seconds into integer nanoseconds, exactly.

    Args:
        text: e.g. ``"1305031102.160407"`` or ``"1.3e9"``.

    Returns:
        Nanoseconds, rounded half to even below 1 ns.

    Raises:
        ValueError: if the text is not a finite number.
    """
    try:
        value = Decimal(text.strip())
    except InvalidOperation as exc:
        raise ValueError(f"not a number: {text!r}") from exc
    if not value.is_finite():
        raise ValueError(f"not a finite number: {text!r}")
    return int((value * NS_PER_SEC).to_integral_value())


def ns_to_seconds_text(stamp_ns: int) -> str:
    """Format integer nanoseconds as seconds with 9 decimals, exactly.

    Args:
        stamp_ns: nanoseconds (may be negative).

    Returns:
        e.g. ``"1305031102.160407000"``.
    """
    sign = "-" if stamp_ns < 0 else ""
    whole, frac = divmod(abs(int(stamp_ns)), NS_PER_SEC)
    return f"{sign}{whole}.{frac:09d}"


def _open_text(path: str | Path) -> TextIO:
    """Open a text file, through gzip when its name ends in ``.gz``."""
    path = Path(path)
    if path.suffix == ".gz":
        return gzip.open(path, "rt", encoding="utf-8")
    return path.open("r", encoding="utf-8")


class _BadLineLog:
    """Logs the first few bad lines of one file, then a total when the read ends."""

    def __init__(self, path: str | Path) -> None:
        self.path = str(path)
        self.count = 0

    def report(self, line_no: int, reason: str) -> None:
        self.count += 1
        if self.count <= MAX_LOGGED_BAD_LINES:
            _log.warning("%s:%d: dropped line: %s", self.path, line_no, reason)

    def finish(self) -> None:
        if self.count > MAX_LOGGED_BAD_LINES:
            _log.warning("%s: dropped %d malformed lines in total", self.path, self.count)


def _data_lines(handle: TextIO) -> Iterator[tuple[int, list[str]]]:
    """Yield ``(line number, fields)`` of non-empty, non-comment lines."""
    for line_no, line in enumerate(handle, start=1):
        text = line.split("#", 1)[0].strip()
        if text:
            yield line_no, text.replace(",", " ").split()


def _parse_row(
    fields: list[str], n_fields: int, n_stamps: int
) -> tuple[list[int], list[float]] | str:
    """Split a row into exact stamps and finite floats, or return why it is bad."""
    if len(fields) != n_fields:
        return f"expected {n_fields} fields, got {len(fields)}"
    try:
        stamps = [seconds_text_to_ns(f) for f in fields[:n_stamps]]
        values = [float(f) for f in fields[n_stamps:]]
    except ValueError as exc:
        return str(exc)
    if not all(math.isfinite(v) for v in values):
        return "non-finite value"
    return stamps, values


def _read_rows(path: str | Path, n_fields: int, n_stamps: int) -> tuple[IntArray, FloatArray]:
    """Read a whitespace table whose first ``n_stamps`` columns are stamps in seconds.

    Returns:
        ``(stamps_ns (N, n_stamps) int64, values (N, n_fields - n_stamps) float64)``.
    """
    bad = _BadLineLog(path)
    stamps_rows: list[list[int]] = []
    value_rows: list[list[float]] = []
    with _open_text(path) as handle:
        for line_no, fields in _data_lines(handle):
            parsed = _parse_row(fields, n_fields, n_stamps)
            if isinstance(parsed, str):
                bad.report(line_no, parsed)
                continue
            stamps_rows.append(parsed[0])
            value_rows.append(parsed[1])
    bad.finish()
    stamps = np.array(stamps_rows, dtype=np.int64).reshape(-1, n_stamps)
    values = np.array(value_rows, dtype=np.float64).reshape(-1, n_fields - n_stamps)
    return stamps, values


def read_tum(path: str | Path) -> TumTrajectory:
    """Read a TUM trajectory file.

    Rows with a zero-norm quaternion are dropped (they encode no orientation).

    Args:
        path: file path (``.gz`` allowed).

    Returns:
        The stamped poses in file order.
    """
    stamps, values = _read_rows(path, n_fields=8, n_stamps=1)
    quats = values[:, 3:7]
    valid = np.linalg.norm(quats, axis=1) > 0.0
    if not np.all(valid):
        _log.warning("%s: dropped %d poses with a zero quaternion", path, int(np.sum(~valid)))
    return TumTrajectory(stamps[valid, 0], values[valid, :3], quats[valid])


def read_tum_xyt(path: str | Path) -> tuple[IntArray, FloatArray]:
    """Read a TUM file as planar poses (x, y and the yaw of each orientation).

    Args:
        path: file path.

    Returns:
        ``(stamps_ns (N,), poses_xyt (N, 3))``.
    """
    traj = read_tum(path)
    yaw = quat_xyzw_to_yaw(traj.quats_xyzw)
    return traj.stamps_ns, np.column_stack([traj.positions_xyz[:, :2], yaw])


def write_tum(path: str | Path, stamps_ns: ArrayLike, poses_xyt: ArrayLike) -> None:
    """Write planar poses as a TUM file (z = 0, yaw-only quaternion).

    Args:
        path: output path.
        stamps_ns: ``(N,)`` integer stamps in nanoseconds.
        poses_xyt: ``(N, 3)`` poses ``[x, y, theta]`` (m, m, rad).
    """
    stamps = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
    poses = np.asarray(poses_xyt, dtype=np.float64).reshape(-1, 3)
    if len(stamps) != len(poses):
        raise ValueError(f"{len(stamps)} stamps for {len(poses)} poses")
    quats = yaw_to_quat_xyzw(poses[:, 2])
    with Path(path).open("w", encoding="utf-8") as handle:
        handle.write("# t x y z qx qy qz qw\n")
        for stamp, pose, quat in zip(stamps.tolist(), poses.tolist(), quats.tolist(), strict=True):
            # Shortest round-trip float text: a read-back gives the same numbers.
            x, y, _ = pose
            qx, qy, qz, qw = quat
            handle.write(
                f"{ns_to_seconds_text(stamp)} {x!r} {y!r} 0.0 {qx!r} {qy!r} {qz!r} {qw!r}\n"
            )


def read_kitti(path: str | Path) -> KittiPoses:
    """Read a KITTI pose file (12 row-major entries of each 3x4 pose a line).

    Args:
        path: file path (``.gz`` allowed).

    Returns:
        Positions and rotation matrices in file order.
    """
    bad = _BadLineLog(path)
    rows: list[list[float]] = []
    with _open_text(path) as handle:
        for line_no, fields in _data_lines(handle):
            parsed = _parse_row(fields, n_fields=12, n_stamps=0)
            if isinstance(parsed, str):
                bad.report(line_no, parsed)
                continue
            rows.append(parsed[1])
    bad.finish()
    mats = np.array(rows, dtype=np.float64).reshape(-1, 3, 4)
    return KittiPoses(mats[:, :, 3].copy(), mats[:, :, :3].copy())


def read_relations(path: str | Path) -> Relations:
    """Read a CARMEN ``.relations`` file (``t1 t2 x y z roll pitch yaw`` a line).

    Args:
        path: file path (``.gz`` allowed).

    Returns:
        The relations in file order.
    """
    stamps, values = _read_rows(path, n_fields=8, n_stamps=2)
    return Relations(stamps[:, 0].copy(), stamps[:, 1].copy(), values[:, :3], values[:, 3:6])


def yaw_to_quat_xyzw(yaw: ArrayLike) -> FloatArray:
    """Quaternions of rotations about z.

    Args:
        yaw: ``(N,)`` angles in radians.

    Returns:
        ``(N, 4)`` quaternions ``[qx, qy, qz, qw]``.
    """
    half = 0.5 * np.asarray(yaw, dtype=np.float64).reshape(-1)
    zeros = np.zeros_like(half)
    return np.column_stack([zeros, zeros, np.sin(half), np.cos(half)])


def quat_xyzw_to_yaw(quats_xyzw: ArrayLike) -> FloatArray:
    """Heading of each orientation: the angle of its x axis projected onto the xy plane.

    Args:
        quats_xyzw: ``(N, 4)`` quaternions (need not be unit).

    Returns:
        ``(N,)`` yaw in radians, in (-pi, pi].
    """
    rot = quat_xyzw_to_rotation(quats_xyzw)
    return np.arctan2(rot[:, 1, 0], rot[:, 0, 0])


def quat_xyzw_to_rotation(quats_xyzw: ArrayLike) -> FloatArray:
    """Rotation matrices of quaternions, normalised first.

    Args:
        quats_xyzw: ``(N, 4)`` quaternions ``[qx, qy, qz, qw]``.

    Returns:
        ``(N, 3, 3)`` rotation matrices.
    """
    q = np.asarray(quats_xyzw, dtype=np.float64).reshape(-1, 4)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    x, y, z, w = q.T
    rot = np.empty((len(q), 3, 3))
    rot[:, 0, 0] = 1.0 - 2.0 * (y * y + z * z)
    rot[:, 0, 1] = 2.0 * (x * y - z * w)
    rot[:, 0, 2] = 2.0 * (x * z + y * w)
    rot[:, 1, 0] = 2.0 * (x * y + z * w)
    rot[:, 1, 1] = 1.0 - 2.0 * (x * x + z * z)
    rot[:, 1, 2] = 2.0 * (y * z - x * w)
    rot[:, 2, 0] = 2.0 * (x * z - y * w)
    rot[:, 2, 1] = 2.0 * (y * z + x * w)
    rot[:, 2, 2] = 1.0 - 2.0 * (x * x + y * y)
    return rot

"""Crash-safe save files of the back end: ``<path>`` (.g2o) plus ``<path>.json``.

The JSON sidecar is the authoritative record: it holds the whole graph
(poses, stamps, factors with their kinds), the odom-frame poses of the
keyframes, the open odometry segment, the pending queue, counters and the
parameters. It is written last and in one atomic rename, so a crash at any
moment leaves either the previous complete save or the new one. The ``.g2o``
next to it is the same graph for g2o-speaking tools (written first, also
atomically); it is not needed to resume.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from posegraph_ros.graph import FactorKind, PoseGraph

SIDECAR_FORMAT = "posegraph_ros.backend.save"
SIDECAR_VERSION = 1


class PersistenceError(RuntimeError):
    """A save file is missing, truncated, corrupted or inconsistent."""


def sidecar_path(path: str | Path) -> Path:
    """``<path>.json``."""
    return Path(str(path) + ".json")


def _fsync_dir(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return  # not supported on every platform or file system; the rename still happened
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write(path: Path, write) -> None:
    """Write through ``write(tmp_path)``, fsync, then rename over ``path``.

    Args:
        path: final file.
        write: callable writing the whole content to the path it is given.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        write(tmp)
        with open(tmp, "rb+") as handle:
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    _fsync_dir(path.parent)


def graph_to_dict(graph: PoseGraph) -> dict[str, Any]:
    """JSON-ready arrays of a graph (floats round-trip exactly through JSON)."""
    return {
        "stamps_ns": graph.stamps_ns.tolist(),
        "poses_xyt": graph.poses_xyt.tolist(),
        "fixed": np.flatnonzero(graph.fixed).tolist(),
        "factor_i": graph.factor_i.tolist(),
        "factor_j": graph.factor_j.tolist(),
        "factor_z_xyt": graph.factor_z_xyt.tolist(),
        "factor_info": graph.factor_info.reshape(-1, 9).tolist(),
        "factor_kind": graph.factor_kind.tolist(),
    }


def graph_from_dict(d: dict[str, Any]) -> PoseGraph:
    """Inverse of :func:`graph_to_dict`.

    Raises:
        PersistenceError: missing keys, wrong shapes or non-finite values.
    """
    try:
        poses = np.asarray(d["poses_xyt"], dtype=np.float64).reshape(-1, 3)
        stamps = np.asarray(d["stamps_ns"], dtype=np.int64).reshape(-1)
        fi = np.asarray(d["factor_i"], dtype=np.int64).reshape(-1)
        fj = np.asarray(d["factor_j"], dtype=np.int64).reshape(-1)
        z = np.asarray(d["factor_z_xyt"], dtype=np.float64).reshape(-1, 3)
        info = np.asarray(d["factor_info"], dtype=np.float64).reshape(-1, 3, 3)
        kind = np.asarray(d["factor_kind"], dtype=np.int8).reshape(-1)
        fixed = np.asarray(d.get("fixed", []), dtype=np.int64).reshape(-1)
    except (KeyError, TypeError, ValueError) as exc:
        raise PersistenceError(f"graph record is malformed: {exc}") from exc
    if len(stamps) != len(poses) or not (len(fi) == len(fj) == len(z) == len(info) == len(kind)):
        raise PersistenceError("graph record has inconsistent array lengths")
    if not (np.all(np.isfinite(poses)) and np.all(np.isfinite(z)) and np.all(np.isfinite(info))):
        raise PersistenceError("graph record holds non-finite values")
    if not np.all(np.isin(kind, [int(k) for k in FactorKind])):
        raise PersistenceError("graph record holds unknown factor kinds")
    if len(info) and not _positive_definite(info):
        raise PersistenceError("graph record holds information matrices that are not SPD")
    graph = PoseGraph()
    graph.add_poses(poses, stamps)
    try:
        graph.add_factors(fi, fj, z, info, kind)
        if len(fixed):
            graph.set_fixed(fixed)
    except IndexError as exc:
        raise PersistenceError(f"graph record is inconsistent: {exc}") from exc
    return graph


def _positive_definite(info: np.ndarray) -> bool:
    """True when every ``(M, 3, 3)`` block is symmetric positive definite."""
    scale = np.abs(info).max(axis=(1, 2), keepdims=True)
    if not np.all(np.abs(info - np.transpose(info, (0, 2, 1))) <= 1e-9 * scale):
        return False
    return bool(np.all(np.linalg.eigvalsh(info)[:, 0] > 0.0))


def write_save(path: str | Path, graph: PoseGraph, state: dict[str, Any]) -> None:
    """Write ``path`` (.g2o) and ``path.json`` atomically.

    Args:
        path: the .g2o file; the sidecar is ``<path>.json``.
        graph: the graph to save (a snapshot the caller no longer mutates).
        state: the back end's JSON-ready state (without the graph).
    """
    from posegraph_ros import g2o  # local: only saving needs the writer

    path = Path(path)
    atomic_write(path, lambda tmp: g2o.write_g2o(tmp, graph))
    record = {
        "format": SIDECAR_FORMAT,
        "version": SIDECAR_VERSION,
        "graph": graph_to_dict(graph),
        **state,
    }
    text = json.dumps(record, separators=(",", ":"), allow_nan=False)
    atomic_write(sidecar_path(path), lambda tmp: tmp.write_text(text, encoding="utf-8"))


def read_save(path: str | Path) -> tuple[PoseGraph, dict[str, Any]]:
    """Read a save written by :func:`write_save`.

    Returns:
        ``(graph, state)``.

    Raises:
        PersistenceError: the sidecar is missing, unreadable, of another
            format, or inconsistent.
    """
    side = sidecar_path(path)
    try:
        text = side.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise PersistenceError(f"cannot read save sidecar {side}: {exc}") from exc
    try:
        record = json.loads(text)
    except (json.JSONDecodeError, RecursionError) as exc:
        raise PersistenceError(f"save sidecar {side} is truncated or corrupted: {exc}") from exc
    if not isinstance(record, dict) or record.get("format") != SIDECAR_FORMAT:
        raise PersistenceError(f"{side} is not a posegraph_ros save file")
    if record.get("version") != SIDECAR_VERSION:
        raise PersistenceError(f"{side}: unsupported save version {record.get('version')!r}")
    if not isinstance(record.get("graph"), dict):
        raise PersistenceError(f"{side}: no graph record")
    try:
        graph = graph_from_dict(record.pop("graph"))
    except PersistenceError as exc:
        raise PersistenceError(f"{side}: {exc}") from exc
    return graph, record

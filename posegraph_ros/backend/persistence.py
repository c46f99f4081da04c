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
import math
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from posegraph_ros.backend.config import BackendConfig
from posegraph_ros.backend.keyframes import KeyframeChain
from posegraph_ros.backend.odom_buffer import OdomBuffer
from posegraph_ros.backend.status import PendingInput
from posegraph_ros.core.graph import FactorKind, PoseGraph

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
    except (KeyError, TypeError, ValueError, OverflowError) as exc:  # e.g. a stamp past int64
        raise PersistenceError(f"graph record is malformed: {exc}") from exc
    if len(stamps) != len(poses) or not (len(fi) == len(fj) == len(z) == len(info) == len(kind)):
        raise PersistenceError("graph record has inconsistent array lengths")
    if not (np.all(np.isfinite(poses)) and np.all(np.isfinite(z)) and np.all(np.isfinite(info))):
        raise PersistenceError("graph record holds non-finite values")
    if not np.all(np.isin(kind, [int(k) for k in FactorKind])):
        raise PersistenceError("graph record holds unknown factor kinds")
    if len(info) and not _positive_definite(info, kind == FactorKind.PRIOR):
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


def _positive_definite(info: np.ndarray, semi: NDArray[np.bool_]) -> bool:
    """True when every ``(M, 3, 3)`` block is symmetric positive definite.

    Blocks where ``semi`` (``(M,)``) need only be semi-definite and not zero:
    priors with unknown axes (``prior_axes``).
    """
    scale = np.abs(info).max(axis=(1, 2), keepdims=True)
    if not np.all(np.abs(info - np.transpose(info, (0, 2, 1))) <= 1e-9 * scale):
        return False
    smallest = np.linalg.eigvalsh(info)[:, 0]
    semi_ok = semi & (smallest >= -1e-12 * scale[:, 0, 0]) & (scale[:, 0, 0] > 0.0)
    return bool(np.all((smallest > 0.0) | semi_ok))


def write_save(path: str | Path, graph: PoseGraph, state: dict[str, Any]) -> None:
    """Write ``path`` (.g2o) and ``path.json`` atomically.

    Args:
        path: the .g2o file; the sidecar is ``<path>.json``.
        graph: the graph to save (a snapshot the caller no longer mutates).
        state: the back end's JSON-ready state (without the graph).
    """
    from posegraph_ros.core import g2o  # local: only saving needs the writer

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


# What a well-formed JSON document of the wrong shape raises while it is restored.
RESTORE_ERRORS = (KeyError, TypeError, ValueError, IndexError, AttributeError, OverflowError)


def _finite(name: str, values: Any, shape: tuple[int, ...]) -> NDArray[np.float64]:
    """A float array of a save, reshaped; ValueError when it holds NaN or inf."""
    arr = np.asarray(values, dtype=np.float64).reshape(shape)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"'{name}' holds non-finite values")
    return arr


def _counters(d: Any) -> dict[str, Any]:
    """Saved counters (``received``, ``accepted``, ``rejected``, ...) of str -> int."""
    if d is None:
        d = {}

    def flat(m: Any) -> dict[str, int]:
        return {str(k): int(v) for k, v in dict(m).items()}

    return {
        "received": flat(d.get("received", {})),
        "accepted": flat(d.get("accepted", {})),
        "rejected": {str(k): flat(v) for k, v in dict(d.get("rejected", {})).items()},
        "adjusted": {str(k): flat(v) for k, v in dict(d.get("adjusted", {})).items()},
        "time_events": flat(d.get("time_events", {})),
    }


def _check_chain_links(graph: PoseGraph, indices: NDArray[np.int64], next_factor: Any) -> None:
    """Each chain entry's factor must be the odometry factor to the next entry."""
    n = len(indices)
    if not n:
        return
    if next_factor[-1] != -1:
        raise ValueError("the last chain entry has a next factor")
    links = next_factor[:-1]
    if np.any(links < 0) or np.any(links >= graph.num_factors):
        raise ValueError("chain refers to unknown factors")
    ok = (
        (graph.factor_kind[links] == FactorKind.ODOMETRY)
        & (graph.factor_i[links] == indices[:-1])
        & (graph.factor_j[links] == indices[1:])
    )
    if not np.all(ok):
        raise ValueError("chain factors do not link consecutive keyframes")


def restore_state(graph: PoseGraph, state: dict[str, Any], config: BackendConfig) -> dict[str, Any]:
    """Arrays of a saved state, checked against the graph (ValueError & co. when broken)."""
    n = graph.num_poses
    odom = _finite("odom_xyt", state["odom_xyt"], (n, 3))
    travel = _finite("travel", state["travel"], (n, 2))
    indices = np.asarray(state["chain_indices"], dtype=np.int64).reshape(-1)
    next_factor = np.asarray(state["chain_next_factor"], dtype=np.int64).reshape(-1)
    # Saves from before loaded maps have no map poses: the chain holds every pose.
    map_indices = np.asarray(state.get("map_indices", []), dtype=np.int64).reshape(-1)
    if len(indices) + len(map_indices) != n or len(next_factor) != len(indices):
        raise ValueError("chain and map poses do not add up to the number of poses")
    every = np.concatenate([indices, map_indices])
    if n and (every.min() < 0 or every.max() >= n or len(np.unique(every)) != n):
        raise ValueError("chain or map refers to unknown or repeated poses")
    _check_chain_links(graph, indices, next_factor)
    stamps = graph.stamps_ns[indices]
    if np.any(np.diff(stamps) <= 0) or (len(stamps) and stamps[0] <= 0):
        raise ValueError("chain stamps are not positive and increasing")
    buffer = OdomBuffer(config.odom_buffer_size, round(config.odom_buffer_sec * 1e9))
    buffer.restore(state["odom_buffer"])
    if not (math.isfinite(buffer.total_distance_m) and math.isfinite(buffer.total_rotation_rad)):
        raise ValueError("odometry buffer totals are not finite")
    latest = state.get("latest")
    if latest is not None:
        latest = (
            int(latest["stamp_ns"]),
            _finite("latest.odom_xyt", latest["odom_xyt"], (3,)),
            _finite("latest.travel", latest["travel"], (2,)),
        )
        if len(stamps) and latest[0] < stamps[-1]:
            raise ValueError("latest odometry stamp is older than the newest keyframe")
    pending = [PendingInput.from_dict(d) for d in state.get("pending", [])]
    for item in pending:
        _finite("pending.z_xyt", item.z_xyt, (3,))
        if item.cov_xyt is not None:
            _finite("pending.cov_xyt", item.cov_xyt, (3, 3))
    return {
        "odom_xyt": odom,
        "travel": travel,
        "chain": KeyframeChain.from_arrays(stamps, indices, next_factor),
        "map_indices": map_indices,
        "open_cov": _finite("open_cov", state["open_cov"], (3, 3)),
        "tail_cov": _finite("tail_cov", state["tail_cov"], (3, 3)),
        "latest": latest,
        "odom_buffer": buffer,
        "counters": _counters(state.get("counters")),
        "pending": pending,
        "seen": {
            (str(k), int(si), int(sj)): _finite("seen", z, (3,))
            for k, si, sj, z in state.get("seen", [])
        },
    }


def state_to_dict(
    *,
    odom_xyt: NDArray[np.float64],
    travel: NDArray[np.float64],
    chain: KeyframeChain,
    latest: tuple[int, NDArray[np.float64], NDArray[np.float64]] | None,
    odom_buffer: OdomBuffer,
    open_cov: NDArray[np.float64],
    tail_cov: NDArray[np.float64],
    pending: list[PendingInput],
    seen: dict[tuple[str, int, int], NDArray[np.float64]],
    counters: dict[str, Any],
    config: BackendConfig,
    map_indices: NDArray[np.int64] | None = None,
) -> dict[str, Any]:
    """The back end's JSON-ready state besides the graph (read back by :func:`restore_state`).

    Args:
        odom_xyt: ``(N, 3)`` odom pose of each graph pose.
        travel: ``(N, 2)`` running (distance_m, rotation_rad) at each pose.
        chain: the keyframe chain.
        latest: ``(stamp_ns, odom_xyt (3,), travel (2,))`` of the newest odometry, or None.
        odom_buffer: the odometry buffer.
        open_cov: ``(3, 3)`` covariance of the open odometry segment.
        tail_cov: ``(3, 3)`` map covariance of the newest keyframe.
        pending: queued inputs.
        seen: ``(kind, stamp_i_ns, stamp_j_ns) -> z_xyt`` of inputs already taken.
        counters: ``association.Counters.to_dict()`` output.
        config: parameters in use.
        map_indices: graph indices of the map poses (not on the chain); None = none.
    """
    return {
        "odom_xyt": odom_xyt.tolist(),
        "travel": travel.tolist(),
        "chain_indices": chain.indices.tolist(),
        "chain_next_factor": chain.next_factor.tolist(),
        "latest": None
        if latest is None
        else {"stamp_ns": latest[0], "odom_xyt": latest[1].tolist(), "travel": latest[2].tolist()},
        "odom_buffer": odom_buffer.to_dict(),
        "open_cov": open_cov.tolist(),
        "tail_cov": tail_cov.tolist(),
        "pending": [item.to_dict() for item in pending],
        "seen": [[k[0], k[1], k[2], v.tolist()] for k, v in seen.items()],
        "counters": counters,
        "parameters": config.to_dict(),
        "map_indices": [] if map_indices is None else np.asarray(map_indices).tolist(),
    }

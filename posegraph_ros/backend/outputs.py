"""What the back end publishes: path, latest pose, map->odom and loop-closure edges.

Plain functions on the state they are given (the caller holds the lock).
Map poses are the graph's estimates; odom poses are the odometry at the
same stamps, so ``compose(map, inverse(odom))`` is the map->odom correction.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from posegraph_ros.backend import covariance as cv
from posegraph_ros.backend import keyframes as kf
from posegraph_ros.backend.config import BackendConfig
from posegraph_ros.backend.status import LOOP_CLOSURE, LoopEdges, RejectedLog
from posegraph_ros.core import se2
from posegraph_ros.core.graph import FactorKind, PoseGraph

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Estimate:
    """One immutable snapshot of what the back end publishes, taken under one lock.

    The Path, the latest pose and map->odom of one snapshot come from the same
    solve. Arrays are copies marked read-only.

    Attributes:
        version: ``Backend.graph_version`` of the snapshot.
        path_stamps_ns: ``(K,)`` keyframe stamps plus the latest odometry stamp, ascending.
        path_xyt: ``(K, 3)`` their map poses.
        latest: ``(stamp_ns, pose_xyt (3,), cov_xyt (3, 3))`` of the newest odometry
            in the map frame, None while the graph is empty.
        map_to_odom_xyt: ``(3,)`` the map->odom correction (zero while empty).
        loop_edges: loop edges for markers, None when not asked for.
    """

    version: int
    path_stamps_ns: NDArray[np.int64]
    path_xyt: FloatArray
    latest: tuple[int, FloatArray, FloatArray] | None
    map_to_odom_xyt: FloatArray
    loop_edges: LoopEdges | None = None


def frozen(array: NDArray) -> NDArray:
    """``array`` made read-only (callers pass copies)."""
    array.setflags(write=False)
    return array


def path(
    chain: kf.KeyframeChain,
    poses_xyt: FloatArray,
    latest: tuple[int, FloatArray, FloatArray] | None,
) -> tuple[NDArray[np.int64], FloatArray]:
    """Keyframes at their estimates plus the latest pose when newer, in stamp order.

    Returns:
        ``(stamps_ns (K,), poses_xyt (K, 3))`` in the map frame.
    """
    chain_stamps, n = chain.stamps_ns, len(chain)
    extra = latest is not None and latest[0] > (chain_stamps[-1] if n else 0)
    # One allocation each, the latest pose written in place (no append/vstack copies).
    stamps = np.empty(n + extra, dtype=np.int64)
    poses = np.empty((n + extra, 3))
    stamps[:n] = chain_stamps
    np.take(poses_xyt, chain.indices, axis=0, out=poses[:n])
    if extra:
        assert latest is not None
        stamps[n] = latest[0]
        poses[n] = latest[1]
    return stamps, poses


def open_covariance(
    cfg: BackendConfig, open_cov: FloatArray, latest_travel: FloatArray, tail_travel: FloatArray
) -> FloatArray:
    """``(3, 3)`` covariance of the odometry since the newest keyframe (its frame)."""
    if cfg.covariance_mode == "message":
        return open_cov.copy()
    if cfg.covariance_mode == "fixed":
        return cv.fixed_covariance(cfg)
    d_travel = latest_travel - tail_travel
    return cv.motion_scaled_covariance(cfg, d_travel[0], d_travel[1])


def latest_pose(
    chain: kf.KeyframeChain,
    poses_xyt: FloatArray,
    odom_xyt: FloatArray,
    latest_stamp_ns: int,
    latest_odom_xyt: FloatArray,
    tail_cov: FloatArray,
    open_cov: FloatArray,
) -> tuple[int, FloatArray, FloatArray]:
    """Newest odometry stamp, its map pose and its first-order covariance.

    Args:
        chain: the (non-empty) keyframe chain.
        poses_xyt: ``(N, 3)`` map estimates.
        odom_xyt: ``(N, 3)`` odom pose of each graph pose.
        latest_stamp_ns: stamp of the newest odometry.
        latest_odom_xyt: ``(3,)`` its odom pose.
        tail_cov: ``(3, 3)`` map covariance of the newest keyframe.
        open_cov: ``(3, 3)`` covariance of the odometry since it (:func:`open_covariance`).

    Returns:
        ``(stamp_ns, pose_xyt (3,), cov_xyt (3, 3))``.
    """
    tail = chain.tail_index
    tail_map = poses_xyt[tail].copy()
    stamp = int(latest_stamp_ns)
    if stamp <= chain.tail_stamp_ns:  # the newest odometry is the newest keyframe
        return stamp, tail_map, tail_cov.copy()
    rel = se2.between(odom_xyt[tail], latest_odom_xyt)
    cov = cv.compound_covariance(tail_map, tail_cov, rel, open_cov)
    return stamp, se2.compose(tail_map, rel), cov


def map_to_odom(chain: kf.KeyframeChain, poses_xyt: FloatArray, odom_xyt: FloatArray) -> FloatArray:
    """``(3,)`` T_map_odom = X_map(newest keyframe) * X_odom(newest keyframe)^-1 (0 if empty)."""
    if not len(chain):
        return np.zeros(3)
    tail = chain.tail_index
    return se2.compose(poses_xyt[tail], se2.inverse(odom_xyt[tail]))


def odom_to_map(
    chain: kf.KeyframeChain,
    poses_xyt: FloatArray,
    odom_xyt: FloatArray,
    stamps: NDArray[np.int64],
    odom_at_stamps_xyt: FloatArray,
) -> FloatArray:
    """``(M, 3)`` map poses of odom poses at stamps, corrected by the keyframe before each."""
    if not len(stamps) or not len(chain):
        return np.full((len(stamps), 3), np.nan)
    pos = np.clip(np.searchsorted(chain.stamps_ns, stamps, side="right") - 1, 0, None)
    anchors = chain.indices[pos]
    rel = se2.between(odom_xyt[anchors], odom_at_stamps_xyt)
    return se2.compose(poses_xyt[anchors], rel)


def loop_edges(
    graph: PoseGraph, chain: kf.KeyframeChain, odom_xyt: FloatArray, rejected_log: RejectedLog
) -> LoopEdges:
    """Accepted loop factors and recent rejected closures, as arrays for markers."""
    mask = graph.factor_kind == FactorKind.LOOP
    fi, fj = graph.factor_i[mask], graph.factor_j[mask]
    poses, stamps = graph.poses_xyt, graph.stamps_ns
    entries = [e for e in rejected_log.entries if e[0].kind == LOOP_CLOSURE]
    rej_stamps = np.array(
        [(e[0].stamp_i_ns, e[0].stamp_j_ns) for e in entries], dtype=np.int64
    ).reshape(-1, 2)
    odom_i = np.array([e[1] for e in entries]).reshape(-1, 3)
    odom_j = np.array([e[2] for e in entries]).reshape(-1, 3)
    return LoopEdges(
        # Fancy indexing and column_stack copy already: no further copies.
        accepted_ij=np.column_stack([fi, fj]).astype(np.int64, copy=False),
        accepted_stamps_ns=np.column_stack([stamps[fi], stamps[fj]]).astype(np.int64, copy=False),
        accepted_xyt_i=poses[fi],
        accepted_xyt_j=poses[fj],
        rejected_stamps_ns=rej_stamps,
        rejected_xyt_i=odom_to_map(chain, poses, odom_xyt, rej_stamps[:, 0], odom_i),
        rejected_xyt_j=odom_to_map(chain, poses, odom_xyt, rej_stamps[:, 1], odom_j),
        rejected_reasons=[e[0].reason for e in entries],
    )

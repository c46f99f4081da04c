"""Where a stamp lands in the keyframe chain, splitting odometry factors, and the chi2 gate.

A stamped input (loop closure, prior) names its states by stamp. A stamp
resolves to an existing keyframe (within ``stamp_tolerance_sec``), to a new
pose interpolated from the odometry buffer, to "pending" (odometry has not
reached it) or to a rejection with its reason. Plain functions on the state
they are given; the caller holds the lock and owns the mutation of its arrays.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from posegraph_ros.backend import covariance as cv
from posegraph_ros.backend import keyframes as kf
from posegraph_ros.backend.odom_buffer import OdomBuffer
from posegraph_ros.backend.status import BEFORE_FIRST_POSE, IN_ODOM_GAP
from posegraph_ros.core import geodesic, se2
from posegraph_ros.core.graph import FactorKind, PoseGraph

FloatArray = NDArray[np.float64]
_NAN3 = np.full(3, np.nan)


@dataclass
class Location:
    """Where a stamp lands: an existing pose, a new interpolated one, pending, or rejected."""

    kind: str  # "pose" | "new" | "pending" | "reject"
    stamp_ns: int
    index: int = -1
    reason: str = ""
    chain_pos: int = -1  # insertion position for "new"
    odom_xyt: FloatArray | None = None
    travel: FloatArray | None = None
    map_xyt: FloatArray | None = None


def nearest_keyframe(chain: kf.KeyframeChain, stamp: int, tol_ns: float) -> int | None:
    """Graph index of the keyframe nearest to ``stamp`` within ``tol_ns``, else None."""
    n = len(chain)
    if not n:
        return None
    stamps = chain.stamps_ns
    k = int(np.searchsorted(stamps, stamp))
    best, best_gap = None, math.inf
    for pos in (k - 1, k):
        if 0 <= pos < n:
            gap = abs(int(stamps[pos]) - stamp)
            if gap <= tol_ns and gap < best_gap:
                best, best_gap = pos, gap
    return None if best is None else int(chain.indices[best])


def odom_at(
    buffer: OdomBuffer, chain: kf.KeyframeChain, odom_xyt: FloatArray, stamp: int, tol_ns: float
) -> FloatArray:
    """``(3,)`` odom pose at a stamp from the buffer or a keyframe within tolerance, else NaN."""
    found = buffer.lookup(stamp)
    if found is not None:
        return found[0]
    loc = nearest_keyframe(chain, stamp, tol_ns)
    return odom_xyt[loc].copy() if loc is not None else _NAN3.copy()


def _is_gap_factor(graph: PoseGraph, factor: int, gap_var_xy: float) -> bool:
    """True for an odometry factor made across a gap (it holds the ``odom_gap_sigma_*`` part).

    A gap factor's covariance is its segment's plus the gap covariance, so its
    x-y block's smallest eigenvalue is at least ``gap_var_xy`` (the gap part is
    isotropic); an ordinary factor reaches that only over hundreds of metres.
    """
    z = graph.factor_z_xyt[factor]
    cov = cv.covariance_from_information(graph.factor_info[factor], float(z[2]))
    return bool(np.linalg.eigvalsh(cov[:2, :2])[0] >= gap_var_xy * (1.0 - 1e-9))


def _between_keyframes(
    stamp: int,
    pos: int,
    chain: kf.KeyframeChain,
    buffer: OdomBuffer,
    odom_xyt: FloatArray,
    travel: FloatArray,
    graph: PoseGraph,
    gap_var_xy: float,
) -> tuple[FloatArray, FloatArray] | None:
    """Odom pose and travel at a stamp older than the buffer, from the states around it.

    The states are the chain entry before the stamp and the nearer of the
    chain entry after it and the oldest buffered message. The pose is on the
    SE(2) arc between them at the time fraction, the travel linear in it (so
    the split of the odometry factor gets the same fraction as the buffered
    path would give a robot moving evenly). None when the stamp falls in an
    odometry gap (``gap_var_xy`` > 0 and the factor there is a gap factor).

    Args:
        stamp: the stamp (ns), inside the chain's span or before the buffer.
        pos: insertion position of the stamp in the chain (>= 1).
        chain: keyframe chain.
        buffer: recent odometry (not empty; its oldest stamp is after ``stamp``).
        odom_xyt: ``(N, 3)`` odom pose of each graph pose.
        travel: ``(N, 2)`` running ``(distance_m, rotation_rad)`` of each graph pose.
        graph: the graph (factor covariances for the gap test).
        gap_var_xy: ``odom_gap_sigma_xy_m**2`` when gaps are detected, else 0.
    """
    a = int(chain.indices[pos - 1])
    t_a = int(chain.stamps_ns[pos - 1])
    t_m = buffer.first_stamp_ns
    if pos < len(chain) and (t_m is None or int(chain.stamps_ns[pos]) <= t_m):
        b = int(chain.indices[pos])
        if gap_var_xy > 0.0 and _is_gap_factor(graph, int(chain.next_factor[pos - 1]), gap_var_xy):
            return None  # no odometry was measured inside a gap
        t_b, odom_b, travel_b = int(chain.stamps_ns[pos]), odom_xyt[b], travel[b]
    elif t_m is None:
        return None
    else:
        # A message between keyframe a and the stamp's next keyframe: no gap in between.
        odom_b, travel_b = buffer.lookup(t_m)
        t_b = t_m
    alpha = (stamp - t_a) / (t_b - t_a)
    odom_p = geodesic.geodesic_interpolate(odom_xyt[a], odom_b, np.array([alpha]))[0]
    travel_p = travel[a] + alpha * (travel_b - travel[a])
    return odom_p, travel_p


def locate(
    stamp: int,
    *,
    chain: kf.KeyframeChain,
    buffer: OdomBuffer,
    poses_xyt: FloatArray,
    odom_xyt: FloatArray,
    travel: FloatArray,
    graph: PoseGraph,
    latest_stamp_ns: int | None,
    tol_ns: float,
    max_gap_ns: float,
    gap_var_xy: float,
) -> Location:
    """Resolve a stamp: exact/nearest keyframe, a new interpolated pose, pending or rejected.

    Inside the buffer the pose is interpolated between the two messages
    around the stamp; older (but after the first keyframe) between the chain
    states around it (:func:`_between_keyframes`). Only a stamp before the
    first keyframe, or in an odometry gap, is rejected.

    Args:
        stamp: the stamp (ns).
        chain: keyframe chain.
        buffer: recent odometry.
        poses_xyt: ``(N, 3)`` map estimates.
        odom_xyt: ``(N, 3)`` odom pose of each graph pose.
        travel: ``(N, 2)`` running travel totals of each graph pose.
        graph: the graph (gap test of factors older than the buffer).
        latest_stamp_ns: newest odometry stamp.
        tol_ns: ``stamp_tolerance_sec`` in ns.
        max_gap_ns: ``max_odom_gap_sec`` in ns (<= 0: no gap check).
        gap_var_xy: ``odom_gap_sigma_xy_m**2`` (used when ``max_gap_ns`` > 0).
    """
    if not len(chain):
        return Location("pending", stamp)
    index = nearest_keyframe(chain, stamp, tol_ns)
    if index is not None:
        return Location("pose", stamp, index=index)
    stamps = chain.stamps_ns
    if stamp < stamps[0]:
        return Location("reject", stamp, reason=BEFORE_FIRST_POSE)
    if stamp > latest_stamp_ns:
        return Location("pending", stamp)
    pos = int(np.searchsorted(stamps, stamp))
    found = buffer.lookup(stamp)
    if found is None:
        # Older than the buffer but inside the trajectory: between the keyframes around it.
        gap_var = gap_var_xy if max_gap_ns > 0.0 else 0.0
        found = _between_keyframes(stamp, pos, chain, buffer, odom_xyt, travel, graph, gap_var)
        if found is None:
            return Location("reject", stamp, reason=IN_ODOM_GAP)
    elif max_gap_ns > 0.0 and buffer.spacing_around_ns(stamp) > max_gap_ns:
        # Interpolating across a silence of the odometry would invent the pose.
        return Location("reject", stamp, reason=IN_ODOM_GAP)
    odom_p, travel_p = found
    anchor = int(chain.indices[pos - 1])
    map_p = se2.compose(poses_xyt[anchor], se2.between(odom_xyt[anchor], odom_p))
    return Location("new", stamp, chain_pos=pos, odom_xyt=odom_p, travel=travel_p, map_xyt=map_p)


def map_pose_of(poses_xyt: FloatArray, loc: Location) -> FloatArray:
    """``(3,)`` map pose of a located state ("pose" or "new")."""
    return poses_xyt[loc.index].copy() if loc.kind == "pose" else loc.map_xyt


def split_odometry_factor(
    graph: PoseGraph,
    chain: kf.KeyframeChain,
    odom_xyt: FloatArray,
    travel: FloatArray,
    loc: Location,
    p: int,
) -> None:
    """Split factor a->b around the new pose p (already in the graph) at ``loc``.

    Factor a->b becomes a->p and a new factor p->b is added; each gets its
    fraction of a->b's covariance by motion (see ``covariance.split_covariance``),
    so the chain keeps the information it had. ``odom_xyt``/``travel`` must
    already hold p's row.
    """
    pos = loc.chain_pos
    a = int(chain.indices[pos - 1])
    b = int(chain.indices[pos])
    factor = int(chain.next_factor[pos - 1])
    z_ab = graph.factor_z_xyt[factor].copy()
    cov_ab = cv.covariance_from_information(graph.factor_info[factor], z_ab[2])
    z_ap = se2.between(odom_xyt[a], loc.odom_xyt)
    z_pb = se2.between(loc.odom_xyt, odom_xyt[b])
    fraction = kf.split_fraction(
        travel[a],
        loc.travel,
        travel[b],
        int(graph.stamps_ns[a]),
        loc.stamp_ns,
        int(graph.stamps_ns[b]),
    )
    cov_ap, cov_pb = cv.split_covariance(cov_ab, z_ap, fraction)
    # Rewrite a->b in place as a->p.
    graph.set_factor(factor, j=p, z_xyt=z_ap, info=cv.information_from_covariance(cov_ap, z_ap[2]))
    factor_pb = graph.add_factor(
        p, b, z_pb, cv.information_from_covariance(cov_pb, z_pb[2]), FactorKind.ODOMETRY
    )
    chain.insert(pos, loc.stamp_ns, p, factor_pb)


def _gate_index(chain: kf.KeyframeChain, loc: Location) -> int:
    """Graph pose whose uncertainty stands for a state: itself, or the keyframe before it."""
    if loc.kind == "pose":
        return loc.index
    return int(chain.indices[loc.chain_pos - 1])


def gate_chi2(
    graph: PoseGraph,
    chain: kf.KeyframeChain,
    loc_i: Location,
    loc_j: Location,
    z: FloatArray,
    info: FloatArray,
) -> float:
    """Squared Mahalanobis distance of a candidate closure (``gating``), graph untouched.

    The residual is taken at the states' map poses (interpolated ones
    included); the pose uncertainty is the joint marginal of the graph
    poses at the states, or of the keyframe before a state not yet in the
    graph (its odometry since then is left out: a slightly stricter gate).
    Without a usable marginal (singular information) only the closure's own
    covariance counts, which is stricter as well.

    Args:
        graph: the graph (its current estimate).
        chain: keyframe chain.
        loc_i: located state i.
        loc_j: located state j.
        z: ``(3,)`` measured pose of j in frame i.
        info: ``(3, 3)`` its information.
    """
    # Imported here: gating pulls in scipy.stats, which only a gated back end needs.
    from posegraph_ros.core import gating

    poses_xyt = graph.poses_xyt
    pair = np.array([[_gate_index(chain, loc_i)], [_gate_index(chain, loc_j)]])
    try:
        joint = gating.joint_marginals(graph, poses_xyt, pair[0], pair[1])
    except (ArithmeticError, ValueError, RuntimeError):  # singular: see the docstring
        joint = np.zeros((1, 6, 6))
    states_xyt = np.stack([map_pose_of(poses_xyt, loc_i), map_pose_of(poses_xyt, loc_j)])
    e, cov = gating.relative_residual_covariance(
        states_xyt, np.array([0]), np.array([1]), z[None], joint
    )
    return float(gating.mahalanobis_chi2(e, info[None], cov)[0])

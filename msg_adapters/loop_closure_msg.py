"""``posegraph_msgs/LoopClosure`` <-> plain values (rclpy and rosbags messages alike).

Also the ``posegraph_msgs/LoopClosureDecision`` of the echo topics (a closure,
accepted or not, and the reason).

The typed message carries the two stamps as ``builtin_interfaces/Time``, the
pose of j in i's frame with its 6x6 covariance, an optional score and a source
name; decoding applies the same checks as the ``nav_msgs/Odometry`` convention
(:func:`msg_adapters.inputs.loop_closure_from_msg`) and returns the same
:class:`~msg_adapters.inputs.LoopClosure`, so the back end sees one type.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from msg_adapters.construct import field_class, make
from msg_adapters.conversions import (
    AdapterError,
    ns_to_sec_nanosec,
    planar_block,
    planar_covariance,
    pose_msg_to_xyt,
    stamp_to_ns,
)
from msg_adapters.inputs import LoopClosure, orientation_xyzw
from msg_adapters.outputs import fill_pose_with_covariance


def loop_closure_from_typed_msg(msg: Any) -> LoopClosure:
    """Decode a ``posegraph_msgs/LoopClosure``.

    Returns:
        stamps in ns, ``z_xyt`` ``(3,)`` [m, m, rad], ``cov_xyt`` ``(3, 3)`` in
        frame i (None when the message marks it unknown), ``score`` (None when
        ``has_score`` is false) and ``source``.

    Raises:
        AdapterError: stamp_i not older than stamp_j (``stamp_order``), a
            non-finite pose or score (``non_finite``), a non-finite covariance
            (``bad_covariance``) or a zero quaternion (``zero_quaternion``).
    """
    stamp_i = stamp_to_ns(msg.stamp_i)
    stamp_j = stamp_to_ns(msg.stamp_j)
    if stamp_i >= stamp_j:
        raise AdapterError(
            f"stamp_i ({stamp_i}) is not older than stamp_j ({stamp_j})", "stamp_order"
        )
    score: float | None = None
    if msg.has_score:
        score = float(msg.score)
        if not math.isfinite(score):
            reason = f"score {score} is not finite (clear has_score instead)"
            raise AdapterError(reason, "non_finite")
    return LoopClosure(
        stamp_i_ns=stamp_i,
        stamp_j_ns=stamp_j,
        z_xyt=pose_msg_to_xyt(msg.pose.pose),
        cov_xyt=planar_covariance(msg.pose.covariance),
        score=score,
        source=str(msg.source),
        # As received, for the back end's covariance repair and quaternion checks.
        cov_block_xyt=planar_block(msg.pose.covariance),
        quaternion_xyzw=orientation_xyzw(msg.pose.pose),
    )


def typed_loop_closure_msg(
    msg_cls: type,
    stamp_i_ns: int,
    stamp_j_ns: int,
    z_xyt: ArrayLike,
    cov_xyt: ArrayLike | None = None,
    score: float | None = None,
    source: str = "",
) -> Any:
    """Build a ``posegraph_msgs/LoopClosure`` (inverse of :func:`loop_closure_from_typed_msg`).

    Args:
        msg_cls: the LoopClosure class (rclpy, or rosbags from a typestore with
            :func:`msg_adapters.register_posegraph_types` applied).
        stamp_i_ns: stamp of the older state i.
        stamp_j_ns: stamp of the newer state j.
        z_xyt: ``(3,)`` pose of j in the frame of i [m, m, rad].
        cov_xyt: ``(3, 3)`` covariance in frame i at the x, y, yaw entries of
            the 6x6; None writes all zeros ("unknown").
        score: front-end confidence; None clears ``has_score``.
        source: what produced the closure.

    Raises:
        ValueError: a stamp outside ``builtin_interfaces/Time``.
    """
    time_cls = field_class(msg_cls, "stamp_i")
    stamps = []
    for stamp_ns in (stamp_i_ns, stamp_j_ns):
        sec, nanosec = ns_to_sec_nanosec(stamp_ns)
        stamps.append(make(time_cls, sec=sec, nanosec=nanosec))
    pose = fill_pose_with_covariance(msg_cls, z_xyt, cov_xyt)
    return make(
        msg_cls,
        stamp_i=stamps[0],
        stamp_j=stamps[1],
        pose=pose,
        has_score=score is not None,
        score=0.0 if score is None else float(score),
        source=str(source),
    )


def loop_closure_decision_msg(
    decision_cls: type,
    stamp_i_ns: int,
    stamp_j_ns: int,
    z_xyt: ArrayLike,
    cov_xyt: ArrayLike | None,
    accepted: bool,
    reason: str,
    score: float | None = None,
    source: str = "",
) -> Any:
    """Build a ``posegraph_msgs/LoopClosureDecision`` (the echo of a decided closure).

    Args:
        decision_cls: the LoopClosureDecision class (rclpy, or rosbags as for
            :func:`typed_loop_closure_msg`).
        stamp_i_ns: stamp of state i; one outside ``builtin_interfaces/Time``
            (a stamp id of 19 digits) is written as 0.
        stamp_j_ns: stamp of state j, likewise.
        z_xyt: ``(3,)`` pose of j in i's frame (may be NaN: it was not a pose).
        cov_xyt: ``(3, 3)`` covariance, None for all zeros.
        accepted: True when the closure became a factor.
        reason: ``"ok"`` or the rejection reason (the diagnostics vocabulary).
        score: as received (None: ``has_score`` false).
        source: as received.
    """
    stamps = [s if _fits_time(s) else 0 for s in (stamp_i_ns, stamp_j_ns)]
    closure = typed_loop_closure_msg(
        field_class(decision_cls, "loop_closure"), *stamps, z_xyt, cov_xyt, score, source
    )
    return make(decision_cls, loop_closure=closure, accepted=bool(accepted), reason=str(reason))


def loop_event_decision_msg(decision_cls: type, event: Any) -> Any:
    """:func:`loop_closure_decision_msg` of a decided closure given as one object.

    Args:
        decision_cls: the LoopClosureDecision class.
        event: has ``stamp_i_ns``, ``stamp_j_ns``, ``z_xyt``, ``cov_xyt``,
            ``accepted``, ``reason``, ``score`` and ``source`` (the back end's
            ``LoopEvent``).
    """
    return loop_closure_decision_msg(
        decision_cls,
        event.stamp_i_ns,
        event.stamp_j_ns,
        event.z_xyt,
        event.cov_xyt,
        event.accepted,
        event.reason,
        event.score,
        event.source,
    )


def refused_loop_closure_decision_msg(decision_cls: type, msg: Any, reason: str) -> Any:
    """The rejected echo of a closure that could not be read, from the message as received.

    A ``posegraph_msgs/LoopClosure`` is carried unchanged. For the
    ``nav_msgs/Odometry`` convention (its stamp ids were unreadable):
    ``stamp_i`` 0, ``stamp_j`` the header stamp, the pose and covariance as
    received (``Odometry.pose`` is a ``geometry_msgs/PoseWithCovariance`` too),
    no score, empty source.
    """
    closure_cls = field_class(decision_cls, "loop_closure")
    if hasattr(msg, "stamp_i"):
        closure = msg
    else:
        time_cls = field_class(closure_cls, "stamp_i")
        stamp = msg.header.stamp
        pose_cov_cls = field_class(closure_cls, "pose")
        pose_cls = field_class(pose_cov_cls, "pose")
        p, q = msg.pose.pose.position, msg.pose.pose.orientation
        # Copied field by field: the received objects may be of another class family.
        pose = make(
            pose_cov_cls,
            pose=make(
                pose_cls,
                position=make(field_class(pose_cls, "position"), x=p.x, y=p.y, z=p.z),
                orientation=make(field_class(pose_cls, "orientation"), x=q.x, y=q.y, z=q.z, w=q.w),
            ),
            covariance=np.asarray(msg.pose.covariance, dtype=np.float64).reshape(36),
        )
        closure = make(
            closure_cls,
            stamp_i=make(time_cls, sec=0, nanosec=0),
            stamp_j=make(time_cls, sec=int(stamp.sec), nanosec=int(stamp.nanosec)),
            pose=pose,
            has_score=False,
            score=0.0,
            source="",
        )
    return make(decision_cls, loop_closure=closure, accepted=False, reason=str(reason))


def _fits_time(stamp_ns: int) -> bool:
    try:
        ns_to_sec_nanosec(stamp_ns)
    except ValueError:
        return False
    return True

"""``posegraph_msgs/LoopClosure`` <-> plain values (rclpy and rosbags messages alike).

The typed message carries the two stamps as ``builtin_interfaces/Time``, the
pose of j in i's frame with its 6x6 covariance, an optional score and a source
name; decoding applies the same checks as the ``nav_msgs/Odometry`` convention
(:func:`msg_adapters.inputs.loop_closure_from_msg`) and returns the same
:class:`~msg_adapters.inputs.LoopClosure`, so the back end sees one type.
"""

from __future__ import annotations

import math
from typing import Any

from numpy.typing import ArrayLike

from msg_adapters.construct import field_class, make
from msg_adapters.conversions import (
    AdapterError,
    ns_to_sec_nanosec,
    planar_block,
    planar_covariance,
    planar_to_covariance36,
    pose_msg_to_xyt,
    stamp_to_ns,
)
from msg_adapters.inputs import LoopClosure, orientation_xyzw
from msg_adapters.outputs import fill_pose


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
    pose_cov_cls = field_class(msg_cls, "pose")
    pose = make(
        pose_cov_cls,
        pose=fill_pose(field_class(pose_cov_cls, "pose"), z_xyt),
        covariance=planar_to_covariance36(cov_xyt),
    )
    return make(
        msg_cls,
        stamp_i=stamps[0],
        stamp_j=stamps[1],
        pose=pose,
        has_score=score is not None,
        score=0.0 if score is None else float(score),
        source=str(source),
    )

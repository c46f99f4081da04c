"""Incoming messages -> core arrays: odometry, loop closures, pose priors.

Every function reads fields by name only, so rclpy and rosbags messages both
work. Malformed input raises :class:`AdapterError` with a short reason the node
logs (throttled) and counts; nothing here has side effects.
"""

from __future__ import annotations

import re
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from msg_adapters.conversions import (
    AdapterError,
    covariance_problem,
    is_unknown_covariance,
    planar_block,
    planar_covariance,
    pose_msg_to_xyt,
    stamp_to_ns,
)

FloatArray = NDArray[np.float64]

# A stamp id is a plain non-negative decimal integer of nanoseconds; signs,
# decimal points and exponents are refused so a frame name never parses by accident.
_STAMP_ID = re.compile(r"[0-9]{1,19}")
_INT64_MAX = 2**63 - 1


class OdometrySample(NamedTuple):
    """One odometry message in core units.

    ``cov_xyt`` is None when the message gives none (all zero, or a diagonal
    entry <= 0) or a non-finite one; ``cov_problem`` then says which ("" if fine).
    ``cov_block_xyt`` is the ``(3, 3)`` x, y, yaw block exactly as received (None
    when the decoder skipped the covariance), for checks that count repairs.
    ``quaternion_xyzw`` is the orientation as received, for the planarity and
    unit-norm checks of the back end.
    """

    stamp_ns: int
    pose_xyt: FloatArray
    cov_xyt: FloatArray | None
    frame_id: str
    child_frame_id: str
    cov_problem: str
    quaternion_xyzw: tuple[float, float, float, float] | None = None
    cov_block_xyt: FloatArray | None = None


class LoopClosure(NamedTuple):
    """A relative pose of state j in the frame of state i (stamps in ns).

    ``score`` and ``source`` come only with the typed ``posegraph_msgs/LoopClosure``
    (None and ``""`` for the ``nav_msgs/Odometry`` convention).
    ``cov_xyt`` is the usable covariance (None: unknown); ``cov_block_xyt`` the
    ``(3, 3)`` x, y, yaw block as received and ``quaternion_xyzw`` the
    orientation as received, for the back end's checks and repairs.
    """

    stamp_i_ns: int
    stamp_j_ns: int
    z_xyt: FloatArray
    cov_xyt: FloatArray | None
    score: float | None = None
    source: str = ""
    cov_block_xyt: FloatArray | None = None
    quaternion_xyzw: tuple[float, float, float, float] | None = None


class PosePrior(NamedTuple):
    """An absolute pose measurement in the map frame.

    ``frame_id``, ``cov_block_xyt`` and ``quaternion_xyzw`` as received, for the
    back end's checks (as :class:`LoopClosure`).
    """

    stamp_ns: int
    pose_xyt: FloatArray
    cov_xyt: FloatArray | None
    frame_id: str = ""
    cov_block_xyt: FloatArray | None = None
    quaternion_xyzw: tuple[float, float, float, float] | None = None


def orientation_xyzw(pose_msg: Any) -> tuple[float, float, float, float]:
    """``(x, y, z, w)`` of a ``geometry_msgs/Pose``-like object's orientation."""
    q = pose_msg.orientation
    return float(q.x), float(q.y), float(q.z), float(q.w)


def normalize_frame_id(frame_id: str) -> str:
    """Frame name without surrounding blanks or a leading ``/`` (ROS 1 style)."""
    return frame_id.strip().lstrip("/")


def odometry_from_msg(msg: Any) -> OdometrySample:
    """Convert a ``nav_msgs/Odometry``.

    Raises:
        AdapterError: non-finite pose or zero quaternion.
    """
    return odometry_sample(
        stamp_to_ns(msg.header.stamp),
        pose_msg_to_xyt(msg.pose.pose),
        msg.pose.covariance,
        msg.header.frame_id,
        msg.child_frame_id,
        orientation_xyzw(msg.pose.pose),
    )


def odometry_sample(
    stamp_ns: int,
    pose_xyt: FloatArray,
    covariance36: Any,
    frame_id: str,
    child_frame_id: str,
    quaternion_xyzw: tuple[float, float, float, float] | None = None,
) -> OdometrySample:
    """OdometrySample of decoded fields (shared by the message and the CDR decoders).

    Args:
        stamp_ns: header stamp.
        pose_xyt: ``(3,)`` validated planar pose.
        covariance36: ``(36,)`` row-major pose covariance.
        frame_id: header frame.
        child_frame_id: child frame.
        quaternion_xyzw: orientation ``(x, y, z, w)`` as received.
    """
    block = planar_block(covariance36)
    cov: FloatArray | None = None
    problem = covariance_problem(block)
    if not problem and is_unknown_covariance(block):
        problem = "covariance unknown"
    elif not problem:
        cov = 0.5 * (block + block.T)
    return OdometrySample(
        stamp_ns=stamp_ns,
        pose_xyt=pose_xyt,
        cov_xyt=cov,
        frame_id=normalize_frame_id(frame_id),
        child_frame_id=normalize_frame_id(child_frame_id),
        cov_problem=problem,
        quaternion_xyzw=quaternion_xyzw,
        cov_block_xyt=block,
    )


def parse_stamp_id(text: str, field: str) -> int:
    """Parse a decimal-nanoseconds stamp id.

    Args:
        text: the id, e.g. ``"1702312345123456789"``.
        field: the message field it came from, for the error reason.

    Raises:
        AdapterError: not a plain non-negative decimal integer within int64.
    """
    stripped = text.strip()
    if not _STAMP_ID.fullmatch(stripped) or int(stripped) > _INT64_MAX:
        shown = text if len(text) <= 40 else text[:37] + "..."
        raise AdapterError(f"{field} {shown!r} is not a decimal nanosecond stamp", "malformed_id")
    return int(stripped)


def loop_closure_from_msg(msg: Any) -> LoopClosure:
    """Decode a loop closure in the ``nav_msgs/Odometry`` wire convention.

    ``header.frame_id`` is t_i; ``child_frame_id`` is t_j, and when empty
    ``header.stamp`` is. When both are present the explicit id wins, since it is
    the association key a front end sets on purpose.

    Raises:
        AdapterError: malformed ids, t_i not older than t_j, a non-finite pose or
            covariance, or a zero quaternion.
    """
    stamp_i = parse_stamp_id(msg.header.frame_id, "frame_id")
    child = msg.child_frame_id
    stamp_j = parse_stamp_id(child, "child_frame_id") if child.strip() else None
    if stamp_j is None:
        stamp_j = stamp_to_ns(msg.header.stamp)
    if stamp_i >= stamp_j:
        raise AdapterError(
            f"stamp of state i ({stamp_i}) is not older than of state j ({stamp_j})", "stamp_order"
        )
    return LoopClosure(
        stamp_i_ns=stamp_i,
        stamp_j_ns=stamp_j,
        z_xyt=pose_msg_to_xyt(msg.pose.pose),
        cov_xyt=planar_covariance(msg.pose.covariance),
        cov_block_xyt=planar_block(msg.pose.covariance),
        quaternion_xyzw=orientation_xyzw(msg.pose.pose),
    )


def pose_prior_from_msg(msg: Any, map_frame: str | None = "map") -> PosePrior:
    """Decode a ``geometry_msgs/PoseWithCovarianceStamped`` prior.

    Args:
        msg: the message.
        map_frame: the frame the prior must be in; None leaves the frame to the
            caller (the back end checks it against its configuration).

    Raises:
        AdapterError: frame is not ``map_frame``, non-finite pose or covariance.
    """
    raw_frame = str(msg.header.frame_id)
    frame = normalize_frame_id(raw_frame)
    if map_frame is not None and frame != normalize_frame_id(map_frame):
        raise AdapterError(f"prior frame {frame!r} is not {map_frame!r}", "wrong_frame")
    return PosePrior(
        stamp_ns=stamp_to_ns(msg.header.stamp),
        pose_xyt=pose_msg_to_xyt(msg.pose.pose),
        cov_xyt=planar_covariance(msg.pose.covariance),
        frame_id=raw_frame,
        cov_block_xyt=planar_block(msg.pose.covariance),
        quaternion_xyzw=orientation_xyzw(msg.pose.pose),
    )

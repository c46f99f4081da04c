"""Checks of incoming data that the message adapters leave to the back end.

The adapters turn messages into arrays and refuse what cannot be converted
(NaN, zero quaternion, malformed ids). What depends on the configuration --
the frames, how far from unit a quaternion may be, how tilted a "planar" pose
may be -- is checked here, so the back end (and through it the node and the
replay) applies one policy. Everything is scalar ``math``: these run once per
odometry message, where small numpy calls would cost more than the arithmetic.

Policy (the README documents it):

- quaternion: non-finite -> ``nonfinite_pose``; norm below 1e-6 ->
  ``zero_quaternion``; ``| |q| - 1 |`` above ``quaternion_norm_tolerance`` ->
  ``non_unit_quaternion``; otherwise it is normalized (the heading does not
  depend on the scale).
- planarity: roll or pitch (ZYX) of the normalized quaternion beyond
  ``max_tilt_rad`` -> ``not_planar``.
- frames: a non-empty frame id that differs from the configured one (after
  dropping a leading ``/``) -> ``wrong_frame`` / ``wrong_child_frame``; an empty
  id means "not stated" and is accepted for odometry (many drivers and bag
  converters leave it empty); a prior must state ``map_frame``.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import msg_adapters as ma
from posegraph_ros.association import (
    MALFORMED_ID,
    MALFORMED_MESSAGE,
    NON_UNIT_QUATERNION,
    NONFINITE_COVARIANCE,
    NONFINITE_POSE,
    NOT_PLANAR,
    SELF_LOOP,
    STAMP_ORDER,
    WRONG_CHILD_FRAME,
    WRONG_FRAME,
    ZERO_QUATERNION,
)
from posegraph_ros.config import Config

# Below this norm a quaternion carries no orientation (as msg_adapters decides).
MIN_QUATERNION_NORM = 1e-6


def quaternion_problem(quaternion_xyzw: Any, config: Config) -> tuple[str, str]:
    """Why an orientation is unusable for a planar pose.

    Args:
        quaternion_xyzw: ``(4,)`` quaternion ``[x, y, z, w]`` (any sequence).
        config: ``quaternion_norm_tolerance`` and ``max_tilt_rad``.

    Returns:
        ``("", "")`` when usable, else ``(reason, detail)``.
    """
    try:
        x, y, z, w = (float(v) for v in quaternion_xyzw)
    except (TypeError, ValueError):
        return NONFINITE_POSE, f"quaternion {quaternion_xyzw!r} is not 4 numbers"
    norm_sq = x * x + y * y + z * z + w * w
    if not math.isfinite(norm_sq):
        return NONFINITE_POSE, "quaternion is not finite"
    norm = math.sqrt(norm_sq)
    if norm < MIN_QUATERNION_NORM:
        return ZERO_QUATERNION, "quaternion is zero"
    if abs(norm - 1.0) > config.quaternion_norm_tolerance:
        return (
            NON_UNIT_QUATERNION,
            f"|q| = {norm:.6g} is beyond quaternion_norm_tolerance "
            f"{config.quaternion_norm_tolerance:g} of 1",
        )
    x, y, z, w = x / norm, y / norm, z / norm, w / norm
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    limit = config.max_tilt_rad
    if abs(roll) > limit or abs(pitch) > limit:
        return (
            NOT_PLANAR,
            f"roll {roll:.3f} rad / pitch {pitch:.3f} rad beyond max_tilt_rad {limit:g}",
        )
    return "", ""


def _bare(frame_id: str) -> str:
    """Frame name without surrounding blanks or a leading ``/`` (ROS 1 style)."""
    return frame_id.strip().lstrip("/")


def frame_problem(
    frame_id: Any, expected: str, reason: str = WRONG_FRAME, allow_empty: bool = True
) -> tuple[str, str]:
    """Whether a frame id names the configured frame.

    Args:
        frame_id: the message's frame id, or None when the caller has none (not checked).
        expected: the configured frame.
        reason: reason to report on a mismatch.
        allow_empty: True to accept an empty id as "not stated".

    Returns:
        ``("", "")`` when acceptable, else ``(reason, detail)``.
    """
    if frame_id is None:
        return "", ""
    if not isinstance(frame_id, str):
        return reason, f"frame id {frame_id!r} is not a string"
    bare = _bare(frame_id)
    if bare == _bare(expected) or (allow_empty and not bare):
        return "", ""
    return reason, f"frame {frame_id!r} is not the configured {expected!r}"


def odometry_frames_problem(frame_id: Any, child_frame_id: Any, config: Config) -> tuple[str, str]:
    """``header.frame_id`` must be ``odom_frame`` and ``child_frame_id`` ``base_frame``."""
    why = frame_problem(frame_id, config.odom_frame, WRONG_FRAME)
    if why[0]:
        return why
    return frame_problem(child_frame_id, config.base_frame, WRONG_CHILD_FRAME)


def prior_frame_problem(frame_id: Any, config: Config) -> tuple[str, str]:
    """A prior must be stated in ``map_frame`` (an empty id is ambiguous: refused)."""
    return frame_problem(frame_id, config.map_frame, WRONG_FRAME, allow_empty=False)


def orientation_xyzw(pose_msg: Any) -> tuple[float, float, float, float]:
    """``(x, y, z, w)`` of a ``geometry_msgs/Pose``-like object's orientation."""
    q = pose_msg.orientation
    return float(q.x), float(q.y), float(q.z), float(q.w)


# ------------------------------------------------------------ whole messages
class Decoded(NamedTuple):
    """A message turned into back-end call arguments, or the reason it cannot be.

    Attributes:
        args: positional arguments of the ``Backend.add_*`` method.
        kwargs: keyword arguments (frames, quaternion) for its checks.
        reason: "" when decoded, else the rejection reason.
        detail: what was wrong, for the log.
    """

    args: tuple
    kwargs: dict
    reason: str = ""
    detail: str = ""


# msg_adapters' AdapterError codes -> the back end's reason vocabulary.
_ADAPTER_REASONS = {
    "non_finite": NONFINITE_POSE,
    "bad_covariance": NONFINITE_COVARIANCE,
    "zero_quaternion": ZERO_QUATERNION,
    "malformed_id": MALFORMED_ID,
    "stamp_order": STAMP_ORDER,
    "wrong_frame": WRONG_FRAME,
    "malformed_cdr": MALFORMED_MESSAGE,
}
# What reading a message with missing or mistyped fields can raise.
_FIELD_ERRORS = (AttributeError, TypeError, ValueError, OverflowError, IndexError, KeyError)


def _refused(exc: Exception) -> Decoded:
    if isinstance(exc, ma.AdapterError):
        return Decoded((), {}, _ADAPTER_REASONS.get(exc.code, exc.code), exc.reason)
    return Decoded((), {}, MALFORMED_MESSAGE, f"unreadable message ({type(exc).__name__}: {exc})")


def _odometry_args(sample: ma.OdometrySample, config: Config) -> Decoded:
    """``Backend.add_odometry`` arguments of a decoded sample, frames and quaternion included.

    In ``message`` covariance mode the planar block is passed on as received,
    so the back end applies (and counts) its covariance policy.
    """
    cov = sample.cov_block_xyt if config.covariance_mode == "message" else None
    return Decoded(
        (sample.stamp_ns, sample.pose_xyt, cov),
        {
            "frame_id": sample.frame_id,
            "child_frame_id": sample.child_frame_id,
            "quaternion_xyzw": sample.quaternion_xyzw,
        },
    )


def decode_odometry(msg: Any, config: Config) -> Decoded:
    """``nav_msgs/Odometry`` (rclpy or rosbags) -> ``Backend.add_odometry`` arguments."""
    try:
        sample = ma.odometry_from_msg(msg)
    except _FIELD_ERRORS as exc:  # AdapterError is a ValueError
        return _refused(exc)
    return _odometry_args(sample, config)


def decode_odometry_cdr(data: bytes, config: Config) -> Decoded:
    """Serialized ``nav_msgs/Odometry`` (a raw subscription's bytes) -> ``add_odometry`` args.

    The same checks and arguments as :func:`decode_odometry` of the decoded message;
    the covariance is read only in ``message`` mode (the other modes ignore it).
    """
    try:
        sample = ma.decode_odometry_cdr(data, with_covariance=config.covariance_mode == "message")
    except _FIELD_ERRORS as exc:
        return _refused(exc)
    return _odometry_args(sample, config)


def _equal_stamp_ids(msg: Any) -> bool:
    """True when a loop closure's two stamps are one (a self-loop, not a mis-ordering)."""
    try:
        stamp_i = ma.parse_stamp_id(msg.header.frame_id, "frame_id")
        child = msg.child_frame_id
        if child.strip():
            return stamp_i == ma.parse_stamp_id(child, "child_frame_id")
        return stamp_i == ma.stamp_to_ns(msg.header.stamp)
    except _FIELD_ERRORS:
        return False


def decode_loop_closure(msg: Any, config: Config) -> Decoded:
    """Loop closure in the ``nav_msgs/Odometry`` wire convention -> ``add_loop_closure`` args."""
    try:
        closure = ma.loop_closure_from_msg(msg)
        quaternion = orientation_xyzw(msg.pose.pose)
        cov = ma.planar_block(msg.pose.covariance)
    except _FIELD_ERRORS as exc:
        decoded = _refused(exc)
        if decoded.reason == STAMP_ORDER and _equal_stamp_ids(msg):
            return decoded._replace(reason=SELF_LOOP)
        return decoded
    return Decoded(
        (closure.stamp_i_ns, closure.stamp_j_ns, closure.z_xyt, cov),
        {"quaternion_xyzw": quaternion},
    )


def decode_pose_prior(msg: Any, config: Config) -> Decoded:
    """``geometry_msgs/PoseWithCovarianceStamped`` -> ``add_pose_prior`` arguments."""
    try:
        prior = ma.pose_prior_from_msg(msg, config.map_frame)
        quaternion = orientation_xyzw(msg.pose.pose)
        cov = ma.planar_block(msg.pose.covariance)
        frame = str(msg.header.frame_id)
    except _FIELD_ERRORS as exc:
        return _refused(exc)
    return Decoded(
        (prior.stamp_ns, prior.pose_xyt, cov), {"frame_id": frame, "quaternion_xyzw": quaternion}
    )

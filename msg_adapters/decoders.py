"""Whole incoming messages -> plain values for the back end, or why they cannot be read.

The readers of ``inputs`` and ``cdr`` raise on what cannot be converted (NaN,
a zero quaternion, malformed ids or bytes, missing fields). The functions here
catch that and return a :class:`Refused` naming the reason in the back end's
vocabulary (the keys of ``Backend.diagnostics()["rejected"]``), so every
transport (node, replay, ``bag_convert check``) counts an unreadable message
the same way (``Backend.refuse``). What depends on the configuration -- frames,
how far from unit a quaternion may be, tilt, covariance repair -- is not
checked here: the values carry what was received and the back end decides.
"""

from __future__ import annotations

from typing import Any, NamedTuple

from msg_adapters.cdr import decode_odometry_cdr
from msg_adapters.conversions import AdapterError, stamp_to_ns
from msg_adapters.inputs import (
    LoopClosure,
    OdometrySample,
    PosePrior,
    loop_closure_from_msg,
    odometry_from_msg,
    parse_stamp_id,
    pose_prior_from_msg,
)
from msg_adapters.loop_closure_msg import loop_closure_from_typed_msg

# AdapterError codes -> the back end's rejection reasons.
REFUSAL_REASONS = {
    "non_finite": "nonfinite_pose",
    "bad_covariance": "nonfinite_covariance",
    "zero_quaternion": "zero_quaternion",
    "malformed_id": "malformed_id",
    "stamp_order": "stamp_order",
    "wrong_frame": "wrong_frame",
    "malformed_cdr": "malformed_message",
}
MALFORMED_MESSAGE = "malformed_message"
SELF_LOOP = "self_loop"
# What reading a message with missing or mistyped fields can raise (AdapterError is a ValueError).
_FIELD_ERRORS = (AttributeError, TypeError, ValueError, OverflowError, IndexError, KeyError)


class Refused(NamedTuple):
    """A message that could not be read into values.

    Attributes:
        reason: the back end's rejection reason (``REFUSAL_REASONS`` values,
            ``malformed_message``, ``self_loop``).
        detail: what was wrong, for the log.
    """

    reason: str
    detail: str


def _refused(exc: Exception) -> Refused:
    if isinstance(exc, AdapterError):
        return Refused(REFUSAL_REASONS.get(exc.code, exc.code), exc.reason)
    return Refused(MALFORMED_MESSAGE, f"unreadable message ({type(exc).__name__}: {exc})")


def read_odometry(msg: Any) -> OdometrySample | Refused:
    """``nav_msgs/Odometry`` (rclpy or rosbags) -> its values, or why not."""
    try:
        return odometry_from_msg(msg)
    except _FIELD_ERRORS as exc:
        return _refused(exc)


def read_odometry_cdr(data: bytes, with_covariance: bool = True) -> OdometrySample | Refused:
    """Serialized ``nav_msgs/Odometry`` (a raw subscription's bytes) -> its values, or why not.

    The values of :func:`read_odometry` of the decoded message; ``with_covariance``
    False skips the covariance (covariance modes that do not read it).
    """
    try:
        return decode_odometry_cdr(data, with_covariance=with_covariance)
    except _FIELD_ERRORS as exc:
        return _refused(exc)


def _equal_stamp_ids(msg: Any) -> bool:
    """True when a loop closure's two stamps are one (a self-loop, not a mis-ordering)."""
    try:
        stamp_i = parse_stamp_id(msg.header.frame_id, "frame_id")
        child = msg.child_frame_id
        if child.strip():
            return stamp_i == parse_stamp_id(child, "child_frame_id")
        return stamp_i == stamp_to_ns(msg.header.stamp)
    except _FIELD_ERRORS:
        return False


def read_loop_closure(msg: Any) -> LoopClosure | Refused:
    """Loop closure in the ``nav_msgs/Odometry`` wire convention -> its values, or why not."""
    try:
        return loop_closure_from_msg(msg)
    except _FIELD_ERRORS as exc:
        refused = _refused(exc)
        if refused.reason == "stamp_order" and _equal_stamp_ids(msg):
            return refused._replace(reason=SELF_LOOP)
        return refused


def read_typed_loop_closure(msg: Any) -> LoopClosure | Refused:
    """``posegraph_msgs/LoopClosure`` (rclpy or rosbags) -> its values, or why not.

    Refused with the reasons of :func:`read_loop_closure`: equal stamps are a
    ``self_loop``, a newer stamp_i ``stamp_order``, NaN ``nonfinite_pose`` or
    ``nonfinite_covariance``, a zero quaternion ``zero_quaternion``.
    """
    try:
        return loop_closure_from_typed_msg(msg)
    except _FIELD_ERRORS as exc:
        refused = _refused(exc)
        if refused.reason == "stamp_order":
            try:
                if stamp_to_ns(msg.stamp_i) == stamp_to_ns(msg.stamp_j):
                    return refused._replace(reason=SELF_LOOP)
            except _FIELD_ERRORS:
                pass
        return refused


def read_pose_prior(msg: Any) -> PosePrior | Refused:
    """``geometry_msgs/PoseWithCovarianceStamped`` -> its values (frame unchecked), or why not."""
    try:
        return pose_prior_from_msg(msg, map_frame=None)
    except _FIELD_ERRORS as exc:
        return _refused(exc)

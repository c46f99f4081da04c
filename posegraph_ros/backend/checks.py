"""Checks of incoming data that the message adapters leave to the back end.

The adapters (``msg_adapters``, outside the back end) turn messages into plain
values and refuse what cannot be converted (NaN, zero quaternion, malformed
ids). What depends on the configuration --
the frames, how far from unit a quaternion may be, how tilted a "planar" pose
may be -- is checked here, so the back end (and through it the node and the
replay) applies one policy. Everything is scalar ``math``: these run once per
odometry message, where small numpy calls would cost more than the arithmetic.

Policy (doc/bad-input.md documents it):

- quaternion: non-finite -> ``nonfinite_pose``; norm below 1e-6 ->
  ``zero_quaternion``; ``| |q| - 1 |`` above ``quaternion_norm_tolerance`` ->
  ``non_unit_quaternion``; otherwise it is normalized (the heading does not
  depend on the scale).
- planarity: roll or pitch (ZYX) of the normalized quaternion beyond
  ``max_tilt_rad`` -> ``not_planar``.
- frames: a non-empty frame id that differs from the configured one (after
  dropping a leading ``/``) -> ``wrong_frame`` / ``wrong_child_frame``; an empty
  id means "not stated" and is accepted for odometry (many drivers and bag
  converters leave it empty); a prior must state ``map_frame``. ``base_frame: ''``
  takes the body frame from the first accepted odometry message (``input_frames``).
"""

from __future__ import annotations

import math
from typing import Any

from posegraph_ros.backend.config import BackendConfig
from posegraph_ros.backend.status import (
    NON_UNIT_QUATERNION,
    NONFINITE_POSE,
    NOT_PLANAR,
    WRONG_CHILD_FRAME,
    WRONG_FRAME,
    ZERO_QUATERNION,
)
from posegraph_ros.core import se2


def quaternion_problem(quaternion_xyzw: Any, config: BackendConfig) -> tuple[str, str]:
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
    if norm < se2.MIN_QUATERNION_NORM:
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


def odometry_frames_problem(
    frame_id: Any, child_frame_id: Any, config: BackendConfig, base_frame: str | None
) -> tuple[str, str]:
    """``header.frame_id`` must be ``odom_frame`` and ``child_frame_id`` ``base_frame``.

    ``base_frame`` is the expected body frame (``input_frames.BaseFrameChoice``);
    None accepts any (``base_frame: ''`` before the first accepted message).
    """
    why = frame_problem(frame_id, config.odom_frame, WRONG_FRAME)
    if why[0] or base_frame is None:
        return why
    return frame_problem(child_frame_id, base_frame, WRONG_CHILD_FRAME)


def prior_frame_problem(frame_id: Any, config: BackendConfig) -> tuple[str, str]:
    """A prior must be stated in ``map_frame`` (an empty id is ambiguous: refused)."""
    return frame_problem(frame_id, config.map_frame, WRONG_FRAME, allow_empty=False)

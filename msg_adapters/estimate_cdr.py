"""CDR bytes of the small outputs without message objects: pose, transform, TF, diagnostics.

A replay writes these after every solve and every live publish (thousands per
bag); building rosbags objects and serializing them costs about 40 us a
message, these encoders a few. The bytes are those of rosbags' serialization
of what ``build_pose_with_covariance``, ``build_transform``,
``build_tf_message`` and ``build_diagnostic_array`` build (tests compare them),
from the same numbers: the quaternion of ``yaw_to_quaternion``, the 6x6 of
``planar_to_covariance36``, the key/values of ``flatten_values``. No rclpy here.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from msg_adapters.cdr_writer import CdrWriter
from msg_adapters.conversions import (
    ns_to_sec_nanosec,
    planar_to_covariance36,
    yaw_to_quaternion,
)
from msg_adapters.outputs import flatten_values


def _planar(pose_xyt: ArrayLike) -> tuple[float, float, float, float]:
    """``(x, y, qz, qw)`` of a planar pose, with the builders' quaternion."""
    x, y, yaw = (float(v) for v in np.asarray(pose_xyt, dtype=np.float64).reshape(3))
    q = yaw_to_quaternion(yaw)
    return x, y, float(q[2]), float(q[3])


def _header(w: CdrWriter, stamp_ns: int, frame_id: str) -> None:
    sec, nanosec = ns_to_sec_nanosec(stamp_ns)
    w.pack("iI", sec, nanosec)
    w.string(frame_id)


def encode_pose_with_covariance_cdr(
    stamp_ns: int, frame_id: str, pose_xyt: ArrayLike, cov_xyt: ArrayLike | None = None
) -> bytes:
    """``geometry_msgs/PoseWithCovarianceStamped`` as ``build_pose_with_covariance`` builds it.

    Args:
        stamp_ns: header stamp.
        frame_id: header frame.
        pose_xyt: ``(3,)`` planar pose.
        cov_xyt: ``(3, 3)`` covariance (x, y, yaw entries of the 6x6); None gives zeros.

    Returns:
        The serialized message (encapsulation header included).
    """
    x, y, qz, qw = _planar(pose_xyt)
    w = CdrWriter()
    _header(w, stamp_ns, frame_id)
    w.pack("7d", x, y, 0.0, 0.0, 0.0, qz, qw)
    w.float64s(planar_to_covariance36(cov_xyt))
    return w.getvalue()


def _transform(
    w: CdrWriter, stamp_ns: int, parent_frame: str, child_frame: str, pose_xyt: ArrayLike
) -> None:
    x, y, qz, qw = _planar(pose_xyt)
    _header(w, stamp_ns, parent_frame)
    w.string(child_frame)
    w.pack("7d", x, y, 0.0, 0.0, 0.0, qz, qw)


def encode_transform_cdr(
    stamp_ns: int, parent_frame: str, child_frame: str, pose_xyt: ArrayLike
) -> bytes:
    """``geometry_msgs/TransformStamped`` as ``build_transform`` builds it (same arguments)."""
    w = CdrWriter()
    _transform(w, stamp_ns, parent_frame, child_frame, pose_xyt)
    return w.getvalue()


def encode_tf_message_cdr(
    stamp_ns: int, parent_frame: str, child_frame: str, pose_xyt: ArrayLike
) -> bytes:
    """``tf2_msgs/TFMessage`` holding the one transform of :func:`encode_transform_cdr`."""
    w = CdrWriter()
    w.pack("I", 1)
    _transform(w, stamp_ns, parent_frame, child_frame, pose_xyt)
    return w.getvalue()


def encode_diagnostic_array_cdr(
    stamp_ns: int,
    name: str,
    values: Mapping[str, Any],
    level: int = 0,
    message: str = "",
    hardware_id: str = "",
) -> bytes:
    """``diagnostic_msgs/DiagnosticArray`` as ``build_diagnostic_array`` builds it (same arguments).

    One status: ``level`` (0 OK, 1 WARN, 2 ERROR, 3 STALE), ``name``,
    ``message``, ``hardware_id`` and the key/values of ``values`` (nested
    mappings flattened with dots); header frame empty.
    """
    w = CdrWriter()
    _header(w, stamp_ns, "")
    w.pack("I", 1)  # one status
    w.pack("B", level)
    w.string(name)
    w.string(message)
    w.string(hardware_id)
    flat = flatten_values(values)
    w.pack("I", len(flat))
    for key, text in flat:
        w.string(key)
        w.string(text)
    return w.getvalue()

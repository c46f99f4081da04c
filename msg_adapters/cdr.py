"""CDR without message objects: encode ``nav_msgs/Path``, decode ``nav_msgs/Odometry``.

A Path of N poses built as Python message objects costs about N * 15 us plus
serialization; ``encode_path_cdr`` writes the same bytes from numpy arrays
directly (a publisher accepts raw serialized bytes, and so does a bag writer).
Deserializing an Odometry into rclpy objects costs about 45 us, more than the
back end spends on it; ``decode_odometry_cdr`` reads the few fields the node
needs from a raw subscription's bytes in a few microseconds. The layout is
plain CDR (XCDR1) as Fast DDS and rosbags produce it; tests check both
directions against rclpy and rosbags.
"""

from __future__ import annotations

import math
import struct

import numpy as np
from numpy.typing import ArrayLike

from msg_adapters.conversions import (
    NS_PER_SEC,
    AdapterError,
    ns_to_sec_nanosec,
    quaternion_msg_to_yaw,
)
from msg_adapters.inputs import OdometrySample, normalize_frame_id, odometry_sample

# Encapsulation header: CDR, little endian, no options.
_CDR_LE_HEADER = b"\x00\x01\x00\x00"


def _cdr_string(text: str) -> bytes:
    """CDR string body: bytes plus the terminating NUL (length written separately)."""
    return text.encode("utf-8") + b"\x00"


def _pose_stamped_dtype(start_offset: int, frame_len: int) -> np.dtype:
    """Packed dtype of one PoseStamped element starting at ``start_offset`` (4-aligned).

    The doubles of the pose are 8-aligned relative to the payload start, so the
    padding before them depends on where the element starts.
    """
    before_doubles = start_offset + 12 + frame_len
    pad = -before_doubles % 8
    fields = [
        ("sec", "<i4"),
        ("nanosec", "<u4"),
        ("frame_len", "<u4"),
        ("frame", f"S{frame_len}"),
    ]
    if pad:
        fields.append(("pad", f"V{pad}"))
    fields.append(("pose", "<f8", (7,)))
    return np.dtype(fields)


def _fill_elements(
    elements: np.ndarray, frame: bytes, secs: np.ndarray, nanosecs: np.ndarray, poses: np.ndarray
) -> None:
    """Write PoseStamped elements into a zeroed structured view (``_pose_stamped_dtype``)."""
    elements["sec"] = secs
    elements["nanosec"] = nanosecs
    elements["frame_len"] = len(frame)
    elements["frame"] = frame
    pose7 = elements["pose"]  # position x, y, z, orientation x, y, z, w; z, qx, qy stay 0
    pose7[:, 0] = poses[:, 0]
    pose7[:, 1] = poses[:, 1]
    half = 0.5 * poses[:, 2]
    pose7[:, 5] = np.sin(half)
    pose7[:, 6] = np.cos(half)


def encode_path_cdr(
    frame_id: str,
    stamps_ns: ArrayLike,
    poses_xyt: ArrayLike,
    header_stamp_ns: int | None = None,
) -> bytes:
    """Serialize a planar ``nav_msgs/Path`` to CDR bytes.

    The message is laid out in one zeroed numpy buffer and its poses are
    written as strided columns (no per-pose Python work, one copy out).

    Args:
        frame_id: frame of the path and of every pose.
        stamps_ns: ``(N,)`` int64 pose stamps in ns.
        poses_xyt: ``(N, 3)`` poses ``[x, y, yaw]``.
        header_stamp_ns: header stamp; the last pose stamp (or 0) when None.

    Returns:
        The serialized message (encapsulation header included).

    Raises:
        ValueError: a stamp does not fit ``builtin_interfaces/Time``.
    """
    stamps = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
    poses = np.asarray(poses_xyt, dtype=np.float64).reshape(-1, 3)
    n = len(stamps)
    if header_stamp_ns is None:
        header_stamp_ns = int(stamps[-1]) if n else 0
    frame = _cdr_string(frame_id)
    head_sec, head_nanosec = ns_to_sec_nanosec(header_stamp_ns)
    head = struct.pack("<iII", head_sec, head_nanosec, len(frame)) + frame
    head += b"\x00" * (-len(head) % 4) + struct.pack("<I", n)
    secs, nanosecs = np.divmod(stamps, NS_PER_SEC)
    if n and (secs.min() < -(2**31) or secs.max() > 2**31 - 1):
        raise ValueError("a pose stamp is outside builtin_interfaces/Time (int32 seconds)")
    # The first element may start 4 bytes off 8-alignment; every element
    # ends 8-aligned, so all later ones share one layout.
    first = _pose_stamped_dtype(len(head), len(frame))
    rest = _pose_stamped_dtype(len(head) + first.itemsize, len(frame))
    begin = len(_CDR_LE_HEADER) + len(head)
    out = np.zeros(begin + (first.itemsize + (n - 1) * rest.itemsize if n else 0), np.uint8)
    out[:begin] = np.frombuffer(_CDR_LE_HEADER + head, np.uint8)
    if n:
        split = begin + first.itemsize
        _fill_elements(out[begin:split].view(first), frame, secs[:1], nanosecs[:1], poses[:1])
        _fill_elements(out[split:].view(rest), frame, secs[1:], nanosecs[1:], poses[1:])
    return out.tobytes()


class _Quaternion:
    """The four numbers ``quaternion_msg_to_yaw`` reads, without a message object."""

    __slots__ = ("w", "x", "y", "z")

    def __init__(self, x: float, y: float, z: float, w: float) -> None:
        self.x, self.y, self.z, self.w = x, y, z, w


def _cdr_text(data: bytes, offset: int, end: str, field: str) -> tuple[str, int]:
    """A CDR string at ``offset`` (4-aligned length incl. NUL); returns text and next offset."""
    (length,) = struct.unpack_from(end + "I", data, offset)
    start, stop = offset + 4, offset + 4 + length
    if length == 0 or stop > len(data):
        raise AdapterError(f"malformed CDR: {field} length {length}", "malformed_cdr")
    return data[start : stop - 1].decode("utf-8", "replace"), stop


def decode_odometry_cdr(data: bytes, with_covariance: bool = True) -> OdometrySample:
    """Decode the fields of a serialized ``nav_msgs/Odometry`` the back end uses.

    Args:
        data: serialized message with its 4-byte encapsulation header (what a
            raw subscription delivers or a bag stores).
        with_covariance: False skips the covariance (``cov_xyt`` None,
            ``cov_problem`` ""), for covariance modes that do not read it.

    Returns:
        The same OdometrySample as ``odometry_from_msg`` of the decoded message,
        ``quaternion_xyzw`` included (so the back end can check planarity).

    Raises:
        AdapterError: truncated or malformed bytes (``malformed_cdr``), or the
            checks of ``odometry_from_msg``.
    """
    data = bytes(data)
    try:
        # Encapsulation 0x0001 is little endian, 0x0000 big endian (byte 1, bit 0).
        end = "<" if data[1] & 1 else ">"
        sec, nanosec = struct.unpack_from(end + "iI", data, 4)
        frame_id, offset = _cdr_text(data, 12, end, "frame_id")
        offset += -(offset - 4) % 4
        child_frame_id, offset = _cdr_text(data, offset, end, "child_frame_id")
        offset += -(offset - 4) % 8  # doubles are 8-aligned relative to the payload
        values = struct.unpack_from(end + "43d", data, offset)
    except (struct.error, IndexError) as exc:
        raise AdapterError(f"malformed CDR: {exc}", "malformed_cdr") from exc
    x, y = values[0], values[1]
    if not (math.isfinite(x) and math.isfinite(y)):
        raise AdapterError("position is not finite", "non_finite")
    quaternion_xyzw = values[3:7]
    yaw = quaternion_msg_to_yaw(_Quaternion(*quaternion_xyzw))
    if not with_covariance:
        return OdometrySample(
            sec * NS_PER_SEC + nanosec,
            np.array([x, y, yaw]),
            None,
            normalize_frame_id(frame_id),
            normalize_frame_id(child_frame_id),
            "",
            quaternion_xyzw,
        )
    return odometry_sample(
        sec * NS_PER_SEC + nanosec,
        np.array([x, y, yaw]),
        np.array(values[7:43]),
        frame_id,
        child_frame_id,
        quaternion_xyzw,
    )

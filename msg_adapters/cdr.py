"""Vectorized CDR encoding of ``nav_msgs/Path`` for publishing raw bytes.

A Path of N poses built as Python message objects costs about N * 15 us plus
serialization; this writes the same bytes from numpy arrays directly (a
publisher accepts raw serialized bytes, and so does a bag writer). The layout
is plain little-endian CDR (XCDR1) as Fast DDS and rosbags produce it; a test
checks byte equality with both.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from msg_adapters.conversions import NS_PER_SEC, ns_to_sec_nanosec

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


def _elements(
    frame: bytes, secs: np.ndarray, nanosecs: np.ndarray, pose7: np.ndarray, start: int
) -> bytes:
    """Serialized PoseStamped elements from ``start`` (payload offset)."""
    dtype = _pose_stamped_dtype(start, len(frame))
    arr = np.zeros(len(secs), dtype=dtype)
    arr["sec"] = secs
    arr["nanosec"] = nanosecs
    arr["frame_len"] = len(frame)
    arr["frame"] = frame
    arr["pose"] = pose7
    return arr.tobytes()


def encode_path_cdr(
    frame_id: str,
    stamps_ns: ArrayLike,
    poses_xyt: ArrayLike,
    header_stamp_ns: int | None = None,
) -> bytes:
    """Serialize a planar ``nav_msgs/Path`` to CDR bytes.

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
    if header_stamp_ns is None:
        header_stamp_ns = int(stamps[-1]) if stamps.size else 0
    frame = _cdr_string(frame_id)
    head_sec, head_nanosec = ns_to_sec_nanosec(header_stamp_ns)
    payload = bytearray(np.array([head_sec], "<i4").tobytes())
    payload += np.array([head_nanosec, len(frame)], "<u4").tobytes()
    payload += frame
    payload += b"\x00" * (-len(payload) % 4)
    payload += np.array([len(stamps)], "<u4").tobytes()

    secs, nanosecs = np.divmod(stamps, NS_PER_SEC)
    if secs.size and (secs.min() < -(2**31) or secs.max() > 2**31 - 1):
        raise ValueError("a pose stamp is outside builtin_interfaces/Time (int32 seconds)")
    pose7 = np.zeros((len(stamps), 7))
    pose7[:, 0:2] = poses[:, :2]
    pose7[:, 5] = np.sin(0.5 * poses[:, 2])
    pose7[:, 6] = np.cos(0.5 * poses[:, 2])
    if len(stamps):
        # The first element may start 4 bytes off 8-alignment; every element
        # ends 8-aligned, so all later ones share one layout.
        start = len(payload)
        payload += _elements(frame, secs[:1], nanosecs[:1], pose7[:1], start)
        payload += _elements(frame, secs[1:], nanosecs[1:], pose7[1:], len(payload))
    return _CDR_LE_HEADER + bytes(payload)

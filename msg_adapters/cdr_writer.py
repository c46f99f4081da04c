"""A little-endian CDR (XCDR1) writer for the encoders that skip message objects.

The bytes are those rosbags' and Fast DDS' serializers produce: primitives
aligned to their size relative to the payload start (after the 4-byte
encapsulation header). Pieces are collected and joined once, so numpy arrays
(point lists, covariances) are copied only into the result. No rclpy here.
"""

from __future__ import annotations

import struct

import numpy as np

# Encapsulation header: CDR, little endian, no options.
CDR_LE_HEADER = b"\x00\x01\x00\x00"


class CdrWriter:
    """Sequential little-endian CDR as a list of pieces joined once at the end.

    Attributes:
        parts: the encapsulation header and the payload pieces written so far.
        size: payload bytes so far (what alignment is relative to).
    """

    def __init__(self) -> None:
        self.parts: list[bytes | np.ndarray] = [CDR_LE_HEADER]
        self.size = 0

    def raw(self, data: bytes) -> None:
        """Bytes as they are (no alignment)."""
        self.parts.append(data)
        self.size += len(data)

    def align(self, size: int) -> None:
        """Zero padding up to a multiple of ``size`` bytes."""
        pad = -self.size % size
        if pad:
            self.raw(b"\x00" * pad)

    def pack(self, fmt: str, *values: object) -> None:
        """Values of one primitive size (``fmt`` without byte order, e.g. ``"3d"``)."""
        self.align(struct.calcsize(fmt[-1]))
        self.raw(struct.pack("<" + fmt, *values))

    def string(self, text: str) -> None:
        """A ``string``: uint32 length with the NUL, UTF-8 bytes, NUL."""
        data = text.encode("utf-8") + b"\x00"
        self.pack("I", len(data))
        self.raw(data)

    def header(self, stamp_ns: int, frame_id: str) -> None:
        """A ``std_msgs/Header`` (stamp as given: no range check)."""
        sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
        self.pack("iI", sec, nanosec)
        self.string(frame_id)

    def float64s(self, values: np.ndarray) -> None:
        """A C-contiguous float64 array, 8-aligned (a fixed array, or a sequence's body)."""
        self.align(8)
        self.parts.append(values)
        self.size += values.nbytes

    def points(self, xyz: np.ndarray) -> None:
        """``sequence<geometry_msgs/Point>`` of a C-contiguous ``(K, 3)`` float64 array."""
        self.pack("I", xyz.shape[0])
        if xyz.shape[0]:
            self.float64s(xyz)

    def getvalue(self) -> bytes:
        """The message: encapsulation header and payload."""
        return b"".join(self.parts)

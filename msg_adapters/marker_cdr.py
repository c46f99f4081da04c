"""Vectorized CDR encoding of the graph ``visualization_msgs/MarkerArray``.

``msg_adapters.build_graph_markers`` builds one Point object per pose and per
edge end, about 9 ms per 500 poses; the node and offline replay publish the
markers after every solve, so both use these bytes instead. This writes the same bytes
(little-endian CDR as rosbags and Fast DDS produce them; a test checks byte
equality with rosbags' serialization of ``build_graph_markers``) with the
point lists as one numpy buffer each. No rclpy here.
"""

from __future__ import annotations

import struct
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from msg_adapters.outputs import (
    MARKER_ACCEPTED,
    MARKER_COLORS,
    MARKER_ODOMETRY,
    MARKER_POSES,
    MARKER_REJECTED,
)

# visualization_msgs/Marker constants.
SPHERE_LIST = 7
LINE_LIST = 5
ADD = 0
DELETE = 2

_CDR_LE_HEADER = b"\x00\x01\x00\x00"


class _CdrWriter:
    """Sequential little-endian CDR; alignment is relative to the payload start."""

    def __init__(self) -> None:
        self.buf = bytearray()

    def align(self, size: int) -> None:
        self.buf += b"\x00" * (-len(self.buf) % size)

    def pack(self, fmt: str, *values: object) -> None:
        """Values of one primitive size (``fmt`` without byte order, e.g. ``"3d"``)."""
        self.align(struct.calcsize(fmt[-1]))
        self.buf += struct.pack("<" + fmt, *values)

    def string(self, text: str) -> None:
        data = text.encode("utf-8") + b"\x00"
        self.pack("I", len(data))
        self.buf += data

    def header(self, stamp_ns: int, frame_id: str) -> None:
        sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
        self.pack("iI", sec, nanosec)
        self.string(frame_id)

    def points(self, xy: np.ndarray) -> None:
        """``sequence<geometry_msgs/Point>`` of ``(K, 2)`` coordinates, z = 0."""
        self.pack("I", xy.shape[0])
        if xy.shape[0]:
            self.align(8)
            xyz = np.zeros((xy.shape[0], 3), dtype="<f8")
            xyz[:, :2] = xy
            self.buf += xyz.tobytes()


def _marker(
    w: _CdrWriter,
    stamp_ns: int,
    frame_id: str,
    namespace: str,
    marker_type: int,
    xy: np.ndarray,
    scale_m: float,
) -> None:
    """One list marker (fields in Jazzy's Marker order); DELETE when there is nothing to draw."""
    w.header(stamp_ns, frame_id)
    w.string(namespace)
    w.pack("3i", 0, marker_type, ADD if len(xy) else DELETE)
    w.pack("7d", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)  # identity pose
    w.pack("3d", scale_m, scale_m, scale_m)
    w.pack("4f", *MARKER_COLORS[namespace])
    w.pack("iI", 0, 0)  # lifetime: forever
    w.pack("B", 0)  # frame_locked
    w.points(xy)
    w.pack("I", 0)  # colors
    w.string("")  # texture_resource
    w.header(0, "")  # texture.header
    w.string("")  # texture.format
    w.pack("I", 0)  # texture.data
    w.pack("I", 0)  # uv_coordinates
    w.string("")  # text
    w.string("")  # mesh_resource
    w.string("")  # mesh_file.filename
    w.pack("I", 0)  # mesh_file.data
    w.pack("B", 0)  # mesh_use_embedded_materials


def encode_graph_markers_cdr(
    stamp_ns: int,
    frame_id: str,
    poses_xyt: ArrayLike,
    odometry_segments_xy: ArrayLike,
    accepted_segments_xy: ArrayLike,
    rejected_segments_xy: ArrayLike,
    pose_scale_m: float = 0.1,
    line_width_m: float = 0.03,
) -> bytes:
    """CDR bytes of the MarkerArray ``msg_adapters.build_graph_markers`` builds (same arguments).

    Args:
        stamp_ns: header stamp.
        frame_id: frame of all markers.
        poses_xyt: ``(N, 3)`` poses, a sphere list.
        odometry_segments_xy: ``(K, 2, 2)`` odometry edges.
        accepted_segments_xy: ``(A, 2, 2)`` accepted loop edges.
        rejected_segments_xy: ``(R, 2, 2)`` rejected loop edges.
        pose_scale_m: sphere diameter (m).
        line_width_m: edge line width (m).

    Returns:
        The serialized message (encapsulation header included).
    """
    poses_xy = np.asarray(poses_xyt, dtype=np.float64).reshape(-1, 3)[:, :2]
    layers = [
        (MARKER_POSES, SPHERE_LIST, poses_xy, pose_scale_m),
        (MARKER_ODOMETRY, LINE_LIST, odometry_segments_xy, line_width_m),
        (MARKER_ACCEPTED, LINE_LIST, accepted_segments_xy, line_width_m),
        (MARKER_REJECTED, LINE_LIST, rejected_segments_xy, line_width_m),
    ]
    w = _CdrWriter()
    w.pack("I", len(layers))
    for namespace, marker_type, xy, scale in layers:
        points = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        _marker(w, stamp_ns, frame_id, namespace, marker_type, points, scale)
    return _CDR_LE_HEADER + bytes(w.buf)


def segments_xy(a_xyt: ArrayLike, b_xyt: ArrayLike) -> np.ndarray:
    """``(K, 2, 2)`` segments between matching rows of two ``(K, 3)`` pose arrays, NaN dropped."""
    seg = np.stack([np.asarray(a_xyt)[:, :2], np.asarray(b_xyt)[:, :2]], axis=1).reshape(-1, 2, 2)
    return seg[np.all(np.isfinite(seg), axis=(1, 2))]


def encode_pose_graph_markers_cdr(
    stamp_ns: int, frame_id: str, path_xyt: ArrayLike, loop_edges: Any
) -> bytes:
    """Markers of a path and its loop edges, as the node and replay publish them.

    Args:
        stamp_ns: header stamp.
        frame_id: frame of all markers (the map frame).
        path_xyt: ``(N, 3)`` path poses in order; consecutive ones are the odometry edges.
        loop_edges: any object with ``accepted_xyt_i/_j`` and ``rejected_xyt_i/_j``
            ``(K, 3)`` arrays (the back end's ``LoopEdges``).

    Returns:
        The serialized MarkerArray.
    """
    path = np.asarray(path_xyt, dtype=np.float64).reshape(-1, 3)
    return encode_graph_markers_cdr(
        stamp_ns,
        frame_id,
        path,
        segments_xy(path[:-1], path[1:]),
        segments_xy(loop_edges.accepted_xyt_i, loop_edges.accepted_xyt_j),
        segments_xy(loop_edges.rejected_xyt_i, loop_edges.rejected_xyt_j),
    )

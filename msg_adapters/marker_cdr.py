"""Vectorized CDR encoding of the graph ``visualization_msgs/MarkerArray``.

``msg_adapters.build_graph_markers`` builds one Point object per pose and per
edge end, about 9 ms per 500 poses; the node and offline replay publish the
markers after every solve, so both use these bytes instead. This writes the same bytes
(little-endian CDR as rosbags and Fast DDS produce them; a test checks byte
equality with rosbags' serialization of ``build_graph_markers``) with the
point lists as one numpy buffer each. No rclpy here.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from msg_adapters.cdr_writer import CdrWriter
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


def _marker(
    w: CdrWriter,
    stamp_ns: int,
    frame_id: str,
    namespace: str,
    marker_type: int,
    xyz: np.ndarray,
    scale_m: float,
) -> None:
    """One list marker (fields in Jazzy's Marker order); DELETE when there is nothing to draw."""
    w.header(stamp_ns, frame_id)
    w.string(namespace)
    w.pack("3i", 0, marker_type, ADD if len(xyz) else DELETE)
    w.pack("7d", 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)  # identity pose
    w.pack("3d", scale_m, scale_m, scale_m)
    w.pack("4f", *MARKER_COLORS[namespace])
    w.pack("iI", 0, 0)  # lifetime: forever
    w.pack("B", 0)  # frame_locked
    w.points(xyz)
    w.raw(_MARKER_TAIL[w.size % 4])


def _marker_tail(offset: int) -> bytes:
    """The empty fields after ``points`` (the same bytes for every marker) from ``offset % 4``."""
    w = CdrWriter()
    w.size = offset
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
    return b"".join(w.parts[1:])


_MARKER_TAIL = [_marker_tail(offset) for offset in range(4)]


def _xyz(xy: np.ndarray) -> np.ndarray:
    """``(K, 3)`` points of ``(K, 2)`` coordinates, z = 0."""
    xyz = np.zeros((xy.shape[0], 3))
    xyz[:, :2] = xy
    return xyz


def _segment_points(a_xyt: np.ndarray, b_xyt: np.ndarray) -> np.ndarray:
    """``(2K, 3)`` line-list points of segments a[k] -> b[k]; one with a NaN is dropped."""
    xyz = np.zeros((2 * a_xyt.shape[0], 3))
    xyz[0::2, :2] = a_xyt[:, :2]
    xyz[1::2, :2] = b_xyt[:, :2]
    finite = np.isfinite(xyz)
    if not finite.all():
        keep = finite.reshape(-1, 6).all(axis=1)
        xyz = xyz.reshape(-1, 6)[keep].reshape(-1, 3)
    return xyz


def _encode(
    stamp_ns: int, frame_id: str, layers: list[tuple[str, int, np.ndarray, float]]
) -> bytes:
    """The MarkerArray of ``(namespace, type, (K, 3) points, scale)`` layers."""
    w = CdrWriter()
    w.pack("I", len(layers))
    for namespace, marker_type, xyz, scale in layers:
        _marker(w, stamp_ns, frame_id, namespace, marker_type, xyz, scale)
    return w.getvalue()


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

    def points(segments: ArrayLike) -> np.ndarray:
        return _xyz(np.asarray(segments, dtype=np.float64).reshape(-1, 2))

    return _encode(
        stamp_ns,
        frame_id,
        [
            (MARKER_POSES, SPHERE_LIST, _xyz(poses_xy), pose_scale_m),
            (MARKER_ODOMETRY, LINE_LIST, points(odometry_segments_xy), line_width_m),
            (MARKER_ACCEPTED, LINE_LIST, points(accepted_segments_xy), line_width_m),
            (MARKER_REJECTED, LINE_LIST, points(rejected_segments_xy), line_width_m),
        ],
    )


def segments_xy(a_xyt: ArrayLike, b_xyt: ArrayLike) -> np.ndarray:
    """``(K, 2, 2)`` segments between matching rows of two ``(K, 3)`` pose arrays, NaN dropped."""
    seg = np.stack([np.asarray(a_xyt)[:, :2], np.asarray(b_xyt)[:, :2]], axis=1).reshape(-1, 2, 2)
    return seg[np.all(np.isfinite(seg), axis=(1, 2))]


def encode_pose_graph_markers_cdr(
    stamp_ns: int,
    frame_id: str,
    path_xyt: ArrayLike,
    loop_edges: Any,
    pose_scale_m: float = 0.1,
    line_width_m: float = 0.03,
) -> bytes:
    """Markers of a path and its loop edges, as the node and replay publish them.

    The bytes of ``encode_graph_markers_cdr(stamp_ns, frame_id, path, segments_xy(path[:-1],
    path[1:]), segments_xy(accepted i, j), segments_xy(rejected i, j))``, with each
    line list's points written straight from the pose arrays.

    Args:
        stamp_ns: header stamp.
        frame_id: frame of all markers (the map frame).
        path_xyt: ``(N, 3)`` path poses in order; consecutive ones are the odometry edges.
        loop_edges: any object with ``accepted_xyt_i/_j`` and ``rejected_xyt_i/_j``
            ``(K, 3)`` arrays (the back end's ``LoopEdges``).
        pose_scale_m: sphere diameter (m).
        line_width_m: edge line width (m).

    Returns:
        The serialized MarkerArray.
    """
    path = np.asarray(path_xyt, dtype=np.float64).reshape(-1, 3)

    def edges(i_xyt: ArrayLike, j_xyt: ArrayLike) -> np.ndarray:
        i = np.asarray(i_xyt, dtype=np.float64).reshape(-1, 3)
        return _segment_points(i, np.asarray(j_xyt, dtype=np.float64).reshape(-1, 3))

    return _encode(
        stamp_ns,
        frame_id,
        [
            (MARKER_POSES, SPHERE_LIST, _xyz(path[:, :2]), pose_scale_m),
            (MARKER_ODOMETRY, LINE_LIST, _segment_points(path[:-1], path[1:]), line_width_m),
            (
                MARKER_ACCEPTED,
                LINE_LIST,
                edges(loop_edges.accepted_xyt_i, loop_edges.accepted_xyt_j),
                line_width_m,
            ),
            (
                MARKER_REJECTED,
                LINE_LIST,
                edges(loop_edges.rejected_xyt_i, loop_edges.rejected_xyt_j),
                line_width_m,
            ),
        ],
    )

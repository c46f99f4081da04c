"""Core arrays -> outgoing messages of a caller-given class (rclpy or rosbags).

Each builder takes the top-level message class and finds nested classes itself
(``construct.field_class``). Per-pose numbers are prepared in numpy once and
handed over as Python floats, so building a long Path costs one small object
tree per pose and no per-pose numpy calls.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from msg_adapters.construct import field_class, make
from msg_adapters.conversions import (
    NS_PER_SEC,
    ns_to_sec_nanosec,
    planar_to_covariance36,
    yaw_to_quaternion,
)

FloatArray = NDArray[np.float64]

# Marker namespaces and colours (RGBA) of the graph view; a fixed id per
# namespace so each publish replaces the previous drawing.
MARKER_POSES = "poses"
MARKER_ODOMETRY = "odometry_edges"
MARKER_ACCEPTED = "loop_closures_accepted"
MARKER_REJECTED = "loop_closures_rejected"
MARKER_COLORS: dict[str, tuple[float, float, float, float]] = {
    MARKER_POSES: (0.2, 0.4, 1.0, 1.0),
    MARKER_ODOMETRY: (0.6, 0.6, 0.6, 0.8),
    MARKER_ACCEPTED: (0.1, 0.8, 0.1, 1.0),
    MARKER_REJECTED: (0.9, 0.1, 0.1, 1.0),
}
# visualization_msgs/Marker constants (same values in every distribution).
_SPHERE_LIST = 7
_LINE_LIST = 5
_ADD = 0
_DELETE = 2


def make_header(header_cls: type, stamp_ns: int, frame_id: str) -> Any:
    """Build a ``std_msgs/Header`` of class ``header_cls``."""
    sec, nanosec = ns_to_sec_nanosec(stamp_ns)
    stamp = make(field_class(header_cls, "stamp"), sec=sec, nanosec=nanosec)
    return make(header_cls, stamp=stamp, frame_id=frame_id)


def fill_pose(pose_cls: type, pose_xyt: ArrayLike) -> Any:
    """Build a ``geometry_msgs/Pose`` of class ``pose_cls`` from ``[x, y, yaw]``."""
    x, y, yaw = (float(v) for v in np.asarray(pose_xyt, dtype=np.float64).reshape(3))
    q = yaw_to_quaternion(yaw)
    position = make(field_class(pose_cls, "position"), x=x, y=y, z=0.0)
    orientation = make(
        field_class(pose_cls, "orientation"), x=0.0, y=0.0, z=float(q[2]), w=float(q[3])
    )
    return make(pose_cls, position=position, orientation=orientation)


def fill_pose_with_covariance(msg_cls: type, pose_xyt: ArrayLike, cov_xyt: ArrayLike | None) -> Any:
    """The ``pose`` field (``geometry_msgs/PoseWithCovariance``) of ``msg_cls``.

    Args:
        msg_cls: a message class with a ``pose`` field of that type (``Odometry``,
            ``PoseWithCovarianceStamped``, ``LoopClosure``).
        pose_xyt: ``(3,)`` planar pose.
        cov_xyt: ``(3, 3)`` covariance at the x, y, yaw entries of the 6x6; None gives all zeros.
    """
    pose_cov_cls = field_class(msg_cls, "pose")
    return make(
        pose_cov_cls,
        pose=fill_pose(field_class(pose_cov_cls, "pose"), pose_xyt),
        covariance=planar_to_covariance36(cov_xyt),
    )


def build_odometry(
    odometry_cls: type,
    stamp_ns: int,
    frame_id: str,
    child_frame_id: str,
    pose_xyt: ArrayLike,
    cov_xyt: ArrayLike | None = None,
    twist_xyt: ArrayLike | None = None,
) -> Any:
    """``nav_msgs/Odometry`` of a planar pose.

    Args:
        odometry_cls: ``nav_msgs/Odometry`` class (rclpy or rosbags).
        stamp_ns: header stamp.
        frame_id: header frame.
        child_frame_id: child frame.
        pose_xyt: ``(3,)`` pose of ``child_frame_id`` in ``frame_id``.
        cov_xyt: ``(3, 3)`` pose covariance (x, y, yaw); None gives all zeros ("unknown").
        twist_xyt: ``(3,)`` body velocity ``(vx m/s, vy m/s, wz rad/s)``; None gives 0.
    """
    pose = fill_pose_with_covariance(odometry_cls, pose_xyt, cov_xyt)
    vx, vy, wz = (0.0, 0.0, 0.0) if twist_xyt is None else (float(v) for v in twist_xyt)
    twist_cov_cls = field_class(odometry_cls, "twist")
    twist_cls = field_class(twist_cov_cls, "twist")
    vector_cls = field_class(twist_cls, "linear")
    twist = make(
        twist_cov_cls,
        twist=make(
            twist_cls,
            linear=make(vector_cls, x=vx, y=vy, z=0.0),
            angular=make(vector_cls, x=0.0, y=0.0, z=wz),
        ),
        covariance=np.zeros(36),
    )
    header = make_header(field_class(odometry_cls, "header"), stamp_ns, frame_id)
    return make(odometry_cls, header=header, child_frame_id=child_frame_id, pose=pose, twist=twist)


def loop_closure_to_msg(
    odometry_cls: type,
    stamp_i_ns: int,
    stamp_j_ns: int,
    z_xyt: ArrayLike,
    cov_xyt: ArrayLike | None = None,
) -> Any:
    """Encode a loop closure in the wire convention (inverse of ``loop_closure_from_msg``).

    Args:
        odometry_cls: ``nav_msgs/Odometry`` class (rclpy or rosbags).
        stamp_i_ns: stamp of the older state i.
        stamp_j_ns: stamp of the newer state j (also the header stamp).
        z_xyt: ``(3,)`` pose of j in the frame of i.
        cov_xyt: ``(3, 3)`` covariance in frame i, or None for "unknown" (all zeros).

    Returns:
        An ``Odometry`` message with ``frame_id = str(t_i)``, ``child_frame_id =
        str(t_j)``; twist zero.
    """
    return build_odometry(
        odometry_cls, stamp_j_ns, str(int(stamp_i_ns)), str(int(stamp_j_ns)), z_xyt, cov_xyt
    )


def build_pose_with_covariance(
    msg_cls: type,
    stamp_ns: int,
    frame_id: str,
    pose_xyt: ArrayLike,
    cov_xyt: ArrayLike | None = None,
) -> Any:
    """``geometry_msgs/PoseWithCovarianceStamped`` of a planar pose.

    Only the x, y, yaw entries of the 6x6 covariance are set (z, roll, pitch
    stay 0, as 2D localizers such as AMCL publish them); None gives all zeros.
    """
    pose = fill_pose_with_covariance(msg_cls, pose_xyt, cov_xyt)
    return make(
        msg_cls, header=make_header(field_class(msg_cls, "header"), stamp_ns, frame_id), pose=pose
    )


def build_transform(
    msg_cls: type, stamp_ns: int, parent_frame: str, child_frame: str, pose_xyt: ArrayLike
) -> Any:
    """``geometry_msgs/TransformStamped``: ``child_frame`` expressed in ``parent_frame``."""
    x, y, yaw = (float(v) for v in np.asarray(pose_xyt, dtype=np.float64).reshape(3))
    q = yaw_to_quaternion(yaw)
    transform_cls = field_class(msg_cls, "transform")
    transform = make(
        transform_cls,
        translation=make(field_class(transform_cls, "translation"), x=x, y=y, z=0.0),
        rotation=make(
            field_class(transform_cls, "rotation"), x=0.0, y=0.0, z=float(q[2]), w=float(q[3])
        ),
    )
    return make(
        msg_cls,
        header=make_header(field_class(msg_cls, "header"), stamp_ns, parent_frame),
        child_frame_id=child_frame,
        transform=transform,
    )


def build_tf_message(msg_cls: type, transforms: Iterable[Any]) -> Any:
    """``tf2_msgs/TFMessage`` holding already built ``TransformStamped`` messages."""
    return make(msg_cls, transforms=list(transforms))


def build_path(
    msg_cls: type,
    frame_id: str,
    stamps_ns: ArrayLike,
    poses_xyt: ArrayLike,
    header_stamp_ns: int | None = None,
) -> Any:
    """``nav_msgs/Path`` of planar poses.

    Args:
        msg_cls: ``nav_msgs/Path`` class.
        frame_id: frame of every pose and of the path header.
        stamps_ns: ``(N,)`` int64 pose stamps.
        poses_xyt: ``(N, 3)`` poses.
        header_stamp_ns: header stamp; the last pose stamp (0 if empty) when None.

    Returns:
        The Path message.
    """
    stamps = np.asarray(stamps_ns, dtype=np.int64).reshape(-1)
    poses = np.asarray(poses_xyt, dtype=np.float64).reshape(-1, 3)
    pose_stamped_cls = field_class(msg_cls, "poses")
    header_cls = field_class(pose_stamped_cls, "header")
    time_cls = field_class(header_cls, "stamp")
    pose_cls = field_class(pose_stamped_cls, "pose")
    point_cls = field_class(pose_cls, "position")
    quat_cls = field_class(pose_cls, "orientation")
    # Everything numeric in one numpy pass, then plain Python scalars per pose.
    secs, nanosecs = np.divmod(stamps, NS_PER_SEC)
    half = 0.5 * poses[:, 2]
    columns = zip(
        secs.tolist(),
        nanosecs.tolist(),
        poses[:, 0].tolist(),
        poses[:, 1].tolist(),
        np.sin(half).tolist(),
        np.cos(half).tolist(),
        strict=True,
    )
    elements = [
        make(
            pose_stamped_cls,
            header=make(header_cls, stamp=make(time_cls, sec=s, nanosec=ns), frame_id=frame_id),
            pose=make(
                pose_cls,
                position=make(point_cls, x=x, y=y, z=0.0),
                orientation=make(quat_cls, x=0.0, y=0.0, z=qz, w=qw),
            ),
        )
        for s, ns, x, y, qz, qw in columns
    ]
    if header_stamp_ns is None:
        header_stamp_ns = int(stamps[-1]) if stamps.size else 0
    header = make_header(field_class(msg_cls, "header"), header_stamp_ns, frame_id)
    return make(msg_cls, header=header, poses=elements)


def _points(point_cls: type, xy: FloatArray) -> list[Any]:
    """``geometry_msgs/Point`` list of ``(K, 2)`` coordinates (z = 0)."""
    return [make(point_cls, x=x, y=y, z=0.0) for x, y in xy.tolist()]


def _marker(
    marker_cls: type,
    header: Any,
    namespace: str,
    marker_type: int,
    xy: FloatArray,
    scale_m: float,
) -> Any:
    """One list marker; DELETE when there is nothing to draw (RViz warns on empty lists)."""
    pose_cls = field_class(marker_cls, "pose")
    color_cls = field_class(marker_cls, "color")
    r, g, b, a = MARKER_COLORS[namespace]
    return make(
        marker_cls,
        header=header,
        ns=namespace,
        id=0,
        type=marker_type,
        action=_ADD if len(xy) else _DELETE,
        pose=fill_pose(pose_cls, (0.0, 0.0, 0.0)),
        scale=make(field_class(marker_cls, "scale"), x=scale_m, y=scale_m, z=scale_m),
        color=make(color_cls, r=r, g=g, b=b, a=a),
        points=_points(field_class(marker_cls, "points"), xy),
    )


def build_graph_markers(
    msg_cls: type,
    stamp_ns: int,
    frame_id: str,
    poses_xyt: ArrayLike,
    odometry_segments_xy: ArrayLike,
    accepted_segments_xy: ArrayLike,
    rejected_segments_xy: ArrayLike,
    pose_scale_m: float = 0.1,
    line_width_m: float = 0.03,
) -> Any:
    """``visualization_msgs/MarkerArray`` of the pose graph.

    Args:
        msg_cls: ``MarkerArray`` class.
        stamp_ns: header stamp.
        frame_id: frame of all markers (the map frame).
        poses_xyt: ``(N, 3)`` poses, drawn as a sphere list.
        odometry_segments_xy: ``(K, 2, 2)`` segment end points ``[[x0, y0], [x1, y1]]``.
        accepted_segments_xy: ``(A, 2, 2)`` accepted loop-closure segments.
        rejected_segments_xy: ``(R, 2, 2)`` rejected loop-closure segments.
        pose_scale_m: sphere diameter.
        line_width_m: line width of the edges.

    Returns:
        A MarkerArray with one marker per namespace (``MARKER_*``).
    """
    marker_cls = field_class(msg_cls, "markers")
    header = make_header(field_class(marker_cls, "header"), stamp_ns, frame_id)
    poses_xy = np.asarray(poses_xyt, dtype=np.float64).reshape(-1, 3)[:, :2]
    layers = [
        (MARKER_POSES, _SPHERE_LIST, poses_xy, pose_scale_m),
        (MARKER_ODOMETRY, _LINE_LIST, odometry_segments_xy, line_width_m),
        (MARKER_ACCEPTED, _LINE_LIST, accepted_segments_xy, line_width_m),
        (MARKER_REJECTED, _LINE_LIST, rejected_segments_xy, line_width_m),
    ]
    markers = [
        _marker(
            marker_cls,
            header,
            namespace,
            marker_type,
            np.asarray(xy, dtype=np.float64).reshape(-1, 2),
            scale,
        )
        for namespace, marker_type, xy, scale in layers
    ]
    return make(msg_cls, markers=markers)


def _format_value(value: Any) -> str:
    """Diagnostic value text: floats with 9 significant digits, others via str."""
    if isinstance(value, (float, np.floating)):
        return f"{float(value):.9g}"
    if isinstance(value, (bool, np.bool_)):
        return "true" if value else "false"
    return str(value)


def flatten_values(values: Mapping[str, Any], prefix: str = "") -> list[tuple[str, str]]:
    """Nested mapping -> ``[(dotted key, text)]`` (e.g. ``rejected.malformed_id``)."""
    flat: list[tuple[str, str]] = []
    for key, value in values.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            flat.extend(flatten_values(value, f"{name}."))
        else:
            flat.append((name, _format_value(value)))
    return flat


def build_diagnostic_array(
    msg_cls: type,
    stamp_ns: int,
    name: str,
    values: Mapping[str, Any],
    level: int = 0,
    message: str = "",
    hardware_id: str = "",
) -> Any:
    """``diagnostic_msgs/DiagnosticArray`` with one status of key/values.

    Args:
        msg_cls: ``DiagnosticArray`` class.
        stamp_ns: header stamp.
        name: status name, e.g. ``"posegraph_node: pose graph"``.
        values: key -> value (nested mappings flattened with dots).
        level: 0 OK, 1 WARN, 2 ERROR, 3 STALE.
        message: one-line summary.
        hardware_id: hardware id of the status.

    Returns:
        The DiagnosticArray.
    """
    status_cls = field_class(msg_cls, "status")
    key_value_cls = field_class(status_cls, "values")
    key_values = [make(key_value_cls, key=k, value=v) for k, v in flatten_values(values)]
    status = make(
        status_cls,
        level=bytes([level]) if _level_is_bytes(status_cls) else level,
        name=name,
        message=message,
        hardware_id=hardware_id,
        values=key_values,
    )
    header = make_header(field_class(msg_cls, "header"), stamp_ns, "")
    return make(msg_cls, header=header, status=[status])


def _level_is_bytes(status_cls: type) -> bool:
    """Whether ``DiagnosticStatus.level`` is a byte (rclpy ``octet``) or an int (rosbags)."""
    fields = getattr(status_cls, "get_fields_and_field_types", None)
    return fields is not None and fields()["level"] == "octet"

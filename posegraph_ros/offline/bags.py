"""Write and read rosbag2 (MCAP storage) bags with ``rosbags``; no rclpy.

A bag is a rosbag2 directory (``metadata.yaml`` + one ``.mcap``) whose schemas
are embedded as ``ros2msg`` text from the Jazzy typestore (with this project's
``posegraph_msgs`` types registered in it), so ``mcap_ros2``,
Foxglove and ``rosbags.highlevel.AnyReader`` decode it without ROS. Messages
are built as rosbags objects, which carry the same field names as rclpy
messages, so ``msg_adapters`` works on what :func:`read_messages` yields.

Conventions written by the helpers (see doc/node.md, "Loop closures on the wire"):

* Odometry: ``nav_msgs/Odometry`` with ``pose.covariance`` holding the 3x3
  (x, y, yaw) block at rows/columns 0, 1, 5 of the 6x6, every other entry 0.
* Typed loop closures: ``posegraph_msgs/LoopClosure`` (:func:`typed_loop_closure_msg`).
* Loop closures (compatibility convention): ``nav_msgs/Odometry`` with
  ``header.stamp`` = newer stamp j,
  ``header.frame_id`` / ``child_frame_id`` = decimal ns of stamps i / j,
  ``pose.pose`` = pose of j in the frame of i, covariance in frame i.
* Time: integer nanoseconds since the epoch everywhere.

The message builders wrap ``msg_adapters``' (given the rosbags classes), so
bags and the node's publishers share one implementation of each convention.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, NamedTuple

import numpy as np
import yaml
from numpy.typing import ArrayLike, NDArray
from rosbags.highlevel import AnyReader
from rosbags.interfaces import Qos
from rosbags.rosbag2.enums import CompressionFormat, CompressionMode, StoragePlugin
from rosbags.typesys import Stores, get_typestore

import msg_adapters as ma
from posegraph_ros.backend import covariance as cv
from posegraph_ros.core import se2
from posegraph_ros.core.g2o import compose_chain
from posegraph_ros.offline.mcap_storage import McapBagWriter
from posegraph_ros.offline.topics import absolute_topic

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

NS_PER_SEC = ma.NS_PER_SEC

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
# posegraph_msgs is not in any upstream store: without it a bag could not hold typed closures.
ma.register_posegraph_types(TYPESTORE)

ODOMETRY = "nav_msgs/msg/Odometry"
POSE_WITH_COVARIANCE_STAMPED = "geometry_msgs/msg/PoseWithCovarianceStamped"
NAVSATFIX = "sensor_msgs/msg/NavSatFix"
PATH = "nav_msgs/msg/Path"
TRANSFORM_STAMPED = "geometry_msgs/msg/TransformStamped"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
MARKER_ARRAY = "visualization_msgs/msg/MarkerArray"
DIAGNOSTIC_ARRAY = "diagnostic_msgs/msg/DiagnosticArray"
CLOCK = "rosgraph_msgs/msg/Clock"
LOOP_CLOSURE = ma.LOOP_CLOSURE
LOOP_CLOSURE_DECISION = ma.LOOP_CLOSURE_DECISION

NODE_NAMESPACE = "/posegraph_node"

# Inputs and outputs of the node, with their types: the recorder's default.
NODE_TOPIC_TYPES: dict[str, str] = {
    "/odom": ODOMETRY,
    "/loop_closures": LOOP_CLOSURE,
    "/loop_closures_odom": ODOMETRY,
    "/pose_priors": POSE_WITH_COVARIANCE_STAMPED,
    "/ground_truth": ODOMETRY,
    f"{NODE_NAMESPACE}/path": PATH,
    f"{NODE_NAMESPACE}/pose": POSE_WITH_COVARIANCE_STAMPED,
    f"{NODE_NAMESPACE}/map_to_odom": TRANSFORM_STAMPED,
    f"{NODE_NAMESPACE}/graph_markers": MARKER_ARRAY,
    f"{NODE_NAMESPACE}/loop_closures/accepted": LOOP_CLOSURE_DECISION,
    f"{NODE_NAMESPACE}/loop_closures/rejected": LOOP_CLOSURE_DECISION,
    "/tf": TF_MESSAGE,
    "/diagnostics": DIAGNOSTIC_ARRAY,
}

_T = TYPESTORE.types
_Time = _T["builtin_interfaces/msg/Time"]
_Header = _T["std_msgs/msg/Header"]
_Pose = _T["geometry_msgs/msg/Pose"]


# ------------------------------------------------------------- messages
# Thin wrappers of the msg_adapters builders with the rosbags classes, so a bag
# and the node write the wire conventions with one implementation.
def time_msg(stamp_ns: int) -> Any:
    """``builtin_interfaces/Time`` of integer nanoseconds (nanosec in [0, 1e9))."""
    sec, nanosec = ma.ns_to_sec_nanosec(stamp_ns)
    return _Time(sec=sec, nanosec=nanosec)


def header_msg(stamp_ns: int, frame_id: str) -> Any:
    """``std_msgs/Header``."""
    return ma.make_header(_Header, stamp_ns, frame_id)


def pose_msg(pose_xyt: ArrayLike) -> Any:
    """``geometry_msgs/Pose`` of a planar pose ``(3,)`` [m, m, rad]."""
    return ma.fill_pose(_Pose, pose_xyt)


def covariance36(cov_xyt: ArrayLike | None) -> FloatArray:
    """Row-major 6x6 (``(36,)``) of a 3x3 (x, y, yaw) covariance; None -> zeros ("unknown")."""
    return ma.planar_to_covariance36(cov_xyt)


def planar_covariance(covariance: ArrayLike) -> FloatArray:
    """(x, y, yaw) blocks of 6x6 covariances: ``(..., 36)`` -> ``(..., 3, 3)``."""
    return ma.planar_block(covariance)


def odometry_msg(
    stamp_ns: int,
    pose_xyt: ArrayLike,
    cov_xyt: ArrayLike | None = None,
    frame_id: str = "odom",
    child_frame_id: str = "base_link",
    twist_xyt: ArrayLike | None = None,
) -> Any:
    """``nav_msgs/Odometry`` (rosbags class).

    Args:
        stamp_ns: header stamp, ns.
        pose_xyt: ``(3,)`` pose of ``child_frame_id`` in ``frame_id``.
        cov_xyt: ``(3, 3)`` pose covariance (x, y, yaw); None writes zeros.
        frame_id: header frame.
        child_frame_id: child frame.
        twist_xyt: ``(3,)`` body velocity (vx m/s, vy m/s, wz rad/s); None -> 0.
    """
    return ma.build_odometry(
        _T[ODOMETRY], stamp_ns, frame_id, child_frame_id, pose_xyt, cov_xyt, twist_xyt
    )


def loop_closure_msg(
    stamp_i_ns: int, stamp_j_ns: int, z_xyt: ArrayLike, cov_xyt: ArrayLike | None = None
) -> Any:
    """Loop closure in the ``nav_msgs/Odometry`` wire convention (rosbags class).

    Args:
        stamp_i_ns: stamp of the older state i, ns.
        stamp_j_ns: stamp of the newer state j, ns (also the header stamp).
        z_xyt: ``(3,)`` pose of j in the frame of i.
        cov_xyt: ``(3, 3)`` covariance of ``z`` in frame i; None = unknown (zeros).
    """
    return ma.loop_closure_to_msg(_T[ODOMETRY], stamp_i_ns, stamp_j_ns, z_xyt, cov_xyt)


def typed_loop_closure_msg(
    stamp_i_ns: int,
    stamp_j_ns: int,
    z_xyt: ArrayLike,
    cov_xyt: ArrayLike | None = None,
    score: float | None = None,
    source: str = "",
) -> Any:
    """``posegraph_msgs/LoopClosure`` (rosbags class).

    Args:
        stamp_i_ns: stamp of the older state i, ns.
        stamp_j_ns: stamp of the newer state j, ns.
        z_xyt: ``(3,)`` pose of j in the frame of i.
        cov_xyt: ``(3, 3)`` covariance of ``z`` in frame i; None = unknown (zeros).
        score: front-end confidence; None = no score (``has_score`` false).
        source: what produced the closure.
    """
    return ma.typed_loop_closure_msg(
        _T[LOOP_CLOSURE], stamp_i_ns, stamp_j_ns, z_xyt, cov_xyt, score, source
    )


def pose_with_covariance_stamped_msg(
    stamp_ns: int, pose_xyt: ArrayLike, cov_xyt: ArrayLike | None = None, frame_id: str = "map"
) -> Any:
    """``geometry_msgs/PoseWithCovarianceStamped`` (a prior / AMCL-style pose)."""
    return ma.build_pose_with_covariance(
        _T[POSE_WITH_COVARIANCE_STAMPED], stamp_ns, frame_id, pose_xyt, cov_xyt
    )


def path_msg(
    stamp_ns: int, stamps_ns: ArrayLike, poses_xyt: ArrayLike, frame_id: str = "map"
) -> Any:
    """``nav_msgs/Path`` of ``(N,)`` stamps and ``(N, 3)`` poses."""
    return ma.build_path(_T[PATH], frame_id, stamps_ns, poses_xyt, header_stamp_ns=stamp_ns)


def transform_stamped_msg(
    stamp_ns: int, pose_xyt: ArrayLike, frame_id: str = "map", child_frame_id: str = "odom"
) -> Any:
    """``geometry_msgs/TransformStamped`` of ``child_frame_id`` in ``frame_id``."""
    return ma.build_transform(_T[TRANSFORM_STAMPED], stamp_ns, frame_id, child_frame_id, pose_xyt)


def tf_message_msg(transforms: Sequence[Any]) -> Any:
    """``tf2_msgs/TFMessage`` of ``TransformStamped`` messages."""
    return ma.build_tf_message(_T[TF_MESSAGE], transforms)


def clock_msg(stamp_ns: int) -> Any:
    """``rosgraph_msgs/Clock``."""
    return _T[CLOCK](clock=time_msg(stamp_ns))


def serialize(msg: Any, msgtype: str | None = None) -> bytes:
    """CDR bytes of a rosbags message (what rclpy publishes and subscribes raw)."""
    return bytes(TYPESTORE.serialize_cdr(msg, msgtype or msg.__msgtype__))


def deserialize(data: bytes | memoryview, msgtype: str) -> Any:
    """Rosbags message of CDR bytes of a Jazzy type."""
    return TYPESTORE.deserialize_cdr(data, msgtype)


# ---------------------------------------------------- covariance frames
def invert_measurements(z_xyt: ArrayLike, cov_xyt: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Measurements i -> j turned into j -> i, covariances propagated to first order.

    Args:
        z_xyt: ``(N, 3)`` pose of j in frame i.
        cov_xyt: ``(N, 3, 3)`` their covariance in frame i.

    Returns:
        ``(N, 3)`` pose of i in frame j and ``(N, 3, 3)`` covariance in frame j,
        ``J Sigma J^T`` with J the Jacobian of ``(t, th) -> (-R(th)^T t, -th)``.
    """
    z = np.atleast_2d(np.asarray(z_xyt, dtype=np.float64))
    c, s = np.cos(z[:, 2]), np.sin(z[:, 2])
    x, y = z[:, 0], z[:, 1]
    jac = np.zeros((z.shape[0], 3, 3))
    jac[:, :2, :2] = -se2.rot2(z[:, 2]).transpose(0, 2, 1)
    # d/dth of -R(th)^T t.
    jac[:, 0, 2] = s * x - c * y
    jac[:, 1, 2] = c * x + s * y
    jac[:, 2, 2] = -1.0
    cov = jac @ np.asarray(cov_xyt, dtype=np.float64) @ jac.transpose(0, 2, 1)
    return se2.inverse(z), 0.5 * (cov + cov.transpose(0, 2, 1))


# --------------------------------------------------------------- writing
class BagWriter:
    """A rosbag2 MCAP bag being written; use as a context manager.

    Topics are declared with :meth:`add_topic` (the Jazzy typestore supplies
    the message definition and type hash), then messages are written as
    rosbags objects (:meth:`write`) or CDR bytes (:meth:`write_raw`) with
    their log time in ns. Closing writes the MCAP summary and
    ``metadata.yaml``; a bag that was not closed is not readable.
    """

    def __init__(self, path: str | Path, *, compress: bool = True) -> None:
        """Prepare a new bag directory (it must not exist yet).

        Args:
            path: bag directory to create.
            compress: zstd chunk compression (MCAP-internal, readable by every
                MCAP reader).
        """
        self.path = Path(path)
        self._writer = McapBagWriter(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
        if compress:
            self._writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        self._connections: dict[str, Any] = {}
        self._msgtypes: dict[str, str] = {}
        self._opened = False

    def open(self) -> BagWriter:
        """Create the directory and the storage file."""
        self._writer.open()
        self._opened = True
        return self

    def __enter__(self) -> BagWriter:
        return self.open()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        # Even after an error, closing keeps what was written readable.
        self.close()

    def add_topic(
        self,
        topic: str,
        msgtype: str,
        *,
        msgdef: str | None = None,
        rihs01: str | None = None,
        offered_qos: Sequence[Qos] = (),
    ) -> None:
        """Declare a topic; its definition comes from the Jazzy typestore unless given.

        ``offered_qos`` (the QoS profiles of the topic's publishers) goes into
        ``metadata.yaml`` as rosbag2's ``offered_qos_profiles``, for a player to
        re-offer. Re-declaring a topic with the same type is a no-op.

        Raises:
            ValueError: the topic exists with another type.
        """
        known = self._msgtypes.get(topic)
        if known == msgtype:
            return
        if known is not None:
            raise ValueError(f"topic {topic} already has type {known}, not {msgtype}")
        if msgdef is None or rihs01 is None:
            self._connections[topic] = self._writer.add_connection(
                topic, msgtype, typestore=TYPESTORE, offered_qos_profiles=offered_qos
            )
        else:
            self._connections[topic] = self._writer.add_connection(
                topic, msgtype, msgdef=msgdef, rihs01=rihs01, offered_qos_profiles=offered_qos
            )
        self._msgtypes[topic] = msgtype

    def set_custom_data(self, key: str, value: str) -> None:
        """Set a ``custom_data`` entry of ``metadata.yaml`` (before closing)."""
        self._writer.set_custom_data(key, value)

    def add_topics(self, topic_types: dict[str, str]) -> None:
        """Declare several topics: ``{topic: msgtype}``."""
        for topic, msgtype in topic_types.items():
            self.add_topic(topic, msgtype)

    @property
    def topic_types(self) -> dict[str, str]:
        """Declared topics and their types."""
        return dict(self._msgtypes)

    def write(self, topic: str, log_time_ns: int, msg: Any) -> None:
        """Serialize a rosbags message and write it (topic declared on first use)."""
        self.add_topic(topic, msg.__msgtype__)
        self.write_raw(topic, log_time_ns, serialize(msg, self._msgtypes[topic]))

    def write_raw(self, topic: str, log_time_ns: int, data: bytes | memoryview) -> None:
        """Write CDR bytes on a declared topic at ``log_time_ns``."""
        self._writer.write(self._connections[topic], int(log_time_ns), data)

    def close(self) -> None:
        """Finish the bag (idempotent)."""
        if self._opened:
            self._opened = False
            self._writer.close()


def write_pose_stamped_covariances(
    writer: BagWriter,
    topic: str,
    stamps_ns: ArrayLike,
    poses_xyt: ArrayLike,
    covs_xyt: ArrayLike | None = None,
    *,
    frame_id: str = "map",
) -> int:
    """Write ``PoseWithCovarianceStamped`` messages (priors); log time = stamp."""
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    poses = np.asarray(poses_xyt, dtype=np.float64).reshape(-1, 3)
    covs = None if covs_xyt is None else np.asarray(covs_xyt, dtype=np.float64).reshape(-1, 3, 3)
    writer.add_topic(topic, POSE_WITH_COVARIANCE_STAMPED)
    for k, stamp in enumerate(stamps.tolist()):
        cov = None if covs is None else covs[k]
        writer.write(topic, stamp, pose_with_covariance_stamped_msg(stamp, poses[k], cov, frame_id))
    return stamps.shape[0]


# --------------------------------------------------------------- reading
class BagMessage(NamedTuple):
    """One message of a bag.

    Attributes:
        topic: topic name.
        msgtype: e.g. ``"nav_msgs/msg/Odometry"``.
        log_time_ns: bag (log) time, ns.
        msg: decoded rosbags message, or the CDR ``bytes`` when read raw.
    """

    topic: str
    msgtype: str
    log_time_ns: int
    msg: Any


@dataclass(frozen=True)
class TopicInfo:
    """A topic of a bag: type, count, embedded definition and recorded publisher QoS."""

    msgtype: str
    count: int
    msgdef: str
    rihs01: str
    offered_qos: tuple[Qos, ...] = ()


@dataclass(frozen=True)
class BagSummary:
    """What a bag holds (from its index, nothing decoded)."""

    topics: dict[str, TopicInfo]
    start_ns: int
    end_ns: int
    message_count: int
    custom_data: dict[str, str]


def custom_data(path: str | Path) -> dict[str, str]:
    """``custom_data`` of a rosbag2 directory's ``metadata.yaml`` (``{}`` when absent)."""
    meta = Path(path) / "metadata.yaml"
    if not meta.is_file():
        return {}
    info = yaml.safe_load(meta.read_text()).get("rosbag2_bagfile_information", {})
    return dict(info.get("custom_data") or {})


def bag_summary(path: str | Path) -> BagSummary:
    """Topics, counts, time span (``end_ns`` exclusive) and custom data of a bag."""
    with AnyReader([Path(path)], default_typestore=TYPESTORE) as reader:
        topics = {
            c.topic: TopicInfo(
                c.msgtype,
                c.msgcount,
                c.msgdef.data,
                c.digest,
                tuple(getattr(c.ext, "offered_qos_profiles", ())),
            )
            for c in reader.connections
        }
        return BagSummary(
            topics, reader.start_time, reader.end_time, reader.message_count, custom_data(path)
        )


def read_messages(
    path: str | Path, topics: Iterable[str] | None = None, *, raw: bool = False
) -> Iterator[BagMessage]:
    """Iterate a bag in log-time order (ties in write order).

    Args:
        path: rosbag2 directory (or ROS 1 bag).
        topics: only these topics (``odom`` matches ``/odom``); None for all.
        raw: yield CDR ``bytes`` instead of decoding.

    Yields:
        :class:`BagMessage` per message.
    """
    wanted = None if topics is None else {absolute_topic(t) for t in topics}
    with AnyReader([Path(path)], default_typestore=TYPESTORE) as reader:
        connections = [
            c for c in reader.connections if wanted is None or absolute_topic(c.topic) in wanted
        ]
        if not connections:
            return
        for conn, log_time, data in reader.messages(connections=connections):
            msg = bytes(data) if raw else reader.deserialize(data, conn.msgtype)
            yield BagMessage(conn.topic, conn.msgtype, int(log_time), msg)


class PoseStream(NamedTuple):
    """The planar poses of an ``Odometry`` or ``PoseWithCovarianceStamped`` topic.

    Attributes:
        stamps_ns: ``(N,)`` header stamps.
        log_times_ns: ``(N,)`` bag times.
        poses_xyt: ``(N, 3)`` planar poses (yaw from the quaternion).
        covs_xyt: ``(N, 3, 3)`` (x, y, yaw) pose covariance blocks.
        frame_ids: header frames.
        child_frame_ids: child frames ("" for PoseWithCovarianceStamped).
    """

    stamps_ns: IntArray
    log_times_ns: IntArray
    poses_xyt: FloatArray
    covs_xyt: FloatArray
    frame_ids: list[str]
    child_frame_ids: list[str]


def read_pose_stream(path: str | Path, topic: str) -> PoseStream:
    """All planar poses of one pose-carrying topic, in log-time order.

    Works for ``nav_msgs/Odometry`` and ``geometry_msgs/PoseWithCovarianceStamped``
    (both keep a ``PoseWithCovariance`` in ``.pose``).
    """
    stamps, logs, rows, covs, frames, children = [], [], [], [], [], []
    for item in read_messages(path, [topic]):
        m = item.msg
        p, q = m.pose.pose.position, m.pose.pose.orientation
        stamps.append(int(m.header.stamp.sec) * NS_PER_SEC + int(m.header.stamp.nanosec))
        logs.append(item.log_time_ns)
        rows.append((p.x, p.y, q.x, q.y, q.z, q.w))
        covs.append(np.asarray(m.pose.covariance, dtype=np.float64))
        frames.append(m.header.frame_id)
        children.append(getattr(m, "child_frame_id", ""))
    arr = np.asarray(rows, dtype=np.float64).reshape(-1, 6)
    poses = np.column_stack([arr[:, 0], arr[:, 1], ma.quaternion_to_yaw(arr[:, 2:6])])
    return PoseStream(
        np.asarray(stamps, dtype=np.int64),
        np.asarray(logs, dtype=np.int64),
        poses,
        planar_covariance(np.asarray(covs).reshape(-1, 36)),
        frames,
        children,
    )


# ------------------------------------------------------ graphs as streams
@dataclass(frozen=True)
class GraphStreams:
    """A pose graph cut into what a robot and a front end would publish.

    Attributes:
        odom_stamps_ns: ``(N,)`` stamp of pose k.
        odom_poses_xyt: ``(N, 3)`` the sequential edges integrated from ``start_xyt``.
        odom_covs_xyt: ``(N, 3, 3)`` covariance of the motion k-1 -> k in frame k-1
            (zeros for k = 0: no motion yet).
        loop_stamps_i_ns: ``(M,)`` older stamp of each other edge.
        loop_stamps_j_ns: ``(M,)`` newer stamp.
        loop_z_xyt: ``(M, 3)`` pose of the newer state in the older one's frame.
        loop_covs_xyt: ``(M, 3, 3)`` its covariance in the older frame.
        loop_factor_index: ``(M,)`` index of the source factor of each closure.
        inverted: ``(M,)`` True where the source edge was stored newer -> older.
        skipped_priors: unary factors of the source (not written).
    """

    odom_stamps_ns: IntArray
    odom_poses_xyt: FloatArray
    odom_covs_xyt: FloatArray
    loop_stamps_i_ns: IntArray
    loop_stamps_j_ns: IntArray
    loop_z_xyt: FloatArray
    loop_covs_xyt: FloatArray
    loop_factor_index: IntArray
    inverted: NDArray[np.bool_]
    skipped_priors: int


def _sequential_factor_index(factor_i: IntArray, factor_j: IntArray, num_poses: int) -> IntArray:
    """Index of the first factor linking k-1 and k, per k = 1..N-1 (``(N-1,)``).

    Raises:
        ValueError: some pose has no factor to its predecessor.
    """
    link = np.abs(factor_i - factor_j) == 1
    newer = np.maximum(factor_i, factor_j)
    rows = np.flatnonzero(link)
    k_found, first = np.unique(newer[rows], return_index=True)
    if not np.array_equal(k_found, np.arange(1, num_poses)):
        missing = np.setdiff1d(np.arange(1, num_poses), k_found)
        raise ValueError(f"no edge between poses {missing[0] - 1} and {missing[0]}")
    return rows[first]


def graph_streams(
    stamps_ns: ArrayLike,
    factor_i: ArrayLike,
    factor_j: ArrayLike,
    factor_z_xyt: ArrayLike,
    factor_info: ArrayLike,
    start_xyt: ArrayLike = (0.0, 0.0, 0.0),
) -> GraphStreams:
    """Cut a pose graph into an odometry stream and loop closures.

    The first factor between k-1 and k is pose k's odometry; every other
    relative factor becomes a loop closure older -> newer. Information of
    the g2o residual becomes a covariance in the older frame
    (``covariance.covariance_from_information``), so a back end that applies
    The rotation of doc/bags.md recovers the file's information exactly; edges
    stored newer -> older are inverted (covariance to first order).

    Args:
        stamps_ns: ``(N,)`` increasing stamp of each pose.
        factor_i: ``(F,)`` first pose index; ``i == j`` marks a prior.
        factor_j: ``(F,)`` second pose index.
        factor_z_xyt: ``(F, 3)`` pose of j in frame i.
        factor_info: ``(F, 3, 3)`` information of the g2o residual.
        start_xyt: ``(3,)`` odometry pose of pose 0.

    Returns:
        The streams.

    Raises:
        ValueError: stamps not increasing, or the sequential chain is broken.
    """
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    fi, fj = np.asarray(factor_i, np.int64), np.asarray(factor_j, np.int64)
    z = np.asarray(factor_z_xyt, dtype=np.float64).reshape(-1, 3)
    cov = cv.covariance_from_information(np.asarray(factor_info, np.float64), z[:, 2])
    if np.any(np.diff(stamps) <= 0):
        raise ValueError("pose stamps must be strictly increasing")
    n = stamps.shape[0]
    backwards = fi > fj
    z_fwd, cov_fwd = z.copy(), cov.copy()
    if backwards.any():
        z_fwd[backwards], cov_fwd[backwards] = invert_measurements(z[backwards], cov[backwards])
    older, newer = np.minimum(fi, fj), np.maximum(fi, fj)

    seq = _sequential_factor_index(fi, fj, n)
    odom_covs = np.zeros((n, 3, 3))
    odom_covs[1:] = cov_fwd[seq]
    poses = compose_chain(np.asarray(start_xyt, dtype=np.float64), z_fwd[seq])

    is_loop = fi != fj
    is_loop[seq] = False
    loops = np.flatnonzero(is_loop)
    return GraphStreams(
        odom_stamps_ns=stamps,
        odom_poses_xyt=poses,
        odom_covs_xyt=odom_covs,
        loop_stamps_i_ns=stamps[older[loops]],
        loop_stamps_j_ns=stamps[newer[loops]],
        loop_z_xyt=z_fwd[loops],
        loop_covs_xyt=cov_fwd[loops],
        loop_factor_index=loops,
        inverted=backwards[loops],
        skipped_priors=int(np.count_nonzero(fi == fj)),
    )


class Stream(NamedTuple):
    """Messages of one topic, built on demand: ``build(k)`` is message k.

    Attributes:
        topic: topic name.
        msgtype: message type.
        log_times_ns: ``(K,)`` log time of each message.
        build: ``k -> rosbags message`` (or CDR ``bytes``).
    """

    topic: str
    msgtype: str
    log_times_ns: IntArray
    build: Callable[[int], Any]


def write_streams(writer: BagWriter, streams: Sequence[Stream]) -> None:
    """Write several streams merged in log-time order, building each message when written.

    ``build`` may return a rosbags message or CDR bytes (copied as is). Ties
    keep the order of ``streams``, then the order within a stream.
    """
    for stream in streams:
        writer.add_topic(stream.topic, stream.msgtype)
    logs = np.concatenate([np.asarray(s.log_times_ns, np.int64) for s in streams])
    which = np.concatenate([np.full(len(s.log_times_ns), n) for n, s in enumerate(streams)])
    local = np.concatenate([np.arange(len(s.log_times_ns)) for s in streams])
    for k in np.argsort(logs, kind="stable").tolist():
        stream = streams[which[k]]
        msg = stream.build(int(local[k]))
        if isinstance(msg, (bytes, memoryview)):
            writer.write_raw(stream.topic, int(logs[k]), msg)
        else:
            writer.write(stream.topic, int(logs[k]), msg)


def odometry_stream(
    topic: str,
    stamps_ns: ArrayLike,
    poses_xyt: ArrayLike,
    covs_xyt: ArrayLike | None = None,
    *,
    log_times_ns: ArrayLike | None = None,
    frame_id: str = "odom",
    child_frame_id: str = "base_link",
) -> Stream:
    """A stream of ``nav_msgs/Odometry`` (``(N,)`` stamps, ``(N, 3)`` poses, ``(N, 3, 3)`` covs)."""
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    poses = np.asarray(poses_xyt, dtype=np.float64).reshape(-1, 3)
    covs = None if covs_xyt is None else np.asarray(covs_xyt, dtype=np.float64).reshape(-1, 3, 3)
    logs = stamps if log_times_ns is None else np.asarray(log_times_ns, dtype=np.int64)

    def build(k: int) -> Any:
        cov = None if covs is None else covs[k]
        return odometry_msg(int(stamps[k]), poses[k], cov, frame_id, child_frame_id)

    return Stream(topic, ODOMETRY, logs, build)


def loop_closure_stream(
    topic: str,
    stamps_i_ns: ArrayLike,
    stamps_j_ns: ArrayLike,
    z_xyt: ArrayLike,
    covs_xyt: ArrayLike | None = None,
    *,
    log_times_ns: ArrayLike | None = None,
    typed: bool = False,
) -> Stream:
    """A stream of loop closures; log times default to ``stamps_j_ns``.

    ``typed``: ``posegraph_msgs/LoopClosure`` messages (no score, empty source)
    instead of the ``nav_msgs/Odometry`` convention.
    """
    stamps_i = np.asarray(stamps_i_ns, dtype=np.int64)
    stamps_j = np.asarray(stamps_j_ns, dtype=np.int64)
    z = np.asarray(z_xyt, dtype=np.float64).reshape(-1, 3)
    covs = None if covs_xyt is None else np.asarray(covs_xyt, dtype=np.float64).reshape(-1, 3, 3)
    logs = stamps_j if log_times_ns is None else np.asarray(log_times_ns, dtype=np.int64)

    def build(k: int) -> Any:
        cov = None if covs is None else covs[k]
        return make(int(stamps_i[k]), int(stamps_j[k]), z[k], cov)

    make = typed_loop_closure_msg if typed else loop_closure_msg
    return Stream(topic, LOOP_CLOSURE if typed else ODOMETRY, logs, build)


def write_odometry(writer: BagWriter, topic: str, *args: Any, **kwargs: Any) -> int:
    """Write one :func:`odometry_stream` (same arguments after ``topic``); returns the count."""
    stream = odometry_stream(topic, *args, **kwargs)
    write_streams(writer, [stream])
    return len(stream.log_times_ns)


def write_loop_closures(writer: BagWriter, topic: str, *args: Any, **kwargs: Any) -> int:
    """Write one :func:`loop_closure_stream` (same arguments after ``topic``); returns the count."""
    stream = loop_closure_stream(topic, *args, **kwargs)
    write_streams(writer, [stream])
    return len(stream.log_times_ns)


def graph_stream_list(
    streams: GraphStreams,
    *,
    odom_topic: str = "/odom",
    loop_topic: str = "/loop_closures",
    loop_delay_ns: int = 1_000_000,
    typed: bool = False,
) -> list[Stream]:
    """Odometry and loop-closure streams of a cut graph.

    A closure is logged ``loop_delay_ns`` after the odometry of its newer
    state, as a front end would publish it once that state exists; ``typed``
    as in :func:`loop_closure_stream`.
    """
    s = streams
    return [
        odometry_stream(odom_topic, s.odom_stamps_ns, s.odom_poses_xyt, s.odom_covs_xyt),
        loop_closure_stream(
            loop_topic,
            s.loop_stamps_i_ns,
            s.loop_stamps_j_ns,
            s.loop_z_xyt,
            s.loop_covs_xyt,
            log_times_ns=s.loop_stamps_j_ns + int(loop_delay_ns),
            typed=typed,
        ),
    ]


# ------------------------------------------------------------ simulation
def _select_false_closures(is_false_loop: NDArray[np.bool_], false_fraction: float | None):
    """Keep-mask over loop closures: every true one, and the first false ones asked for.

    Raises:
        ValueError: more false closures asked for than the simulation holds.
    """
    keep = np.ones(is_false_loop.shape[0], dtype=bool)
    if false_fraction is None:
        return keep
    if false_fraction < 0:
        raise ValueError(f"false_fraction must be >= 0, got {false_fraction}")
    wanted = round(false_fraction * int(np.count_nonzero(~is_false_loop)))
    false_rows = np.flatnonzero(is_false_loop)
    if wanted > false_rows.shape[0]:
        raise ValueError(
            f"false_fraction {false_fraction} needs {wanted} false closures, the simulation "
            f"has {false_rows.shape[0]} (simulate with a larger false_fraction)"
        )
    keep[false_rows[wanted:]] = False
    return keep


def write_simulation_bag(
    sim: Any,
    out_dir: str | Path,
    rate_hz: float | None = None,
    false_fraction: float | None = None,
    *,
    loop_delay_ns: int = 1_000_000,
    compress: bool = True,
    typed: bool = False,
) -> Path:
    """Write a simulation (``posegraph_ros.offline.simulate.Simulation``) as a bag.

    Topics: ``/odom`` (noisy odometry integrated from (0, 0, 0), frame
    ``odom`` -> ``base_link``, covariance of each step in the previous frame),
    ``/loop_closures`` (true and false, Odometry convention or, with
    ``typed``, ``posegraph_msgs/LoopClosure``, logged ``loop_delay_ns`` after
    the newer pose) and ``/ground_truth``
    (``nav_msgs/Odometry``, frame ``map`` -> ``base_link``, covariance zero).
    ``metadata.yaml`` custom_data holds the simulation parameters and the
    stamp pairs of the false closures (``posegraph_ros.*`` keys).

    Args:
        sim: the simulation (``stamps_ns``, ``poses_gt_xyt``, ``factor_*``, ``is_false``).
        out_dir: bag directory to create (must not exist).
        rate_hz: pose rate; None keeps ``sim.stamps_ns``, else pose k is at
            ``sim.stamps_ns[0] + k / rate_hz``.
        false_fraction: None writes every closure of the simulation; a number
            keeps every true closure and the first ``round(f * true)`` false ones.
        loop_delay_ns: log-time delay of a closure after its newer pose.
        compress: zstd chunk compression.
        typed: write the closures as ``posegraph_msgs/LoopClosure``.

    Returns:
        The bag directory.

    Raises:
        ValueError: bad rate, or more false closures asked for than simulated.
    """
    stamps = np.asarray(sim.stamps_ns, dtype=np.int64)
    if rate_hz is not None:
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        period_ns = round(1e9 / rate_hz)
        stamps = stamps[0] + period_ns * np.arange(stamps.shape[0], dtype=np.int64)
    streams = graph_streams(stamps, sim.factor_i, sim.factor_j, sim.factor_z_xyt, sim.factor_info)
    is_false_loop = np.asarray(sim.is_false, bool)[streams.loop_factor_index]
    keep = _select_false_closures(is_false_loop, false_fraction)
    streams = _keep_loops(streams, keep)
    false_pairs = np.column_stack(
        [
            streams.loop_stamps_i_ns[is_false_loop[keep]],
            streams.loop_stamps_j_ns[is_false_loop[keep]],
        ]
    )
    writer = BagWriter(out_dir, compress=compress)
    writer.set_custom_data("posegraph_ros.source", "posegraph_ros.simulate.simulate_manhattan")
    writer.set_custom_data("posegraph_ros.simulation", json.dumps(_params_dict(sim.params)))
    writer.set_custom_data("posegraph_ros.false_loop_closures", json.dumps(false_pairs.tolist()))
    with writer:
        write_streams(
            writer,
            [
                *graph_stream_list(streams, loop_delay_ns=loop_delay_ns, typed=typed),
                odometry_stream("/ground_truth", stamps, sim.poses_gt_xyt, frame_id="map"),
            ],
        )
    return Path(out_dir)


def _params_dict(params: Any) -> dict[str, Any]:
    """JSON-ready fields of a parameters dataclass (or ``{}``)."""
    if dataclasses.is_dataclass(params):
        return dataclasses.asdict(params)
    return {}


def _keep_loops(streams: GraphStreams, keep: NDArray[np.bool_]) -> GraphStreams:
    """The same streams with only the loop closures where ``keep``."""
    return dataclasses.replace(
        streams,
        loop_stamps_i_ns=streams.loop_stamps_i_ns[keep],
        loop_stamps_j_ns=streams.loop_stamps_j_ns[keep],
        loop_z_xyt=streams.loop_z_xyt[keep],
        loop_covs_xyt=streams.loop_covs_xyt[keep],
        loop_factor_index=streams.loop_factor_index[keep],
        inverted=streams.inverted[keep],
    )

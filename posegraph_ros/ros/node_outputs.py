"""Publishers of the node and the messages they carry, built from estimate snapshots.

Kept apart from ``node.py`` so the wiring there stays short. The Path goes out
as raw CDR bytes built in numpy (``msg_adapters.encode_path_cdr``): a 10,000
pose Path costs about 2 ms instead of about 0.2 s of message objects. Markers
are built only when someone subscribes.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseWithCovarianceStamped, TransformStamped
from nav_msgs.msg import Path
from numpy.typing import NDArray
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from visualization_msgs.msg import MarkerArray

import msg_adapters as ma
from posegraph_msgs.msg import LoopClosureDecision
from posegraph_ros.backend.config import Config
from posegraph_ros.backend.outputs import Estimate
from posegraph_ros.backend.status import LOOP_CLOSURE, LoopEvent

try:  # generated at install time (tools/gen_tf2_msgs.sh); optional
    from tf2_msgs.msg import TFMessage
except ImportError:  # pragma: no cover - depends on the install
    TFMessage = None

FloatArray = NDArray[np.float64]

# Late subscribers (RViz, tests) get the last Path, pose and markers at once.
LATCHED_QOS = QoSProfile(
    depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
)
# tf2 listeners subscribe with depth 100, reliable, volatile.
TF_QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
ECHO_QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
DIAGNOSTICS_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
DIAGNOSTICS_NAME = "posegraph_node: pose graph"


def tf2_msgs_available() -> bool:
    """True when the generated ``tf2_msgs`` package imports."""
    return TFMessage is not None


class NodeOutputs:
    """Every publisher of the node: the ``session.Outputs`` of the live node."""

    def __init__(self, node: Node, config: Config) -> None:
        self._node = node
        self._config = config
        self.path = node.create_publisher(Path, "~/path", LATCHED_QOS)
        self.pose = node.create_publisher(PoseWithCovarianceStamped, "~/pose", LATCHED_QOS)
        self.map_to_odom = node.create_publisher(TransformStamped, "~/map_to_odom", LATCHED_QOS)
        self.markers = node.create_publisher(MarkerArray, "~/graph_markers", LATCHED_QOS)
        self.accepted = node.create_publisher(
            LoopClosureDecision, "~/loop_closures/accepted", ECHO_QOS
        )
        self.rejected = node.create_publisher(
            LoopClosureDecision, "~/loop_closures/rejected", ECHO_QOS
        )
        self.diagnostics = node.create_publisher(DiagnosticArray, "/diagnostics", DIAGNOSTICS_QOS)
        self._path_version = -1
        # /tf on the node's timer (``publish_tf_at``) or, with period 0, after each update.
        self._tf_on_timer = config.transform_publish_period > 0.0
        # map->odom (x, y, yaw) of the last estimate published; None before the first pose
        # and after a reset. Replaced whole (one reference), so the timer thread reads it safely.
        self.latest_map_to_odom: FloatArray | None = None
        self.tf = None
        if config.publish_tf and tf2_msgs_available():
            self.tf = node.create_publisher(TFMessage, "/tf", TF_QOS)
        elif config.publish_tf:
            node.get_logger().warning(
                "tf2_msgs is not installed, so map->odom goes to ~/map_to_odom only "
                "(run tools/gen_tf2_msgs.sh VENV, as make install does)"
            )

    # ------------------------------------------------------------ estimate
    def publish_estimate(self, estimate: Estimate, now_ns: int) -> None:
        """Path, latest pose and map->odom (stamped with the newest odometry).

        The Path is skipped while nobody subscribes (it is the big one);
        ``path_pending`` then tells the session to send it once someone does.
        /tf gets the transform here only when ``transform_publish_period`` is 0;
        else the node's timer sends it (``publish_tf_at``).
        """
        cfg = self._config
        if self.path.get_subscription_count() > 0:
            self.path.publish(
                ma.encode_path_cdr(cfg.map_frame, estimate.path_stamps_ns, estimate.path_xyt)
            )
            self._path_version = estimate.version
        if estimate.latest is None:
            self.latest_map_to_odom = None
            return
        self.latest_map_to_odom = np.asarray(estimate.map_to_odom_xyt, dtype=np.float64)
        stamp_ns, pose_xyt, cov_xyt = estimate.latest
        self.pose.publish(
            ma.build_pose_with_covariance(
                PoseWithCovarianceStamped, stamp_ns, cfg.map_frame, pose_xyt, cov_xyt
            )
        )
        transform = ma.build_transform(
            TransformStamped, stamp_ns, cfg.map_frame, cfg.odom_frame, estimate.map_to_odom_xyt
        )
        self.map_to_odom.publish(transform)
        if self.tf is not None and not self._tf_on_timer:
            self.tf.publish(ma.build_tf_message(TFMessage, [transform]))

    def publish_tf_at(self, stamp_ns: int) -> bool:
        """map->odom of the last published estimate on /tf, stamped ``stamp_ns`` (the timer).

        Returns:
            False when nothing went out (no /tf publisher, or no pose yet).
        """
        map_to_odom_xyt = self.latest_map_to_odom
        if self.tf is None or map_to_odom_xyt is None:
            return False
        cfg = self._config
        transform = ma.build_transform(
            TransformStamped, stamp_ns, cfg.map_frame, cfg.odom_frame, map_to_odom_xyt
        )
        self.tf.publish(ma.build_tf_message(TFMessage, [transform]))
        return True

    def path_pending(self, version: int) -> bool:
        """True when the Path of ``version`` was held back and a subscriber now waits."""
        return version != self._path_version and self.path.get_subscription_count() > 0

    def publish_empty_path(self, now_ns: int) -> None:
        """An empty Path after a reset, so viewers drop the old trajectory."""
        self.latest_map_to_odom = None  # the graph is gone: no map->odom until a new pose
        empty = np.zeros(0, np.int64)
        self.path.publish(
            ma.encode_path_cdr(self._config.map_frame, empty, np.zeros((0, 3)), now_ns)
        )

    # ------------------------------------------------------------- markers
    def wants_markers(self) -> bool:
        """True when someone listens to the markers (thousands of points are costly)."""
        return self.markers.get_subscription_count() > 0

    def publish_markers(self, estimate: Estimate, now_ns: int) -> None:
        """Graph markers of a snapshot taken with its loop edges."""
        if estimate.loop_edges is None:
            return
        self.markers.publish(
            ma.encode_pose_graph_markers_cdr(
                now_ns, self._config.map_frame, estimate.path_xyt, estimate.loop_edges
            )
        )

    # --------------------------------------------------------------- echoes
    def publish_loop_events(self, events: list[LoopEvent], now_ns: int) -> None:
        """Echo decided loop closures as ``LoopClosureDecision`` (priors are only counted)."""
        for event in events:
            if event.kind == LOOP_CLOSURE:
                msg = ma.loop_event_decision_msg(LoopClosureDecision, event)
                (self.accepted if event.accepted else self.rejected).publish(msg)

    def echo_rejected(self, msg: Any, now_ns: int, reason: str) -> None:
        """Echo a closure the adapters refused (either convention) with the reason."""
        echo = ma.refused_loop_closure_decision_msg(LoopClosureDecision, msg, reason)
        self.rejected.publish(echo)

    # ---------------------------------------------------------- diagnostics
    def publish_diagnostics(self, values: Mapping[str, Any], now_ns: int) -> None:
        """One DiagnosticStatus of the back end's key/values; WARN when solves fail."""
        last = values.get("last_solve") or {}
        level, message = 0, "paused" if values.get("paused") else "ok"
        if last and not last.get("applied", True):
            level, message = 1, f"last solve not applied: {last.get('reason', '')}"
        self.diagnostics.publish(
            ma.build_diagnostic_array(
                DiagnosticArray, now_ns, DIAGNOSTICS_NAME, values, level, message
            )
        )

"""What the live node would publish, written into a rosbag2 MCAP bag (offline replay).

The ``session.Outputs`` of a replay: the same messages as
``node_outputs.NodeOutputs`` (topics under ``/posegraph_node``, plus ``/tf`` and
``/diagnostics``), built from the same estimate snapshots with the
``msg_adapters`` builders, and logged at the bag time at which the node would
have published them. What is written after every solve goes in as raw CDR
encoded without message objects (``msg_adapters.encode_path_cdr``, the
markers', pose's, transforms' and diagnostics' encoders: the bytes rosbags
would serialize); the loop-closure echoes are rosbags objects. No rclpy here.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

import msg_adapters as ma
from posegraph_ros.backend.config import Config
from posegraph_ros.backend.outputs import Estimate
from posegraph_ros.backend.status import LOOP_CLOSURE, LoopEvent
from posegraph_ros.offline import bags

FloatArray = NDArray[np.float64]

NAMESPACE = bags.NODE_NAMESPACE
PATH_TOPIC = f"{NAMESPACE}/path"
POSE_TOPIC = f"{NAMESPACE}/pose"
MAP_TO_ODOM_TOPIC = f"{NAMESPACE}/map_to_odom"
MARKERS_TOPIC = f"{NAMESPACE}/graph_markers"
ACCEPTED_TOPIC = f"{NAMESPACE}/loop_closures/accepted"
REJECTED_TOPIC = f"{NAMESPACE}/loop_closures/rejected"
TF_TOPIC = "/tf"
DIAGNOSTICS_TOPIC = "/diagnostics"
# The status name the live node gives its DiagnosticStatus.
DIAGNOSTICS_NAME = "posegraph_node: pose graph"

OUTPUT_TOPIC_TYPES: dict[str, str] = {
    PATH_TOPIC: bags.PATH,
    POSE_TOPIC: bags.POSE_WITH_COVARIANCE_STAMPED,
    MAP_TO_ODOM_TOPIC: bags.TRANSFORM_STAMPED,
    TF_TOPIC: bags.TF_MESSAGE,
    MARKERS_TOPIC: bags.MARKER_ARRAY,
    ACCEPTED_TOPIC: bags.LOOP_CLOSURE_DECISION,
    REJECTED_TOPIC: bags.LOOP_CLOSURE_DECISION,
    DIAGNOSTICS_TOPIC: bags.DIAGNOSTIC_ARRAY,
}

_TYPES = bags.TYPESTORE.types


class OutputBag:
    """The node's outputs as a bag; open with ``with OutputBag(...) as out:``.

    Attributes:
        counts: messages written per topic.
    """

    def __init__(self, path: str | Path, config: Config, *, markers: bool = True) -> None:
        """Prepare the bag (the directory must not exist).

        Args:
            path: bag directory to create.
            config: frames and ``publish_tf``.
            markers: write ``graph_markers`` (the costliest message: one point per pose).
        """
        self.path = Path(path)
        self._config = config
        self._markers = markers
        self._writer = bags.BagWriter(self.path)
        self.counts: dict[str, int] = {}

    def __enter__(self) -> OutputBag:
        self._writer.open()
        topics = dict(OUTPUT_TOPIC_TYPES)
        if not self._config.publish_tf:
            topics.pop(TF_TOPIC)
        if not self._markers:
            topics.pop(MARKERS_TOPIC)
        self._writer.add_topics(topics)
        self.counts = dict.fromkeys(topics, 0)
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Finish the bag (idempotent)."""
        self._writer.close()

    def _write(self, topic: str, log_time_ns: int, msg: Any) -> None:
        self._writer.write(topic, log_time_ns, msg)
        self.counts[topic] += 1

    def _write_raw(self, topic: str, log_time_ns: int, data: bytes) -> None:
        self._writer.write_raw(topic, log_time_ns, data)
        self.counts[topic] += 1

    # ------------------------------------------------------------ estimate
    def publish_estimate(self, estimate: Estimate, now_ns: int) -> None:
        """Path, latest pose and map->odom (stamped with the newest odometry, as the node does)."""
        cfg = self._config
        self._write_raw(
            PATH_TOPIC,
            now_ns,
            ma.encode_path_cdr(cfg.map_frame, estimate.path_stamps_ns, estimate.path_xyt),
        )
        if estimate.latest is None:
            return
        stamp_ns, pose_xyt, cov_xyt = estimate.latest
        self._write_raw(
            POSE_TOPIC,
            now_ns,
            ma.encode_pose_with_covariance_cdr(stamp_ns, cfg.map_frame, pose_xyt, cov_xyt),
        )
        frames = (stamp_ns, cfg.map_frame, cfg.odom_frame, estimate.map_to_odom_xyt)
        self._write_raw(MAP_TO_ODOM_TOPIC, now_ns, ma.encode_transform_cdr(*frames))
        if cfg.publish_tf:
            self._write_raw(TF_TOPIC, now_ns, ma.encode_tf_message_cdr(*frames))

    def path_pending(self, version: int) -> bool:
        """Never: every estimate is written with its Path."""
        return False

    def publish_empty_path(self, now_ns: int) -> None:
        """An empty Path (after a reset), so viewers drop the old trajectory."""
        empty = ma.encode_path_cdr(
            self._config.map_frame, np.zeros(0, np.int64), np.zeros((0, 3)), now_ns
        )
        self._write_raw(PATH_TOPIC, now_ns, empty)

    def wants_markers(self) -> bool:
        """True unless the bag was opened with ``markers=False``."""
        return self._markers

    def publish_markers(self, estimate: Estimate, now_ns: int) -> None:
        """Graph markers: poses, odometry edges, accepted and rejected loop edges.

        Encoded straight to CDR (``msg_adapters.marker_cdr``), as the node publishes them.
        Nothing when the bag was opened with ``markers=False`` or the snapshot has no edges.
        """
        if not self._markers or estimate.loop_edges is None:
            return
        markers = ma.encode_pose_graph_markers_cdr(
            now_ns, self._config.map_frame, estimate.path_xyt, estimate.loop_edges
        )
        self._write_raw(MARKERS_TOPIC, now_ns, markers)

    def publish_diagnostics(self, values: Mapping[str, Any], now_ns: int) -> None:
        """One DiagnosticStatus of the given counters; WARN when the last solve failed.

        Args:
            values: the node's diagnostics (``Backend.diagnostics()`` plus the
                adapter-level rejections), nested mappings flattened with dots.
            now_ns: bag time, also the header stamp.
        """
        last = values.get("last_solve") or {}
        level, message = 0, "paused" if values.get("paused") else "ok"
        if last and not last.get("applied", True):
            level, message = 1, f"last solve not applied: {last.get('reason', '')}"
        diag = ma.encode_diagnostic_array_cdr(now_ns, DIAGNOSTICS_NAME, values, level, message)
        self._write_raw(DIAGNOSTICS_TOPIC, now_ns, diag)

    # --------------------------------------------------------------- echoes
    def publish_loop_events(self, events: list[LoopEvent], now_ns: int) -> None:
        """Echo decided loop closures as ``LoopClosureDecision`` (priors are only counted)."""
        decision_cls = _TYPES[bags.LOOP_CLOSURE_DECISION]
        for event in events:
            if event.kind != LOOP_CLOSURE:
                continue
            msg = ma.loop_event_decision_msg(decision_cls, event)
            self._write(ACCEPTED_TOPIC if event.accepted else REJECTED_TOPIC, now_ns, msg)

    def echo_rejected(self, msg: Any, now_ns: int, reason: str) -> None:
        """Echo a closure the adapters refused (either convention) with the reason."""
        topic, data = rejected_echo(msg, reason)
        self.write_raw_message(topic, now_ns, data)

    def write_raw_message(self, topic: str, now_ns: int, data: bytes) -> None:
        """Write serialized bytes on one of the output topics (counted)."""
        self._write_raw(topic, now_ns, data)


def rejected_echo(msg: Any, reason: str) -> tuple[str, bytes]:
    """``(topic, CDR)`` of the rejected echo of a closure the adapters refused."""
    decision_cls = _TYPES[bags.LOOP_CLOSURE_DECISION]
    decision = ma.refused_loop_closure_decision_msg(decision_cls, msg, reason)
    return REJECTED_TOPIC, bags.serialize(decision, bags.LOOP_CLOSURE_DECISION)

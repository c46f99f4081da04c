"""``posegraph-record``: record DDS topics into a rosbag2 (MCAP) bag.

Subscriptions are raw (``raw=True``): the CDR bytes go into the bag as
received, with the Jazzy message definition embedded so ``mcap_ros2`` and
Foxglove decode the bag. A topic is subscribed once a publisher of it is
discovered, with QoS adapted to the publishers' (reliable unless one of them
is best effort; transient local when all are, so latched messages arrive),
as ``ros2 bag record`` does; the node's topics (known types) are subscribed
right away, reliable, and downgraded to best effort if such a publisher
appears. Each topic's publisher QoS profiles, as discovered, are stored in
``metadata.yaml`` (rosbag2's ``offered_qos_profiles``) when the topic's first
message arrives, so ``posegraph-play`` re-offers them (a latched topic stays
latched). The log time of a message is its receive time on
the node's clock (system time, or sim time with ``use_sim_time``; messages
received before the first ``/clock`` are logged at the first clock time).

Stops cleanly on SIGINT / SIGTERM or after ``--duration``: the bag is closed
(MCAP summary and ``metadata.yaml`` written) and the exit code is 0.
"""

from __future__ import annotations

import argparse
import signal
import sys
import time
from collections.abc import Iterable
from enum import Enum
from pathlib import Path
from typing import Any

import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rosbags.interfaces import (
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)

from posegraph_ros.offline import bags
from posegraph_ros.offline.topics import absolute_topic
from posegraph_ros.ros.play import message_class

DEFAULT_TOPICS: tuple[str, ...] = tuple(bags.NODE_TOPIC_TYPES)
# Topics whose type is known before any publisher is seen.
KNOWN_TOPIC_TYPES: dict[str, str] = {**bags.NODE_TOPIC_TYPES, "/clock": bags.CLOCK}
_DISCOVERY_PERIOD_SEC = 0.2


def adapted_qos(publisher_qos: Iterable[QoSProfile], depth: int) -> QoSProfile:
    """Subscription QoS that matches every given publisher QoS.

    Reliable unless some publisher is best effort; transient local only when
    every publisher is (a transient-local reader does not match a volatile
    writer).
    """
    offered = list(publisher_qos)
    best_effort = any(q.reliability == ReliabilityPolicy.BEST_EFFORT for q in offered)
    latched = bool(offered) and all(
        q.durability == DurabilityPolicy.TRANSIENT_LOCAL for q in offered
    )
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.BEST_EFFORT if best_effort else ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


def _bag_enum(cls: type[Enum], policy: Enum) -> Any:
    """The rosbags enum member of an rclpy policy, by name (both follow rmw's names)."""
    return cls.__members__.get(policy.name, cls.__members__["UNKNOWN"])


def _bag_time(duration: Any) -> QosTime:
    """An rclpy Duration as rosbag2's ``{sec, nsec}`` (infinite stays rmw's infinite)."""
    sec, nsec = divmod(int(duration.nanoseconds), 1_000_000_000)
    return QosTime(sec, nsec)


def bag_qos(profile: QoSProfile) -> Qos:
    """A publisher's QoS as rosbag2 stores it in ``offered_qos_profiles``.

    Discovery does not carry a writer's history: it reads back as unknown with
    depth 0, which is what ``ros2 bag record`` stores too.
    """
    return Qos(
        history=_bag_enum(QosHistory, profile.history),
        depth=int(profile.depth),
        reliability=_bag_enum(QosReliability, profile.reliability),
        durability=_bag_enum(QosDurability, profile.durability),
        deadline=_bag_time(profile.deadline),
        lifespan=_bag_time(profile.lifespan),
        liveliness=_bag_enum(QosLiveliness, profile.liveliness),
        liveliness_lease_duration=_bag_time(profile.liveliness_lease_duration),
        avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions),
    )


class BagRecorder:
    """Records topics of a node's graph into an open :class:`bags.BagWriter`.

    Call :meth:`discover` periodically (the recorder's own timer does it when
    the node spins); every callback runs in the node's executor, so writes
    are serialized without a lock when that executor is single threaded.
    """

    def __init__(
        self,
        node: Node,
        writer: bags.BagWriter,
        topics: Iterable[str],
        *,
        qos_depth: int = 1000,
        discovery_period_sec: float = _DISCOVERY_PERIOD_SEC,
    ) -> None:
        """Start watching for ``topics`` (names made absolute)."""
        self.node = node
        self.writer = writer
        self.topics = sorted({absolute_topic(t) for t in topics})
        self.qos_depth = qos_depth
        self.counts: dict[str, int] = {}
        self.skipped: dict[str, str] = {}
        self._subscriptions: dict[str, Any] = {}
        self._qos: dict[str, QoSProfile] = {}
        self._msgtypes: dict[str, str] = {}
        # Distinct offered QoS of each topic's publishers, as discovered so far.
        self._offered: dict[str, list[Qos]] = {}
        self._declared: set[str] = set()
        self._before_clock: list[tuple[str, bytes]] = []
        self._closed = False
        self.discover()
        self._timer = node.create_timer(discovery_period_sec, self.discover)

    @property
    def subscribed(self) -> list[str]:
        """Topics currently recorded."""
        return sorted(self._subscriptions)

    @property
    def subscription_qos(self) -> dict[str, QoSProfile]:
        """QoS of each current subscription."""
        return dict(self._qos)

    def discover(self) -> None:
        """Subscribe to wanted topics; adapt reliability to newly seen publishers.

        A topic with a publisher is subscribed with QoS adapted to them; a
        topic of known type (the node's, ``/clock``) is subscribed at once,
        reliable and volatile, so nothing published before discovery
        completes is missed. When a best-effort publisher appears on a topic
        subscribed reliably, the subscription is re-created best effort (a
        reliable reader would not match it).
        """
        if self._closed:
            return
        graph = dict(self.node.get_topic_names_and_types())
        for topic in self.topics:
            if topic in self.skipped:
                continue
            infos = self.node.get_publishers_info_by_topic(topic) if topic in graph else []
            offered = [i.qos_profile for i in infos]
            self._note_offered(topic, offered)
            if topic in self._subscriptions:
                self._maybe_downgrade(topic, offered)
                continue
            if topic in graph:
                types = graph[topic]
                if len(types) != 1:
                    self._skip(topic, f"published with several types {types}")
                    continue
                self._subscribe(topic, types[0], adapted_qos(offered, self.qos_depth))
            elif topic in KNOWN_TOPIC_TYPES:
                self._subscribe(topic, KNOWN_TOPIC_TYPES[topic], adapted_qos([], self.qos_depth))

    def _note_offered(self, topic: str, offered: list[QoSProfile]) -> None:
        known = self._offered.setdefault(topic, [])
        for profile in map(bag_qos, offered):
            if profile not in known:
                known.append(profile)

    def _declare(self, topic: str) -> None:
        """Add the topic to the bag with the publisher QoS known now (once)."""
        if topic in self._declared:
            return
        try:
            infos = self.node.get_publishers_info_by_topic(topic)
        except Exception as err:  # e.g. the context is already shut down at close
            # The bag must still close; what discovery saw before is kept.
            self.node.get_logger().warning(f"publisher QoS of {topic} not refreshed: {err}")
            infos = []
        self._note_offered(topic, [i.qos_profile for i in infos])
        self.writer.add_topic(
            topic, self._msgtypes[topic], offered_qos=self._offered.get(topic, [])
        )
        self._declared.add(topic)

    def _write(self, topic: str, log_time_ns: int, data: bytes) -> None:
        self._declare(topic)
        self.writer.write_raw(topic, log_time_ns, data)

    def _maybe_downgrade(self, topic: str, offered: list[QoSProfile]) -> None:
        current = self._qos[topic]
        wanted = adapted_qos(offered, self.qos_depth)
        if (
            current.reliability == ReliabilityPolicy.RELIABLE
            and wanted.reliability == ReliabilityPolicy.BEST_EFFORT
        ):
            self.node.destroy_subscription(self._subscriptions.pop(topic))
            downgraded = QoSProfile(
                history=current.history,
                depth=current.depth,
                reliability=ReliabilityPolicy.BEST_EFFORT,
                durability=current.durability,
            )
            self._subscribe(topic, self._msgtypes[topic], downgraded)

    def _skip(self, topic: str, reason: str) -> None:
        self.skipped[topic] = reason
        self.node.get_logger().warning(f"not recording {topic}: {reason}")

    def _subscribe(self, topic: str, msgtype: str, qos: QoSProfile) -> None:
        if msgtype not in bags.TYPESTORE.fielddefs:
            self._skip(topic, f"no message definition of {msgtype} in the Jazzy typestore")
            return
        try:
            cls = message_class(msgtype)
        except (ImportError, ValueError) as err:
            self._skip(topic, f"{msgtype} cannot be recorded ({err})")
            return
        self.counts.setdefault(topic, 0)
        self._qos[topic] = qos
        self._msgtypes[topic] = msgtype
        self._subscriptions[topic] = self.node.create_subscription(
            cls, topic, lambda data, topic=topic: self._on_message(topic, data), qos, raw=True
        )
        self.node.get_logger().info(
            f"recording {topic} ({msgtype}, {qos.reliability.name.lower()},"
            f" {qos.durability.name.lower()})"
        )

    def _on_message(self, topic: str, data: bytes) -> None:
        if self._closed:
            return
        now_ns = self.node.get_clock().now().nanoseconds
        self.counts[topic] += 1
        if now_ns == 0:
            # Sim time before the first /clock: hold the message until time starts,
            # so the bag does not begin at t = 0 (decades before its other messages).
            self._before_clock.append((topic, data))
            return
        self._flush_before_clock(now_ns)
        self._write(topic, now_ns, data)

    def _flush_before_clock(self, now_ns: int) -> None:
        for topic, data in self._before_clock:
            self._write(topic, now_ns, data)
        self._before_clock.clear()

    def close(self) -> None:
        """Stop recording and close the bag (idempotent)."""
        if self._closed:
            return
        self._closed = True
        if self._before_clock:
            # If time never started, log them at system time rather than lose them.
            now_ns = self.node.get_clock().now().nanoseconds
            self._flush_before_clock(now_ns or time.time_ns())
        # Topics without messages are listed in the bag too, as before any arrived.
        for topic in self._msgtypes:
            self._declare(topic)
        self.node.destroy_timer(self._timer)
        for sub in self._subscriptions.values():
            self.node.destroy_subscription(sub)
        self.writer.close()


# ------------------------------------------------------------------ CLI
def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="posegraph-record", description="Record DDS topics into a rosbag2 (MCAP) bag."
    )
    p.add_argument("out", type=Path, help="bag directory to create (must not exist)")
    p.add_argument(
        "--topics",
        nargs="+",
        default=list(DEFAULT_TOPICS),
        help="topics to record (default: the posegraph node's inputs and outputs)",
    )
    p.add_argument("--duration", type=float, default=0.0, help="stop after S seconds (0 = off)")
    p.add_argument("--no-compress", action="store_true", help="no zstd chunk compression")
    p.add_argument("--qos-depth", type=int, default=1000)
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``posegraph-record``; ROS arguments after ``--ros-args``."""
    argv = sys.argv[1:] if argv is None else argv
    ros_args = argv[argv.index("--ros-args") :] if "--ros-args" in argv else []
    args = _parser().parse_args(argv[: len(argv) - len(ros_args)])
    if args.out.exists():
        print(f"posegraph-record: {args.out} exists already, not overwriting", file=sys.stderr)
        return 2
    stop = {"requested": False}

    def request_stop(*_: object) -> None:
        stop["requested"] = True

    # Own handlers: the spin loop sees the flag, then the bag is closed normally.
    signal.signal(signal.SIGINT, request_stop)
    signal.signal(signal.SIGTERM, request_stop)
    rclpy.init(args=["posegraph-record", *ros_args], signal_handler_options=SignalHandlerOptions.NO)
    node = Node("posegraph_record")
    writer = bags.BagWriter(args.out, compress=not args.no_compress).open()
    recorder = BagRecorder(node, writer, args.topics, qos_depth=args.qos_depth)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    deadline = time.monotonic() + args.duration if args.duration > 0 else None
    try:
        while not stop["requested"] and (deadline is None or time.monotonic() < deadline):
            executor.spin_once(timeout_sec=0.1)
    finally:
        recorder.close()
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
    total = sum(recorder.counts.values())
    print(f"recorded {total} messages on {len(recorder.counts)} topics into {args.out}")
    for topic, count in sorted(recorder.counts.items()):
        print(f"  {topic}: {count}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

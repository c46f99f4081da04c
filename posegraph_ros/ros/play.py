"""``posegraph-play``: publish a rosbag2 bag over DDS in bag-time order.

Messages go out as the raw CDR bytes stored in the bag (no decoding, no
re-serialization). With ``--clock`` a ``rosgraph_msgs/Clock`` on ``/clock``
carries the bag time, so nodes with ``use_sim_time`` follow the bag. Before
the first message the player waits (bounded) until subscribers have matched.

QoS: each topic is re-offered as its publishers offered it when recorded
(``offered_qos_profiles`` in ``metadata.yaml``, see :func:`replay_qos`): a
latched (transient-local) topic stays latched, so a subscriber that joins after
the replay still gets its last message. Topics without recorded QoS are played
reliable and volatile.

Pacing: message k is published at ``wall_start + (t_k - t_0) / rate``; rate 0
(or ``max``) publishes as fast as DDS takes the messages, waiting after each
batch until every reliable subscriber has acknowledged it. An acknowledgement
means "in the subscriber's queue", not "processed": a subscriber whose
callbacks fall behind by more than its queue depth drops the oldest messages
(the node's default depth is 100). For a loss-free fast replay over DDS give
the subscriptions a deep queue (the node: ``odom_qos_depth``) or use a finite
rate; ``posegraph-replay`` is the deterministic offline path.
"""

from __future__ import annotations

import argparse
import importlib
import signal
import sys
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import rclpy
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rosbags.interfaces import Qos, QosDurability, QosReliability

from posegraph_ros.offline import bags
from posegraph_ros.offline.topics import absolute_topic

CLOCK_TOPIC = "/clock"
_WAIT_POLL_SEC = 0.05


def message_class(msgtype: str) -> type:
    """Rclpy class of ``pkg/msg/Name``.

    Raises:
        ImportError: the package is not installed or has no such message.
    """
    package, _, name = msgtype.split("/")
    module = importlib.import_module(f"{package}.msg")
    try:
        return getattr(module, name)
    except AttributeError:
        raise ImportError(f"{package}.msg has no {name}") from None


def replay_qos(offered: Sequence[Qos], depth: int) -> QoSProfile:
    """Publisher QoS that re-offers a topic's recorded publisher QoS.

    Reliable unless every recorded publisher was best effort, transient local
    if any was (a reliable, transient-local writer also serves best-effort and
    volatile readers, so every subscriber that matched then matches now).
    A latched topic keeps the recorded depth, or 1 when discovery reported none
    (the usual case): late joiners get its last message, as from the original
    publisher. Other topics use ``depth`` (the history the acknowledgement
    waits need). No recorded QoS: reliable, volatile.
    """
    best_effort = bool(offered) and all(
        q.reliability == QosReliability.BEST_EFFORT for q in offered
    )
    latched = any(q.durability == QosDurability.TRANSIENT_LOCAL for q in offered)
    recorded_depth = max((q.depth for q in offered), default=0)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=max(recorded_depth, 1) if latched else depth,
        reliability=ReliabilityPolicy.BEST_EFFORT if best_effort else ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


def parse_remaps(remaps: Iterable[str]) -> dict[str, str]:
    """``["old:=new", ...]`` -> ``{"/old": "/new"}`` (names made absolute).

    Raises:
        ValueError: an entry without ``:=`` or with an empty side.
    """
    out: dict[str, str] = {}
    for entry in remaps:
        old, sep, new = entry.partition(":=")
        if not sep or not old.strip() or not new.strip():
            raise ValueError(f"remap {entry!r} is not of the form old:=new")
        out[absolute_topic(old)] = absolute_topic(new)
    return out


@dataclass
class PlayOptions:
    """How to play a bag.

    Attributes:
        rate: bag seconds per wall second; 0 = as fast as possible.
        clock: publish ``/clock`` with the bag time.
        clock_period_ns: at most one clock message per this much bag time
            (and always one before a message whose time moved past it).
        topics: only these bag topics (None: all).
        remaps: bag topic -> published topic.
        wait_subscribers_sec: how long to wait for subscribers before starting.
        settle_sec: after the first subscriber matched, how long to wait for more.
        batch: in as-fast-as-possible mode, wait for acknowledgements every this
            many messages.
        ack_timeout_sec: bound of each acknowledgement wait.
        qos_depth: publisher history depth of the topics that are not latched.
        wait_for: ``{published topic: count}``: instead of the default rule, wait
            until each of these topics has at least that many subscribers.
    """

    rate: float = 1.0
    clock: bool = False
    clock_period_ns: int = 10_000_000
    topics: Sequence[str] | None = None
    remaps: dict[str, str] = field(default_factory=dict)
    wait_subscribers_sec: float = 10.0
    settle_sec: float = 0.5
    batch: int = 100
    ack_timeout_sec: float = 5.0
    qos_depth: int = 1000
    wait_for: dict[str, int] = field(default_factory=dict)


@dataclass
class PlayResult:
    """What was published."""

    published: dict[str, int] = field(default_factory=dict)
    clock_messages: int = 0
    skipped_topics: dict[str, str] = field(default_factory=dict)
    wall_sec: float = 0.0
    bag_sec: float = 0.0
    interrupted: bool = False


class BagPlayer:
    """Publishes one bag through a node's publishers (raw CDR bytes).

    The node needs no spinning: publishing and acknowledgement waits work
    without an executor, so a test may spin its subscribers elsewhere.
    """

    def __init__(self, node: Node, bag: str | Path, options: PlayOptions | None = None) -> None:
        """Create the publishers of every playable topic of ``bag``."""
        self.node = node
        self.bag = Path(bag)
        self.options = options or PlayOptions()
        self.result = PlayResult()
        self._stop = False
        self._publishers: dict[str, Any] = {}
        self._out_topic: dict[str, str] = {}
        self._qos: dict[str, QoSProfile] = {}
        qos = QoSProfile(
            history=HistoryPolicy.KEEP_LAST,
            depth=self.options.qos_depth,
            reliability=ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.VOLATILE,
        )
        summary = bags.bag_summary(self.bag)
        wanted = (
            None
            if self.options.topics is None
            else {absolute_topic(t) for t in self.options.topics}
        )
        for topic, info in summary.topics.items():
            name = absolute_topic(topic)
            if wanted is not None and name not in wanted:
                continue
            if self.options.clock and name == CLOCK_TOPIC:
                self.result.skipped_topics[topic] = "replaced by --clock"
                continue
            try:
                cls = message_class(info.msgtype)
            except (ImportError, ValueError) as err:
                self.result.skipped_topics[topic] = f"type {info.msgtype} not available: {err}"
                node.get_logger().warning(f"skipping {topic}: {info.msgtype} is not importable")
                continue
            out = self.options.remaps.get(name, name)
            self._qos[topic] = replay_qos(info.offered_qos, self.options.qos_depth)
            self._publishers[topic] = node.create_publisher(cls, out, self._qos[topic])
            self._out_topic[topic] = out
        self._clock_pub = None
        if self.options.clock:
            clock_cls = message_class(bags.CLOCK)
            self._clock_pub = node.create_publisher(clock_cls, CLOCK_TOPIC, qos)
        self._start_ns = summary.start_ns
        self._end_ns = summary.end_ns

    @property
    def output_topics(self) -> dict[str, str]:
        """Bag topic -> published topic of every played topic."""
        return dict(self._out_topic)

    @property
    def publisher_qos(self) -> dict[str, QoSProfile]:
        """Bag topic -> QoS it is published with."""
        return dict(self._qos)

    def stop(self) -> None:
        """Ask a running :meth:`play` to return after the current message."""
        self._stop = True

    def wait_for_subscribers(self) -> bool:
        """Wait (bounded) until subscribers match; True if any did.

        Returns when every publisher has a subscriber, or ``settle_sec`` after
        the first match (other topics may simply have no subscriber), or at
        ``wait_subscribers_sec``.
        """
        opts = self.options
        deadline = time.monotonic() + opts.wait_subscribers_sec
        if opts.wait_for:
            return self._wait_for_counts(deadline)
        first_match: float | None = None
        while not self._stop and time.monotonic() < deadline:
            counts = [p.get_subscription_count() for p in self._publishers.values()]
            if counts and all(counts):
                return True
            if any(counts) and first_match is None:
                first_match = time.monotonic()
            if first_match is not None and time.monotonic() - first_match >= opts.settle_sec:
                return True
            time.sleep(_WAIT_POLL_SEC)
        return first_match is not None

    def _wait_for_counts(self, deadline: float) -> bool:
        by_output = {out: self._publishers[t] for t, out in self._out_topic.items()}
        if self._clock_pub is not None:
            by_output[CLOCK_TOPIC] = self._clock_pub
        unknown = set(self.options.wait_for) - set(by_output)
        if unknown:
            self.node.get_logger().warning(f"--wait-for names unplayed topics {sorted(unknown)}")
        wanted = {t: n for t, n in self.options.wait_for.items() if t in by_output}
        while not self._stop and time.monotonic() < deadline:
            if all(by_output[t].get_subscription_count() >= n for t, n in wanted.items()):
                return True
            time.sleep(_WAIT_POLL_SEC)
        return all(by_output[t].get_subscription_count() >= n for t, n in wanted.items())

    def play(self) -> PlayResult:
        """Publish every message in bag-time order; returns the counts."""
        opts = self.options
        topics = list(self._publishers)
        wall_start = time.monotonic()
        last_clock_ns: int | None = None
        since_ack = 0
        bag_ns = self._start_ns
        for item in bags.read_messages(self.bag, topics, raw=True):
            if self._stop:
                self.result.interrupted = True
                break
            bag_ns = item.log_time_ns
            if opts.rate > 0:
                self._sleep_until(wall_start + (bag_ns - self._start_ns) / 1e9 / opts.rate)
            if self._clock_pub is not None and (
                last_clock_ns is None or bag_ns - last_clock_ns >= opts.clock_period_ns
            ):
                self._publish_clock(bag_ns)
                last_clock_ns = bag_ns
            self._publishers[item.topic].publish(item.msg)
            self.result.published[item.topic] = self.result.published.get(item.topic, 0) + 1
            since_ack += 1
            if opts.rate <= 0 and since_ack >= opts.batch:
                self._wait_acked()
                since_ack = 0
        if self._clock_pub is not None and not self.result.interrupted:
            # The last clock tick is the bag's last time, so sim-time timers reach it.
            self._publish_clock(bag_ns)
        self._wait_acked()
        self.result.wall_sec = time.monotonic() - wall_start
        self.result.bag_sec = (bag_ns - self._start_ns) / 1e9
        return self.result

    def _publish_clock(self, stamp_ns: int) -> None:
        assert self._clock_pub is not None
        self._clock_pub.publish(bags.serialize(bags.clock_msg(stamp_ns), bags.CLOCK))
        self.result.clock_messages += 1

    def _sleep_until(self, wall_time: float) -> None:
        # Short sleeps so a stop request is seen promptly even at slow rates.
        while not self._stop:
            remaining = wall_time - time.monotonic()
            if remaining <= 0:
                return
            time.sleep(min(remaining, 0.1))

    def _wait_acked(self) -> None:
        timeout = Duration(seconds=self.options.ack_timeout_sec)
        pubs = list(self._publishers.values())
        if self._clock_pub is not None:
            pubs.append(self._clock_pub)
        for pub in pubs:
            if pub.get_subscription_count():
                pub.wait_for_all_acked(timeout)


# ------------------------------------------------------------------ CLI
def parse_wait_for(entries: Iterable[str]) -> dict[str, int]:
    """``["/odom=2", "loop_closures"]`` -> ``{"/odom": 2, "/loop_closures": 1}``.

    Raises:
        ValueError: a count that is not a positive integer.
    """
    out: dict[str, int] = {}
    for entry in entries:
        topic, sep, count = entry.partition("=")
        value = int(count) if sep else 1
        if value < 1 or not topic.strip():
            raise ValueError(f"--wait-for {entry!r}: expected TOPIC or TOPIC=N with N >= 1")
        out[absolute_topic(topic)] = value
    return out


def _rate(text: str) -> float:
    if text.strip().lower() == "max":
        return 0.0
    value = float(text)
    if value < 0:
        raise argparse.ArgumentTypeError("rate must be >= 0 (0 or 'max': as fast as possible)")
    return value


def _parser() -> argparse.ArgumentParser:
    defaults = PlayOptions()
    p = argparse.ArgumentParser(
        prog="posegraph-play", description="Publish a rosbag2 (MCAP) bag over DDS in bag time."
    )
    p.add_argument("bag", type=Path, help="rosbag2 directory")
    p.add_argument(
        "--rate", type=_rate, default=1.0, help="playback rate; 0 or 'max' = as fast as possible"
    )
    p.add_argument("--clock", action="store_true", help="publish /clock (for use_sim_time)")
    p.add_argument(
        "--clock-hz",
        type=float,
        default=1e9 / defaults.clock_period_ns,
        help="max /clock messages per bag second (default %(default)g)",
    )
    p.add_argument("--remap", nargs="+", default=[], metavar="OLD:=NEW", help="rename topics")
    p.add_argument("--topics", nargs="+", help="only these bag topics")
    p.add_argument(
        "--wait-subscribers",
        type=float,
        default=defaults.wait_subscribers_sec,
        metavar="SEC",
        help="wait at most this long for subscribers before starting (default %(default)g)",
    )
    p.add_argument(
        "--wait-for",
        nargs="+",
        default=[],
        metavar="TOPIC[=N]",
        help="wait until each (published) topic has N subscribers (default rule: all topics"
        " matched, or 0.5 s after the first match)",
    )
    p.add_argument("--qos-depth", type=int, default=defaults.qos_depth)
    return p


def _options(args: argparse.Namespace) -> PlayOptions:
    if args.clock_hz <= 0:
        raise ValueError("--clock-hz must be > 0")
    return PlayOptions(
        rate=args.rate,
        clock=args.clock,
        clock_period_ns=round(1e9 / args.clock_hz),
        topics=args.topics,
        remaps=parse_remaps(args.remap),
        wait_subscribers_sec=args.wait_subscribers,
        qos_depth=args.qos_depth,
        wait_for=parse_wait_for(args.wait_for),
    )


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``posegraph-play``; ROS arguments after ``--ros-args``."""
    argv = sys.argv[1:] if argv is None else argv
    ros_args = argv[argv.index("--ros-args") :] if "--ros-args" in argv else []
    args = _parser().parse_args(argv[: len(argv) - len(ros_args)])
    try:
        options = _options(args)
        bags.bag_summary(args.bag)
    except Exception as err:
        print(f"posegraph-play: {err}", file=sys.stderr)
        return 2
    # Own signal handling: a stop request finishes the current message and
    # returns normally, instead of rclpy shutting the context under a publish.
    rclpy.init(args=["posegraph-play", *ros_args], signal_handler_options=SignalHandlerOptions.NO)
    node = Node("posegraph_play")
    try:
        player = BagPlayer(node, args.bag, options)
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: player.stop())
        if not player.wait_for_subscribers():
            node.get_logger().warning("no subscriber matched; playing anyway")
        result = player.play()
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    total = sum(result.published.values())
    print(
        f"published {total} messages on {len(result.published)} topics"
        f" ({result.clock_messages} /clock) in {result.wall_sec:.2f} s wall"
        f" for {result.bag_sec:.2f} s of bag" + (" (interrupted)" if result.interrupted else "")
    )
    for topic, reason in result.skipped_topics.items():
        print(f"skipped {topic}: {reason}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

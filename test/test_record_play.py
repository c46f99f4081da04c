"""posegraph-play and posegraph-record through rclpy, launch-less, in their own DDS domain."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import rclpy
from geometry_msgs.msg import PoseWithCovarianceStamped
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from msg_compare import assert_messages_match
from nav_msgs.msg import Odometry
from nav_msgs.msg import Path as PathMsg
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from rclpy_helpers import dying_with_this_process, next_domain_id
from rosbags.highlevel import AnyReader
from rosgraph_msgs.msg import Clock

from posegraph_ros.offline import bags
from posegraph_ros.ros.play import BagPlayer, PlayOptions, parse_remaps, parse_wait_for, replay_qos
from posegraph_ros.ros.record import BagRecorder, adapted_qos, bag_qos

REPO = Path(__file__).resolve().parent.parent
T0_NS = 1_700_000_000_000_000_000
PERIOD_NS = 100_000_000
RELIABLE = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
# Bound of every wait here: it only ends a wait that will not succeed, sized for a loaded
# 2-core machine (a process start-up there takes several times its unloaded ~2 s).
WAIT_SEC = 60.0


@pytest.fixture
def context() -> Iterator[rclpy.context.Context]:
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx, domain_id=next_domain_id())
    yield ctx
    ctx.try_shutdown()


class Spinner:
    """An executor spinning nodes in a thread until stopped."""

    def __init__(self, ctx: rclpy.context.Context, *nodes: Node) -> None:
        self.executor = SingleThreadedExecutor(context=ctx)
        for node in nodes:
            self.executor.add_node(node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            self.executor.spin_once(timeout_sec=0.02)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=WAIT_SEC)
        self.executor.shutdown()


def _wait_until(predicate: Callable[[], bool], timeout_sec: float = WAIT_SEC) -> bool:
    deadline = time.monotonic() + timeout_sec
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


def _write_bag(path: Path, n: int = 40) -> Path:
    rng = np.random.default_rng(0)
    stamps = T0_NS + PERIOD_NS * np.arange(n, dtype=np.int64)
    poses = rng.uniform(-3, 3, (n, 3))
    with bags.BagWriter(path) as writer:
        bags.write_streams(
            writer,
            [
                bags.odometry_stream("/odom", stamps, poses, np.tile(np.eye(3) * 1e-2, (n, 1, 1))),
                bags.loop_closure_stream(
                    "/loop_closures",
                    stamps[:5],
                    stamps[-5:],
                    poses[:5],
                    log_times_ns=stamps[-5:] + 1000,
                ),
                bags.odometry_stream("/ground_truth", stamps[::4], poses[::4], frame_id="map"),
            ],
        )
    return path


def _raw_by_topic(path: Path) -> dict[str, list[bytes]]:
    out: dict[str, list[bytes]] = {}
    for item in bags.read_messages(path, raw=True):
        out.setdefault(item.topic, []).append(item.msg)
    return out


class Listener:
    """Raw subscriptions on some topics, collecting what arrives per topic."""

    def __init__(self, ctx: rclpy.context.Context, topics: dict[str, type]) -> None:
        self.node = Node("listener", context=ctx)
        self.received: dict[str, list[bytes]] = {t: [] for t in topics}
        for topic, cls in topics.items():
            self.node.create_subscription(
                cls, topic, lambda d, t=topic: self.received[t].append(d), RELIABLE, raw=True
            )

    def count(self) -> int:
        return sum(len(v) for v in self.received.values())


# ------------------------------------------------------------------ play
def test_play_delivers_every_message_in_order_as_the_bag_bytes(tmp_path, context):
    bag = _write_bag(tmp_path / "bag")
    expected = _raw_by_topic(bag)
    listener = Listener(context, {"/odom": Odometry, "/loop_closures": Odometry})
    player_node = Node("player", context=context)
    options = PlayOptions(
        rate=0.0, wait_subscribers_sec=WAIT_SEC, wait_for={"/odom": 1, "/loop_closures": 1}
    )
    player = BagPlayer(player_node, bag, options)
    spinner = Spinner(context, listener.node)
    try:
        assert player.wait_for_subscribers()
        result = player.play()
        assert _wait_until(lambda: listener.count() >= 45)
    finally:
        spinner.stop()
        player_node.destroy_node()
        listener.node.destroy_node()
    assert result.published == {"/odom": 40, "/loop_closures": 5, "/ground_truth": 10}
    assert listener.received["/odom"] == expected["/odom"]
    assert listener.received["/loop_closures"] == expected["/loop_closures"]


def test_play_with_clock_and_remap(tmp_path, context):
    bag = _write_bag(tmp_path / "bag", n=10)
    received: dict[str, list] = {"clock": [], "odom": []}
    node = Node("listener", context=context)
    node.create_subscription(Clock, "/clock", lambda m: received["clock"].append(m), RELIABLE)
    node.create_subscription(
        Odometry, "/robot/odom", lambda m: received["odom"].append(m), RELIABLE
    )
    player_node = Node("player", context=context)
    options = PlayOptions(
        rate=50.0,
        clock=True,
        topics=["odom"],
        remaps=parse_remaps(["odom:=/robot/odom"]),
        wait_subscribers_sec=WAIT_SEC,
        # Without wait_for the player waits for its topic publishers only, not /clock's.
        wait_for={"/robot/odom": 1, "/clock": 1},
    )
    player = BagPlayer(player_node, bag, options)
    spinner = Spinner(context, node)
    try:
        assert player.output_topics == {"/odom": "/robot/odom"}
        assert player.wait_for_subscribers()
        result = player.play()
        assert _wait_until(lambda: len(received["odom"]) >= 10 and len(received["clock"]) >= 11)
    finally:
        spinner.stop()
        player_node.destroy_node()
        node.destroy_node()
    assert result.published == {"/odom": 10}
    stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in received["odom"]]
    assert stamps == (T0_NS + PERIOD_NS * np.arange(10)).tolist()
    clock = [m.clock.sec * 10**9 + m.clock.nanosec for m in received["clock"]]
    # One tick per message (10 Hz bag, 100 Hz clock cap) plus the final one.
    assert clock == sorted(clock) and clock[0] == T0_NS and clock[-1] == stamps[-1]
    assert result.clock_messages == len(clock) == 11


def test_parse_remaps_rejects_malformed_entries():
    assert parse_remaps(["a:=b", "/c:=/d/e"]) == {"/a": "/b", "/c": "/d/e"}
    for bad in ["a=b", ":=b", "a:="]:
        with pytest.raises(ValueError, match="old:=new"):
            parse_remaps([bad])


# ---------------------------------------------------------------- record
def test_record_in_process_and_read_back(tmp_path, context):
    pub_node = Node("talker", context=context)
    odom_pub = pub_node.create_publisher(Odometry, "/odom", RELIABLE)
    best_effort = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)
    pose_pub = pub_node.create_publisher(PoseWithCovarianceStamped, "/posegraph_node/pose", 10)
    path_pub = pub_node.create_publisher(PathMsg, "/posegraph_node/path", best_effort)
    rec_node = Node("recorder", context=context)
    out = tmp_path / "recorded"
    writer = bags.BagWriter(out).open()
    recorder = BagRecorder(rec_node, writer, ["odom", "/posegraph_node/path"], qos_depth=1000)
    spinner = Spinner(context, rec_node)
    sent = []
    try:
        assert _wait_until(lambda: len(recorder.subscribed) == 2)
        assert _wait_until(lambda: odom_pub.get_subscription_count() == 1)
        assert _wait_until(lambda: path_pub.get_subscription_count() == 1)
        for k in range(30):
            msg = Odometry()
            msg.header.stamp.sec = 1_700_000_000 + k
            msg.header.frame_id = "odom"
            msg.child_frame_id = "base_link"
            msg.pose.pose.position.x = 0.5 * k
            msg.pose.pose.orientation.w = 1.0
            msg.pose.covariance[0] = 0.01 * (k + 1)
            odom_pub.publish(msg)
            sent.append(msg)
            pose_pub.publish(PoseWithCovarianceStamped())
        path = PathMsg()
        path.header.frame_id = "map"
        path_pub.publish(path)
        assert _wait_until(lambda: recorder.counts["/odom"] == 30)
        assert _wait_until(lambda: recorder.counts["/posegraph_node/path"] == 1)
    finally:
        spinner.stop()
        recorder.close()
        rec_node.destroy_node()
        pub_node.destroy_node()
    assert "/posegraph_node/pose" not in recorder.counts  # not asked for
    # Known topics start reliable; the best-effort publisher made the path one best effort.
    assert recorder.subscription_qos["/odom"].reliability == ReliabilityPolicy.RELIABLE
    assert (
        recorder.subscription_qos["/posegraph_node/path"].reliability
        == ReliabilityPolicy.BEST_EFFORT
    )
    # Decoded, not as bytes: the publisher's serialization leaves the CDR padding
    # uninitialised, so the recorded bytes need not equal another serialization's.
    raw = _raw_by_topic(out)
    assert len(raw["/odom"]) == len(sent)
    for k, (data, msg) in enumerate(zip(raw["/odom"], sent, strict=True)):
        assert_messages_match(deserialize_message(data, Odometry), msg, where=f"odom {k}")
    with AnyReader([out]) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        xs = [
            reader.deserialize(d, c.msgtype).pose.pose.position.x
            for c, _, d in reader.messages()
            if c.topic == "/odom"
        ]
    assert types["/odom"] == bags.ODOMETRY
    assert xs == [0.5 * k for k in range(30)]
    (mcap_file,) = out.glob("*.mcap")
    with open(mcap_file, "rb") as handle:
        reader = make_reader(handle, decoder_factories=[DecoderFactory()])
        decoded = [(ch.topic, m) for _, ch, _, m in reader.iter_decoded_messages()]
    covs = [m.pose.covariance[0] for t, m in decoded if t == "/odom"]
    np.testing.assert_allclose(covs, 0.01 * np.arange(1, 31))


def test_record_with_sim_time_holds_messages_until_the_clock_starts(tmp_path, context):
    from rclpy.parameter import Parameter

    pub_node = Node("talker", context=context)
    odom_pub = pub_node.create_publisher(Odometry, "/odom", RELIABLE)
    clock_pub = pub_node.create_publisher(Clock, "/clock", RELIABLE)
    rec_node = Node(
        "recorder",
        context=context,
        parameter_overrides=[Parameter("use_sim_time", Parameter.Type.BOOL, True)],
    )
    out = tmp_path / "sim_time"
    recorder = BagRecorder(rec_node, bags.BagWriter(out).open(), ["/odom"])
    spinner = Spinner(context, rec_node)
    try:
        assert _wait_until(lambda: odom_pub.get_subscription_count() == 1)
        for _ in range(3):
            odom_pub.publish(Odometry())
        assert _wait_until(lambda: recorder.counts["/odom"] == 3)
        clock = Clock()
        clock.clock.sec = 1_700_000_123
        assert _wait_until(lambda: clock_pub.get_subscription_count() >= 1)
        clock_pub.publish(clock)
        assert _wait_until(lambda: rec_node.get_clock().now().nanoseconds > 0)
        odom_pub.publish(Odometry())
        assert _wait_until(lambda: recorder.counts["/odom"] == 4)
    finally:
        spinner.stop()
        recorder.close()
        rec_node.destroy_node()
        pub_node.destroy_node()
    times = [m.log_time_ns for m in bags.read_messages(out)]
    assert times == [1_700_000_123 * 10**9] * 4


def test_parse_wait_for():
    assert parse_wait_for(["/odom=2", "loop_closures"]) == {"/odom": 2, "/loop_closures": 1}
    for bad in ["/odom=0", "=3", "/odom=x"]:
        with pytest.raises(ValueError):
            parse_wait_for([bad])


def test_adapted_qos_matches_the_publishers():
    reliable = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE)
    best_effort = QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)
    latched = QoSProfile(depth=1, durability=rclpy.qos.DurabilityPolicy.TRANSIENT_LOCAL)
    assert adapted_qos([reliable], 5).reliability == ReliabilityPolicy.RELIABLE
    assert adapted_qos([reliable, best_effort], 5).reliability == ReliabilityPolicy.BEST_EFFORT
    transient = rclpy.qos.DurabilityPolicy.TRANSIENT_LOCAL
    assert adapted_qos([latched], 5).durability == transient
    assert adapted_qos([latched, reliable], 5).durability != transient


# ------------------------------------------------------------ QoS in bags
def test_bag_qos_and_replay_qos_rules():
    from rclpy.duration import Duration
    from rclpy.qos import DurabilityPolicy, HistoryPolicy
    from rosbags.interfaces import QosDurability, QosHistory, QosReliability

    latched = QoSProfile(
        depth=3,
        reliability=ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL,
        deadline=Duration(seconds=2, nanoseconds=5),
    )
    stored = bag_qos(latched)
    assert stored.history == QosHistory.KEEP_LAST and stored.depth == 3
    assert stored.reliability == QosReliability.RELIABLE
    assert stored.durability == QosDurability.TRANSIENT_LOCAL
    assert (stored.deadline.sec, stored.deadline.nsec) == (2, 5)
    # Discovery reports an unset duration as rmw's "infinite" (int64 max ns).
    discovered = QoSProfile(depth=1, lifespan=Duration(nanoseconds=2**63 - 1))
    infinite = bag_qos(discovered).lifespan
    assert (infinite.sec, infinite.nsec) == (9223372036, 854775807)
    best_effort = bag_qos(QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT))
    volatile = bag_qos(QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE))
    unknown_depth = stored._replace(depth=0)

    replayed = replay_qos([stored], 1000)
    assert replayed.durability == DurabilityPolicy.TRANSIENT_LOCAL
    assert (replayed.depth, replayed.history) == (3, HistoryPolicy.KEEP_LAST)
    assert replay_qos([unknown_depth], 1000).depth == 1
    assert replay_qos([best_effort], 1000).reliability == ReliabilityPolicy.BEST_EFFORT
    mixed = replay_qos([best_effort, volatile, unknown_depth], 1000)
    assert mixed.reliability == ReliabilityPolicy.RELIABLE
    assert mixed.durability == DurabilityPolicy.TRANSIENT_LOCAL
    none = replay_qos([], 1000)
    assert (none.reliability, none.durability, none.depth) == (
        ReliabilityPolicy.RELIABLE,
        DurabilityPolicy.VOLATILE,
        1000,
    )


def _metadata_qos(path: Path) -> dict[str, list[dict]]:
    import yaml

    info = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    return {
        t["topic_metadata"]["name"]: t["topic_metadata"]["offered_qos_profiles"]
        for t in info["topics_with_message_count"]
    }


def test_recorded_qos_is_reoffered_and_latched_topics_stay_latched(tmp_path, context):
    from rclpy.qos import DurabilityPolicy
    from std_msgs.msg import String

    latched_qos = QoSProfile(
        depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
    )
    talker = Node("talker", context=context)
    latched_pub = talker.create_publisher(String, "/map_meta", latched_qos)
    sensor_pub = talker.create_publisher(
        String, "/sensor", QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)
    )
    # Published before the recorder exists: only a transient-local reader gets it.
    latched_pub.publish(String(data="the map"))
    rec_node = Node("recorder", context=context)
    out = tmp_path / "qos"
    recorder = BagRecorder(rec_node, bags.BagWriter(out).open(), ["/map_meta", "/sensor"])
    spinner = Spinner(context, rec_node)
    try:
        assert _wait_until(lambda: recorder.counts.get("/map_meta") == 1)
        assert _wait_until(lambda: sensor_pub.get_subscription_count() == 1)
        for k in range(5):
            sensor_pub.publish(String(data=f"s{k}"))
        assert _wait_until(lambda: recorder.counts.get("/sensor", 0) >= 1)
    finally:
        spinner.stop()
        recorder.close()
        rec_node.destroy_node()
        talker.destroy_node()
    (latched,) = _metadata_qos(out)["/map_meta"]
    (sensor,) = _metadata_qos(out)["/sensor"]
    assert (latched["reliability"], latched["durability"]) == ("reliable", "transient_local")
    assert (sensor["reliability"], sensor["durability"]) == ("best_effort", "volatile")

    player_node = Node("player", context=context)
    player = BagPlayer(player_node, out, PlayOptions(rate=0.0, wait_subscribers_sec=0.0))
    assert player.publisher_qos["/map_meta"].durability == DurabilityPolicy.TRANSIENT_LOCAL
    assert player.publisher_qos["/sensor"].reliability == ReliabilityPolicy.BEST_EFFORT
    result = player.play()
    assert result.published["/map_meta"] == 1
    # A subscriber that joins after the replay ended still gets the latched message.
    late = Node("late", context=context)
    got: list[str] = []
    late.create_subscription(String, "/map_meta", lambda m: got.append(m.data), latched_qos)
    spinner = Spinner(context, late)
    try:
        assert _wait_until(lambda: got == ["the map"])
        offered = [i.qos_profile for i in late.get_publishers_info_by_topic("/map_meta")]
        assert [q.durability for q in offered] == [DurabilityPolicy.TRANSIENT_LOCAL]
    finally:
        spinner.stop()
        late.destroy_node()
        player_node.destroy_node()


def test_recorder_closes_a_valid_bag_after_the_context_shut_down(tmp_path):
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx, domain_id=next_domain_id())
    node = Node("recorder", context=ctx)
    out = tmp_path / "after_shutdown"
    recorder = BagRecorder(node, bags.BagWriter(out).open(), ["/odom"])
    ctx.try_shutdown()
    recorder.close()  # the publisher-QoS query fails now; the bag must close anyway
    assert bags.bag_summary(out).topics["/odom"].count == 0


def test_typed_loop_closures_are_recorded_and_played(tmp_path, context):
    import msg_adapters as ma
    from posegraph_msgs.msg import LoopClosure

    talker = Node("talker", context=context)
    pub = talker.create_publisher(LoopClosure, "/typed_closures", RELIABLE)
    rec_node = Node("recorder", context=context)
    out = tmp_path / "typed"
    recorder = BagRecorder(rec_node, bags.BagWriter(out).open(), ["/typed_closures"])
    spinner = Spinner(context, rec_node)
    sent = [
        ma.typed_loop_closure_msg(
            LoopClosure, T0_NS + k, T0_NS + 10 + k, [k, 0.0, 0.0], None, k, "t"
        )
        for k in range(3)
    ]
    try:
        assert _wait_until(lambda: pub.get_subscription_count() == 1)
        for msg in sent:
            pub.publish(msg)
        assert _wait_until(lambda: recorder.counts.get("/typed_closures") == 3)
    finally:
        spinner.stop()
        recorder.close()
        rec_node.destroy_node()
        talker.destroy_node()
    decoded = [ma.loop_closure_from_typed_msg(m.msg) for m in bags.read_messages(out)]
    assert [(c.stamp_i_ns, c.score, c.source) for c in decoded] == [
        (T0_NS + k, float(k), "t") for k in range(3)
    ]
    listener = Listener(context, {"/typed_closures": LoopClosure})
    spinner = Spinner(context, listener.node)
    player_node = Node("player", context=context)
    try:
        player = BagPlayer(player_node, out, PlayOptions(rate=0.0, wait_subscribers_sec=WAIT_SEC))
        assert player.wait_for_subscribers()
        player.play()
        assert _wait_until(lambda: listener.count() == 3)
    finally:
        spinner.stop()
        player_node.destroy_node()
        listener.node.destroy_node()
    # Decoded, not bytes: rclpy leaves CDR alignment padding uninitialised.
    received = listener.received["/typed_closures"]
    assert len(received) == len(sent)
    for k, (data, msg) in enumerate(zip(received, sent, strict=True)):
        assert_messages_match(deserialize_message(data, LoopClosure), msg, where=f"closure {k}")


def test_default_topics_record_both_closure_conventions(tmp_path, context):
    """Known before any publisher: typed on /loop_closures, Odometry on /loop_closures_odom."""
    import msg_adapters as ma
    from posegraph_msgs.msg import LoopClosure
    from posegraph_ros.ros.record import DEFAULT_TOPICS, KNOWN_TOPIC_TYPES

    assert {"/loop_closures", "/loop_closures_odom"} <= set(DEFAULT_TOPICS)
    assert KNOWN_TOPIC_TYPES["/loop_closures"] == bags.LOOP_CLOSURE
    assert KNOWN_TOPIC_TYPES["/loop_closures_odom"] == bags.ODOMETRY
    echo = "/posegraph_node/loop_closures/rejected"
    assert KNOWN_TOPIC_TYPES[echo] == bags.LOOP_CLOSURE_DECISION
    rec_node = Node("recorder", context=context)
    out = tmp_path / "defaults"
    recorder = BagRecorder(rec_node, bags.BagWriter(out).open(), list(DEFAULT_TOPICS))
    talker = Node("talker", context=context)
    typed_pub = talker.create_publisher(LoopClosure, "/loop_closures", RELIABLE)
    odom_pub = talker.create_publisher(Odometry, "/loop_closures_odom", RELIABLE)
    spinner = Spinner(context, rec_node)
    try:
        assert _wait_until(
            lambda: typed_pub.get_subscription_count() == odom_pub.get_subscription_count() == 1
        )
        typed_pub.publish(ma.typed_loop_closure_msg(LoopClosure, T0_NS, T0_NS + 5, [1, 0, 0]))
        odom_pub.publish(ma.loop_closure_to_msg(Odometry, T0_NS + 1, T0_NS + 6, [2, 0, 0]))
        assert _wait_until(
            lambda: (
                recorder.counts.get("/loop_closures") == 1
                and recorder.counts.get("/loop_closures_odom") == 1
            )
        )
    finally:
        spinner.stop()
        recorder.close()
        rec_node.destroy_node()
        talker.destroy_node()
    topics = bags.bag_summary(out).topics
    assert topics["/loop_closures"].msgtype == bags.LOOP_CLOSURE
    assert topics["/loop_closures_odom"].msgtype == bags.ODOMETRY
    got = {m.topic: m.msg for m in bags.read_messages(out)}
    assert ma.read_typed_loop_closure(got["/loop_closures"]).stamp_i_ns == T0_NS
    assert ma.read_loop_closure(got["/loop_closures_odom"]).stamp_i_ns == T0_NS + 1


# ------------------------------------------------------ command lines
def _cli(module: str, *args: str) -> list[str]:
    return [sys.executable, "-m", module, *args, "--ros-args", "-r", "__node:=cli_under_test"]


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(next_domain_id())
    env["PYTHONPATH"] = str(REPO)
    return env


def test_record_cli_stops_cleanly_on_sigint(tmp_path):
    out = tmp_path / "rec"
    proc = subprocess.Popen(
        dying_with_this_process(_cli("posegraph_ros.ros.record", str(out))),
        cwd=REPO,
        env=_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        # The bag directory is created after the stop handlers are installed: from then
        # on SIGINT ends the recording cleanly (no pause needed).
        assert _wait_until(lambda: (out / "metadata.yaml").exists() or out.exists())
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=WAIT_SEC)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, stderr
    assert "recorded 0 messages" in stdout
    assert bags.bag_summary(out).message_count == 0


def test_play_cli_plays_a_bag_and_exits_zero(tmp_path):
    bag = _write_bag(tmp_path / "bag", n=8)
    proc = subprocess.run(
        _cli("posegraph_ros.ros.play", str(bag), "--rate", "max", "--wait-subscribers", "0"),
        cwd=REPO,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=2 * WAIT_SEC,
    )
    assert proc.returncode == 0, proc.stderr
    assert "published 15 messages on 3 topics" in proc.stdout


def test_play_cli_refuses_a_missing_bag(tmp_path):
    proc = subprocess.run(
        _cli("posegraph_ros.ros.play", str(tmp_path / "nope")),
        cwd=REPO,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    assert "posegraph-play:" in proc.stderr

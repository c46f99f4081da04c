"""Promises of doc/node.md about the node's behaviour that no other test checks.

- ``~/pause true``: automatic solves stop, also the immediate one after an
  accepted closure; data is still ingested and published by odometry
  composition; the held-back solve runs once resumed.
- Publishing as odometry arrives: at most every 0.1 s of the steady clock,
  plus a trailing publish so the last message of a burst always goes out.
- Path and markers are built only when someone subscribes; a late Path
  subscriber then gets the current Path.

In-process through rclpy (``rclpy_helpers``). Nothing here depends on how long
anything takes: the throttle's clock is replaced by one the test advances, the
trailing-edge timer is held while the test counts, and every wait is for an
event (a message, a counter) with a generous timeout that only bounds a hang.
"Everything before has been handled" is a service call answered in the node's
ingestion callback group, which is mutually exclusive: it runs after the
callbacks of messages already taken.
"""

from __future__ import annotations

import time
import types

import numpy as np
import pytest
import se2_reference as ref
from geometry_msgs.msg import PoseWithCovarianceStamped
from nav_msgs.msg import Odometry, Path
from rclpy.clock import ClockType
from rclpy_helpers import LATCHED, Inbox, RosEnv, make_node, odometry, path_arrays
from std_srvs.srv import SetBool, Trigger
from visualization_msgs.msg import MarkerArray

import msg_adapters as ma
from posegraph_msgs.msg import LoopClosureDecision
from posegraph_ros.ros import node as node_module
from posegraph_ros.ros.node import LIVE_PUBLISH_PERIOD_SEC, PoseGraphNode

T0_NS = 1_700_000_000_000_000_000
STEP_NS = 100_000_000
TIMEOUT = 30.0  # only bounds a hang; every wait ends on an event
LOOP_COV = np.diag([0.01, 0.01, 0.001])
EVERY_MESSAGE_A_KEYFRAME = {
    "min_translation_m": 0.0,
    "min_rotation_rad": 0.0,
    "covariance_mode": "fixed",
    "optimize_period_sec": 1000.0,  # no timer solve during a test
}


@pytest.fixture
def env():
    with RosEnv() as ros:
        yield ros


class Driver:
    """Publishers, a pose inbox and the services; a Path inbox only when asked."""

    def __init__(self, env: RosEnv, path: bool = True) -> None:
        self.env = env
        self.node = env.node("driver")
        self.odom = self.node.create_publisher(Odometry, "odom", 100)
        # The nav_msgs/Odometry closure convention has its own topic (typed ones: loop_closures).
        self.loops = self.node.create_publisher(Odometry, "loop_closures_odom", 100)
        self.pose = Inbox(self.node, PoseWithCovarianceStamped, "posegraph_node/pose", LATCHED)
        self.accepted = Inbox(
            self.node, LoopClosureDecision, "posegraph_node/loop_closures/accepted"
        )
        self.path = Inbox(self.node, Path, "posegraph_node/path", LATCHED) if path else None
        self.pause_client = self.node.create_client(SetBool, "posegraph_node/pause")
        self.optimize_client = self.node.create_client(Trigger, "posegraph_node/optimize")
        assert env.spin_until(
            lambda: (
                self.odom.get_subscription_count() > 0
                and self.loops.get_subscription_count() > 0
                and self.pose.subscription.get_publisher_count() > 0
                and (self.path is None or self.path.subscription.get_publisher_count() > 0)
            ),
            TIMEOUT,
        ), "node topics not matched"

    def pause(self, value: bool) -> None:
        assert self.env.call(self.pause_client, SetBool.Request(data=value), TIMEOUT).success

    def barrier(self, paused: bool) -> None:
        """Return once the node's ingestion group has handled what it has taken."""
        self.pause(paused)  # same value: a no-op answered in that group

    def optimize(self) -> Trigger.Response:
        return self.env.call(self.optimize_client, Trigger.Request(), TIMEOUT)

    def send(self, stamps_ns, poses_xyt) -> None:
        for stamp, pose in zip(stamps_ns, poses_xyt, strict=True):
            self.odom.publish(odometry(int(stamp), pose))


def walk(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stamps, true poses and drifting odometry of a 2 m square walk."""
    true = np.zeros((n, 3))
    odom = np.zeros((n, 3))
    for k in range(1, n):
        step = np.array([0.5, 0.0, np.pi / 2 if k % 4 == 0 else 0.0])
        true[k] = ref.compose(true[k - 1], step)
        odom[k] = ref.compose(odom[k - 1], step + np.array([0.01, 0.005, 0.015]))
    return T0_NS + STEP_NS * np.arange(n, dtype=np.int64), true, odom


def pose_stamp(inbox: Inbox) -> int | None:
    last = inbox.last
    return None if last is None else ma.stamp_to_ns(last.header.stamp)


class CountingTrigger:
    """Stands in for the node's solve-request guard condition and counts requests."""

    def __init__(self, guard) -> None:
        self._guard = guard
        self.count = 0

    def trigger(self) -> None:
        self.count += 1
        self._guard.trigger()


# ------------------------------------------------------------------- pause
def test_pause_suppresses_the_solve_after_a_closure_and_still_publishes(env) -> None:
    node = make_node(env, **EVERY_MESSAGE_A_KEYFRAME, optimize_on_loop_closure=True)
    requests = CountingTrigger(node._solve_request)
    node._solve_request = requests
    drive = Driver(env)
    drive.pause(True)
    stamps, true, odom = walk(14)
    drive.send(stamps[:12], odom[:12])
    assert env.spin_until(lambda: node.backend.num_poses == 12, TIMEOUT)
    drive.loops.publish(
        ma.loop_closure_to_msg(
            Odometry, int(stamps[0]), int(stamps[11]), ref.between(true[0], true[11]), LOOP_COV
        )
    )
    assert env.spin_until(lambda: len(drive.accepted) == 1, TIMEOUT)
    drive.barrier(paused=True)
    assert node.backend.diagnostics()["loop_factors"] == 1
    assert requests.count == 0  # no immediate solve was asked for
    assert node.backend.wants_immediate_solve  # ... although the closure wants one
    assert node.backend.diagnostics()["solves"] == 0

    # Still ingested and published, by odometry composition: map = odom (no solve).
    drive.send(stamps[12:13], odom[12:13])
    assert env.spin_until(
        lambda: drive.path.last is not None and path_arrays(drive.path.last)[0][-1] == stamps[12],
        TIMEOUT,
    )
    got_stamps, got_poses = path_arrays(drive.path.last)
    assert got_stamps.tolist() == stamps[:13].tolist()
    np.testing.assert_allclose(got_poses[:, :2], odom[:13, :2], rtol=0, atol=1e-9)
    assert env.spin_until(lambda: pose_stamp(drive.pose) == stamps[12], TIMEOUT)
    drive.barrier(paused=True)
    assert requests.count == 0 and node.backend.diagnostics()["solves"] == 0

    # Resumed: the next input asks for the held-back solve, which moves the path.
    drive.pause(False)
    drive.send(stamps[13:14], odom[13:14])
    assert env.spin_until(lambda: node.backend.diagnostics()["solves"] == 1, TIMEOUT)
    assert requests.count == 1
    assert env.spin_until(
        lambda: (
            drive.path.last is not None
            and np.abs(path_arrays(drive.path.last)[1][:12, :2] - odom[:12, :2]).max() > 0.05
        ),
        TIMEOUT,
    )


# --------------------------------------------------------- publish throttle
class SteadyClock:
    """The node's ``time`` module with a steady clock the test advances (ns)."""

    def __init__(self) -> None:
        self.now_ns = 0
        self.module = types.SimpleNamespace(
            monotonic_ns=lambda: self.now_ns,
            monotonic=lambda: self.now_ns / 1e9,
            sleep=time.sleep,
        )


def live_timer(node: PoseGraphNode):
    """The node's trailing-edge timer: the one on the steady clock at the live-publish period."""
    found = [
        t
        for t in node.timers
        if t.clock.clock_type == ClockType.STEADY_TIME
        and t.timer_period_ns == round(LIVE_PUBLISH_PERIOD_SEC * 1e9)
    ]
    assert len(found) == 1, found
    return found[0]


def test_live_publish_at_most_every_period_and_the_trailing_publish(env, monkeypatch) -> None:
    clock = SteadyClock()
    monkeypatch.setattr(node_module, "time", clock.module)  # the node takes its steady clock
    node = make_node(env, optimize_period_sec=1000.0, optimize_on_loop_closure=False)
    trailing = live_timer(node)
    trailing.cancel()  # the trailing edge is held until the counts are taken
    published: list[int] = []
    real_publish = node._outputs.publish_estimate

    def counting_publish(estimate, now_ns) -> None:
        published.append(None if estimate.latest is None else estimate.latest[0])
        real_publish(estimate, now_ns)

    monkeypatch.setattr(node._outputs, "publish_estimate", counting_publish)
    drive = Driver(env)
    stamps, _, odom = walk(13)

    # A burst at one instant of the steady clock: one publish.
    drive.send(stamps[:10], odom[:10])
    assert env.spin_until(lambda: node.backend.latest_odometry_stamp_ns == stamps[9], TIMEOUT)
    drive.barrier(paused=False)
    assert len(published) == 1
    # One period later the next message goes out at once...
    clock.now_ns += round(LIVE_PUBLISH_PERIOD_SEC * 1e9)
    drive.send(stamps[10:11], odom[10:11])
    assert env.spin_until(lambda: node.backend.latest_odometry_stamp_ns == stamps[10], TIMEOUT)
    drive.barrier(paused=False)
    assert published[1:] == [stamps[10]]
    # ... half a period after that it is held back.
    clock.now_ns += round(LIVE_PUBLISH_PERIOD_SEC * 1e9) // 2
    drive.send(stamps[11:13], odom[11:13])
    assert env.spin_until(lambda: node.backend.latest_odometry_stamp_ns == stamps[12], TIMEOUT)
    drive.barrier(paused=False)
    assert published[1:] == [stamps[10]]
    assert pose_stamp(drive.pose) != stamps[12]

    # The trailing publish sends the last message of the burst.
    trailing.reset()
    assert env.spin_until(lambda: pose_stamp(drive.pose) == stamps[12], TIMEOUT)
    assert env.spin_until(
        lambda: drive.path.last is not None and path_arrays(drive.path.last)[0][-1] == stamps[12],
        TIMEOUT,
    )
    assert published[2] == stamps[12]
    # The trailing edge publishes only what was held back: one message held back
    # again (the clock has not moved) gives exactly one more publish, of it.
    count = len(published)
    drive.send(stamps[12:13] + 1, odom[12:13])
    assert env.spin_until(lambda: pose_stamp(drive.pose) == stamps[12] + 1, TIMEOUT)
    assert published[count:] == [stamps[12] + 1]


# ------------------------------------------------------ without subscribers
def test_path_and_markers_are_built_only_for_subscribers(env, monkeypatch) -> None:
    built = {"path": 0, "markers": 0}
    real_path, real_markers = ma.encode_path_cdr, ma.encode_pose_graph_markers_cdr

    def path_cdr(frame_id, stamps_ns, poses_xyt, *args, **kwargs):
        built["path"] += int(len(stamps_ns) > 0)  # an empty Path (reset) does not count
        return real_path(frame_id, stamps_ns, poses_xyt, *args, **kwargs)

    def markers_cdr(*args, **kwargs):
        built["markers"] += 1
        return real_markers(*args, **kwargs)

    monkeypatch.setattr(ma, "encode_path_cdr", path_cdr)
    monkeypatch.setattr(ma, "encode_pose_graph_markers_cdr", markers_cdr)
    node = make_node(env, **EVERY_MESSAGE_A_KEYFRAME)
    drive = Driver(env, path=False)
    stamps, _, odom = walk(8)
    drive.send(stamps, odom)
    assert env.spin_until(lambda: node.backend.num_poses == 8, TIMEOUT)
    response = drive.optimize()  # a solve publishes everything it can
    assert response.success and "iterations" in response.message
    # The pose goes out (a subscriber is there), Path and markers are never built.
    assert env.spin_until(lambda: pose_stamp(drive.pose) == stamps[-1], TIMEOUT)
    drive.barrier(paused=False)
    assert built == {"path": 0, "markers": 0}

    # A late Path subscriber gets the current Path (the trailing timer sends it).
    late = Inbox(drive.node, Path, "posegraph_node/path", LATCHED)
    assert env.spin_until(lambda: late.last is not None, TIMEOUT)
    got_stamps, got_poses = path_arrays(late.last)
    want_stamps, want_poses = node.backend.path()
    assert got_stamps.tolist() == want_stamps.tolist()
    np.testing.assert_allclose(got_poses[:, :2], want_poses[:, :2], rtol=0, atol=1e-9)
    assert built["path"] >= 1 and built["markers"] == 0
    # Markers once someone listens: the next solve builds them.
    markers = Inbox(drive.node, MarkerArray, "posegraph_node/graph_markers", LATCHED)
    assert env.spin_until(lambda: node._outputs.markers.get_subscription_count() > 0, TIMEOUT)
    drive.send([stamps[-1] + STEP_NS], [ref.compose(odom[-1], np.array([0.5, 0.0, 0.0]))])
    assert env.spin_until(lambda: node.backend.num_poses == 9, TIMEOUT)
    assert drive.optimize().success
    assert env.spin_until(lambda: markers.last is not None, TIMEOUT)
    assert built["markers"] == 1

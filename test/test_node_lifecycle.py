"""PoseGraphNode as a managed node, driven through lifecycle_msgs services (no launch).

Transitions, what each state has (publishers, subscriptions, timers, services),
that an inactive node neither publishes nor takes inputs, that cleanup
releases everything and a new configure starts afresh; the /tf timer under
simulated time; QoS overrides on the closure subscription.
"""

from __future__ import annotations

import signal
import subprocess
import threading

import numpy as np
import pytest
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState
from nav_msgs.msg import Odometry, Path
from rclpy.event_handler import PublisherEventCallbacks
from rclpy.lifecycle import TransitionCallbackReturn
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy_helpers import (
    LATCHED,
    WAIT_SEC,
    Inbox,
    RosEnv,
    make_node,
    next_domain_id,
    odometry,
    start_node_process,
)
from std_srvs.srv import Trigger

import msg_adapters as ma
from posegraph_msgs.msg import LoopClosure
from posegraph_ros.ros.node import PoseGraphNode
from posegraph_ros.ros.node_outputs import tf2_msgs_available

T0_NS = 1_700_000_000_000_000_000
STEP_NS = 100_000_000
# Every odometry message a keyframe, so counts of poses are counts of messages.
KEYFRAME_EACH = {"min_translation_m": 0.0, "min_rotation_rad": 0.0, "covariance_mode": "fixed"}
# Bound of the waits on the node process (start-up, discovery, transitions over DDS):
# several times their unloaded time on a loaded 2-core machine; it only ends a hang.
PROCESS_WAIT_SEC = 90.0
# Requests safe to repeat are sent again after this long without a response
# (RosEnv.call: a server may drop the response while it has not yet discovered
# the client's response reader).
RESEND_SEC = 5.0
# Topics and services the node creates on activation (relative to its namespace).
OUTPUT_TOPICS = ("path", "pose", "map_to_odom", "graph_markers")
ACTING_SERVICES = (
    "optimize",
    "reset",
    "pause",
    "save_graph",
    "save_graph_as",
    "load_graph",
    "add_loop_closure",
    "set_mode",
)


@pytest.fixture
def env():
    with RosEnv() as ros:
        yield ros


class Manager:
    """A lifecycle manager's view of the node: ``~/change_state`` and ``~/get_state``."""

    def __init__(self, env: RosEnv, helper) -> None:
        self.env = env
        self.change = helper.create_client(ChangeState, "posegraph_node/change_state")
        self.get = helper.create_client(GetState, "posegraph_node/get_state")

    def state(self) -> str:
        return self.env.call(self.get, GetState.Request()).current_state.label

    def transition(self, transition_id: int) -> bool:
        return self.request(transition_id=transition_id)

    def request(self, transition_id: int = 0, label: str = "") -> bool:
        """``~/change_state`` with this id and label (a non-empty label is what rclpy reads)."""
        return self.env.call(self.change, change_request(transition_id, label)).success


def change_request(transition_id: int = 0, label: str = "") -> ChangeState.Request:
    request = ChangeState.Request()
    request.transition.id, request.transition.label = transition_id, label
    return request


# Requests no state has, and per primary state what its transitions are not (ids the
# state machine knows, but from another state; labels likewise). Refused, the state stays.
NEVER_VALID = [
    (255, ""),
    (0, "no_such_transition"),
    (Transition.TRANSITION_ON_CONFIGURE_SUCCESS, ""),
]
INVALID_IN = {
    "unconfigured": [
        (Transition.TRANSITION_ACTIVATE, ""),
        (Transition.TRANSITION_DEACTIVATE, ""),
        (Transition.TRANSITION_CLEANUP, ""),
        (Transition.TRANSITION_ACTIVE_SHUTDOWN, ""),
        (0, "activate"),
        # A valid id with an invalid label: rclpy goes by the label.
        (Transition.TRANSITION_CONFIGURE, "cleanup"),
    ],
    "inactive": [
        (Transition.TRANSITION_CONFIGURE, ""),
        (Transition.TRANSITION_DEACTIVATE, ""),
        (Transition.TRANSITION_UNCONFIGURED_SHUTDOWN, ""),
        (0, "configure"),
        (0, "deactivate"),
    ],
    "active": [
        (Transition.TRANSITION_CONFIGURE, ""),
        (Transition.TRANSITION_ACTIVATE, ""),
        (Transition.TRANSITION_CLEANUP, ""),
        (Transition.TRANSITION_INACTIVE_SHUTDOWN, ""),
        (0, "cleanup"),
        (0, "activate"),
    ],
}


def entity_names(node: PoseGraphNode) -> dict[str, object]:
    """Names of the node's publishers, subscriptions and services; counts of timers and guards."""
    return {
        "publishers": {p.topic_name for p in node.publishers},
        "subscriptions": {s.topic_name for s in node.subscriptions},
        "services": {s.srv_name for s in node.services},
        "timers": len(list(node.timers)),
        "guards": len(list(node.guards)),
    }


def send(env: RosEnv, publisher, first: int, count: int) -> None:
    for k in range(first, first + count):
        publisher.publish(odometry(T0_NS + k * STEP_NS, [0.1 * k, 0.0, 0.0]))


def test_transitions_create_and_release_the_node_entities(env) -> None:
    node = make_node(env, autostart=False, **KEYFRAME_EACH)
    helper = env.node("manager")
    manager = Manager(env, helper)
    odom = helper.create_publisher(Odometry, "odom", 100)
    baseline = entity_names(node)
    ns = f"{env.namespace}/posegraph_node"
    assert manager.state() == "unconfigured"
    assert f"{env.namespace}/odom" not in baseline["subscriptions"]
    assert f"{ns}/path" not in baseline["publishers"]
    assert "~/optimize" not in baseline["services"]
    with pytest.raises(RuntimeError, match="unconfigured"):
        _ = node.backend

    assert manager.transition(Transition.TRANSITION_CONFIGURE)
    assert manager.state() == "inactive"
    assert node.backend.num_poses == 0  # state exists, nothing to take inputs or publish
    assert entity_names(node) == baseline

    assert manager.transition(Transition.TRANSITION_ACTIVATE)
    assert manager.state() == "active"
    active = entity_names(node)
    assert f"{env.namespace}/odom" in active["subscriptions"]
    assert {f"{env.namespace}/loop_closures", f"{env.namespace}/pose_priors"} <= active[
        "subscriptions"
    ]
    assert {f"{ns}/{t}" for t in OUTPUT_TOPICS} <= active["publishers"]
    assert {f"~/{s}" for s in ACTING_SERVICES} <= active["services"]
    # Optimize, live-publish and /tf timers; the immediate-solve guard condition.
    assert active["timers"] == baseline["timers"] + (3 if tf2_msgs_available() else 2)
    assert active["guards"] == baseline["guards"] + 1
    assert env.spin_until(lambda: odom.get_subscription_count() == 1)
    send(env, odom, 0, 3)
    assert env.spin_until(lambda: node.backend.num_poses == 3)

    assert manager.transition(Transition.TRANSITION_DEACTIVATE)
    assert manager.state() == "inactive"
    assert entity_names(node) == baseline
    assert node.backend.num_poses == 3  # the graph stays while inactive
    assert env.spin_until(lambda: odom.get_subscription_count() == 0)

    assert manager.transition(Transition.TRANSITION_CLEANUP)
    assert manager.state() == "unconfigured"
    assert entity_names(node) == baseline
    with pytest.raises(RuntimeError, match="unconfigured"):
        _ = node.backend

    # A new configure starts from an empty graph and works as the first did.
    assert manager.transition(Transition.TRANSITION_CONFIGURE)
    assert node.backend.num_poses == 0
    assert manager.transition(Transition.TRANSITION_ACTIVATE)
    assert env.spin_until(lambda: odom.get_subscription_count() == 1)
    send(env, odom, 10, 2)
    assert env.spin_until(lambda: node.backend.num_poses == 2)
    assert node.backend.diagnostics()["received"]["odometry"] == 2

    assert manager.transition(Transition.TRANSITION_ACTIVE_SHUTDOWN)
    assert manager.state() == "finalized"
    assert entity_names(node) == baseline


def test_invalid_transitions_are_refused_and_the_node_goes_on(env) -> None:
    node = make_node(env, autostart=False, **KEYFRAME_EACH)
    helper = env.node("manager")
    manager = Manager(env, helper)
    odom = helper.create_publisher(Odometry, "odom", 100)

    def refuse_all(state: str) -> None:
        for transition_id, label in [*INVALID_IN[state], *NEVER_VALID]:
            assert not manager.request(transition_id, label), (state, transition_id, label)
            assert manager.state() == state, (state, transition_id, label)

    refuse_all("unconfigured")
    assert node.valid_transitions() == [
        (Transition.TRANSITION_CONFIGURE, "configure"),
        (Transition.TRANSITION_UNCONFIGURED_SHUTDOWN, "shutdown"),
    ]
    assert manager.request(0, "configure")  # by label
    refuse_all("inactive")
    assert manager.transition(Transition.TRANSITION_ACTIVATE)
    refuse_all("active")
    # Still serving: odometry goes in, and every valid transition still works.
    assert env.spin_until(lambda: odom.get_subscription_count() == 1)
    send(env, odom, 0, 3)
    assert env.spin_until(lambda: node.backend.num_poses == 3)
    assert node.diagnostics()["callback_errors"] == {}
    assert manager.transition(Transition.TRANSITION_DEACTIVATE)
    assert manager.transition(Transition.TRANSITION_CLEANUP)
    assert manager.state() == "unconfigured"
    assert manager.transition(Transition.TRANSITION_CONFIGURE)
    assert manager.request(0, "activate")
    assert env.spin_until(lambda: odom.get_subscription_count() == 1)
    send(env, odom, 10, 2)
    assert env.spin_until(lambda: node.backend.num_poses == 2)
    assert manager.transition(Transition.TRANSITION_ACTIVE_SHUTDOWN)
    assert manager.state() == "finalized"
    # Finalized has no transitions: anything asked is refused.
    for transition_id, label in [(Transition.TRANSITION_CONFIGURE, ""), (0, "shutdown"), (255, "")]:
        assert not manager.request(transition_id, label)
    assert manager.state() == "finalized"
    assert node.valid_transitions() == []


def test_an_inactive_node_publishes_nothing_and_takes_no_input(env) -> None:
    node = make_node(env, **KEYFRAME_EACH)  # autostart: active at once
    helper = env.node("manager")
    manager = Manager(env, helper)
    assert manager.state() == "active"
    odom = helper.create_publisher(Odometry, "odom", 100)
    path = Inbox(helper, Path, "posegraph_node/path", LATCHED)
    optimize = helper.create_client(Trigger, "posegraph_node/optimize")
    assert env.spin_until(
        lambda: odom.get_subscription_count() == 1 and path.subscription.get_publisher_count() == 1
    )
    send(env, odom, 0, 3)
    assert env.spin_until(lambda: path.last is not None and len(path.last.poses) == 3)
    assert env.spin_until(optimize.service_is_ready)

    assert manager.transition(Transition.TRANSITION_DEACTIVATE)
    # No publisher and no subscription left on the graph: nothing can go out or come in.
    assert env.spin_until(
        lambda: path.subscription.get_publisher_count() == 0 and odom.get_subscription_count() == 0
    )
    assert env.spin_until(lambda: not optimize.service_is_ready())  # the acting services go
    published = len(path)
    send(env, odom, 3, 5)  # while inactive: nobody takes these

    assert manager.transition(Transition.TRANSITION_ACTIVATE)
    assert env.spin_until(lambda: odom.get_subscription_count() == 1)
    # Reactivation re-sends the kept graph on the latched Path before new input.
    assert env.spin_until(lambda: len(path) > published)
    assert len(path.last.poses) == 3
    send(env, odom, 8, 1)
    assert env.spin_until(lambda: node.backend.num_poses == 4)
    assert node.backend.diagnostics()["received"]["odometry"] == 4  # 3 + 1: none while inactive
    assert env.spin_until(lambda: len(path.last.poses) == 4)
    assert ma.stamp_to_ns(path.last.poses[-1].header.stamp) == T0_NS + 8 * STEP_NS


def test_deactivation_waits_for_a_running_solve(env, monkeypatch) -> None:
    node = make_node(env, optimize_period_sec=1000.0, **KEYFRAME_EACH)
    helper = env.node("client")
    odom = helper.create_publisher(Odometry, "odom", 100)
    optimize = helper.create_client(Trigger, "posegraph_node/optimize")
    assert env.spin_until(lambda: odom.get_subscription_count() == 1)
    send(env, odom, 0, 3)
    assert env.spin_until(lambda: node.backend.num_poses == 3)
    assert optimize.wait_for_service(timeout_sec=WAIT_SEC)

    entered, release = threading.Event(), threading.Event()
    outputs_after_solve: list[bool] = []
    real_optimize = node.backend.optimize

    def held_optimize(**kwargs):
        entered.set()
        release.wait(30.0)
        result = real_optimize(**kwargs)
        outputs_after_solve.append(node._outputs is not None)  # still there to publish
        return result

    monkeypatch.setattr(node.backend, "optimize", held_optimize)
    env.spin_in_background()
    optimize.call_async(Trigger.Request())
    assert entered.wait(WAIT_SEC), "the solve did not start"
    results: list = []
    deactivator = threading.Thread(target=lambda: results.append(node.trigger_deactivate()))
    deactivator.start()
    assert env.spin_until(lambda: not node._active)  # deactivation began, the solve runs on
    release.set()
    deactivator.join(WAIT_SEC)
    assert results == [TransitionCallbackReturn.SUCCESS]
    assert outputs_after_solve == [True]
    assert node.diagnostics()["callback_errors"] == {}  # nothing published on a destroyed topic
    assert node.backend.diagnostics()["solves"] == 1
    assert node.lifecycle_state == "inactive"


def test_load_path_is_read_at_configure_and_published_at_activate(env, tmp_path) -> None:
    save = tmp_path / "graph.g2o"
    first = make_node(env, save_path=str(save), **KEYFRAME_EACH)
    helper = env.node("writer")
    odom = helper.create_publisher(Odometry, "odom", 100)
    assert env.spin_until(lambda: odom.get_subscription_count() == 1)
    send(env, odom, 0, 4)
    assert env.spin_until(lambda: first.backend.num_poses == 4)
    first.backend.save(str(save))
    first.trigger_shutdown()
    assert first.lifecycle_state == "finalized"

    node = make_node(env, autostart=False, load_path=str(save))
    assert node.lifecycle_state == "unconfigured"
    node.trigger_configure()
    assert node.lifecycle_state == "inactive" and node.backend.num_poses == 4
    path = Inbox(helper, Path, "posegraph_node/path", LATCHED)
    node.trigger_activate()
    assert env.spin_until(lambda: path.last is not None and len(path.last.poses) == 4)


@pytest.mark.skipif(
    not tf2_msgs_available(), reason="tf2_msgs not generated (make install does it)"
)
def test_tf_timer_under_sim_time_is_future_dated_once_per_period(env) -> None:
    from rosgraph_msgs.msg import Clock
    from tf2_msgs.msg import TFMessage

    period_ns, timeout_ns = 50_000_000, 100_000_000
    node = make_node(
        env,
        use_sim_time=True,
        transform_publish_period=period_ns / 1e9,
        transform_timeout=timeout_ns / 1e9,
        optimize_period_sec=1000.0,
        **KEYFRAME_EACH,
    )
    helper = env.node("sim")
    clock = helper.create_publisher(Clock, "/clock", 10)
    odom = helper.create_publisher(Odometry, "odom", 100)
    tf = Inbox(helper, TFMessage, "/tf")
    assert env.spin_until(
        lambda: clock.get_subscription_count() > 0 and odom.get_subscription_count() > 0
    )

    def set_clock(ns: int) -> None:
        msg = Clock()
        msg.clock.sec, msg.clock.nanosec = ma.ns_to_sec_nanosec(ns)
        clock.publish(msg)
        assert env.spin_until(lambda: node.get_clock().now().nanoseconds == ns)

    # Mid-period clock values: each step crosses exactly one period boundary.
    start_ns = 100 * 10**9 + period_ns // 2
    set_clock(start_ns)
    # The jump from 0 makes the /tf timer due once, before there is a pose: let that call
    # finish before the odometry goes in (late, it would find the pose and publish).
    assert env.spin_until(lambda: node._tf_timer.time_until_next_call() > 0)
    env.settle()
    send(env, odom, 0, 3)
    assert env.spin_until(lambda: node.backend.num_poses == 3)
    assert env.spin_until(lambda: node._outputs.latest_map_to_odom is not None)
    assert len(tf) == 0  # no /tf from updates: only the timer sends it

    expected = []
    for k in range(1, 21):  # one simulated second
        now_ns = start_ns + k * period_ns
        set_clock(now_ns)
        expected.append(now_ns + timeout_ns)
        assert env.spin_until(lambda k=k: len(tf) >= k), f"no transform in period {k}"
        assert len(tf) == k, f"{len(tf)} transforms after {k} periods"
    transforms = [t for m in tf.messages for t in m.transforms]
    assert [ma.stamp_to_ns(t.header.stamp) for t in transforms] == expected
    assert {(t.header.frame_id, t.child_frame_id) for t in transforms} == {("map", "odom")}


def test_best_effort_closures_connect_through_a_qos_override(env) -> None:
    best_effort = QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT)
    helper = env.node("front_end")
    incompatible: list = []
    closures = helper.create_publisher(
        LoopClosure,
        "loop_closures",
        best_effort,
        event_callbacks=PublisherEventCallbacks(incompatible_qos=incompatible.append),
    )
    # Default (reliable) subscription: the best-effort publisher is refused.
    plain = make_node(env, **KEYFRAME_EACH)
    assert env.spin_until(lambda: len(incompatible) > 0)
    assert closures.get_subscription_count() == 0
    plain.trigger_shutdown()
    env.nodes.remove(plain)
    plain.destroy_node()

    key = f"qos_overrides.{env.namespace}/loop_closures.subscription.reliability"
    node = make_node(env, **{key: "best_effort", **KEYFRAME_EACH})
    assert node.get_parameter(key).value == "best_effort"
    odom = helper.create_publisher(Odometry, "odom", 100)
    assert env.spin_until(
        lambda: closures.get_subscription_count() == 1 and odom.get_subscription_count() == 1
    )
    send(env, odom, 0, 10)
    assert env.spin_until(lambda: node.backend.num_poses == 10)
    z = np.array([0.9, 0.0, 0.0])
    closures.publish(
        ma.typed_loop_closure_msg(
            LoopClosure, T0_NS, T0_NS + 9 * STEP_NS, z, np.diag([0.01, 0.01, 0.001])
        )
    )
    assert env.spin_until(lambda: node.backend.diagnostics()["loop_factors"] == 1)
    # Every subscription carries override parameters (priors and odometry too).
    for topic in ("odom", "pose_priors", "loop_closures_odom"):
        name = f"qos_overrides.{env.namespace}/{topic}.subscription.reliability"
        assert node.has_parameter(name), name


def test_managed_process_goes_through_cycles_while_odometry_streams() -> None:
    """posegraph-node unmanaged at start, cycled by a manager while odometry keeps coming.

    Each deactivation destroys subscriptions and publishers while the executor
    is busy with the stream: the process must keep serving (rclpy#1284 would
    end its spin) and exit cleanly.
    """
    domain = next_domain_id()
    keyframes = ["-p", "min_translation_m:=0.0", "-p", "min_rotation_rad:=0.0"]
    proc = start_node_process(domain, ["-p", "autostart:=false", *keyframes])
    stop = threading.Event()
    try:
        with RosEnv(domain_id=domain) as env:
            helper = env.node("manager")
            change = helper.create_client(ChangeState, "/posegraph_node/change_state")
            get = helper.create_client(GetState, "/posegraph_node/get_state")
            odom = helper.create_publisher(Odometry, "/odom", 100)
            path = Inbox(helper, Path, "/posegraph_node/path", LATCHED)
            assert get.wait_for_service(timeout_sec=PROCESS_WAIT_SEC), (
                "posegraph-node not discovered"
            )

            def state() -> str:
                return env.call(
                    get, GetState.Request(), PROCESS_WAIT_SEC, RESEND_SEC
                ).current_state.label

            def transition(transition_id: int) -> bool:
                request = ChangeState.Request()
                request.transition.id = transition_id
                return env.call(change, request, PROCESS_WAIT_SEC).success

            assert state() == "unconfigured"
            # A refused request, repeated until answered, proves the server answers this
            # client before the first transition (which must not be sent twice).
            never = change_request(*NEVER_VALID[0])
            assert not env.call(change, never, PROCESS_WAIT_SEC, RESEND_SEC).success
            assert transition(Transition.TRANSITION_CONFIGURE)

            def stream() -> None:
                k = 0
                while not stop.is_set():
                    odom.publish(odometry(T0_NS + k * STEP_NS, [0.01 * k, 0.0, 0.0]))
                    k += 1
                    stop.wait(0.002)

            streamer = threading.Thread(target=stream)
            streamer.start()
            for cycle in range(8):
                assert transition(Transition.TRANSITION_ACTIVATE), f"activate {cycle}"
                assert env.spin_until(lambda: odom.get_subscription_count() == 1, PROCESS_WAIT_SEC)
                seen = len(path)
                assert env.spin_until(lambda seen=seen: len(path) > seen + 2, PROCESS_WAIT_SEC), (
                    cycle
                )
                assert transition(Transition.TRANSITION_DEACTIVATE), f"deactivate {cycle}"
                assert state() == "inactive"
            assert transition(Transition.TRANSITION_ACTIVATE)
            assert state() == "active"
            stop.set()
            streamer.join()
            assert path.last.poses  # the graph outlived every cycle
    finally:
        stop.set()
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        try:
            out, _ = proc.communicate(timeout=PROCESS_WAIT_SEC)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, _ = proc.communicate()
        # Shown by pytest when the test fails (also when an assertion above failed first).
        print(out)
    assert proc.returncode == 0, out
    assert "Traceback" not in out and "callback failed" not in out, out


def test_managed_process_refuses_invalid_transitions_and_keeps_serving() -> None:
    """posegraph-node (active by autostart) answers bad ``~/change_state`` requests and lives."""
    domain = next_domain_id()
    keyframes = ["-p", "min_translation_m:=0.0", "-p", "min_rotation_rad:=0.0"]
    proc = start_node_process(domain, keyframes)
    try:
        with RosEnv(domain_id=domain) as env:
            helper = env.node("manager")
            change = helper.create_client(ChangeState, "/posegraph_node/change_state")
            get = helper.create_client(GetState, "/posegraph_node/get_state")
            odom = helper.create_publisher(Odometry, "/odom", 100)
            path = Inbox(helper, Path, "/posegraph_node/path", LATCHED)
            assert get.wait_for_service(timeout_sec=PROCESS_WAIT_SEC), (
                "posegraph-node not discovered"
            )

            def state() -> str:
                return env.call(
                    get, GetState.Request(), PROCESS_WAIT_SEC, RESEND_SEC
                ).current_state.label

            def request(transition_id: int, label: str = "", resend: bool = False) -> bool:
                return env.call(
                    change,
                    change_request(transition_id, label),
                    PROCESS_WAIT_SEC,
                    RESEND_SEC if resend else None,
                ).success

            assert state() == "active"
            # Refused requests are safe to repeat: the first ones prove the server
            # answers this client before a valid transition is sent (only once).
            for transition_id, label in [*INVALID_IN["active"], *NEVER_VALID]:
                assert not request(transition_id, label, resend=True), (transition_id, label)
            assert state() == "active"
            assert env.spin_until(lambda: odom.get_subscription_count() == 1, PROCESS_WAIT_SEC)
            send(env, odom, 0, 3)
            assert env.spin_until(
                lambda: path.last is not None and len(path.last.poses) == 3, PROCESS_WAIT_SEC
            )
            assert request(Transition.TRANSITION_DEACTIVATE)
            assert not request(Transition.TRANSITION_DEACTIVATE)
            assert request(0, "activate")
            assert state() == "active"
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        try:
            out, _ = proc.communicate(timeout=PROCESS_WAIT_SEC)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, _ = proc.communicate()
        # Shown by pytest when the test fails (also when an assertion above failed first).
        print(out)
    assert proc.returncode == 0, out
    assert "Traceback" not in out and "callback failed" not in out, out
    # The first refusal's warning names the state and what it allows (later ones are throttled).
    assert (
        "change_state: transition id 1 not a transition of this state; the node is 'active'" in out
    )
    assert "valid transitions: deactivate (4), shutdown (7)" in out, out

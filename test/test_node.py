"""PoseGraphNode in-process through rclpy (no launch): topics, services, parameters."""

from __future__ import annotations

import math
import sys

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseWithCovarianceStamped, TransformStamped
from nav_msgs.msg import Odometry, Path
from rclpy.exceptions import ParameterException
from rclpy.parameter import Parameter
from rclpy_helpers import (
    LATCHED,
    REPO_ROOT,
    WAIT_SEC,
    Inbox,
    RosEnv,
    make_node,
    odometry,
    path_arrays,
)
from std_srvs.srv import SetBool, Trigger
from visualization_msgs.msg import MarkerArray

import msg_adapters as ma
from posegraph_msgs.msg import LoopClosure, LoopClosureDecision
from posegraph_ros.backend.config import Config
from posegraph_ros.backend.persistence import sidecar_path
from posegraph_ros.core import se2
from posegraph_ros.core.graph import FactorKind, PoseGraph
from posegraph_ros.core.solver import Solver, SolverOptions
from posegraph_ros.ros.node import PoseGraphNode
from posegraph_ros.ros.node_outputs import tf2_msgs_available

T0_NS = 1_700_000_000_000_000_000
STEP_NS = 100_000_000
LOOP_COV = np.diag([0.01, 0.01, 0.001])


@pytest.fixture
def env():
    with RosEnv() as ros:
        yield ros


class Driver:
    """The test's publishers and inboxes, relative to the test namespace."""

    def __init__(self, env: RosEnv) -> None:
        self.env = env
        node = env.node("driver")
        self.node = node
        self.odom = node.create_publisher(Odometry, "odom", 100)
        self.loops = node.create_publisher(LoopClosure, "loop_closures", 100)
        self.odom_loops = node.create_publisher(Odometry, "loop_closures_odom", 100)
        self.priors = node.create_publisher(PoseWithCovarianceStamped, "pose_priors", 100)
        self.path = Inbox(node, Path, "posegraph_node/path", LATCHED)
        self.pose = Inbox(node, PoseWithCovarianceStamped, "posegraph_node/pose", LATCHED)
        self.map_to_odom = Inbox(node, TransformStamped, "posegraph_node/map_to_odom", LATCHED)
        self.markers = Inbox(node, MarkerArray, "posegraph_node/graph_markers", LATCHED)
        self.accepted = Inbox(node, LoopClosureDecision, "posegraph_node/loop_closures/accepted")
        self.rejected = Inbox(node, LoopClosureDecision, "posegraph_node/loop_closures/rejected")
        self.diagnostics = Inbox(node, DiagnosticArray, "/diagnostics")
        self.clients = {
            name: node.create_client(Trigger, f"posegraph_node/{name}")
            for name in ("optimize", "reset", "save_graph")
        }
        self.pause_client = node.create_client(SetBool, "posegraph_node/pause")
        assert env.spin_until(
            lambda: (
                self.odom.get_subscription_count() > 0
                and self.loops.get_subscription_count() > 0
                and self.odom_loops.get_subscription_count() > 0
                and self.priors.get_subscription_count() > 0
                and self.markers.subscription.get_publisher_count() > 0
            )
        ), "node topics not matched"

    def trigger(self, name: str) -> Trigger.Response:
        return self.env.call(self.clients[name], Trigger.Request())

    def pause(self, value: bool) -> SetBool.Response:
        return self.env.call(self.pause_client, SetBool.Request(data=value))

    def send_odometry(self, stamps_ns, poses_xyt) -> None:
        for stamp, pose in zip(stamps_ns, poses_xyt, strict=True):
            self.odom.publish(odometry(int(stamp), pose))

    def send_loop(self, stamp_i, stamp_j, z_xyt, cov=LOOP_COV, score=None, source="") -> None:
        """A typed closure on ``loop_closures``."""
        msg = ma.typed_loop_closure_msg(LoopClosure, stamp_i, stamp_j, z_xyt, cov, score, source)
        self.loops.publish(msg)

    def send_odom_loop(self, stamp_i, stamp_j, z_xyt, cov=LOOP_COV) -> None:
        """A closure in the nav_msgs/Odometry convention on ``loop_closures_odom``."""
        self.odom_loops.publish(ma.loop_closure_to_msg(Odometry, stamp_i, stamp_j, z_xyt, cov))


def echoed(decision: LoopClosureDecision) -> ma.LoopClosure:
    """The values of the closure an echo carries."""
    return ma.loop_closure_from_typed_msg(decision.loop_closure)


def square_run(n: int = 24, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stamps, true poses and drifting odometry of a walk around a 3 m square."""
    true = np.zeros((n, 3))
    steps = np.tile([0.5, 0.0, 0.0], (n - 1, 1))
    steps[5::6, 2] = math.pi / 2  # turn at each corner
    for k in range(1, n):
        true[k] = se2.compose(true[k - 1], steps[k - 1])
    rng = np.random.default_rng(seed)
    noisy_steps = steps + rng.normal(0.0, [0.02, 0.02, 0.01], steps.shape)
    odom = np.zeros((n, 3))
    odom[0] = [0.3, -0.2, 0.1]
    for k in range(1, n):
        odom[k] = se2.compose(odom[k - 1], noisy_steps[k - 1])
    stamps = T0_NS + STEP_NS * np.arange(n, dtype=np.int64)
    return stamps, true, odom


def frame_i_information(cov: np.ndarray, z_theta: float) -> np.ndarray:
    """The covariance-frame rule: Omega = (T^T Sigma T)^-1 with T = blockdiag(R(theta_z), 1)."""
    t = np.eye(3)
    t[:2, :2] = se2.rot2(np.array([z_theta]))[0]
    return np.linalg.inv(t.T @ cov @ t)


def batch_optimum(stamps, odom, loops, cfg: Config) -> np.ndarray:
    """The graph the node should build (every message a keyframe), solved to convergence."""
    graph = PoseGraph()
    graph.add_poses(odom, stamps)
    prior_cov = np.diag(
        [cfg.first_pose_prior_sigma_xy_m**2] * 2 + [cfg.first_pose_prior_sigma_yaw_rad**2]
    )
    graph.add_prior(0, odom[0], frame_i_information(prior_cov, odom[0, 2]))
    step_cov = np.diag([cfg.fixed_sigma_x_m**2, cfg.fixed_sigma_y_m**2, cfg.fixed_sigma_yaw_rad**2])
    z = se2.between(odom[:-1], odom[1:])
    info = np.stack([frame_i_information(step_cov, th) for th in z[:, 2]])
    graph.add_factors(np.arange(len(z)), np.arange(1, len(z) + 1), z, info, FactorKind.ODOMETRY)
    for i, j, z_ij in loops:
        graph.add_factor(i, j, z_ij, frame_i_information(LOOP_COV, z_ij[2]), FactorKind.LOOP)
    options = SolverOptions(max_iterations=200, rel_chi2_tol=1e-15, step_tol=1e-13)
    return Solver(options).solve(graph).poses_xyt


EVERY_MESSAGE_A_KEYFRAME = {
    "min_translation_m": 0.0,
    "min_rotation_rad": 0.0,
    "covariance_mode": "fixed",
    "optimize_period_sec": 1000.0,
    "optimize_on_loop_closure": False,
}


def test_path_markers_and_map_to_odom_match_batch_optimum(env) -> None:
    node = make_node(env, **EVERY_MESSAGE_A_KEYFRAME)
    drive = Driver(env)
    stamps, true, odom = square_run()
    loops = [(0, 23, se2.between(true[0], true[23])), (2, 20, se2.between(true[2], true[20]))]
    expected = batch_optimum(stamps, odom, loops, node.backend.config)

    drive.send_odometry(stamps, odom)
    assert env.spin_until(lambda: node.backend.num_poses == len(stamps))
    for i, j, z in loops:
        drive.send_loop(int(stamps[i]), int(stamps[j]), z)
    assert env.spin_until(lambda: node.backend.diagnostics()["loop_factors"] == 2)
    response = drive.trigger("optimize")
    assert response.success, response.message

    def path_optimal() -> bool:
        last = drive.path.last
        return last is not None and np.allclose(path_arrays(last)[1], expected, atol=1e-6)

    env.spin_until(path_optimal, WAIT_SEC)  # the assertions below say what differs
    path = drive.path.last
    got_stamps, got_poses = path_arrays(path)
    assert path.header.frame_id == "map"
    assert {p.header.frame_id for p in path.poses} == {"map"}
    assert got_stamps.tolist() == stamps.tolist()
    np.testing.assert_allclose(got_poses, expected, atol=1e-6)
    # The loop actually moved the estimate away from odometry.
    assert np.abs(got_poses - odom).max() > 0.05

    # Markers: every pose, every odometry edge, both loop edges at optimized poses.
    assert env.spin_until(
        lambda: (
            drive.markers.last is not None
            and len(drive.markers.last.markers[0].points) == len(stamps)
        )
    )
    by_ns = {m.ns: m for m in drive.markers.last.markers}
    poses_xy = np.array([(p.x, p.y) for p in by_ns[ma.MARKER_POSES].points])
    np.testing.assert_allclose(poses_xy, expected[:, :2], atol=1e-6)
    assert len(by_ns[ma.MARKER_ODOMETRY].points) == 2 * (len(stamps) - 1)
    loop_ends = np.array([(p.x, p.y) for p in by_ns[ma.MARKER_ACCEPTED].points])
    want_ends = np.array([expected[k, :2] for i, j, _ in loops for k in (i, j)])
    np.testing.assert_allclose(loop_ends, want_ends, atol=1e-6)
    assert by_ns[ma.MARKER_REJECTED].action == 2  # nothing rejected: deleted

    # One more odometry message after the solve: placed by odometry from the
    # optimized tail, and path pose = map->odom * odometry pose at its stamp.
    next_stamp = int(stamps[-1] + STEP_NS)
    next_odom = se2.compose(odom[-1], [0.5, 0.0, 0.0])
    drive.send_odometry([next_stamp], [next_odom])
    assert env.spin_until(
        lambda: (
            drive.path.last is not None
            and len(drive.path.last.poses) == len(stamps) + 1
            and drive.map_to_odom.last is not None
            and ma.stamp_to_ns(drive.map_to_odom.last.header.stamp) == next_stamp
            # ~/pose is its own publisher: its message may arrive after the others.
            and drive.pose.last is not None
            and ma.stamp_to_ns(drive.pose.last.header.stamp) == next_stamp
        )
    )
    tf = drive.map_to_odom.last
    assert (tf.header.frame_id, tf.child_frame_id) == ("map", "odom")
    map_to_odom = np.array(
        [
            tf.transform.translation.x,
            tf.transform.translation.y,
            float(
                ma.quaternion_to_yaw(
                    [
                        tf.transform.rotation.x,
                        tf.transform.rotation.y,
                        tf.transform.rotation.z,
                        tf.transform.rotation.w,
                    ]
                )
            ),
        ]
    )
    last_stamps, last_poses = path_arrays(drive.path.last)
    assert last_stamps[-1] == next_stamp
    for k, odom_pose in ((-1, next_odom), (-2, odom[-1])):
        np.testing.assert_allclose(last_poses[k], se2.compose(map_to_odom, odom_pose), atol=1e-9)
    np.testing.assert_allclose(last_poses[:-1], expected, atol=1e-6)  # nothing jumped
    pose = drive.pose.last
    assert pose.header.frame_id == "map" and ma.stamp_to_ns(pose.header.stamp) == next_stamp
    np.testing.assert_allclose(ma.pose_msg_to_xyt(pose.pose.pose), last_poses[-1], atol=1e-9)


def test_loop_closure_between_keyframes_is_interpolated(env) -> None:
    # No solve on the closure: it runs in another executor thread and could move the
    # inserted pose before the snapshot below reads its interpolated value.
    node = make_node(
        env,
        min_translation_m=1.0,
        min_rotation_rad=0.0,
        optimize_period_sec=1000.0,
        optimize_on_loop_closure=False,
    )
    drive = Driver(env)
    n = 31  # 0.1 m per message: keyframes every 10 messages
    stamps = T0_NS + STEP_NS * np.arange(n, dtype=np.int64)
    odom = np.column_stack([0.1 * np.arange(n), np.zeros(n), np.zeros(n)])
    drive.send_odometry(stamps, odom)
    assert env.spin_until(lambda: node.backend.diagnostics()["received"].get("odometry") == n)
    keyframes_before = node.backend.num_poses
    assert keyframes_before == 4
    # State i halfway between two odometry messages (between keyframes 0 and 1),
    # state j exactly on a non-keyframe message.
    stamp_i = int(stamps[3] + STEP_NS // 2)
    stamp_j = int(stamps[25])
    drive.send_loop(stamp_i, stamp_j, [2.2, 0.0, 0.0])
    assert env.spin_until(lambda: len(drive.accepted) == 1)
    echo = echoed(drive.accepted.last)
    assert (echo.stamp_i_ns, echo.stamp_j_ns) == (stamp_i, stamp_j)
    graph = node.backend.graph_snapshot()
    assert graph.num_poses == keyframes_before + 2
    assert {stamp_i, stamp_j} <= set(graph.stamps_ns.tolist())
    new_pose = graph.poses_xyt[graph.stamps_ns.tolist().index(stamp_i)]
    np.testing.assert_allclose(new_pose, [0.35, 0.0, 0.0], atol=1e-9)  # interpolated
    assert drive.trigger("optimize").success
    assert env.spin_until(
        lambda: drive.path.last is not None and stamp_i in path_arrays(drive.path.last)[0].tolist()
    )


def test_loop_closure_ahead_of_odometry_waits_then_applies(env) -> None:
    node = make_node(env, **EVERY_MESSAGE_A_KEYFRAME)
    drive = Driver(env)
    stamps, true, odom = square_run(12)
    drive.send_odometry(stamps[:6], odom[:6])
    assert env.spin_until(lambda: node.backend.num_poses == 6)
    drive.send_loop(int(stamps[1]), int(stamps[10]), se2.between(true[1], true[10]))
    assert env.spin_until(lambda: node.backend.diagnostics()["loop_queue"] == 1)
    env.spin_for(0.2)
    assert len(drive.accepted) == 0 and len(drive.rejected) == 0
    assert node.backend.diagnostics()["loop_factors"] == 0
    drive.send_odometry(stamps[6:], odom[6:])
    assert env.spin_until(lambda: len(drive.accepted) == 1)
    diag = node.backend.diagnostics()
    assert diag["loop_queue"] == 0 and diag["loop_factors"] == 1
    echo = echoed(drive.accepted.last)
    assert (echo.stamp_i_ns, echo.stamp_j_ns) == (int(stamps[1]), int(stamps[10]))


def test_subscription_depths_follow_parameters(env) -> None:
    defaults = Config()
    assert defaults.odom_qos_depth >= 1000 and defaults.loop_closure_qos_depth >= 1000
    node = make_node(env, odom_qos_depth=1234, loop_closure_qos_depth=4321)
    depths = {
        sub.topic_name.rsplit("/", 1)[-1]: sub.qos_profile.depth for sub in node.subscriptions
    }
    assert depths["odom"] == 1234
    assert depths["loop_closures"] == depths["pose_priors"] == 4321
    assert depths["loop_closures_odom"] == 4321


def test_queued_closure_expires_on_the_timer_without_odometry(env) -> None:
    # Stamps three years behind the wall clock: the timer converts its clock to stamp time.
    node = make_node(
        env,
        **{**EVERY_MESSAGE_A_KEYFRAME, "optimize_period_sec": 0.1, "loop_queue_timeout_sec": 0.5},
    )
    drive = Driver(env)
    stamps, true, odom = square_run(12)
    drive.send_odometry(stamps[:6], odom[:6])
    assert env.spin_until(lambda: node.backend.num_poses == 6)
    # 0.4 s ahead of the odometry: within the timeout, so it is queued. It stays queued
    # for only 0.5 s of wall time, which a loaded machine can let pass before the test
    # looks: so wait on the outcome, whose reason only a queued closure can get.
    drive.send_loop(int(stamps[1]), int(stamps[9]), se2.between(true[1], true[9]))
    assert env.spin_until(lambda: len(drive.rejected) == 1, 30.0)
    d = node.backend.diagnostics()
    assert d["received"]["loop_closure"] == 1
    assert d["loop_queue"] == 0 and d["loop_factors"] == 0
    assert d["rejected"]["loop_closure"] == {"queue_timeout": 1}
    assert node.backend.latest_odometry_stamp_ns == int(stamps[5])  # no odometry since
    echo = echoed(drive.rejected.last)
    assert (echo.stamp_i_ns, echo.stamp_j_ns) == (int(stamps[1]), int(stamps[9]))
    assert drive.rejected.last.reason == "queue_timeout" and not drive.rejected.last.accepted


def diagnostic_values(msg: DiagnosticArray) -> dict[str, str]:
    return {kv.key: kv.value for kv in msg.status[0].values}


def test_malformed_and_early_closures_are_rejected_echoed_and_counted(env) -> None:
    node = make_node(env, **{**EVERY_MESSAGE_A_KEYFRAME, "optimize_period_sec": 0.2})
    drive = Driver(env)
    stamps, _, odom = square_run(7)
    drive.send_odometry(stamps[1:], odom[1:])
    assert env.spin_until(lambda: node.backend.num_poses == 6)
    drive.send_loop(int(stamps[0]), int(stamps[3]), [1.0, 0.0, 0.0])  # before the first pose
    assert env.spin_until(lambda: len(drive.rejected) == 1)
    assert drive.rejected.last.reason == "before_first_pose"
    bad = ma.loop_closure_to_msg(Odometry, int(stamps[1]), int(stamps[4]), [1.0, 0.0, 0.0])
    bad.header.frame_id = "odom"  # a frame name, not a stamp
    drive.odom_loops.publish(bad)
    assert env.spin_until(lambda: len(drive.rejected) == 2)
    # Typed, with the reason: no stamp i (unreadable), stamp j and the pose as received.
    refused = drive.rejected.messages[-1]
    assert (refused.accepted, refused.reason) == (False, "malformed_id")
    closure = refused.loop_closure
    assert (closure.stamp_i.sec, closure.stamp_i.nanosec) == (0, 0)
    assert ma.stamp_to_ns(closure.stamp_j) == int(stamps[4])
    np.testing.assert_array_equal(ma.pose_msg_to_xyt(closure.pose.pose), [1.0, 0.0, 0.0])
    assert node.backend.diagnostics()["loop_factors"] == 0

    def counted() -> bool:
        last = drive.diagnostics.last
        return (
            last is not None
            and diagnostic_values(last).get("rejected.loop_closure.malformed_id") == "1"
        )

    assert env.spin_until(counted)
    values = diagnostic_values(drive.diagnostics.last)
    assert values["rejected.loop_closure.before_first_pose"] == "1"
    assert values["rejected_total"] == "2"
    assert values["poses"] == "6" and "loop_queue" in values


def test_pose_prior_in_map_frame_only(env) -> None:
    node = make_node(env, **EVERY_MESSAGE_A_KEYFRAME)
    drive = Driver(env)
    stamps, _, odom = square_run(4)
    drive.send_odometry(stamps, odom)
    assert env.spin_until(lambda: node.backend.num_poses == 4)
    prior = ma.build_pose_with_covariance(
        PoseWithCovarianceStamped, int(stamps[2]), "map", [1.0, 0.0, 0.0], np.eye(3) * 0.01
    )
    drive.priors.publish(prior)
    assert env.spin_until(lambda: node.backend.diagnostics()["prior_factors"] == 2)
    prior.header.frame_id = "odom"
    drive.priors.publish(prior)
    assert env.spin_until(
        lambda: node.diagnostics()["rejected"].get("pose_prior", {}).get("wrong_frame") == 1
    )
    assert node.backend.diagnostics()["prior_factors"] == 2


def test_services_pause_optimize_save_reset_and_load(env, tmp_path) -> None:
    save = tmp_path / "graph.g2o"
    node = make_node(
        env, **{**EVERY_MESSAGE_A_KEYFRAME, "optimize_period_sec": 0.1, "save_path": str(save)}
    )
    drive = Driver(env)
    assert drive.pause(True).success and node.paused
    stamps, true, odom = square_run(12)
    drive.send_odometry(stamps, odom)
    drive.send_loop(int(stamps[0]), int(stamps[11]), se2.between(true[0], true[11]))
    assert env.spin_until(lambda: node.backend.diagnostics()["loop_factors"] == 1)
    # Several timer periods (each publishes /diagnostics), counted rather than slept:
    # on a loaded machine 0.4 s of wall time may hold none.
    ticks = len(drive.diagnostics)
    assert env.spin_until(lambda: len(drive.diagnostics) >= ticks + 4)
    assert node.backend.diagnostics()["solves"] == 0  # paused: no automatic solve
    response = drive.trigger("optimize")  # an explicit request still solves
    assert response.success and "iterations" in response.message
    assert node.backend.diagnostics()["solves"] == 1
    assert drive.trigger("optimize").message == "nothing new to optimize"
    assert drive.pause(False).success and not node.paused

    saved = drive.trigger("save_graph")
    assert saved.success, saved.message
    assert save.exists() and sidecar_path(save).exists()
    assert "VERTEX_SE2" in save.read_text()
    saved_poses = node.backend.graph_snapshot().poses_xyt.copy()

    assert drive.trigger("reset").success
    assert node.backend.num_poses == 0
    assert env.spin_until(lambda: drive.path.last is not None and not drive.path.last.poses)

    resumed = make_node(env, load_path=str(save), optimize_period_sec=1000.0)
    np.testing.assert_allclose(resumed.backend.graph_snapshot().poses_xyt, saved_poses, atol=1e-9)


def test_save_graph_without_save_path_fails_cleanly(env) -> None:
    make_node(env)
    drive = Driver(env)
    response = drive.trigger("save_graph")
    assert not response.success and "save_path" in response.message


def test_params_file_is_loaded(env, tmp_path) -> None:
    params = tmp_path / "params.yaml"
    params.write_text(
        "posegraph_node:\n  ros__parameters:\n"
        "    min_translation_m: 0.75\n    covariance_mode: message\n    odom_qos_depth: 321\n"
    )
    node = env.add(
        PoseGraphNode(context=env.context, cli_args=["--ros-args", "--params-file", str(params)])
    )
    assert node.get_parameter("min_translation_m").value == 0.75
    assert node.backend.config.covariance_mode == "message"
    assert node.config.odom_qos_depth == 321


def test_shipped_params_file_gives_the_config_defaults(env) -> None:
    shipped = REPO_ROOT / "config" / "posegraph.yaml"
    node = env.add(
        PoseGraphNode(context=env.context, cli_args=["--ros-args", "--params-file", str(shipped)])
    )
    assert node.config == Config.from_yaml(shipped)
    assert node.backend.config == Config.from_yaml(shipped).backend_part()


@pytest.mark.parametrize(
    ("name", "value", "fragment"),
    [
        ("covariance_mode", "bogus", "covariance_mode"),
        ("min_translation_m", -1.0, "min_translation_m"),
        ("optimize_period_sec", 0.0, "optimize_period_sec"),
    ],
)
def test_invalid_parameter_refused_at_runtime(env, name, value, fragment) -> None:
    node = make_node(env)
    before = node.get_parameter(name).value
    (result,) = node.set_parameters([Parameter(name, value=value)])
    assert not result.successful
    assert fragment in result.reason
    assert node.get_parameter(name).value == before
    assert getattr(node.backend.config, name) == before


def test_read_only_parameter_refused_and_valid_change_applied(env) -> None:
    node = make_node(env)
    (result,) = node.set_parameters([Parameter("odom_topic", value="other")])
    assert not result.successful
    (result,) = node.set_parameters([Parameter("min_translation_m", value=0.9)])
    assert result.successful
    assert node.backend.config.min_translation_m == 0.9
    (result,) = node.set_parameters([Parameter("optimize_period_sec", value=0.5)])
    assert result.successful
    assert node._timer.timer_period_ns == 500_000_000  # the timer follows the parameter


def test_invalid_startup_parameter_names_it(env) -> None:
    with pytest.raises(ParameterException, match="covariance_mode"):
        make_node(env, covariance_mode="bogus")


def test_bad_odometry_dropped_with_count(env) -> None:
    node = make_node(env, **EVERY_MESSAGE_A_KEYFRAME)
    drive = Driver(env)
    msg = odometry(T0_NS, [0.0, 0.0, 0.0])
    msg.pose.pose.orientation.w = 0.0
    drive.odom.publish(msg)
    msg = odometry(T0_NS + 1, [math.nan, 0.0, 0.0])
    drive.odom.publish(msg)
    drive.odom.publish(odometry(T0_NS + 2, [0.0, 0.0, 0.0]))
    assert env.spin_until(lambda: node.backend.num_poses == 1)
    rejected = node.diagnostics()["rejected"]["odometry"]
    assert rejected == {"zero_quaternion": 1, "nonfinite_pose": 1}


def test_sim_time_drives_the_timer_and_a_backwards_jump_resets(env) -> None:
    from rosgraph_msgs.msg import Clock

    node = make_node(
        env,
        use_sim_time=True,
        min_translation_m=0.0,
        min_rotation_rad=0.0,
        optimize_period_sec=1.0,
        optimize_on_loop_closure=False,
    )
    drive = Driver(env)
    clock = drive.node.create_publisher(Clock, "/clock", 10)
    assert env.spin_until(lambda: clock.get_subscription_count() > 0)

    def set_clock(sec: float) -> None:
        msg = Clock()
        msg.clock.sec, msg.clock.nanosec = ma.ns_to_sec_nanosec(int(sec * 1e9))
        clock.publish(msg)

    set_clock(100.0)
    assert env.spin_until(lambda: node.get_clock().now().nanoseconds == 100 * 10**9)
    stamps, true, odom = square_run(8)
    drive.send_odometry(stamps, odom)
    drive.send_loop(int(stamps[0]), int(stamps[7]), se2.between(true[0], true[7]))
    assert env.spin_until(lambda: node.backend.diagnostics()["loop_factors"] == 1)
    env.spin_for(0.3)
    assert node.backend.diagnostics()["solves"] == 0  # simulated time stands still
    for sec in (100.5, 101.0, 101.5, 102.0, 102.5):
        set_clock(sec)
        env.spin_for(0.05)
    assert env.spin_until(lambda: node.backend.diagnostics()["solves"] >= 1)

    set_clock(50.0)  # the bag looped
    assert env.spin_until(lambda: node.backend.num_poses == 0)
    assert node.backend.diagnostics()["resets"] == 1
    assert env.spin_until(lambda: drive.path.last is not None and not drive.path.last.poses)


@pytest.mark.skipif(
    not tf2_msgs_available(), reason="tf2_msgs not generated (make install does it)"
)
def test_tf_carries_map_to_odom(env) -> None:
    from tf2_msgs.msg import TFMessage

    # transform_publish_period 0: /tf after each update, stamped with the newest odometry.
    make_node(env, transform_publish_period=0.0, **EVERY_MESSAGE_A_KEYFRAME)
    drive = Driver(env)
    tf_inbox = Inbox(drive.node, TFMessage, "/tf")
    stamps, _, odom = square_run(3)
    drive.send_odometry(stamps, odom)
    assert env.spin_until(
        lambda: (
            any(
                t.child_frame_id == "odom" and ma.stamp_to_ns(t.header.stamp) == stamps[-1]
                for m in tf_inbox.messages
                for t in m.transforms
            )
            # ~/map_to_odom is its own publisher: its message may arrive after /tf's.
            and drive.map_to_odom.last is not None
        )
    )
    transform = drive.map_to_odom.last
    tf = next(t for m in tf_inbox.messages for t in m.transforms if t.child_frame_id == "odom")
    assert tf.header.frame_id == "map"
    # No loop closure yet: map and odom coincide.
    assert abs(transform.transform.translation.x) < 1e-9 and abs(tf.transform.rotation.z) < 1e-9


@pytest.mark.parametrize(("param", "expected"), [(0.002, 0.002), (0.0, 0.007)])
def test_thread_switch_interval_follows_the_parameter(env, param, expected) -> None:
    previous = sys.getswitchinterval()
    sys.setswitchinterval(0.007)  # a recognizable "Python's own" value
    try:
        make_node(env, gil_switch_interval_sec=param)
        assert sys.getswitchinterval() == pytest.approx(expected, rel=1e-9)
    finally:
        sys.setswitchinterval(previous)


def test_a_failing_callback_is_logged_and_counted_and_the_node_goes_on(env, monkeypatch) -> None:
    node = make_node(env, min_translation_m=0.0, min_rotation_rad=0.0)
    driver = Driver(env)
    stamps, _, odom = square_run(12)
    from posegraph_ros.driver import ingest

    real = ingest.add_odometry_cdr
    calls = {"n": 0}

    def fail_on_the_third(backend, data):
        calls["n"] += 1
        if calls["n"] == 3:
            raise RuntimeError("injected fault")
        return real(backend, data)

    monkeypatch.setattr(ingest, "add_odometry_cdr", fail_on_the_third)
    for k in range(12):  # one at a time: each message is its own callback
        driver.send_odometry(stamps[k : k + 1], odom[k : k + 1])
        assert env.spin_until(lambda k=k: calls["n"] >= k + 1), f"message {k} not delivered"
    # calls["n"] counts a callback as it starts: let the last one finish ingesting.
    env.settle()
    assert node.diagnostics()["callback_errors"] == {"odometry": 1}
    # Everything but the faulty message went in, and the services still answer.
    assert node.backend.diagnostics()["received"]["odometry"] == 11
    assert driver.trigger("optimize").success


def test_a_failing_service_answers_with_the_error(env, monkeypatch) -> None:
    node = make_node(env)
    driver = Driver(env)

    def broken_reset():
        raise RuntimeError("injected fault")

    monkeypatch.setattr(node.backend, "reset", broken_reset)
    response = driver.trigger("reset")
    assert not response.success and "injected fault" in response.message
    assert node.diagnostics()["callback_errors"] == {"reset": 1}
    assert driver.trigger("optimize").success  # still serving


def test_gps_fixes_become_position_priors(env) -> None:
    """gps_topic set: fixes about gps_datum become x/y priors; a no-fix is counted, not used."""
    from sensor_msgs.msg import NavSatFix

    datum = [47.0, 8.0, 400.0]
    node = make_node(env, **EVERY_MESSAGE_A_KEYFRAME, gps_topic="gps/fix", gps_datum=datum)
    assert node.config.gps_datum == tuple(datum)
    assert list(node.get_parameter("gps_lever_arm_xy").value) == [0.0, 0.0]
    drive = Driver(env)
    fixes = drive.node.create_publisher(NavSatFix, "gps/fix", 10)
    assert env.spin_until(lambda: fixes.get_subscription_count() > 0)
    stamps, _, odom = square_run(4)
    drive.send_odometry(stamps, odom)
    assert env.spin_until(lambda: node.backend.num_poses == 4)
    fix = NavSatFix()
    fix.header.stamp.sec, fix.header.stamp.nanosec = divmod(int(stamps[2]), 1_000_000_000)
    fix.header.frame_id = "gps"
    fix.status.status = NavSatFix().status.STATUS_FIX  # Jazzy's default is STATUS_UNKNOWN (-2)
    fix.latitude, fix.longitude, fix.altitude = 47.0 + 1e-4, 8.0, 400.0  # 11.1 m north
    fix.position_covariance = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 4.0]
    fix.position_covariance_type = NavSatFix.COVARIANCE_TYPE_DIAGONAL_KNOWN
    fixes.publish(fix)
    assert env.spin_until(lambda: node.backend.diagnostics()["prior_factors"] == 2)
    fix.status.status = -1
    fixes.publish(fix)
    assert env.spin_until(
        lambda: node.diagnostics()["rejected"].get("gps_fix", {}).get("no_fix") == 1
    )
    graph = node.backend.graph_snapshot()
    prior = np.flatnonzero(graph.factor_kind == FactorKind.PRIOR)[-1]
    np.testing.assert_allclose(graph.factor_z_xyt[prior, :2], [0.0, 11.12], atol=0.01)
    np.testing.assert_allclose(graph.factor_info[prior], np.diag([1.0, 1.0, 0.0]), atol=1e-6)


def test_gps_datum_unset_and_bad(env) -> None:
    node = make_node(env)
    assert node.config.gps_datum == () and node.config.gps_topic == ""
    # Read at start-up only (the fix converter is built once).
    (result,) = node.set_parameters([Parameter("gps_lever_arm_xy", value=[1.0, 0.0])])
    assert not result.successful
    with pytest.raises(ParameterException):
        make_node(env, gps_datum=[95.0, 8.0, 0.0])

"""The node's typed map services in-process through rclpy: save as, load, add closure, mode."""

from __future__ import annotations

import numpy as np
import pytest
from rclpy_helpers import RosEnv, make_node

import msg_adapters as ma
from posegraph_msgs.msg import LoopClosure
from posegraph_msgs.srv import AddLoopClosure, LoadGraph, SaveGraph, SetMode
from posegraph_ros.backend.persistence import sidecar_path
from posegraph_ros.core import se2
from posegraph_ros.core.graph import FactorKind
from posegraph_ros.ros.node import PoseGraphNode

T0_NS = 1_700_000_000_000_000_000
STEP_NS = 100_000_000


@pytest.fixture
def env():
    with RosEnv() as ros:
        yield ros


def drive_line(node: PoseGraphNode, n: int = 40, first: int = 0) -> None:
    """Odometry along x at 0.1 m per step (straight into the back end: the services are tested)."""
    for k in range(first, first + n):
        assert node.backend.add_odometry(
            T0_NS + k * STEP_NS, [0.1 * (k - first), 0.0, 0.0]
        ).accepted


class Clients:
    def __init__(self, env: RosEnv) -> None:
        self.env = env
        node = env.node("map_client")
        self.save = node.create_client(SaveGraph, "posegraph_node/save_graph_as")
        self.load = node.create_client(LoadGraph, "posegraph_node/load_graph")
        self.loop = node.create_client(AddLoopClosure, "posegraph_node/add_loop_closure")
        self.mode = node.create_client(SetMode, "posegraph_node/set_mode")

    def save_as(self, filename: str) -> SaveGraph.Response:
        return self.env.call(self.save, SaveGraph.Request(filename=filename))

    def load_graph(self, filename: str, mode: int, pose=None, cov=None) -> LoadGraph.Response:
        request = LoadGraph.Request(filename=filename, mode=mode)
        if pose is not None:
            request.has_initial_pose = True
            request.initial_pose.pose = ma.fill_pose(type(request.initial_pose.pose), pose)
            request.initial_pose.covariance = ma.planar_to_covariance36(cov).tolist()
        return self.env.call(self.load, request)

    def set_mode(self, mode: int) -> SetMode.Response:
        return self.env.call(self.mode, SetMode.Request(mode=mode))

    def add_loop(self, stamp_i: int, stamp_j: int, z) -> AddLoopClosure.Response:
        msg = ma.typed_loop_closure_msg(LoopClosure, stamp_i, stamp_j, z, np.diag([1e-4] * 3))
        return self.env.call(self.loop, AddLoopClosure.Request(loop_closure=msg))


def test_save_as_load_append_with_initial_pose_and_localize(env, tmp_path) -> None:
    mapper = make_node(env, optimize_period_sec=1000.0, localization_window_keyframes=3)
    drive_line(mapper)
    clients = Clients(env)
    target = tmp_path / "maps" / "line.g2o"
    saved = clients.save_as(str(target))
    assert saved.success, saved.message
    assert saved.filename == str(target) and target.exists() and sidecar_path(target).exists()
    n_map = mapper.backend.num_poses
    map_stamps, map_poses = mapper.backend.path()

    # Wrong requests answer why and change nothing.
    before = mapper.backend.graph_snapshot()
    bad = clients.load_graph(str(tmp_path / "missing.g2o"), LoadGraph.Request.MODE_APPEND)
    assert not bad.success and "graph unchanged" in bad.message and bad.num_poses == n_map
    bad = clients.load_graph(str(target), 7)
    assert not bad.success and "MODE_REPLACE" in bad.message
    bad = clients.load_graph(str(target), 0, pose=[np.nan, 0.0, 0.0])
    assert not bad.success and "initial pose" in bad.message
    assert not clients.set_mode(5).success
    after = mapper.backend.graph_snapshot()
    np.testing.assert_array_equal(before.poses_xyt, after.poses_xyt)
    assert after.num_factors == before.num_factors

    # Session 2 in the same node, restarted (no odometry yet): replace by the map, the
    # robot placed at an initial pose.
    mapper.backend.reset()
    initial = np.array([2.0, 0.5, 0.3])
    loaded = clients.load_graph(
        str(target), LoadGraph.Request.MODE_REPLACE, initial, np.diag([0.01, 0.01, 0.001])
    )
    assert loaded.success, loaded.message
    assert loaded.num_poses == n_map and mapper.backend.diagnostics()["map_poses"] == n_map
    mode = clients.set_mode(SetMode.Request.MODE_LOCALIZATION)
    assert mode.success and mode.mode == SetMode.Request.MODE_LOCALIZATION
    assert mapper.backend.mode == "localization"
    drive_line(mapper, 30, first=1000)
    np.testing.assert_allclose(mapper.backend.estimate().path_xyt[0], initial)

    # A typed closure to a map pose (by its stamp) goes in; a malformed one is refused.
    m = len(map_stamps) // 2
    map_stamp = int(map_stamps[m])  # a keyframe of the map
    live_stamp = T0_NS + 1029 * STEP_NS  # odometry 2.9 m from the initial pose
    z = se2.between(map_poses[m], se2.compose(initial, [2.9, 0.0, 0.0]))
    added = clients.add_loop(map_stamp, live_stamp, z)
    assert added.success, added.message
    g = mapper.backend.graph_snapshot()
    assert np.count_nonzero(g.factor_kind == FactorKind.LOOP) == 1
    refused = clients.add_loop(live_stamp, live_stamp, z)
    assert not refused.success and refused.message == "self_loop"

    # Saved with an empty filename: save_path, which is empty here.
    assert not clients.save_as("").success
    # The accepted closure asked the node for a solve, which may still run in an executor
    # thread: optimize() would then return None at once (one solve at a time) and the
    # window be read before that solve prunes it. Let it finish first.
    env.settle()
    mapper.backend.optimize()
    assert mapper.backend.diagnostics()["keyframes"] <= 3
    np.testing.assert_array_equal(
        mapper.backend.graph_snapshot().poses_xyt[:n_map], before.poses_xyt
    )
    assert clients.set_mode(SetMode.Request.MODE_MAPPING).mode == SetMode.Request.MODE_MAPPING

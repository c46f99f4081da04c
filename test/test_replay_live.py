"""Live equals offline: a bag played over DDS into the running node (sim time) ends where
``posegraph-replay`` of the same bag ends.

The player (``posegraph_ros.ros.play.BagPlayer``, as fast as the node acknowledges,
with ``/clock``) feeds the in-process ``PoseGraphNode`` (``use_sim_time``); at
the end one ``~/optimize`` call stands for the replay's final solve.

The bag is the first 30 s of INTEL with every message a keyframe, so each
closure names two existing keyframes: the graph does not depend on how the
node interleaves the odometry and closure callbacks (DDS orders messages per
topic, not across topics; a closure that overtakes its odometry waits in the
queue). With keyframe thresholds and closures between keyframes (the
TurtleBot bag), a closure taken a few odometry messages late is interpolated
into a split segment instead of becoming an early keyframe, so live and
offline graphs can differ in a few poses while both are valid.

Solve times differ (wall clock against bag time), so the two estimates are
warm-started differently: both are the converged optimum of the same graph.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import REPO_ROOT
from nav_msgs.msg import Path as PathMsg
from rclpy.parameter import Parameter
from rclpy_helpers import LATCHED, Inbox, RosEnv, path_arrays
from std_srvs.srv import Trigger

from posegraph_ros.core import se2
from posegraph_ros.offline import bags, replay, trajectory_io
from posegraph_ros.ros.node import PoseGraphNode
from posegraph_ros.ros.play import BagPlayer, PlayOptions

SOURCE = REPO_ROOT / "bags" / "intel"
CUT_SEC = 30.0
INPUTS = ("/odom", "/loop_closures")
EVERY_MESSAGE = {
    "min_translation_m": 0.0,
    "min_rotation_rad": 0.0,
    "max_interval_sec": 0.0,
    "covariance_mode": "message",
}
# Both ends are the solver's optimum of one graph, stopped by its convergence rule
# from different warm starts (measured: 3e-9 m, 4e-10 rad, chi2 equal to 1e-15).
POSITION_TOL_M = 1e-6
YAW_TOL_RAD = 1e-6
CHI2_REL_TOL = 1e-9


def cut_bag(source: Path, out: Path, seconds: float) -> Path:
    """The first ``seconds`` of the input topics of ``source``, bytes unchanged."""
    summary = bags.bag_summary(source)
    stop = summary.start_ns + round(seconds * 1e9)
    with bags.BagWriter(out) as writer:
        for topic in INPUTS:
            writer.add_topic(topic, summary.topics[topic].msgtype)
        for item in bags.read_messages(source, INPUTS, raw=True):
            if item.log_time_ns > stop:
                break
            writer.write_raw(item.topic, item.log_time_ns, item.msg)
    return out


@pytest.mark.slow
@pytest.mark.skipif(not SOURCE.is_dir(), reason="bags/intel not present")
def test_played_bag_into_live_node_ends_at_the_offline_replay(tmp_path):
    bag = cut_bag(SOURCE, tmp_path / "intel_cut", CUT_SEC)
    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump({"/**": {"ros__parameters": EVERY_MESSAGE}}))
    out = tmp_path / "replay"
    args = [str(bag), "--params", str(params), "--out", str(out), "--progress", "off"]
    assert replay.main([*args, "--no-plot", "--no-output-bag"]) == 0
    report = json.loads((out / "report.json").read_text())
    offline_stamps, offline_xyt = trajectory_io.read_tum_xyt(out / "trajectory.tum")
    seen = report["inputs"]

    with RosEnv() as env:
        overrides = [Parameter(k, value=v) for k, v in EVERY_MESSAGE.items()]
        overrides += [
            Parameter("use_sim_time", value=True),
            # The player waits for DDS acknowledgements, not for the callbacks:
            # a history for the whole bag keeps a busy executor from losing any.
            Parameter("odom_qos_depth", value=10000),
        ]
        node = env.add(PoseGraphNode(context=env.context, parameter_overrides=overrides))
        helper = env.node("live_test")
        path_inbox = Inbox(helper, PathMsg, "/posegraph_node/path", LATCHED, raw=True)
        optimize = helper.create_client(Trigger, "/posegraph_node/optimize")
        env.spin_in_background()
        # The bundled bags carry the Odometry convention on /loop_closures; the node
        # takes that convention on loop_closure_odom_topic (a user remaps the same way).
        remaps = {"/loop_closures": "/loop_closures_odom"}
        wait_for = {"/odom": 1, "/loop_closures_odom": 1, "/clock": 1}
        options = PlayOptions(rate=0.0, clock=True, remaps=remaps, wait_for=wait_for)
        player = BagPlayer(helper, bag, options)
        assert player.wait_for_subscribers(), "node did not subscribe"
        played = player.play()
        assert played.published == {
            "/odom": seen["odometry"]["seen"],
            "/loop_closures": seen["loop_closure"]["seen"],
        }
        backend = node.backend

        def all_taken() -> bool:
            received = backend.diagnostics()["received"]
            return (
                received.get("odometry", 0) == seen["odometry"]["seen"]
                and received.get("loop_closure", 0) == seen["loop_closure"]["seen"]
                and backend.diagnostics()["loop_queue"] == 0
            )

        assert env.spin_until(all_taken, 60.0), backend.diagnostics()["received"]
        # A solve the last closure asked for may still run in an executor thread: the
        # service's solve would then return at once ("nothing new", one solve at a time)
        # and the graph change after the final version is read. Wait until none is
        # wanted or running (sim time stands still: no timer solve comes after).
        assert env.spin_until(
            lambda: not backend.wants_immediate_solve and not backend._solve_lock.locked(), 60.0
        ), "the closures' solve did not finish"
        response = env.call(optimize, Trigger.Request(), timeout_sec=60.0)
        assert response.success, response.message
        live_diag = backend.diagnostics()
        final_version = backend.graph_version
        final_stamps, final_xyt = backend.path()

        def final_path_arrived() -> bool:
            """The newest Path received is the final estimate's (yaw via a quaternion)."""
            if path_inbox.last is None:
                return False
            stamps, xyt = path_arrays(path_inbox.last)
            return (
                np.array_equal(stamps, final_stamps)
                and np.abs(xyt[:, :2] - final_xyt[:, :2]).max() <= 1e-9
                and np.abs(se2.wrap_angle(xyt[:, 2] - final_xyt[:, 2])).max() <= 1e-9
            )

        # Waited on the Path of the final graph version, not on a pause.
        assert env.spin_until(final_path_arrived, 30.0), "the final estimate's Path did not arrive"
        assert backend.graph_version == final_version  # nothing changed the graph since
        live_stamps, live_xyt = path_arrays(path_inbox.last)

    # The same graph: every input accepted, the same poses and factors.
    assert live_diag["accepted"] == {
        "odometry": seen["odometry"]["accepted"],
        "loop_closure": seen["loop_closure"]["accepted"],
    }
    assert live_diag["rejected_total"] == 0
    assert (live_diag["poses"], live_diag["factors"]) == (
        report["graph"]["poses"],
        report["graph"]["factors"],
    )
    # The live Path is the keyframes plus, when newer, the latest odometry pose.
    k = len(offline_stamps)
    assert len(live_stamps) in (k, k + 1)
    np.testing.assert_array_equal(live_stamps[:k], offline_stamps)
    np.testing.assert_allclose(live_xyt[:k, :2], offline_xyt[:, :2], rtol=0, atol=POSITION_TOL_M)
    assert np.abs(se2.wrap_angle(live_xyt[:k, 2] - offline_xyt[:, 2])).max() < YAW_TOL_RAD
    live_chi2 = live_diag["last_solve"]["final_chi2"]
    assert live_chi2 == pytest.approx(report["final_chi2"], rel=CHI2_REL_TOL)

"""Typed loop closures (posegraph_msgs/LoopClosure) and the Odometry convention in the live node.

In-process through rclpy: the node subscribes to typed closures on
``loop_closures`` and to the ``nav_msgs/Odometry`` convention on
``loop_closures_odom``; both echo ``posegraph_msgs/LoopClosureDecision``.
"""

from __future__ import annotations

import numpy as np
import pytest
from rclpy.exceptions import ParameterException
from rclpy_helpers import RosEnv, path_arrays
from test_node import (
    EVERY_MESSAGE_A_KEYFRAME,
    LOOP_COV,
    Driver,
    batch_optimum,
    echoed,
    make_node,
    square_run,
)

import msg_adapters as ma
from posegraph_msgs.msg import LoopClosure
from posegraph_ros.core import se2


@pytest.fixture
def env():
    with RosEnv() as ros:
        yield ros


def test_typed_closure_is_accepted_with_score_and_source_echoed(env) -> None:
    node = make_node(env, **EVERY_MESSAGE_A_KEYFRAME)
    drive = Driver(env)
    stamps, true, odom = square_run(12)
    drive.send_odometry(stamps, odom)
    assert env.spin_until(lambda: node.backend.num_poses == 12)
    z = se2.between(true[1], true[10])
    drive.send_loop(int(stamps[1]), int(stamps[10]), z, score=0.87, source="scan_matcher")
    assert env.spin_until(lambda: len(drive.accepted) == 1)
    decision = drive.accepted.last
    assert (decision.accepted, decision.reason) == (True, "ok")
    assert decision.loop_closure.has_score and decision.loop_closure.score == 0.87
    assert decision.loop_closure.source == "scan_matcher"
    echo = echoed(decision)
    assert (echo.stamp_i_ns, echo.stamp_j_ns) == (int(stamps[1]), int(stamps[10]))
    np.testing.assert_allclose(echo.z_xyt, z, atol=1e-12)
    np.testing.assert_allclose(echo.cov_xyt, LOOP_COV, atol=1e-15)
    assert len(drive.rejected) == 0
    assert node.backend.diagnostics()["loop_factors"] == 1


def test_typed_closure_without_covariance_echoes_the_default_it_got(env) -> None:
    node = make_node(env, **EVERY_MESSAGE_A_KEYFRAME)
    drive = Driver(env)
    stamps, true, odom = square_run(12)
    drive.send_odometry(stamps, odom)
    assert env.spin_until(lambda: node.backend.num_poses == 12)
    drive.send_loop(int(stamps[0]), int(stamps[9]), se2.between(true[0], true[9]), cov=None)
    assert env.spin_until(lambda: len(drive.accepted) == 1)
    cfg = node.backend.config
    want = np.diag([cfg.loop_sigma_x_m**2, cfg.loop_sigma_y_m**2, cfg.loop_sigma_yaw_rad**2])
    np.testing.assert_allclose(echoed(drive.accepted.last).cov_xyt, want, atol=1e-15)
    assert not drive.accepted.last.loop_closure.has_score


def test_typed_closures_rejected_with_the_reason_echoed(env) -> None:
    node = make_node(env, **EVERY_MESSAGE_A_KEYFRAME, loop_chi2_gate=20.0)
    drive = Driver(env)
    stamps, _, odom = square_run(12)
    drive.send_odometry(stamps[1:], odom[1:])
    assert env.spin_until(lambda: node.backend.num_poses == 11)
    # Decided by the back end: a stamp before the first pose; a closure 5 m off (gated).
    drive.send_loop(int(stamps[0]), int(stamps[5]), [1.0, 0.0, 0.0], source="early")
    assert env.spin_until(lambda: len(drive.rejected) == 1)
    wrong = se2.compose(se2.between(odom[2], odom[9]), np.array([5.0, 0.0, 0.0]))
    drive.send_loop(int(stamps[2]), int(stamps[9]), wrong, score=0.1, source="place_recognition")
    assert env.spin_until(lambda: len(drive.rejected) == 2)
    # Refused by the reader (stamp_i after stamp_j): echoed unchanged, with the reason.
    backwards = ma.typed_loop_closure_msg(
        LoopClosure, int(stamps[8]), int(stamps[3]), [1.0, 0.0, 0.0], source="backwards"
    )
    drive.loops.publish(backwards)
    assert env.spin_until(lambda: len(drive.rejected) == 3)

    reasons = [(m.accepted, m.reason, m.loop_closure.source) for m in drive.rejected.messages]
    assert reasons == [
        (False, "before_first_pose", "early"),
        (False, "chi2_gate", "place_recognition"),
        (False, "stamp_order", "backwards"),
    ]
    gated = drive.rejected.messages[1].loop_closure
    assert gated.has_score and gated.score == 0.1
    np.testing.assert_allclose(ma.pose_msg_to_xyt(gated.pose.pose), wrong, atol=1e-12)
    refused = drive.rejected.messages[2].loop_closure
    assert ma.stamp_to_ns(refused.stamp_i) == int(stamps[8])
    assert ma.stamp_to_ns(refused.stamp_j) == int(stamps[3])
    assert len(drive.accepted) == 0
    rejected = node.backend.diagnostics()["rejected"]["loop_closure"]
    assert rejected == {"before_first_pose": 1, "chi2_gate": 1, "stamp_order": 1}


def test_both_conventions_at_once_reach_the_batch_optimum(env) -> None:
    node = make_node(env, **EVERY_MESSAGE_A_KEYFRAME)
    drive = Driver(env)
    stamps, true, odom = square_run()
    loops = [(0, 23, se2.between(true[0], true[23])), (2, 20, se2.between(true[2], true[20]))]
    expected = batch_optimum(stamps, odom, loops, node.backend.config)
    drive.send_odometry(stamps, odom)
    assert env.spin_until(lambda: node.backend.num_poses == len(stamps))
    (i, j, z), (k, m, w) = loops
    drive.send_loop(int(stamps[i]), int(stamps[j]), z, source="typed")
    drive.send_odom_loop(int(stamps[k]), int(stamps[m]), w)
    assert env.spin_until(lambda: len(drive.accepted) == 2)
    diag = node.backend.diagnostics()
    assert diag["loop_factors"] == 2 and diag["received"]["loop_closure"] == 2
    sources = sorted(d.loop_closure.source for d in drive.accepted.messages)
    assert sources == ["", "typed"]  # the Odometry convention has no source
    echoes = {(e.stamp_i_ns, e.stamp_j_ns) for e in map(echoed, drive.accepted.messages)}
    assert echoes == {(int(stamps[i]), int(stamps[j])), (int(stamps[k]), int(stamps[m]))}
    assert drive.trigger("optimize").success

    def path_optimal() -> bool:
        last = drive.path.last
        return last is not None and np.allclose(path_arrays(last)[1], expected, atol=1e-6)

    assert env.spin_until(path_optimal, 10.0)
    assert np.abs(expected - odom).max() > 0.05  # the closures moved the estimate


def test_odometry_closures_on_loop_closures_with_the_typed_input_moved(env) -> None:
    """The advice of doc/node.md for an old front end publishing Odometry closures on loop_closures.

    Parameters are declared one at a time; the check that the two closure topics
    differ must see both start-up values (in either order), not one of them and a default.
    """
    with pytest.raises(ParameterException, match="loop_closure_odom_topic"):
        make_node(env, loop_closure_odom_topic="loop_closures")
    node = make_node(
        env, loop_closure_odom_topic="loop_closures", loop_closure_topic="loop_closures_typed"
    )
    assert node.config.loop_closure_topic == "loop_closures_typed"
    assert node.config.loop_closure_odom_topic == "loop_closures"


def test_frames_checked_against_each_others_start_up_values(env) -> None:
    """map_frame is declared before odom_frame: odom_frame:=map is valid with map_frame:=world."""
    other = make_node(env, map_frame="world", odom_frame="map", base_frame="base_footprint")
    assert (other.config.map_frame, other.config.odom_frame) == ("world", "map")


def test_odometry_is_the_last_ingestion_subscription(env) -> None:
    """Closures, priors and fixes come before odometry in the executor's dispatch order.

    rclpy 7.1.6 hands ready subscriptions out in ``node.subscriptions`` order and
    those of the ingestion group then race for it; odometry first won a third of the
    closures' dispatches under load and left them waiting (test_soak's keeps-up check).
    """
    node = make_node(env, gps_topic="fix", **EVERY_MESSAGE_A_KEYFRAME)
    ingestion = [
        s.topic_name.rsplit("/", 1)[-1]
        for s in node.subscriptions
        if s.callback_group is node._ingest_group
    ]
    assert sorted(ingestion) == sorted(
        ["loop_closures", "loop_closures_odom", "pose_priors", "fix", "odom"]
    )
    assert ingestion[-1] == "odom"

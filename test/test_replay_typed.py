"""Replay and ``bag_convert`` with typed closures (posegraph_msgs/LoopClosure) and the Odometry
convention: one graph written both ways gives one estimate.

The bags are the first 200 poses of M3500 (``test/data``), every message a
keyframe and the message covariances used, so the graph is fully determined by
the closures' values and both conventions must give the same numbers.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO_ROOT

import msg_adapters as ma
from posegraph_ros.core.g2o import read_graph
from posegraph_ros.offline import bag_convert, bags, replay, trajectory_io
from posegraph_ros.offline.replay_outputs import ACCEPTED_TOPIC, REJECTED_TOPIC

GRAPH = REPO_ROOT / "test" / "data" / "m3500_first200.g2o"
EVERY_MESSAGE = [
    "-p",
    "min_translation_m:=0.0",
    "-p",
    "min_rotation_rad:=0.0",
    "-p",
    "covariance_mode:=message",
]


def run_replay(bag: Path, out: Path, *extra: str) -> tuple[dict, np.ndarray, np.ndarray]:
    args = [str(bag), "--out", str(out), "--progress", "off", "--no-plot", *EVERY_MESSAGE]
    assert replay.main([*args, *extra]) == 0
    report = json.loads((out / "report.json").read_text())
    stamps, xyt = trajectory_io.read_tum_xyt(out / replay.TRAJECTORY_FILE)
    return report, stamps, xyt


@pytest.fixture(scope="module")
def both_bags(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("typed")
    made = {}
    for name, typed in (("odometry", False), ("typed", True)):
        made[name] = root / name
        bag_convert.convert_g2o(GRAPH, made[name], typed=typed)
    return made


def test_convert_writes_typed_closures_with_the_same_values(both_bags):
    topics = {
        name: bags.bag_summary(path).topics["/loop_closures"] for name, path in both_bags.items()
    }
    assert topics["odometry"].msgtype == bags.ODOMETRY
    assert topics["typed"].msgtype == bags.LOOP_CLOSURE
    assert topics["typed"].count == topics["odometry"].count > 10
    old = [ma.read_loop_closure(m.msg) for m in bags.read_messages(both_bags["odometry"])]
    new = [ma.read_typed_loop_closure(m.msg) for m in bags.read_messages(both_bags["typed"])]
    old = [c for c in old if isinstance(c, ma.LoopClosure)]
    new = [c for c in new if isinstance(c, ma.LoopClosure)]
    assert len(old) == len(new) == topics["typed"].count
    for a, b in zip(old, new, strict=True):
        assert (a.stamp_i_ns, a.stamp_j_ns) == (b.stamp_i_ns, b.stamp_j_ns)
        np.testing.assert_array_equal(a.z_xyt, b.z_xyt)
        np.testing.assert_array_equal(a.cov_xyt, b.cov_xyt)


def test_replay_of_typed_closures_equals_the_odometry_convention(both_bags, tmp_path):
    reports, paths = {}, {}
    for name, bag in both_bags.items():
        reports[name], stamps, xyt = run_replay(bag, tmp_path / name)
        paths[name] = (stamps, xyt)
    closures = bags.bag_summary(both_bags["typed"]).topics["/loop_closures"].count
    for report in reports.values():
        assert report["inputs"]["loop_closure"]["seen"] == closures
        assert report["inputs"]["loop_closure"]["accepted"] == closures
    np.testing.assert_array_equal(paths["typed"][0], paths["odometry"][0])
    np.testing.assert_array_equal(paths["typed"][1], paths["odometry"][1])
    # The closures moved the estimate: the comparison is not one of two odometry chains.
    _, raw = trajectory_io.read_tum_xyt(tmp_path / "typed" / replay.ODOMETRY_FILE)
    assert np.abs(paths["typed"][1][:, :2] - raw[:, :2]).max() > 0.1

    # The echoes of the output bag: LoopClosureDecision, one per accepted closure.
    echo_topics = bags.bag_summary(tmp_path / "typed" / replay.OUTPUT_BAG_DIR).topics
    assert echo_topics[ACCEPTED_TOPIC].msgtype == bags.LOOP_CLOSURE_DECISION
    assert echo_topics[ACCEPTED_TOPIC].count == closures
    echoes = bags.read_messages(tmp_path / "typed" / replay.OUTPUT_BAG_DIR, [ACCEPTED_TOPIC])
    first = next(iter(echoes)).msg
    assert (first.accepted, first.reason) == (True, "ok")


def test_both_conventions_in_one_bag_give_the_same_estimate(both_bags, tmp_path):
    """Some closures typed on /loop_closures, the others Odometry on /loop_closures_odom."""
    graph = read_graph(GRAPH).graph
    period_ns = round(1e9 / 10.0)
    stamps = bag_convert.DEFAULT_START_NS + period_ns * np.arange(graph.num_poses)
    s = bags.graph_streams(
        stamps, graph.factor_i, graph.factor_j, graph.factor_z_xyt, graph.factor_info
    )
    logs = s.loop_stamps_j_ns + bag_convert.LOOP_DELAY_NS
    # Split by the newer pose, so closures logged at one time stay on one topic (in order):
    # across topics at one log time the read order, and with it the rounding, could differ.
    half = (s.loop_stamps_j_ns // period_ns) % 2 == 0
    assert 0 < half.sum() < len(half)
    streams = [bags.odometry_stream("/odom", s.odom_stamps_ns, s.odom_poses_xyt, s.odom_covs_xyt)]
    for topic, keep, typed in (
        ("/loop_closures", half, True),
        ("/loop_closures_odom", ~half, False),
    ):
        streams.append(
            bags.loop_closure_stream(
                topic,
                s.loop_stamps_i_ns[keep],
                s.loop_stamps_j_ns[keep],
                s.loop_z_xyt[keep],
                s.loop_covs_xyt[keep],
                log_times_ns=logs[keep],
                typed=typed,
            )
        )
    mixed = tmp_path / "mixed"
    with bags.BagWriter(mixed) as writer:
        bags.write_streams(writer, streams)
    report, _, mixed_xyt = run_replay(mixed, tmp_path / "mixed_out")
    _, _, odometry_xyt = run_replay(both_bags["odometry"], tmp_path / "odometry_out")
    assert report["inputs"]["loop_closure"]["accepted"] == len(logs)
    np.testing.assert_array_equal(mixed_xyt, odometry_xyt)
    # Without the second topic the odd half is not read (the topic is the parameter's).
    partial, _, _ = run_replay(mixed, tmp_path / "partial", "--loop-odom-topic", "/none")
    assert partial["inputs"]["loop_closure"]["seen"] == int(half.sum())


def test_check_reads_typed_closures_as_the_odometry_convention(both_bags):
    params = {"min_translation_m": "0", "min_rotation_rad": "0", "covariance_mode": "message"}
    results = {name: bag_convert.check_bag(bag, params=params) for name, bag in both_bags.items()}
    assert results["typed"]["loop_factors"] == results["odometry"]["loop_factors"] > 10
    assert results["typed"]["undecodable_messages"] == 0
    assert results["typed"]["chi2"] == results["odometry"]["chi2"]


def test_refused_typed_closure_is_echoed_in_the_output_bag_with_its_reason(tmp_path):
    stamps = 1_700_000_000_000_000_000 + 100_000_000 * np.arange(10)
    poses = np.column_stack([0.5 * np.arange(10), np.zeros(10), np.zeros(10)])
    backwards = bags.typed_loop_closure_msg(
        int(stamps[7]), int(stamps[2]), [2.5, 0.0, 0.0], score=0.5, source="backwards"
    )
    good = bags.typed_loop_closure_msg(
        int(stamps[2]), int(stamps[7]), [2.5, 0.0, 0.0], np.eye(3) * 1e-2, source="good"
    )
    bag = tmp_path / "bag"
    with bags.BagWriter(bag) as writer:
        bags.write_odometry(writer, "/odom", stamps, poses, np.tile(np.eye(3) * 1e-4, (10, 1, 1)))
        writer.write("/loop_closures", int(stamps[9]) + 1, backwards)
        writer.write("/loop_closures", int(stamps[9]) + 2, good)
    out = tmp_path / "out"
    assert replay.main([str(bag), "--out", str(out), "--progress", "off", "--no-plot"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["inputs"]["loop_closure"]["accepted"] == 1
    echoes = {
        m.topic: m.msg
        for m in bags.read_messages(out / replay.OUTPUT_BAG_DIR, [ACCEPTED_TOPIC, REJECTED_TOPIC])
    }
    rejected = echoes[REJECTED_TOPIC]
    assert (rejected.accepted, rejected.reason) == (False, "stamp_order")
    assert rejected.loop_closure.source == "backwards" and rejected.loop_closure.score == 0.5
    assert ma.stamp_to_ns(rejected.loop_closure.stamp_i) == int(stamps[7])
    accepted = echoes[ACCEPTED_TOPIC]
    assert (accepted.accepted, accepted.reason, accepted.loop_closure.source) == (
        True,
        "ok",
        "good",
    )

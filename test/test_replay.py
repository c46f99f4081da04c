"""posegraph-replay: the bundled bags' documented outcomes, artifacts, output bag, CLI.

Expected values come from each bag's README (bags/*/README.md) and from the
shared data sets' reference optima; everything else is checked against an
independent computation (the solver on the written graph, metrics on the
written trajectories and the bag's own messages).
"""

from __future__ import annotations

import io
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import se2_reference as ref
import yaml
from conftest import REPO_ROOT
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader

import msg_adapters as ma
from msg_adapters import encode_graph_markers_cdr
from posegraph_ros.backend.config import Config
from posegraph_ros.core import g2o, se2, solver
from posegraph_ros.core.graph import FactorKind, PoseGraph
from posegraph_ros.offline import bags, metrics, replay, trajectory_io
from posegraph_ros.offline.progress import ProgressBar
from posegraph_ros.offline.replay_outputs import (
    ACCEPTED_TOPIC,
    DIAGNOSTICS_TOPIC,
    MAP_TO_ODOM_TOPIC,
    MARKERS_TOPIC,
    OUTPUT_TOPIC_TYPES,
    PATH_TOPIC,
    POSE_TOPIC,
    REJECTED_TOPIC,
)

BAGS = REPO_ROOT / "bags"
EVERY_MESSAGE = {
    "min_translation_m": 0.0,
    "min_rotation_rad": 0.0,
    "max_interval_sec": 0.0,
    "covariance_mode": "message",
}
JACKAL_ODOM = "/jackal_velocity_controller/odom"
ARDRONE_ODOM = "/ardrone/odometry/raw"


def needs_bag(name: str) -> pytest.MarkDecorator:
    return pytest.mark.skipif(not (BAGS / name).is_dir(), reason=f"bags/{name} not present")


def write_params(path: Path, values: dict, section: str = "/**") -> Path:
    path.write_text(yaml.safe_dump({section: {"ros__parameters": values}}))
    return path


def run_replay(bag: Path, out: Path, *extra: str, code: int = replay.EXIT_OK) -> dict:
    assert replay.main([str(bag), "--out", str(out), "--progress", "off", *extra]) == code
    return json.loads((out / "report.json").read_text())


def yaw_diff(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs(se2.wrap_angle(np.asarray(a) - np.asarray(b)))


def graph_chi2_without_priors(graph) -> float:
    per = solver.factor_chi2(graph)
    return float(per[graph.factor_kind != FactorKind.PRIOR].sum())


# ---------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def turtlebot(tmp_path_factory):
    """Default-parameter replay of the TurtleBot bag with ground truth (output bag kept)."""
    out = tmp_path_factory.mktemp("turtlebot")
    report = run_replay(BAGS / "turtlebot", out, "--gt-topic", "/ground_truth")
    return out, report


@pytest.fixture(scope="module")
def intel_cut(tmp_path_factory):
    """The first 25 s of the INTEL bag, every message a keyframe, message covariances."""
    out = tmp_path_factory.mktemp("intel_cut")
    params = write_params(out.parent / "intel_cut_params.yaml", EVERY_MESSAGE)
    report = run_replay(BAGS / "intel", out, "--params", str(params), "--duration", "25")
    return out, report, params


# ------------------------------------------------------- documented outcomes
@pytest.mark.reproducibility
@needs_bag("jackal")
def test_jackal_odometry_only_path_equals_integrated_odometry(tmp_path):
    report = run_replay(BAGS / "jackal", tmp_path, "--odom-topic", JACKAL_ODOM, "--no-plot")
    stamps, optimized = trajectory_io.read_tum_xyt(tmp_path / "trajectory.tum")
    odo_stamps, odometry = trajectory_io.read_tum_xyt(tmp_path / "odometry.tum")
    # README: default parameters give 406 keyframes, no loop factor, nothing rejected.
    assert len(stamps) == 406
    assert report["graph"]["loop_factors"] == 0
    assert report["inputs"]["odometry"]["rejected_total"] == 0
    np.testing.assert_array_equal(stamps, odo_stamps)
    np.testing.assert_allclose(optimized[:, :2], odometry[:, :2], rtol=0, atol=1e-9)
    assert yaw_diff(optimized[:, 2], odometry[:, 2]).max() < 1e-9
    # odometry.tum holds the bag's own poses at the keyframe stamps.
    raw = bags.read_pose_stream(BAGS / "jackal", JACKAL_ODOM)
    rows = np.searchsorted(raw.stamps_ns, stamps)
    np.testing.assert_array_equal(raw.stamps_ns[rows], stamps)
    np.testing.assert_allclose(odometry[:, :2], raw.poses_xyt[rows, :2], rtol=0, atol=1e-12)
    assert report["final_chi2"] < 1e-12


@pytest.mark.reproducibility
@needs_bag("turtlebot")
def test_turtlebot_loop_closures_lower_ate_by_documented_factor(turtlebot):
    out, report = turtlebot
    loops = report["inputs"]["loop_closure"]
    # README: 256 keyframes, all 53 closures accepted, final chi2 8.60, ATE about 5.8x lower.
    assert report["inputs"]["odometry"]["keyframes"] == 256
    assert (loops["seen"], loops["accepted"], loops["rejected_total"]) == (53, 53, 0)
    assert abs(report["final_chi2"] - 8.60) < 0.005
    # ATE recomputed from the written files and the bag's ground truth.
    stamps, optimized = trajectory_io.read_tum_xyt(out / "trajectory.tum")
    _, odometry = trajectory_io.read_tum_xyt(out / "odometry.tum")
    gt = bags.read_pose_stream(BAGS / "turtlebot", "/ground_truth")
    gt_at, valid = metrics.poses_at_stamps(gt.stamps_ns, gt.poses_xyt, stamps)
    s = stamps[valid]
    ate_opt = metrics.ate_se2(s, optimized[valid], s, gt_at[valid])["rmse"]
    ate_odo = metrics.ate_se2(s, odometry[valid], s, gt_at[valid])["rmse"]
    assert ate_odo / ate_opt > 5.0
    m = report["metrics"]
    assert m["optimized"]["ate"]["rmse"] == pytest.approx(ate_opt, rel=1e-9)
    assert m["odometry"]["ate"]["rmse"] == pytest.approx(ate_odo, rel=1e-9)
    assert m["keyframes_matched"] == int(valid.sum())
    assert m["optimized"]["rpe_1_keyframe"]["n"] > 0
    assert (out / "trajectory.png").stat().st_size > 10_000
    assert (out / "ground_truth.tum").is_file()


@needs_bag("simulated")
@pytest.mark.parametrize(
    "kernel",
    [
        pytest.param("cauchy", marks=pytest.mark.reproducibility),
        pytest.param("none", marks=pytest.mark.slow),
    ],
)
def test_simulated_false_closures_need_the_robust_kernel(tmp_path, kernel):
    params = write_params(tmp_path / "p.yaml", {**EVERY_MESSAGE, "robust_kernel": kernel})
    out = tmp_path / "out"
    report = run_replay(
        BAGS / "simulated",
        out,
        "--params",
        str(params),
        "--gt-topic",
        "/ground_truth",
        "--no-output-bag",
        "--no-plot",
    )
    m = report["metrics"]
    opt, odo = m["optimized"]["ate"]["rmse"], m["odometry"]["ate"]["rmse"]
    assert m["keyframes_matched"] == 500
    if kernel == "cauchy":  # README: 0.109 m against 1.254 m
        assert odo / opt > 10.0
    else:  # README: the false closures distort the map beyond the odometry's error
        assert opt > odo


@pytest.mark.reproducibility
@needs_bag("live_sim")
def test_live_recorded_bag_replays_to_the_recorded_path(tmp_path):
    bag = BAGS / "live_sim"
    report = run_replay(
        bag,
        tmp_path,
        "--params",
        str(REPO_ROOT / "config" / "posegraph.yaml"),
        "-p",
        "robust_kernel:=cauchy",
        "--gt-topic",
        "/ground_truth",
        "--no-output-bag",
        "--no-plot",
    )
    assert report["parameters"]["robust_kernel"] == "cauchy"
    stamps, optimized = trajectory_io.read_tum_xyt(tmp_path / "trajectory.tum")
    with AnyReader([bag]) as reader:
        (conn,) = [c for c in reader.connections if c.topic == PATH_TOPIC]
        *_, (_, _, data) = reader.messages(connections=[conn])
        recorded = reader.deserialize(data, conn.msgtype)
    rec_stamps = np.array([ma.stamp_to_ns(p.header.stamp) for p in recorded.poses])
    rec_xyt = np.array([ma.pose_msg_to_xyt(p.pose) for p in recorded.poses])
    # README: the same keyframe stamps as the last recorded Path, poses within 1 mm
    # and 1 mrad; ATE 0.105 m against the odometry's 0.554 m.
    k = len(stamps)
    np.testing.assert_array_equal(rec_stamps[:k], stamps)
    assert np.abs(rec_xyt[:k, :2] - optimized[:, :2]).max() < 1e-3
    assert yaw_diff(rec_xyt[:k, 2], optimized[:, 2]).max() < 1e-3
    m = report["metrics"]
    assert m["odometry"]["ate"]["rmse"] / m["optimized"]["ate"]["rmse"] > 5.0


@pytest.mark.reproducibility
@needs_bag("ardrone")
def test_ardrone_velocity_only_odometry_is_reported_not_fatal(tmp_path, capsys):
    # Outputs are written; the exit status says that no odometry message was accepted.
    report = run_replay(
        BAGS / "ardrone", tmp_path, "--odom-topic", ARDRONE_ODOM, code=replay.EXIT_NOTHING_ACCEPTED
    )
    odo = report["inputs"]["odometry"]
    # README: every one of the 1991 messages is rejected (zero quaternion); no pose enters.
    assert odo["seen"] == 1991
    assert odo["rejected"] == {"zero_quaternion": 1991}
    assert odo["zero_pose_with_twist_messages"] == 1991
    assert report["graph"]["poses"] == 0
    assert any("velocity-only" in w for w in report["warnings"])
    printed = capsys.readouterr().out
    assert "velocity-only" in printed
    stamps, _ = trajectory_io.read_tum_xyt(tmp_path / "trajectory.tum")
    assert len(stamps) == 0
    # The node still publishes (empty) Paths and its diagnostics, never a pose.
    with AnyReader([tmp_path / "output_bag"]) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
        paths = [
            reader.deserialize(d, c.msgtype)
            for c, _, d in reader.messages()
            if c.topic == PATH_TOPIC
        ]
    assert counts[POSE_TOPIC] == counts[MAP_TO_ODOM_TOPIC] == 0
    assert counts[DIAGNOSTICS_TOPIC] > 0
    assert paths and all(len(p.poses) == 0 for p in paths)


def intel_graph_from_raw_messages(bag: Path, duration_sec: float) -> tuple[PoseGraph, np.ndarray]:
    """The graph the replay should build from the bag's first ``duration_sec``, built here.

    Decoded with rosbags alone (no posegraph_ros reader): every odometry
    message is a pose; message k's covariance (rows/columns 0, 1, 5) is the
    motion k-1 -> k in frame k-1 (bags/README convention); a closure names
    its states' stamps in ``header.frame_id`` / ``child_frame_id``; information
    is (T^T Sigma T)^-1; the first pose gets the default gauge prior.
    """
    cfg = Config()
    stamps, poses, covs, loops = [], [], [], []
    with AnyReader([bag]) as reader:
        stop = reader.start_time + round(duration_sec * 1e9)
        for conn, log_ns, data in reader.messages():
            if log_ns > stop:
                break
            msg = reader.deserialize(data, conn.msgtype)
            q = msg.pose.pose.orientation
            xyt = [
                msg.pose.pose.position.x,
                msg.pose.pose.position.y,
                ref.yaw_of_quaternion(q.x, q.y, q.z, q.w),
            ]
            cov = np.asarray(msg.pose.covariance).reshape(6, 6)[np.ix_([0, 1, 5], [0, 1, 5])]
            if conn.topic == "/odom":
                stamps.append(msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec)
                poses.append(xyt)
                covs.append(cov)
            else:
                header_ns = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
                j_ns = int(msg.child_frame_id or header_ns)
                loops.append((int(msg.header.frame_id), j_ns, np.array(xyt), cov))
    poses = np.array(poses)
    index = {t: k for k, t in enumerate(stamps)}
    graph = PoseGraph()
    graph.add_poses(poses, np.array(stamps, np.int64))
    prior_var = [cfg.first_pose_prior_sigma_xy_m**2] * 2 + [cfg.first_pose_prior_sigma_yaw_rad**2]
    graph.add_prior(0, poses[0], ref.information(np.diag(prior_var), poses[0, 2]))
    for k in range(1, len(poses)):
        z = ref.between(poses[k - 1], poses[k])
        graph.add_factor(k - 1, k, z, ref.information(covs[k], z[2]), FactorKind.ODOMETRY)
    for i_ns, j_ns, z, cov in loops:
        graph.add_factor(index[i_ns], index[j_ns], z, ref.information(cov, z[2]), FactorKind.LOOP)
    return graph, poses


@pytest.mark.reproducibility
@needs_bag("intel")
def test_final_estimate_is_the_batch_optimum_of_a_graph_built_from_the_bag(tmp_path):
    # 32 s: the intel closures start at 27 s of bag time.
    params = write_params(tmp_path / "params.yaml", EVERY_MESSAGE)
    out = tmp_path / "out"
    args = ("--params", str(params), "--duration", "32", "--no-plot")
    report = run_replay(BAGS / "intel", out, *args)
    graph, odometry = intel_graph_from_raw_messages(BAGS / "intel", 32.0)
    assert report["graph"]["poses"] == graph.num_poses
    assert report["inputs"]["loop_closure"]["accepted"] >= 20
    assert report["graph"]["loop_factors"] == int(np.sum(graph.factor_kind == FactorKind.LOOP))
    batch = solver.Solver(
        solver.SolverOptions(max_iterations=200, rel_chi2_tol=1e-15, step_tol=1e-13)
    ).solve(graph)
    assert batch.success
    assert report["final_chi2"] == pytest.approx(batch.final_chi2, rel=1e-6)
    stamps, optimized = trajectory_io.read_tum_xyt(out / "trajectory.tum")
    np.testing.assert_array_equal(stamps, graph.stamps_ns)
    np.testing.assert_allclose(optimized[:, :2], batch.poses_xyt[:, :2], rtol=0, atol=1e-6)
    assert yaw_diff(optimized[:, 2], batch.poses_xyt[:, 2]).max() < 1e-6
    # The closures moved the estimate: a graph without them would not pass.
    assert np.abs(batch.poses_xyt[:, :2] - odometry[:, :2]).max() > 0.05


@pytest.mark.reproducibility
@needs_bag("intel")
def test_replay_is_deterministic(intel_cut, tmp_path):
    out, _, params = intel_cut
    again = tmp_path / "again"
    run_replay(BAGS / "intel", again, "--params", str(params), "--duration", "25", "--no-plot")
    for name in ("trajectory.tum", "odometry.tum", "graph.g2o"):
        assert (again / name).read_bytes() == (out / name).read_bytes(), name
    # Diagnostics carry the solves' wall times; every other output message is identical.
    assert _raw_messages(again / "output_bag") == _raw_messages(out / "output_bag")


def _raw_messages(bag: Path) -> list[tuple[str, int, bytes]]:
    with AnyReader([bag]) as reader:
        return [
            (c.topic, t, bytes(d)) for c, t, d in reader.messages() if c.topic != DIAGNOSTICS_TOPIC
        ]


@needs_bag("intel")
@pytest.mark.slow
def test_intel_full_replay_reaches_the_reference_optimum(tmp_path):
    params = write_params(tmp_path / "p.yaml", EVERY_MESSAGE)
    out = tmp_path / "out"
    report = run_replay(
        BAGS / "intel", out, "--params", str(params), "--no-output-bag", "--no-plot"
    )
    graph = g2o.read_graph(out / "graph.g2o").graph
    # README: exactly the graph of intel.g2o; shared datasets README: optimum 45.0047.
    assert (graph.num_poses, report["graph"]["loop_factors"]) == (1728, 785)
    assert abs(graph_chi2_without_priors(graph) - 45.0047) < 5e-5


@needs_bag("m3500")
@pytest.mark.slow
def test_m3500_full_replay_reaches_the_reference_optimum(tmp_path):
    params = write_params(tmp_path / "p.yaml", EVERY_MESSAGE)
    out = tmp_path / "out"
    report = run_replay(
        BAGS / "m3500", out, "--params", str(params), "--no-output-bag", "--no-plot"
    )
    graph = g2o.read_graph(out / "graph.g2o").graph
    assert (graph.num_poses, report["graph"]["loop_factors"]) == (3500, 1954)
    assert abs(graph_chi2_without_priors(graph) - 137.913) < 5e-4


# ------------------------------------------------------------- output bag


@needs_bag("turtlebot")
def test_output_bag_is_readable_by_anyreader_and_mcap_ros2(turtlebot):
    out, report = turtlebot
    bag = out / "output_bag"
    with AnyReader([bag]) as reader:
        topics = {c.topic: c.msgtype for c in reader.connections}
        raw = list(reader.messages())
        last_path = max(i for i, (c, _, _) in enumerate(raw) if c.topic == PATH_TOPIC)
        # Decoding every Path is slow in Python; all other messages and the last Path.
        decoded = [
            (c.topic, t, reader.deserialize(d, c.msgtype))
            for i, (c, t, d) in enumerate(raw)
            if c.topic != PATH_TOPIC or i == last_path
        ]
        path_count = sum(1 for c, _, _ in raw if c.topic == PATH_TOPIC)
    assert topics == OUTPUT_TOPIC_TYPES
    (mcap_file,) = bag.glob("*.mcap")
    with mcap_file.open("rb") as handle:
        mcap_reader = make_reader(handle, decoder_factories=[DecoderFactory()])
        # The embedded definitions alone decode the first message of every channel.
        factory, first_of = DecoderFactory(), {}
        for schema, channel, message in mcap_reader.iter_messages():
            if channel.topic not in first_of:
                decoder = factory.decoder_for(channel.message_encoding, schema)
                first_of[channel.topic] = decoder(message.data)
    written = {t for t, n in report["output_bag_messages"].items() if n}
    assert set(first_of) == written == set(OUTPUT_TOPIC_TYPES) - {REJECTED_TOPIC}
    assert first_of[PATH_TOPIC].header.frame_id == "map"
    log_times = [t for _, t, _ in raw]
    assert log_times == sorted(log_times)
    assert report["bag"]["start_ns"] <= log_times[0] and log_times[-1] <= report["bag"]["end_ns"]
    by_topic: dict[str, list] = {}
    for topic, _, msg in decoded:
        by_topic.setdefault(topic, []).append(msg)
    assert len(by_topic[ACCEPTED_TOPIC]) == 53
    assert REJECTED_TOPIC not in by_topic
    # Markers after every solve and every skipped (settled) timer solve, as the node.
    solves = report["solves"]
    assert len(by_topic[MARKERS_TOPIC]) == solves["count"] + solves["skipped_settled"]
    assert report["output_bag_messages"][PATH_TOPIC] == path_count

    # The last Path is the keyframes at their final estimate plus the latest pose.
    stamps, optimized = trajectory_io.read_tum_xyt(out / "trajectory.tum")
    path = by_topic[PATH_TOPIC][-1]
    assert path.header.frame_id == "map"
    path_stamps = np.array(
        [p.header.stamp.sec * 10**9 + p.header.stamp.nanosec for p in path.poses]
    )
    path_xy = np.array([(p.pose.position.x, p.pose.position.y) for p in path.poses])
    np.testing.assert_array_equal(path_stamps[: len(stamps)], stamps)
    np.testing.assert_allclose(path_xy[: len(stamps)], optimized[:, :2], rtol=0, atol=1e-12)
    assert len(path.poses) in (len(stamps), len(stamps) + 1)

    # map->odom composed with the odometry at the latest stamp gives the published pose.
    pose = by_topic[POSE_TOPIC][-1]
    tf = by_topic[MAP_TO_ODOM_TOPIC][-1].transform
    map_to_odom = np.array(
        [tf.translation.x, tf.translation.y, 2 * np.arctan2(tf.rotation.z, tf.rotation.w)]
    )
    raw = bags.read_pose_stream(BAGS / "turtlebot", "/odom")
    latest_ns = pose.header.stamp.sec * 10**9 + pose.header.stamp.nanosec
    odom_latest = raw.poses_xyt[np.searchsorted(raw.stamps_ns, latest_ns)]
    expected = se2.compose(map_to_odom, odom_latest)
    p = pose.pose.pose
    got = np.array([p.position.x, p.position.y, 2 * np.arctan2(p.orientation.z, p.orientation.w)])
    np.testing.assert_allclose(got[:2], expected[:2], atol=1e-9)
    assert yaw_diff(got[2], expected[2]) < 1e-9

    diag = by_topic[DIAGNOSTICS_TOPIC][-1].status[0]
    values = {kv.key: kv.value for kv in diag.values}
    assert values["poses"] == str(report["graph"]["poses"])


@needs_bag("turtlebot")
def test_live_publish_period_zero_publishes_only_after_solves(tmp_path):
    report = run_replay(
        BAGS / "turtlebot", tmp_path, "--duration", "30", "--live-publish-period", "0", "--no-plot"
    )
    counts = report["output_bag_messages"]
    # After every solve, and after every timer solve skipped as settled (the node does the same).
    solves = report["solves"]
    assert counts[PATH_TOPIC] == solves["count"] + solves["skipped_settled"]
    assert solves["count"] > 0


@needs_bag("turtlebot")
def test_timer_solves_follow_the_period_in_bag_time(tmp_path):
    params = write_params(
        tmp_path / "p.yaml", {"optimize_period_sec": 2.5, "optimize_on_loop_closure": False}
    )
    report = run_replay(
        BAGS / "turtlebot",
        tmp_path / "out",
        "--params",
        str(params),
        "--no-output-bag",
        "--no-plot",
    )
    solves = report["solves"]["per_solve"]
    assert {s["trigger"] for s in solves} <= {"timer", "final"}
    timer_ns = np.array([s["log_time_ns"] for s in solves if s["trigger"] == "timer"])
    # The phase starts at the first message; a solve runs at the first message at or
    # after each boundary t0 + k * period (missed periods skipped), at most one a period.
    t0, period = report["bag"]["replayed_from_ns"], 2_500_000_000
    periods = (timer_ns - t0) // period
    assert len(timer_ns) > 10 and np.all(np.diff(periods) >= 1) and periods[0] >= 1
    logs = np.array(
        [
            m.log_time_ns
            for m in bags.read_messages(BAGS / "turtlebot", ["/odom", "/loop_closures"], raw=True)
        ]
    )
    before = logs[np.searchsorted(logs, timer_ns) - 1]
    assert np.all(before < t0 + periods * period)
    assert report["parameters"]["optimize_period_sec"] == 2.5


# -------------------------------------------------- inputs, params, CLI
def _bad_input_bag(path: Path) -> Path:
    """30 odometry messages at 10 Hz and closures/priors that each break one rule."""
    t0 = 1_700_000_000_000_000_000
    stamps = t0 + 100_000_000 * np.arange(30)
    poses = np.column_stack([0.5 * np.arange(30), np.zeros(30), np.zeros(30)])
    with bags.BagWriter(path) as writer:
        bags.write_odometry(writer, "/odom", stamps, poses)
        good = bags.loop_closure_msg(int(stamps[2]), int(stamps[20]), poses[20] - poses[2])
        malformed = bags.loop_closure_msg(int(stamps[2]), int(stamps[21]), (9.5, 0, 0))
        malformed.header.frame_id = "not-a-stamp"
        early = bags.loop_closure_msg(t0 - 10**9, int(stamps[22]), (11.0, 0, 0))
        writer.add_topic("/loop_closures", bags.ODOMETRY)
        log = int(stamps[25]) + 1
        for k, msg in enumerate([good, good, malformed, early]):
            writer.write("/loop_closures", log + k, msg)
        prior = bags.pose_with_covariance_stamped_msg(int(stamps[5]), poses[5], frame_id="odom")
        writer.write("/pose_priors", log + 10, prior)
        # One prior in map_frame is taken: a topic with none accepted fails the replay (exit 3).
        prior = bags.pose_with_covariance_stamped_msg(int(stamps[6]), poses[6], frame_id="map")
        writer.write("/pose_priors", log + 11, prior)
    return path


def test_rejected_inputs_are_counted_by_reason_and_echoed(tmp_path):
    bag = _bad_input_bag(tmp_path / "bad")
    report = run_replay(bag, tmp_path / "out", "--no-plot")
    loops = report["inputs"]["loop_closure"]
    assert loops["seen"] == 4
    assert loops["accepted"] == 1
    assert loops["rejected"] == {"before_first_pose": 1, "duplicate": 1, "malformed_id": 1}
    assert report["inputs"]["pose_prior"]["rejected"] == {"wrong_frame": 1}
    assert report["inputs"]["pose_prior"]["accepted"] == 1
    with AnyReader([tmp_path / "out" / "output_bag"]) as reader:
        counts = {c.topic: c.msgcount for c in reader.connections}
    assert counts[ACCEPTED_TOPIC] == 1
    assert counts[REJECTED_TOPIC] == 3


def test_params_file_sections_and_relative_topic_names(tmp_path):
    bag = _bad_input_bag(tmp_path / "bag")
    params = tmp_path / "p.yaml"
    params.write_text(
        yaml.safe_dump(
            {
                "/**": {"ros__parameters": {"min_translation_m": 2.0, "odom_topic": "odom"}},
                "posegraph_node": {"ros__parameters": {"min_translation_m": 1.0}},
            }
        )
    )
    report = run_replay(bag, tmp_path / "out", "--params", str(params), "--no-plot")
    assert report["parameters"]["min_translation_m"] == 1.0
    assert report["topics"]["odometry"] == "/odom"
    # 14.5 m of travel, a keyframe every 1.0 m (plus the first and the closure's states).
    assert report["inputs"]["odometry"]["keyframes"] >= 15


def _error_case_args(case: str, tmp: Path) -> list[str]:
    if case == "missing bag":
        return [str(tmp / "missing")]
    if case == "not a bag":
        junk = tmp / "junk"
        junk.mkdir()
        (junk / "x.txt").write_text("not a bag")
        return [str(junk)]
    bag = str(_bad_input_bag(tmp / "b"))
    return {
        "odometry topic absent": [bag, "--odom-topic", "/nope"],
        "ground truth absent": [bag, "--gt-topic", "/nope"],
        "params file missing": [bag, "--params", str(tmp / "none.yaml")],
        "bad duration": [bag, "--duration", "-1"],
        "override without separator": [bag, "-p", "robust_kernel"],
        "wrong topic type": [bag, "--loop-topic", "/pose_priors"],
        "unknown override": [bag, "-p", "no_such_parameter:=1"],
    }[case]


@pytest.mark.parametrize(
    ("case", "message"),
    [
        ("missing bag", "does not exist"),
        ("not a bag", "cannot read bag"),
        ("odometry topic absent", "/odom (nav_msgs/msg/Odometry)"),
        ("ground truth absent", "ground-truth topic /nope"),
        ("params file missing", "cannot read parameter file"),
        ("bad duration", "--duration"),
        ("override without separator", "expected NAME:=VALUE"),
        ("wrong topic type", "loop closure topic /pose_priors has type geometry_msgs"),
        ("unknown override", "unknown parameter 'no_such_parameter'"),
    ],
)
def test_cli_errors_exit_2_with_a_clear_message(tmp_path, capsys, case, message):
    args = _error_case_args(case, tmp_path)
    assert replay.main([*args, "--out", str(tmp_path / "o"), "--progress", "off"]) == 2
    err = capsys.readouterr().err
    assert "posegraph-replay: error:" in err
    assert message in err


@needs_bag("turtlebot")
def test_damaged_bag_keeps_what_was_read_and_exits_2(tmp_path, capsys):
    import shutil

    bag = tmp_path / "damaged"
    shutil.copytree(BAGS / "turtlebot", bag)
    (mcap_file,) = bag.glob("*.mcap")
    data = bytearray(mcap_file.read_bytes())
    middle = len(data) // 2
    data[middle : middle + 2000] = bytes(b ^ 0x5A for b in data[middle : middle + 2000])
    mcap_file.write_bytes(bytes(data))
    out = tmp_path / "out"
    assert replay.main([str(bag), "--out", str(out), "--progress", "off", "--no-plot"]) == 2
    assert "the bag is damaged" in capsys.readouterr().err
    report = json.loads((out / "report.json").read_text())
    assert report["bag"]["read_error"]
    assert 0 < report["bag"]["replayed_messages"] < report["bag"]["message_count"]
    stamps, _ = trajectory_io.read_tum_xyt(out / "trajectory.tum")
    assert len(stamps) == report["graph"]["poses"] > 0
    with AnyReader([out / "output_bag"]) as reader:
        assert reader.message_count > 0


def test_bad_parameter_value_names_the_parameter(tmp_path, capsys):
    bag = _bad_input_bag(tmp_path / "b")
    params = write_params(tmp_path / "p.yaml", {"optimize_period_sec": -1.0})
    assert replay.main([str(bag), "--params", str(params), "--out", str(tmp_path / "o")]) == 2
    assert "optimize_period_sec" in capsys.readouterr().err


def test_usage_error_exits_2():
    with pytest.raises(SystemExit) as exc:
        replay.main([])
    assert exc.value.code == 2


def test_console_entry_point_runs_with_quiet_progress(tmp_path):
    bag = _bad_input_bag(tmp_path / "b")
    ok = subprocess.run(
        [
            sys.executable,
            "-m",
            "posegraph_ros.offline.replay",
            str(bag),
            "--out",
            str(tmp_path / "o"),
        ],
        capture_output=True,
        text=True,
        cwd=REPO_ROOT,
    )
    assert ok.returncode == 0, ok.stderr
    assert "%" not in ok.stderr  # stderr is a pipe: no progress bar
    assert "report:" in ok.stdout and "picture:" in ok.stdout
    assert (tmp_path / "o" / "trajectory.png").is_file()


def test_default_out_dir_is_replay_out_bag_name(tmp_path, monkeypatch):
    bag = _bad_input_bag(tmp_path / "mybag")
    monkeypatch.chdir(tmp_path)
    assert replay.main([str(bag), "--no-plot", "--progress", "off"]) == 0
    assert (tmp_path / "replay_out" / "mybag" / "report.json").is_file()
    # A second run replaces its own output bag.
    assert replay.main([str(bag), "--no-plot", "--progress", "off"]) == 0


def test_progress_bar_quiet_unless_a_terminal():
    quiet = io.StringIO()
    bar = ProgressBar("replay", stream=quiet)
    bar.update(0.5, 10)
    bar.close(20)
    assert quiet.getvalue() == ""
    loud = io.StringIO()
    bar = ProgressBar("replay", stream=loud, enabled=True, min_interval_s=0.0)
    bar.update(0.5, 10)
    bar.close(20)
    assert "50.0%" in loud.getvalue() and "100.0%" in loud.getvalue()
    assert loud.getvalue().endswith("\n")


@pytest.mark.parametrize(("poses", "accepted", "rejected"), [(0, 0, 0), (1, 0, 1), (40, 7, 3)])
def test_marker_cdr_equals_rosbags_serialization_of_the_node_markers(poses, accepted, rejected):
    rng = np.random.default_rng(poses)
    poses_xyt = rng.normal(size=(poses, 3))
    segments = [rng.normal(size=(k, 2, 2)) for k in (max(poses - 1, 0), accepted, rejected)]
    stamp = 1_700_000_000_123_456_789
    msg = ma.build_graph_markers(
        bags.TYPESTORE.types[bags.MARKER_ARRAY], stamp, "map", poses_xyt, *segments
    )
    assert encode_graph_markers_cdr(stamp, "map", poses_xyt, *segments) == bags.serialize(msg)


def test_output_bag_process_raises_what_failed_in_the_child(tmp_path):
    from posegraph_ros.offline.output_process import OutputBagError, OutputBagProcess

    taken = tmp_path / "taken"
    taken.mkdir()  # the child's writer refuses an existing directory
    out = OutputBagProcess(taken, Config()).__enter__()
    for k in range(40):  # more than one batch: the sends must not block on a failed child
        out.publish_empty_path(1_700_000_000_000_000_000 + k)
    with pytest.raises(OutputBagError, match="exists already"):
        out.close()
    out.close()  # idempotent


def test_output_bag_process_writes_the_calls_in_order(tmp_path):
    from posegraph_ros.offline.output_process import OutputBagProcess

    stamps = 1_700_000_000_000_000_000 + np.arange(3) * 10**8
    with OutputBagProcess(tmp_path / "bag", Config(), markers=False) as out:
        for k, t in enumerate(stamps):
            out.publish_empty_path(int(t))
            out.publish_diagnostics({"poses": k, "ok": True}, int(t))
    assert out.counts[PATH_TOPIC] == 3 and out.counts["/diagnostics"] == 3
    with AnyReader([tmp_path / "bag"], default_typestore=bags.TYPESTORE) as reader:
        got = [(c.topic, t, reader.deserialize(raw, c.msgtype)) for c, t, raw in reader.messages()]
    assert [(topic, t) for topic, t, _ in got] == [
        (topic, int(t)) for t in stamps for topic in (PATH_TOPIC, "/diagnostics")
    ]
    values = [m.status[0].values for topic, _, m in got if topic == "/diagnostics"]
    assert [[(v.key, v.value) for v in vs] for vs in values] == [
        [("poses", str(k)), ("ok", "true")] for k in range(3)
    ]
    paths = [m for topic, _, m in got if topic == PATH_TOPIC]
    assert [(p.header.stamp.sec, p.header.stamp.nanosec, len(p.poses)) for p in paths] == [
        (int(t) // 10**9, int(t) % 10**9, 0) for t in stamps
    ]


def _plot_data():
    from posegraph_ros.offline.plot_data import PlotData

    t = np.arange(20, dtype=np.int64) * 10**8
    opt = np.column_stack([np.cos(t / 1e9), np.sin(t / 1e9), t / 1e9])
    seg = np.array([[[0.0, 0.0], [1.0, 1.0]]])
    return PlotData(t, opt, opt * 1.1, t, opt + 0.01, seg, np.zeros((0, 2, 2)))


def test_plot_process_draws_a_png_and_raises_a_failure(tmp_path):
    from posegraph_ros.offline.plot_process import PlotProcess

    report = {
        "bag": {"name": "b"},
        "graph": {"poses": 20},
        "inputs": {"loop_closure": {"accepted": 1, "rejected_total": 0}},
        "metrics": None,
    }
    plotter = PlotProcess()
    plotter.draw(tmp_path / "p.png", _plot_data(), report)
    plotter.wait()
    assert (tmp_path / "p.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    plotter = PlotProcess()
    plotter.draw(tmp_path / "missing" / "p.png", _plot_data(), report)
    with pytest.raises(RuntimeError, match="No such file or directory"):
        plotter.wait()
    PlotProcess().close()  # unused: stops without a picture


def test_path_delta_gives_back_the_new_path_bit_for_bit():
    from posegraph_ros.offline.output_process import apply_path_delta, path_delta

    rng = np.random.default_rng(9)
    stamps = np.arange(50, dtype=np.int64) * 10**8
    xyt = rng.normal(size=(50, 3))
    zero = np.zeros(3)
    cases = []
    moved = xyt.copy()
    moved[[3, 7]] += 1e-12  # two poses moved a little
    moved[10] = -zero  # -0.0 where 0.0 was: other bits, other bytes
    moved[11, 2] = np.nan
    cases.append((stamps, moved))
    cases.append((np.append(stamps, 5 * 10**9), np.vstack([moved, [1.0, 2.0, 3.0]])))  # grown
    cases.append((stamps[:20], moved[:20]))  # shrunk (a reset)
    inserted = np.insert(stamps, 30, stamps[29] + 5)  # an interpolated pose in the middle
    cases.append((inserted, np.insert(moved, 30, [9.0, 9.0, 9.0], axis=0)))
    cases.append((np.zeros(0, np.int64), np.zeros((0, 3))))
    previous = (stamps, np.where(np.arange(50)[:, None] == 10, zero, xyt))
    for new_stamps, new_xyt in cases:
        delta = path_delta(*previous, new_stamps, new_xyt)
        got_stamps, got_xyt = apply_path_delta(*previous, delta)
        assert got_stamps.dtype == np.int64 and np.array_equal(got_stamps, new_stamps)
        assert got_xyt.tobytes() == np.ascontiguousarray(new_xyt).tobytes()
        previous = (new_stamps, new_xyt)
    small = path_delta(stamps, xyt, stamps, moved)
    assert set(np.frombuffer(small.rows, np.int64).tolist()) == {3, 7, 10, 11}
    assert small.keep == 50 and len(small.tail_xyt) == 0

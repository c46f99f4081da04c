"""Full-rate output: the corrected pose at every accepted odometry stamp (``full_rate``).

Unit checks of the correction interpolation against hand-computed values, the
back end's odometry log, and ``trajectory_full.tum`` of a replay whose ground
truth is denser than its keyframes (the keyframe file alone leaves most
ground-truth stamps unmatched).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import REPO_ROOT

from posegraph_ros.backend import Backend, full_rate
from posegraph_ros.backend.config import Config
from posegraph_ros.core import se2
from posegraph_ros.offline import bags, metrics, replay, trajectory_io

BAGS = REPO_ROOT / "bags"


def test_correction_is_interpolated_on_the_se2_geodesic_between_keyframes():
    keys = np.array([100, 200, 300])
    key_odom = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    # Corrections: identity, a rotation of 0.4 rad about the origin, then a shift of 1 m in x.
    rot = np.array([0.0, 0.0, 0.4])
    shift = np.array([1.0, 0.0, 0.0])
    key_map = np.stack(
        [key_odom[0], se2.compose(rot, key_odom[1]), se2.compose(shift, key_odom[2])]
    )
    stamps = np.array([50, 100, 150, 200, 250, 300, 400])
    odom = np.array(
        [[-0.5, 0, 0], [0, 0, 0], [0.5, 0.1, 0.2], [1, 0, 0], [1.5, 0, 0], [2, 0, 0], [3, 0, 0]],
        dtype=float,
    )
    out_stamps, poses = full_rate.corrected_poses(stamps, odom, keys, key_map, key_odom)
    # Before the first keyframe there is no correction: dropped.
    np.testing.assert_array_equal(out_stamps, stamps[1:])
    # At keyframes: their estimates exactly.
    np.testing.assert_allclose(poses[[0, 2, 4]], key_map, atol=1e-12)
    # Half way from identity to a pure rotation: the rotation by 0.2 rad.
    np.testing.assert_allclose(poses[1], se2.compose([0.0, 0.0, 0.2], odom[2]), atol=1e-12)
    # Half way from the rotation to the shift: the midpoint h of the geodesic, h * h = rel.
    c_half = se2.compose(poses[3], se2.inverse(odom[4]))
    h = se2.between(rot, c_half)
    np.testing.assert_allclose(se2.compose(h, h), se2.between(rot, shift), atol=1e-12)
    assert abs(h[2] - (-0.2)) < 1e-12  # half the heading change
    # After the newest keyframe its correction holds (the node's ~/pose).
    np.testing.assert_allclose(poses[5], se2.compose(shift, odom[6]), atol=1e-12)


def test_backend_odometry_log_holds_accepted_messages_of_the_current_graph():
    b = Backend(Config.from_dict({"clock_jump_threshold_sec": 1.0}))
    b.odometry_log = full_rate.OdometryLog()
    t0 = 1_700_000_000_000_000_000
    for k in range(5):
        assert b.add_odometry(t0 + k * 10**8, np.array([0.1 * k, 0.0, 0.0])).accepted
    assert not b.add_odometry(t0 + 4 * 10**8, np.zeros(3)).accepted  # duplicate stamp
    stamps, poses = b.odometry_log.arrays()
    np.testing.assert_array_equal(stamps, t0 + np.arange(5) * 10**8)
    np.testing.assert_allclose(poses[:, 0], 0.1 * np.arange(5))
    # A backwards jump resets the graph: the log restarts with it.
    assert b.add_odometry(t0 - 100 * 10**9, np.zeros(3)).accepted
    np.testing.assert_array_equal(b.odometry_log.arrays()[0], [t0 - 100 * 10**9])


@pytest.fixture(scope="module")
def simulated_replay(tmp_path_factory):
    out = tmp_path_factory.mktemp("full_rate")
    code = replay.main(
        [
            str(BAGS / "simulated"),
            "--out",
            str(out),
            "--progress",
            "off",
            "-p",
            "robust_kernel:=cauchy",
            "-p",
            "min_translation_m:=1.0",
            "-p",
            "min_rotation_rad:=1.0",
            "--gt-topic",
            "/ground_truth",
            "--no-output-bag",
            "--no-plot",
        ]
    )
    assert code == 0
    return out, json.loads((out / "report.json").read_text())


@pytest.mark.skipif(not (BAGS / "simulated").is_dir(), reason="bags/simulated not present")
def test_replay_writes_trajectory_full_at_every_accepted_odometry_stamp(simulated_replay):
    out, report = simulated_replay
    assert report["outputs"]["trajectory_full"] == "trajectory_full.tum"
    full_stamps, full_xyt = trajectory_io.read_tum_xyt(out / "trajectory_full.tum")
    key_stamps, key_xyt = trajectory_io.read_tum_xyt(out / "trajectory.tum")
    odom = bags.read_pose_stream(BAGS / "simulated", "/odom")
    assert report["inputs"]["odometry"]["accepted"] == odom.stamps_ns.size == 500
    np.testing.assert_array_equal(full_stamps, odom.stamps_ns)
    assert key_stamps.size < full_stamps.size  # keyframes plus closure stamps
    rows = np.searchsorted(full_stamps, key_stamps)
    np.testing.assert_array_equal(full_stamps[rows], key_stamps)
    np.testing.assert_allclose(full_xyt[rows, :2], key_xyt[:, :2], atol=1e-6)
    assert np.abs(se2.wrap_angle(full_xyt[rows, 2] - key_xyt[:, 2])).max() < 1e-6


@pytest.mark.skipif(not (BAGS / "simulated").is_dir(), reason="bags/simulated not present")
def test_report_uses_the_full_rate_trajectory_when_ground_truth_is_denser(simulated_replay):
    out, report = simulated_replay
    m = report["metrics"]
    full = m["full_rate"]
    assert full is not None
    # Keyframes alone match fewer ground-truth poses than there are.
    assert m["keyframes_matched"] < full["ground_truth_matched"] == full["ground_truth_total"]
    # Recomputed from the written files and the bag's ground truth.
    gt = bags.read_pose_stream(BAGS / "simulated", "/ground_truth")
    stamps, full_xyt = trajectory_io.read_tum_xyt(out / "trajectory_full.tum")
    est, valid = metrics.poses_at_stamps(stamps, full_xyt, gt.stamps_ns)
    s = gt.stamps_ns[valid]
    ate = metrics.ate_se2(s, est[valid], s, gt.poses_xyt[valid])["rmse"]
    assert full["optimized"]["ate"]["rmse"] == pytest.approx(ate, rel=1e-6)
    # The corrected full-rate trajectory beats the raw odometry as the keyframes do.
    assert full["odometry"]["ate"]["rmse"] / full["optimized"]["ate"]["rmse"] > 5.0

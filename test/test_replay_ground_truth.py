"""posegraph-replay with ``--gt-topic`` on a ``geometry_msgs/PoseWithCovarianceStamped`` topic.

doc/replay.md: "Ground truth only with ``--gt-topic`` (Odometry or PoseWithCovarianceStamped)";
``ground_truth.tum`` holds the topic, ``report.json`` the ATE against it. The
bag is built here; the expected ATE comes from a planar rigid alignment written
in this test (closed form), on the keyframes of ``trajectory.tum`` and the
ground truth at those stamps (the ground truth has a pose at every odometry stamp).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import se2_reference as ref

from posegraph_ros.offline import bags, replay

T0 = 1_700_000_000_000_000_000
DT = 100_000_000
N = 60


def paths() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Stamps, the true path (a curving walk) and a drifting odometry of it."""
    true = np.zeros((N, 3))
    odom = np.zeros((N, 3))
    odom[0] = [2.0, -1.0, 0.7]  # another origin: the alignment removes it
    for k in range(1, N):
        step = np.array([0.15, 0.0, 0.08 * math.sin(k / 6.0)])
        true[k] = ref.compose(true[k - 1], step)
        odom[k] = ref.compose(odom[k - 1], step * np.array([1.03, 1.0, 1.1]) + [0.0, 0.002, 0.0])
    return T0 + DT * np.arange(N, dtype=np.int64), true, odom


def write_bag(path: Path) -> tuple[np.ndarray, np.ndarray]:
    stamps, true, odom = paths()
    with bags.BagWriter(path) as writer:
        writer.add_topic("/ground_truth_pose", bags.POSE_WITH_COVARIANCE_STAMPED)
        bags.write_odometry(writer, "/odom", stamps, odom)
        bags.write_odometry(writer, "/ground_truth_odom", stamps, true, frame_id="map")
        for t, pose in zip(stamps, true, strict=True):
            msg = bags.pose_with_covariance_stamped_msg(int(t), pose, np.diag([0.01, 0.01, 0.001]))
            writer.write("/ground_truth_pose", int(t) + 1, msg)
    return stamps, true


def read_tum(path: Path) -> tuple[np.ndarray, np.ndarray]:
    stamps, poses = [], []
    for line in path.read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            t, x, y, _z, qx, qy, qz, qw = (float(v) for v in line.split()[:8])
            stamps.append(round(t * 1e9))
            poses.append([x, y, ref.yaw_of_quaternion(qx, qy, qz, qw)])
    return np.array(stamps, np.int64), np.array(poses)


def aligned_rmse(est_xy: np.ndarray, gt_xy: np.ndarray) -> float:
    """RMSE of positions after the best planar rotation + translation of est onto gt."""
    p = est_xy - est_xy.mean(axis=0)
    q = gt_xy - gt_xy.mean(axis=0)
    theta = math.atan2(np.sum(p[:, 0] * q[:, 1] - p[:, 1] * q[:, 0]), np.sum(p * q))
    c, s = math.cos(theta), math.sin(theta)
    rotated = p @ np.array([[c, s], [-s, c]])  # rows p_k -> R(theta) p_k
    return float(np.sqrt(np.mean(np.sum((rotated - q) ** 2, axis=1))))


def run(tmp_path: Path, gt_topic: str) -> tuple[dict, Path]:
    bag = tmp_path / "bag"
    if not bag.exists():
        write_bag(bag)
    out = tmp_path / gt_topic.strip("/")
    argv = [str(bag), "--out", str(out), "--gt-topic", gt_topic, "--no-plot", "--progress", "off"]
    assert replay.main(argv) == 0
    return json.loads((out / "report.json").read_text()), out


def test_pose_with_covariance_ground_truth_gives_the_file_and_the_ate(tmp_path):
    report, out = run(tmp_path, "/ground_truth_pose")
    stamps, true = write_bag(tmp_path / "again")  # same values as the replayed bag
    gt_stamps, gt = read_tum(out / "ground_truth.tum")
    assert gt_stamps.tolist() == stamps.tolist()
    np.testing.assert_allclose(gt[:, :2], true[:, :2], rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.cos(gt[:, 2] - true[:, 2]), 1.0, rtol=0, atol=1e-12)

    kf_stamps, optimized = read_tum(out / "trajectory.tum")
    _, odometry = read_tum(out / "odometry.tum")
    rows = np.searchsorted(stamps, kf_stamps)
    assert np.array_equal(stamps[rows], kf_stamps) and len(kf_stamps) > 20
    m = report["metrics"]
    assert m["keyframes_matched"] == len(kf_stamps)
    want_odom = aligned_rmse(odometry[:, :2], true[rows, :2])
    want_opt = aligned_rmse(optimized[:, :2], true[rows, :2])
    assert want_odom > 0.05  # the drift is visible
    assert m["odometry"]["ate"]["rmse"] == pytest.approx(want_odom, rel=1e-9)
    assert m["optimized"]["ate"]["rmse"] == pytest.approx(want_opt, rel=1e-9)
    assert m["odometry"]["ate"]["n"] == len(kf_stamps)


def test_pose_with_covariance_and_odometry_ground_truth_agree(tmp_path):
    pose_report, pose_out = run(tmp_path, "/ground_truth_pose")
    odom_report, odom_out = run(tmp_path, "/ground_truth_odom")
    assert pose_report["metrics"] == odom_report["metrics"]
    pose_gt = (pose_out / "ground_truth.tum").read_text()
    assert pose_gt == (odom_out / "ground_truth.tum").read_text()

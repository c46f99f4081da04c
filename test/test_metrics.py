"""Metrics against evo's reference numbers, analytic cases, and the trajectory/relations I/O."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest

from posegraph_ros.core import se2
from posegraph_ros.offline import metrics
from posegraph_ros.offline import trajectory_io as tio

# Reference values computed on other machines (run again by test/other_cpu.py).
pytestmark = pytest.mark.reproducibility

EVO_DIR = Path(__file__).parent / "data" / "evo"
CARMEN_DIR = Path(__file__).parent / "data" / "carmen"
# evo prints 6 significant digits; our numbers agree with its full-precision stats.json to
# floating-point rounding, so the check is far tighter than the printed digits.
EVO_REL_TOL = 1e-9


# --------------------------------------------------------------------------- evo cases
def _data_file(name: str) -> Path:
    """A trajectory file of the evo test data (KITTI files are stored gzipped)."""
    path = EVO_DIR / name
    return path if path.exists() else EVO_DIR / f"{name}.gz"


def _load(fmt: str, name: str) -> tuple[np.ndarray | None, np.ndarray, np.ndarray]:
    """``(stamps_ns or None, positions, rotations)`` of one file."""
    if fmt == "kitti":
        poses = tio.read_kitti(_data_file(name))
        return None, poses.positions_xyz, poses.rotations
    traj = tio.read_tum(_data_file(name))
    return traj.stamps_ns, traj.positions_xyz, tio.quat_xyzw_to_rotation(traj.quats_xyzw)


def run_evo_command(command: str, legacy_path_pairs: bool = False) -> dict[str, float]:
    """Our metrics for an ``evo_ape``/``evo_rpe`` command line (the options the cases use)."""
    tool, fmt, ref_name, est_name, *opts = command.split()
    options = {"align": "none", "relation": "trans_m", "project_xy": False}
    max_diff_ns, delta, unit = metrics.DEFAULT_MAX_DIFF_NS, 1.0, "frames"
    it = iter(opts)
    for opt in it:
        if opt == "-a":
            options["align"] = "se3"
        elif opt == "-as":
            options["align"] = "sim3"
        elif opt == "-r":
            options["relation"] = {"angle_deg": "angle_deg", "angle_rad": "angle_rad"}[next(it)]
        elif opt == "--project_to_plane":
            assert next(it) == "xy"
            options["project_xy"] = True
        elif opt == "--t_max_diff":
            max_diff_ns = tio.seconds_text_to_ns(next(it))
        elif opt == "-d":
            delta = float(next(it))
        elif opt == "-u":
            unit = {"f": "frames", "m": "m"}[next(it)]
        else:
            raise AssertionError(f"option {opt} not handled by the test")
    ref_stamps, ref_xyz, ref_rot = _load(fmt, ref_name)
    est_stamps, est_xyz, est_rot = _load(fmt, est_name)
    if fmt == "tum":
        idx_ref, idx_est = metrics.associate_stamps(ref_stamps, est_stamps, max_diff_ns)
        ref_xyz, ref_rot = ref_xyz[idx_ref], ref_rot[idx_ref]
        est_xyz, est_rot = est_xyz[idx_est], est_rot[idx_est]
    if tool == "evo_ape":
        return metrics.ape(ref_xyz, ref_rot, est_xyz, est_rot, **options)
    assert options["align"] == "none" and not options["project_xy"]
    return metrics.rpe(
        ref_xyz,
        ref_rot,
        est_xyz,
        est_rot,
        delta=delta,
        unit=unit,
        relation=options["relation"],
        legacy_path_pairs=legacy_path_pairs,
    )


def _cases(json_name: str) -> list[dict]:
    cases = json.loads((EVO_DIR / json_name).read_text())["results"]
    return [c for c in cases if all(_data_file(n).exists() for n in c["command"].split()[2:4])]


EVO_138_CASES = _cases("expected_evo_metrics.json")
NAV2_CASES = _cases("nav2_turtlebot_baseline_evo.json")
PUBLISHED_CASES = _cases("evo_published_res_files.json")


def _assert_stats_equal(ours: dict[str, float], expected: dict[str, float]) -> None:
    for key in metrics.STAT_KEYS:
        assert ours[key] == pytest.approx(expected[key], rel=EVO_REL_TOL, abs=0.0), key


def test_evo_cases_cover_the_required_commands():
    # Only the S-PTAM cases are left out (its 1.4 MB estimate is not copied into the repo).
    commands = [c["command"] for c in EVO_138_CASES]
    assert len(commands) == 10
    assert not any("SPTAM" in c for c in commands)


@pytest.mark.parametrize("case", EVO_138_CASES, ids=lambda c: c["command"])
def test_matches_evo_1_38_1(case):
    _assert_stats_equal(run_evo_command(case["command"]), case["stats"])


@pytest.mark.parametrize("case", PUBLISHED_CASES, ids=lambda c: c["command"])
def test_matches_evo_published_result_files_with_legacy_pairs(case):
    ours = run_evo_command(case["command"], legacy_path_pairs=True)
    _assert_stats_equal(ours, case["stats"])


def test_rpe_by_metres_differs_between_evo_rules():
    # The two rules pick different pairs on KITTI 00, so the legacy flag is not a no-op.
    command = "evo_rpe kitti KITTI_00_gt.txt KITTI_00_ORB.txt -d 10 -u m"
    new, old = run_evo_command(command), run_evo_command(command, legacy_path_pairs=True)
    assert new["n"] == old["n"] + 1
    assert new["rmse"] != pytest.approx(old["rmse"], rel=1e-3)


@pytest.mark.parametrize("case", NAV2_CASES, ids=lambda c: c["command"])
def test_planar_ate_matches_evo_on_nav2_turtlebot(case):
    # The 3-D path (SE(3) Umeyama, then projection) and the planar helper agree with evo.
    _assert_stats_equal(run_evo_command(case["command"]), case["stats"])
    stamps_gt, gt_xyt = tio.read_tum_xyt(EVO_DIR / "amcl_pose.tum.txt")
    stamps_odom, odom_xyt = tio.read_tum_xyt(EVO_DIR / "odom.tum.txt")
    ours = metrics.ate_se2(stamps_odom, odom_xyt, stamps_gt, gt_xyt, max_diff_ns=60_000_000)
    _assert_stats_equal(ours, case["stats"])
    assert ours["n"] == 134.0


# --------------------------------------------------------------------------- alignment
def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def test_umeyama_recovers_a_similarity():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(50, 3))
    rot, trans, scale = _random_rotation(rng), np.array([1.0, -2.0, 0.5]), 2.5
    dst = scale * src @ rot.T + trans
    rot_fit, trans_fit, scale_fit = metrics.umeyama_alignment(src, dst, with_scale=True)
    np.testing.assert_allclose(rot_fit, rot, atol=1e-12)
    np.testing.assert_allclose(trans_fit, trans, atol=1e-12)
    assert scale_fit == pytest.approx(scale, rel=1e-12)
    rot_se3, _, scale_se3 = metrics.umeyama_alignment(src, src @ rot.T + trans)
    np.testing.assert_allclose(rot_se3, rot, atol=1e-12)
    assert scale_se3 == 1.0


def test_umeyama_returns_a_rotation_for_mirrored_points():
    rng = np.random.default_rng(2)
    src = rng.normal(size=(30, 2))
    mirrored = src * np.array([1.0, -1.0])
    rot, _, _ = metrics.umeyama_alignment(src, mirrored)
    assert np.linalg.det(rot) == pytest.approx(1.0)


def test_umeyama_rejects_too_few_points():
    with pytest.raises(ValueError, match="at least 2"):
        metrics.umeyama_alignment(np.zeros((1, 3)), np.zeros((1, 3)))


def test_rotation_angles_are_accurate_small_and_large():
    angles = np.array([0.0, 1e-9, 0.3, np.pi / 2, np.pi - 1e-6])
    axis = np.array([1.0, 2.0, 2.0]) / 3.0
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    rots = np.stack([np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * k @ k for a in angles])
    np.testing.assert_allclose(metrics.rotation_angles(rots), angles, rtol=1e-7, atol=1e-15)


# --------------------------------------------------------------------------- association
MS = 1_000_000


def test_associate_takes_nearest_of_the_longer_within_tolerance():
    a = MS * np.array([0, 100, 200, 300], dtype=np.int64)
    b = MS * np.array([4, 96, 150, 251, 260, 304, 1000], dtype=np.int64)
    idx_a, idx_b = metrics.associate_stamps(a, b, max_diff_ns=5 * MS)
    # a is shorter: 0->4, 100->96, 200 has nothing within 5 ms, 300->304.
    assert idx_a.tolist() == [0, 1, 3]
    assert idx_b.tolist() == [0, 1, 5]


def test_associate_iterates_the_shorter_and_allows_repeats():
    a = MS * np.array([10, 11, 12], dtype=np.int64)
    b = MS * np.array([11, 500], dtype=np.int64)
    idx_a, idx_b = metrics.associate_stamps(a, b, max_diff_ns=MS)
    # b is shorter: 11 -> a[1]; 500 has no match. From a's side 10 and 12 would both pick 11.
    assert (idx_a.tolist(), idx_b.tolist()) == ([1], [0])
    repeats_a, repeats_b = metrics.associate_stamps(a, MS * np.array([11, 11, 11, 11]), 2 * MS)
    assert repeats_a.tolist() == [0, 1, 2] and repeats_b.tolist() == [0, 0, 0]


def test_associate_breaks_ties_toward_the_earlier_and_handles_unsorted():
    short = MS * np.array([15], dtype=np.int64)
    pool = MS * np.array([20, 10, 30, 40], dtype=np.int64)
    idx_s, idx_p = metrics.associate_stamps(short, pool, max_diff_ns=5 * MS)
    assert (idx_s.tolist(), idx_p.tolist()) == ([0], [1])


def test_associate_tolerance_boundary_is_inclusive():
    stamps = np.array([0, 40 * MS, 80 * MS], dtype=np.int64)
    query = np.array([10 * MS, 50 * MS + 1])
    idx_q, idx_s = metrics.associate_stamps(query, stamps)
    assert (idx_q.tolist(), idx_s.tolist()) == ([0], [0])


def _evo_style_association(stamps_1_s, stamps_2_s, max_diff_s):
    """evo's rule written out: loop over the shorter, float argmin over the longer."""
    second_longer = len(stamps_2_s) > len(stamps_1_s)
    short, long_ = (stamps_1_s, stamps_2_s) if second_longer else (stamps_2_s, stamps_1_s)
    pairs_short, pairs_long = [], []
    for k, stamp in enumerate(short):
        diffs = np.abs(np.asarray(long_) - stamp)
        best = int(np.argmin(diffs))
        if diffs[best] <= max_diff_s:
            pairs_short.append(k)
            pairs_long.append(best)
    return (pairs_short, pairs_long) if second_longer else (pairs_long, pairs_short)


def _as_evo_reads(stamps_ns):
    """Stamps as evo holds them: float() of their seconds text."""
    return [float(tio.ns_to_seconds_text(int(v))) for v in stamps_ns]


@pytest.mark.parametrize("seed", range(4))
def test_associate_equals_evo_rule_on_tie_heavy_stamps(seed):
    # Whole-millisecond stamps at 36 ms and 300 ms rates put many queries exactly midway
    # between two candidates, where only float rounding decides (as in evo).
    rng = np.random.default_rng(seed)
    base = int(rng.integers(0, 2_000)) * 1_000 * MS
    long_ns = base + 36 * MS * np.arange(400, dtype=np.int64)
    random_ns = base + MS * rng.choice(14_000, 40, replace=False).astype(np.int64)
    midway_ns = long_ns[rng.choice(399, 40, replace=False)] + 18 * MS
    short_ns = np.unique(np.concatenate([random_ns, midway_ns]))
    expected = _evo_style_association(_as_evo_reads(short_ns), _as_evo_reads(long_ns), 0.018)
    ours = metrics.associate_stamps(short_ns, long_ns, max_diff_ns=18 * MS)
    assert (ours[0].tolist(), ours[1].tolist()) == expected
    # Float rounding sends some exact ties to the later stamp: the rule is really exercised.
    picked_later = long_ns[ours[1]] > short_ns[ours[0]]
    midway = np.isin(short_ns[ours[0]], midway_ns)
    assert np.any(picked_later & midway) and np.any(~picked_later & midway)


# --------------------------------------------------------------------------- RPE pairs
def test_rpe_pairs_by_frames_and_metres():
    line = np.column_stack([np.arange(11.0), np.zeros(11), np.zeros(11)])
    i, j = metrics.rpe_pair_indices(line, 3, "frames")
    assert (i.tolist(), j.tolist()) == ([0, 3, 6], [3, 6, 9])
    i, j = metrics.rpe_pair_indices(line, 2.5, "m")
    assert (i.tolist(), j.tolist()) == ([0, 3, 6], [3, 6, 9])
    i, j = metrics.rpe_pair_indices(line, 2.5, "m", legacy_path_pairs=True)
    assert (i.tolist(), j.tolist()) == ([3, 6], [6, 9])
    with pytest.raises(ValueError):
        metrics.rpe_pair_indices(line, 0.0, "m")
    with pytest.raises(ValueError):
        metrics.rpe_pair_indices(line, 1.5, "frames")


def test_rpe_by_metres_restarts_the_path_on_each_pair():
    # Steps 1, 2, 2, 1, 3: with delta 3 the path since the previous pick reaches 3 at
    # pose 2 (1+2) and at pose 4 (2+1), then 3 at pose 5.
    xs = np.cumsum([0.0, 1.0, 2.0, 2.0, 1.0, 3.0])
    pos = np.column_stack([xs, np.zeros(6), np.zeros(6)])
    i, j = metrics.rpe_pair_indices(pos, 3.0, "m")
    assert (i.tolist(), j.tolist()) == ([0, 2, 4], [2, 4, 5])


# --------------------------------------------------------------------------- planar helpers
def _stamps(n: int, period_ns: int = 100_000_000) -> np.ndarray:
    return 1_700_000_000_000_000_000 + period_ns * np.arange(n, dtype=np.int64)


def _wavy_path(n: int) -> np.ndarray:
    t = np.linspace(0.0, 6.0, n)
    return np.column_stack([3.0 * np.cos(t) + t, 2.0 * np.sin(2 * t), se2.wrap_angle(1.3 * t)])


def test_ate_se2_is_zero_after_a_rigid_motion_and_known_without_alignment():
    stamps = _stamps(40)
    gt = _wavy_path(40)
    moved = se2.compose(np.array([3.0, 4.0, 0.0]), gt)
    aligned = metrics.ate_se2(stamps, moved, stamps, gt)
    assert aligned["rmse"] < 1e-12 and aligned["rot_deg_max"] < 1e-9
    raw = metrics.ate_se2(stamps, moved, stamps, gt, align="none")
    # A pure (3, 4) shift: every translation error is 5 m, headings are untouched.
    assert raw["min"] == pytest.approx(5.0) and raw["max"] == pytest.approx(5.0)
    assert raw["rot_deg_max"] == pytest.approx(0.0, abs=1e-9)
    rotated = se2.compose(np.array([1.0, -2.0, 0.7]), gt)
    assert metrics.ate_se2(stamps, rotated, stamps, gt)["rmse"] < 1e-12


def test_ate_sim2_removes_a_scale():
    stamps = _stamps(30)
    gt = _wavy_path(30)
    scaled = gt.copy()
    scaled[:, :2] *= 2.0
    assert metrics.ate_se2(stamps, scaled, stamps, gt)["rmse"] > 0.5
    assert metrics.ate_se2(stamps, scaled, stamps, gt, align="sim2")["rmse"] < 1e-12


def test_ate_se2_with_no_match_reports_nan_and_logs(caplog):
    with caplog.at_level(logging.WARNING):
        report = metrics.ate_se2(_stamps(5), _wavy_path(5), _stamps(5) + 10**9 * 60, _wavy_path(5))
    assert report["n"] == 0.0 and np.isnan(report["rmse"])
    assert "ATE needs 2" in caplog.text


def test_rpe_se2_of_a_scaled_odometry():
    # Ground truth steps 1 m along x; the estimate steps 1.1 m: each 1-frame RPE is 0.1 m,
    # each pair 2 steps (2.2 m of estimate path) apart is 0.2 m.
    n = 21
    stamps = _stamps(n)
    gt = np.column_stack([np.arange(n, dtype=float), np.zeros(n), np.zeros(n)])
    est = gt * np.array([1.1, 1.0, 1.0])
    one = metrics.rpe_se2(stamps, est, stamps, gt, delta=1)
    assert one["n"] == n - 1
    assert one["min"] == pytest.approx(0.1) and one["max"] == pytest.approx(0.1)
    assert one["rot_deg_max"] == 0.0
    by_metres = metrics.rpe_se2(stamps, est, stamps, gt, delta=2.15, unit="m")
    assert by_metres["rmse"] == pytest.approx(0.2)
    assert by_metres["n"] == 10


def test_rpe_se2_heading_error_in_degrees():
    # A constant extra turn of 0.01 rad a step, standing still: RPE rotation is 0.01 rad.
    n = 10
    stamps = _stamps(n)
    gt = np.zeros((n, 3))
    est = np.column_stack([np.zeros(n), np.zeros(n), 0.01 * np.arange(n)])
    report = metrics.rpe_se2(stamps, est, stamps, gt)
    assert report["rot_deg_rmse"] == pytest.approx(np.rad2deg(0.01))
    assert report["max"] == 0.0


def test_error_stats_definitions():
    stats = metrics.error_stats([3.0, 4.0])
    assert stats == {
        "rmse": pytest.approx(np.sqrt(12.5)),
        "mean": 3.5,
        "median": 3.5,
        "std": 0.5,
        "min": 3.0,
        "max": 4.0,
        "sse": 25.0,
    }


# --------------------------------------------------------------------------- TUM / KITTI
def test_seconds_text_to_ns_is_exact():
    assert tio.seconds_text_to_ns("1305031102.160407") == 1_305_031_102_160_407_000
    assert tio.seconds_text_to_ns("-0.5") == -500_000_000
    assert tio.seconds_text_to_ns("1.5e3") == 1_500_000_000_000
    assert tio.ns_to_seconds_text(1_700_000_000_000_000_001) == "1700000000.000000001"
    with pytest.raises(ValueError):
        tio.seconds_text_to_ns("nan")


def test_tum_round_trip(tmp_path):
    stamps = _stamps(25) + 7
    poses = _wavy_path(25)
    path = tmp_path / "trajectory.tum"
    tio.write_tum(path, stamps, poses)
    stamps_back, poses_back = tio.read_tum_xyt(path)
    assert stamps_back.tolist() == stamps.tolist()
    np.testing.assert_allclose(poses_back[:, :2], poses[:, :2], rtol=0, atol=0)
    np.testing.assert_allclose(se2.wrap_angle(poses_back[:, 2] - poses[:, 2]), 0, atol=1e-14)
    full = tio.read_tum(path)
    assert np.all(full.positions_xyz[:, 2] == 0.0)
    np.testing.assert_allclose(np.linalg.norm(full.quats_xyzw, axis=1), 1.0, atol=1e-15)


def test_tum_reader_drops_bad_lines_and_reads_commas(tmp_path, caplog):
    path = tmp_path / "mixed.txt"
    path.write_text(
        "# header\n"
        "1.0 1 2 3 0 0 0 1\n"
        "2.0,4,5,6,0,0,0,1\n"
        "3.0 1 2\n"
        "4.0 1 2 3 0 0 0 nan\n"
        "x 1 2 3 0 0 0 1\n"
        "5.0 1 2 3 0 0 0 0\n"
        "\n"
    )
    with caplog.at_level(logging.WARNING):
        traj = tio.read_tum(path)
    assert traj.stamps_ns.tolist() == [1_000_000_000, 2_000_000_000]
    np.testing.assert_array_equal(traj.positions_xyz, [[1, 2, 3], [4, 5, 6]])
    assert caplog.text.count("dropped line") == 3
    assert "zero quaternion" in caplog.text


def test_tum_reader_reads_evo_groundtruth():
    traj = tio.read_tum(EVO_DIR / "freiburg1_xyz-groundtruth.txt")
    # 3 comment lines, then 3000 poses; first: 1305031098.6659 1.3563 0.6305 1.6380 ...
    assert traj.stamps_ns.size == 3000
    assert traj.stamps_ns[0] == 1_305_031_098_665_900_000
    np.testing.assert_array_equal(traj.positions_xyz[0], [1.3563, 0.6305, 1.6380])


def test_kitti_reader():
    poses = tio.read_kitti(EVO_DIR / "KITTI_00_gt.txt.gz")
    assert poses.positions_xyz.shape == (4541, 3)
    # Second line: ... -4.690294e-02 | ... -2.839928e-02 | ... 8.586941e-01
    np.testing.assert_array_equal(
        poses.positions_xyz[1], [-4.690294e-02, -2.839928e-02, 8.586941e-01]
    )
    np.testing.assert_array_equal(
        poses.rotations[1, 0], [9.999978e-01, 5.272628e-04, -2.066935e-03]
    )


# --------------------------------------------------------------------------- relations
@pytest.fixture(scope="module")
def aces() -> tio.Relations:
    return tio.read_relations(CARMEN_DIR / "aces.relations")


def _truth_at_relation_stamps(relations: tio.Relations, seed: int = 3):
    """Random planar poses at every stamp the relations mention."""
    stamps = np.unique(np.concatenate([relations.stamps1_ns, relations.stamps2_ns]))
    rng = np.random.default_rng(seed)
    steps = np.column_stack([rng.uniform(0, 0.5, stamps.size), rng.normal(0, 0.05, stamps.size)])
    poses = np.zeros((stamps.size, 3))
    poses[:, 2] = se2.wrap_angle(np.cumsum(rng.normal(0, 0.2, stamps.size)))
    poses[:, :2] = np.cumsum(steps, axis=0)
    return stamps, poses


def _pose_of(stamps, poses, query):
    return poses[np.searchsorted(stamps, query)]


def test_relations_parser_on_aces(aces):
    assert aces.stamps1_ns.size == 1279
    assert aces.stamps1_ns[0] == 90_239_599_000 and aces.stamps2_ns[0] == 90_719_599_000
    np.testing.assert_array_equal(aces.rel_xyt[0], [0.422330, -0.000750, 0.017260])
    # Last line: 305.610000 1374.009999 1.017670 -0.103740 0 0 0 -1.222240
    assert aces.stamps2_ns[-1] == 1_374_009_999_000
    np.testing.assert_array_equal(aces.rel_xyt[-1], [1.017670, -0.103740, -1.222240])
    assert np.all(aces.rel_xyz[:, 2] == 0) and np.all(aces.rel_rpy[:, :2] == 0)


def _consistent_relations(relations: tio.Relations, stamps, truth) -> np.ndarray:
    x1 = _pose_of(stamps, truth, relations.stamps1_ns)
    x2 = _pose_of(stamps, truth, relations.stamps2_ns)
    return se2.between(x1, x2)


def test_relations_error_is_zero_for_a_consistent_estimate_in_any_frame(aces):
    stamps, truth = _truth_at_relation_stamps(aces)
    rel = _consistent_relations(aces, stamps, truth)
    report = metrics.relations_error(stamps, truth, aces.stamps1_ns, aces.stamps2_ns, rel)
    assert report["n"] == 1279 and report["n_skipped"] == 0
    assert report["trans_mean"] < 1e-12 and report["rot_rad_mean"] < 1e-12
    # The error compares relative poses only: a rigid motion of the estimate changes nothing.
    moved = se2.compose(np.array([10.0, -5.0, 2.0]), truth)
    report = metrics.relations_error(stamps, moved, aces.stamps1_ns, aces.stamps2_ns, rel)
    assert report["trans_max"] < 1e-9 and report["rot_deg_max"] < 1e-9


def test_relations_error_of_known_perturbations(aces):
    stamps, truth = _truth_at_relation_stamps(aces)
    rel = _consistent_relations(aces, stamps, truth)
    rng = np.random.default_rng(4)
    offset = np.column_stack([rng.normal(0, 0.1, rel.shape[0]), rng.normal(0, 0.1, rel.shape[0])])
    offset = np.column_stack([offset, rng.uniform(-0.3, 0.3, rel.shape[0])])
    # With rel' = rel * d the error is d^-1: translation |d_xy|, rotation |d_theta|.
    perturbed = se2.compose(rel, offset)
    report = metrics.relations_error(stamps, truth, aces.stamps1_ns, aces.stamps2_ns, perturbed)
    trans = np.hypot(offset[:, 0], offset[:, 1])
    rot = np.abs(offset[:, 2])
    assert report["trans_mean"] == pytest.approx(np.mean(trans), rel=1e-9)
    assert report["trans_std"] == pytest.approx(np.std(trans), rel=1e-9)
    assert report["trans_sq_mean"] == pytest.approx(np.mean(trans**2), rel=1e-9)
    assert report["trans_sq_std"] == pytest.approx(np.std(trans**2), rel=1e-9)
    assert report["rot_rad_mean"] == pytest.approx(np.mean(rot), rel=1e-9)
    assert report["rot_rad_sq_std"] == pytest.approx(np.std(rot**2), rel=1e-9)
    assert report["rot_deg_mean"] == pytest.approx(np.rad2deg(np.mean(rot)), rel=1e-9)
    assert report["rot_deg_sq_mean"] == pytest.approx(np.mean(np.rad2deg(rot) ** 2), rel=1e-9)


def _v2t(p):
    c, s = np.cos(p[2]), np.sin(p[2])
    return np.array([[c, -s, p[0]], [s, c, p[1]], [0.0, 0.0, 1.0]])


def test_relations_errors_with_the_file_values_match_a_matrix_computation(aces):
    stamps, truth = _truth_at_relation_stamps(aces)
    trans, rot, valid = metrics.relations_errors(
        stamps, truth, aces.stamps1_ns, aces.stamps2_ns, aces.rel_xyt
    )
    assert np.all(valid)
    for k in range(0, 1279, 97):
        x1 = _pose_of(stamps, truth, aces.stamps1_ns[k])
        x2 = _pose_of(stamps, truth, aces.stamps2_ns[k])
        err = np.linalg.inv(_v2t(aces.rel_xyt[k])) @ np.linalg.inv(_v2t(x1)) @ _v2t(x2)
        assert trans[k] == pytest.approx(np.hypot(err[0, 2], err[1, 2]), rel=1e-9)
        assert rot[k] == pytest.approx(abs(np.arctan2(err[1, 0], err[0, 0])), abs=1e-12)


def test_relations_interpolate_between_estimate_stamps(aces):
    # Motion linear in time is reproduced exactly by interpolation, so the relations taken
    # from it have zero error although no estimate stamp equals a relation stamp.
    t0 = int(aces.stamps1_ns.min()) - 10**9
    t1 = int(max(aces.stamps1_ns.max(), aces.stamps2_ns.max())) + 10**9

    def motion(stamps_ns):
        t = (np.asarray(stamps_ns) - t0) / 1e9
        return np.column_stack([0.3 * t, -0.1 * t, se2.wrap_angle(1e-3 * t)])

    est_stamps = np.arange(t0, t1, 333_333_337, dtype=np.int64)
    assert not np.isin(aces.stamps1_ns, est_stamps).any()
    rel = se2.between(motion(aces.stamps1_ns), motion(aces.stamps2_ns))
    est = motion(est_stamps)
    report = metrics.relations_error(est_stamps, est, aces.stamps1_ns, aces.stamps2_ns, rel)
    assert report["n"] == 1279
    assert report["trans_max"] < 1e-9 and report["rot_deg_max"] < 1e-9
    # The nearest lookup with a 10 ms tolerance finds almost none of these stamps.
    nearest = metrics.relations_error(
        est_stamps, est, aces.stamps1_ns, aces.stamps2_ns, rel, lookup="nearest"
    )
    assert nearest["n"] + nearest["n_skipped"] == 1279
    assert nearest["n_skipped"] > 1000


def test_relations_outside_the_estimate_are_skipped(aces, caplog):
    stamps, truth = _truth_at_relation_stamps(aces)
    rel = _consistent_relations(aces, stamps, truth)
    keep = stamps <= np.median(stamps)
    with caplog.at_level(logging.WARNING):
        report = metrics.relations_error(
            stamps[keep], truth[keep], aces.stamps1_ns, aces.stamps2_ns, rel
        )
    inside = (aces.stamps1_ns <= stamps[keep][-1]) & (aces.stamps2_ns <= stamps[keep][-1])
    assert report["n"] == np.count_nonzero(inside)
    assert report["n_skipped"] == 1279 - np.count_nonzero(inside)
    assert report["trans_max"] < 1e-12
    assert "not covered" in caplog.text
    empty = metrics.relations_error(stamps[:0], truth[:0], aces.stamps1_ns, aces.stamps2_ns, rel)
    assert empty["n"] == 0.0 and np.isnan(empty["trans_mean"]) and empty["n_skipped"] == 1279


def test_poses_at_stamps_exact_interpolated_and_outside():
    stamps = np.array([0, 10, 20], dtype=np.int64)
    poses = np.array([[0.0, 0.0, 3.0], [1.0, 2.0, -3.0], [3.0, 2.0, 0.0]])
    out, valid = metrics.poses_at_stamps(stamps, poses, np.array([10, 5, 15, -1, 21]))
    assert valid.tolist() == [True, True, True, False, False]
    np.testing.assert_allclose(out[0], poses[1])
    np.testing.assert_allclose(out[2], [2.0, 2.0, -1.5])
    # Across the +-pi seam the heading goes the short way: 3 -> -3 passes through pi.
    assert abs(out[1, 2]) == pytest.approx(np.pi)
    np.testing.assert_allclose(out[1, :2], [0.5, 1.0])

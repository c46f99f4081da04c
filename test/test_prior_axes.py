"""Absolute priors as users send them: per-axis unknowns, and the first-pose prior as a gauge.

The map is GPS-aligned: the robot starts far from its origin and rotated, the
odometry frame starts at zero. Position fixes come with yaw variance 0 (not
measured). They must pull the map frame onto the fixes, not fight the prior on
the first keyframe, and their unknown yaw must not replace their x/y sigmas.
"""

import math

import numpy as np
import pytest
import se2_lie

from posegraph_ros.backend import Backend, prior_axes
from posegraph_ros.backend.config import Config
from posegraph_ros.core import se2
from posegraph_ros.core.graph import FactorKind
from posegraph_ros.core.solver import Solver, SolverOptions

T0 = 1_700_000_000_000_000_000
HZ = 10
START_MAP = np.array([512.0, -287.0, 0.7])  # first pose in the GPS-aligned map frame
GPS_SIGMA = 0.5  # m
GPS_EVERY = 50  # odometry messages (5 s)


def stamp(k: int) -> int:
    return T0 + k * (10**9 // HZ)


def truth_and_odometry(n: int, seed: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) true map poses and (n, 3) odom poses (starting at 0, with yaw drift)."""
    rng = np.random.default_rng(seed)
    truth = np.zeros((n, 3))
    odom = np.zeros((n, 3))
    truth[0] = START_MAP
    for k in range(1, n):
        turn = 0.03 * math.sin(k / 150.0)
        step = np.array([0.05, 0.0, turn])
        truth[k] = se2.compose(truth[k - 1], step)
        noisy = step + np.array([0.0005, 0.0, 0.0001]) + rng.normal(0, [0.001, 0.0005, 0.0005])
        odom[k] = se2.compose(odom[k - 1], noisy)
    return truth, odom


def gps_fixes(truth: np.ndarray, seed: int = 4) -> list[tuple[int, np.ndarray]]:
    rng = np.random.default_rng(seed)
    out = []
    for k in range(GPS_EVERY, len(truth), GPS_EVERY):
        xy = truth[k, :2] + rng.normal(0.0, GPS_SIGMA, 2)
        out.append((k, np.array([xy[0], xy[1], 0.0])))  # the yaw field carries nothing
    return out


GPS_COV_YAW_UNKNOWN = np.diag([GPS_SIGMA**2, GPS_SIGMA**2, 0.0])


def run(cov, n: int = 3000, **overrides) -> tuple[Backend, np.ndarray]:
    truth, odom = truth_and_odometry(n)
    b = Backend(Config.from_dict(overrides))
    fixes = dict(gps_fixes(truth))
    for k in range(n):
        assert b.add_odometry(stamp(k), odom[k]).accepted
        if k in fixes:
            status = b.add_pose_prior(stamp(k), fixes[k], cov)
            assert status.accepted, status.reason
    b.optimize()
    return b, truth


def estimate_at_truth_stamps(b: Backend, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    g = b.graph_snapshot()
    k = ((g.stamps_ns - T0) // (10**9 // HZ)).astype(int)
    return g.poses_xyt, truth[k]


@pytest.fixture(scope="module")
def gps_run():
    return run(GPS_COV_YAW_UNKNOWN)


def test_yaw_unknown_prior_keeps_its_xy_sigmas_and_leaves_yaw_free():
    b = Backend(Config())
    b.add_odometry(stamp(0), np.zeros(3))
    assert b.add_pose_prior(stamp(0), np.array([3.0, 4.0, 1.0]), GPS_COV_YAW_UNKNOWN).accepted
    g = b.graph_snapshot()
    info = g.factor_info[-1]
    assert g.factor_kind[-1] == FactorKind.PRIOR
    # x/y information is the fix's own (rotated into the prior's frame: isotropic, unchanged).
    np.testing.assert_allclose(info[:2, :2], np.eye(2) / GPS_SIGMA**2, atol=1e-12)
    assert np.all(info[2, :] == 0.0) and np.all(info[:, 2] == 0.0)
    assert b.diagnostics()["adjusted"]["pose_prior"][prior_axes.AXES_UNKNOWN] == 1


@pytest.mark.parametrize("unknown", [0.0, -1.0, 99999.0, 1e9])
def test_heading_only_prior_from_unknown_xy_variances(unknown):
    b = Backend(Config())
    b.add_odometry(stamp(0), np.zeros(3))
    cov = np.diag([unknown, unknown, 0.01])
    assert b.add_pose_prior(stamp(0), np.array([0.0, 0.0, 0.3]), cov).accepted
    info = b.graph_snapshot().factor_info[-1]
    np.testing.assert_allclose(info, np.diag([0.0, 0.0, 100.0]), atol=1e-12)
    # No position: the first-pose prior still holds the gauge.
    first = b.graph_snapshot().factor_info[0]
    assert first[0, 0] > 1e5


def test_all_axes_unknown_uses_the_configured_default():
    b = Backend(Config.from_dict({"prior_sigma_xy_m": 2.0, "prior_sigma_yaw_rad": 0.5}))
    b.add_odometry(stamp(0), np.zeros(3))
    assert b.add_pose_prior(stamp(0), np.zeros(3), np.diag([0.0, 1e7, -1.0])).accepted
    np.testing.assert_allclose(
        b.graph_snapshot().factor_info[-1], np.diag([0.25, 0.25, 4.0]), rtol=1e-12
    )


def test_gps_priors_far_from_origin_align_the_map(gps_run):
    b, truth = gps_run
    est, ref = estimate_at_truth_stamps(b, truth)
    err_xy = np.hypot(*(est[:, :2] - ref[:, :2]).T)
    err_yaw = np.abs(se2.wrap_angle(est[:, 2] - ref[:, 2]))
    # 59 fixes at 0.5 m: the aligned trajectory is well inside the fix noise.
    assert np.sqrt(np.mean(err_xy**2)) < 0.3
    assert np.degrees(err_yaw.mean()) < 1.0
    # The first keyframe lands on the GPS-aligned start, not at the odometry origin.
    first = b.graph_snapshot().poses_xyt[0]
    assert np.hypot(*(first[:2] - START_MAP[:2])) < 0.5
    assert abs(se2.wrap_angle(first[2] - START_MAP[2])) < math.radians(1.0)


def test_first_pose_prior_does_not_bias_the_gps_solution(gps_run):
    b, _ = gps_run
    g = b.graph_snapshot()
    assert g.factor_kind[0] == FactorKind.PRIOR
    np.testing.assert_array_equal(g.factor_info[0], prior_axes.released_gauge_information())
    # Reference: the same graph without any first-pose prior (the fixes hold all 3 dof).
    ref = g.copy()
    ref.set_factor(0, info=np.zeros((3, 3)))
    result = Solver(SolverOptions(max_iterations=100, rel_chi2_tol=1e-14)).solve(ref)
    assert result.success
    diff = result.poses_xyt - g.poses_xyt
    assert np.abs(diff[:, :2]).max() < 1e-3
    # The yaw-only gauge (sigma pi) pulls the heading by ~2e-4 rad at the start here.
    assert np.abs(se2.wrap_angle(diff[:, 2])).max() < 1e-3


def test_strong_first_pose_prior_would_have_fought_the_fixes():
    """What happens without the release: the 1 mm prior pins map = odom at the start."""
    b, truth = run(GPS_COV_YAW_UNKNOWN)
    g = b.graph_snapshot().copy()
    pinned = g.copy()
    pinned.set_factor(0, info=np.diag([1e6, 1e6, 1e6]))  # first_pose_prior_sigma_* = 1 mm
    result = Solver(SolverOptions(max_iterations=100)).solve(pinned)
    est, ref = result.poses_xyt, truth[((g.stamps_ns - T0) // (10**9 // HZ)).astype(int)]
    assert np.sqrt(np.mean(np.sum((est[:, :2] - ref[:, :2]) ** 2, axis=1))) > 5.0


def test_rank_deficient_prior_survives_save_load_and_gives_a_marginal(gps_run, tmp_path):
    b, _ = gps_run
    path = tmp_path / "gps.g2o"
    b.save(path)
    loaded = Backend.from_file(path, Config())
    np.testing.assert_array_equal(
        loaded.graph_snapshot().factor_info, b.graph_snapshot().factor_info
    )
    _, _, cov = b.latest_pose()
    assert np.all(np.isfinite(cov)) and np.linalg.eigvalsh(cov).min() > 0.0


def test_geodesic_interpolation_is_the_arc():
    # Half way along a quarter circle of radius 1 (used for stamps older than the buffer).
    a = np.zeros(3)
    b = se2_lie.expmap(np.array([[math.pi / 2, 0.0, math.pi / 2]]))[0]
    mid = se2_lie.geodesic_interpolate(a, b, np.array([0.5]))[0]
    np.testing.assert_allclose(
        mid, [math.sin(math.pi / 4), 1 - math.cos(math.pi / 4), math.pi / 4], atol=1e-12
    )


def test_yaw_unknown_prior_message_keeps_its_position():
    """The message path (msg_adapters reader -> ingest) passes the raw block on."""
    from rosbags.typesys import Stores, get_typestore

    import msg_adapters as ma
    from posegraph_ros.driver import ingest

    cls = get_typestore(Stores.ROS2_JAZZY).types["geometry_msgs/msg/PoseWithCovarianceStamped"]
    b = Backend(Config())
    b.add_odometry(stamp(0), np.zeros(3))
    msg = ma.build_pose_with_covariance(
        cls, stamp(0), "map", np.array([3.0, 4.0, 0.0]), GPS_COV_YAW_UNKNOWN
    )
    assert ingest.add_pose_prior_msg(b, msg).accepted
    info = b.graph_snapshot().factor_info[-1]
    np.testing.assert_allclose(info, np.diag([4.0, 4.0, 0.0]), atol=1e-12)


def _navsatfix(stamp_ns: int, lat_deg: float, lon_deg: float):
    """A sensor_msgs/NavSatFix with a fix and a 0.5 m diagonal covariance."""
    from sensor_msgs.msg import NavSatFix

    msg = NavSatFix()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 10**9)
    msg.header.frame_id = "gps"
    msg.status.status = NavSatFix().status.STATUS_FIX
    msg.latitude, msg.longitude, msg.altitude = lat_deg, lon_deg, 400.0
    msg.position_covariance = [0.25, 0.0, 0.0, 0.0, 0.25, 0.0, 0.0, 0.0, 1.0]
    msg.position_covariance_type = NavSatFix.COVARIANCE_TYPE_DIAGONAL_KNOWN
    return msg


def test_priors_with_free_axes_warn_once_per_cause_and_count_each(caplog):
    """Every GPS fix is position-only: one warning saying so (and what to change), not one per fix.

    Unthrottled (log_throttle_sec 0), so a warning per prior would show here; another
    set of free axes (heading-only priors) is another cause with its own advice.
    """
    import logging

    from posegraph_ros.driver.gnss_input import GnssInput

    pytest.importorskip("sensor_msgs.msg", reason="the NavSatFix message needs ROS wheels")
    cfg = Config.from_dict({"log_throttle_sec": 0.0, "gps_datum": [47.0, 8.0, 400.0]})
    b = Backend(cfg)
    gps = GnssInput(cfg, logging.getLogger("posegraph_ros.driver.gnss_input"))
    for k in range(30):
        assert b.add_odometry(stamp(k), np.array([0.1 * k, 0.0, 0.0])).accepted
    metres_per_deg_lon = 111_320.0 * math.cos(math.radians(47.0))
    with caplog.at_level(logging.WARNING):
        for k in range(0, 30, 3):  # ten fixes along the odometry (x = east)
            status = gps.add_msg(b, _navsatfix(stamp(k), 47.0, 8.0 + 0.1 * k / metres_per_deg_lon))
            assert status.accepted, status.reason
        for k in (1, 4):  # the same cause from a pose-prior source
            prior = np.array([0.1 * k, 0.0, 0.0])
            assert b.add_pose_prior(stamp(k), prior, GPS_COV_YAW_UNKNOWN).accepted
        for k in (7, 10, 13):  # heading-only priors: another cause
            cov = np.diag([0.0, 99999.0, 0.01])
            assert b.add_pose_prior(stamp(k), np.zeros(3), cov).accepted
    warned = [r.getMessage() for r in caplog.records if "unconstrained" in r.getMessage()]
    assert len(warned) == 2, warned
    position_only, heading_only = warned
    assert position_only.startswith(
        f"pose_prior at {stamp(0)}: covariance leaves yaw unconstrained"
    )
    assert "x, y kept; expected for GPS fixes" in position_only
    assert "publish the yaw variance (0 < variance < 1e4)" in position_only
    assert heading_only.startswith(
        f"pose_prior at {stamp(7)}: covariance leaves x, y unconstrained"
    )
    assert "yaw kept; publish the x, y variances" in heading_only
    assert "GPS" not in heading_only
    # Each prior is still counted (the diagnostics and the report carry the counter).
    assert b.diagnostics()["adjusted"]["pose_prior"][prior_axes.AXES_UNKNOWN] == 10 + 2 + 3

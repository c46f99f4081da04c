"""NavSatFix input through posegraph-replay: a GPS-aligned map, the lever arm, bad fixes counted.

The bag (``gnss_bag``): 240 poses of a Manhattan walk, 1 m steps at 2 Hz,
starting at (40, -25) m heading 0.8 rad in the ENU frame of the datum;
odometry from the walk's start with 3 cm / 0.04 rad noise per step; a fix every
second pose at the antenna 0.8 m ahead, 0.3 m left of the base, with 0.4 m
noise; fix 10 has status -1, fix 20 a NaN latitude.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest
import yaml
from gnss_bag import DATUM, GnssBag, write_gnss_bag

from posegraph_ros.backend import gnss
from posegraph_ros.core import se2
from posegraph_ros.offline import metrics, replay, trajectory_io

FIX_SIGMA_M = 0.4  # the bag's fix noise per axis


@pytest.fixture(scope="module")
def gnss_bag(tmp_path_factory) -> GnssBag:
    return write_gnss_bag(tmp_path_factory.mktemp("gnss") / "bag")


def _replay(bag: GnssBag, out: Path, params: dict) -> tuple[dict, np.ndarray, np.ndarray]:
    """Replay with ``params``; the report, the keyframe poses and their true ENU poses."""
    path = out.parent / f"{out.name}.yaml"
    path.write_text(yaml.safe_dump({"/**": {"ros__parameters": params}}))
    args = [str(bag.path), "--out", str(out), "--progress", "off", "--no-plot"]
    assert replay.main([*args, "--no-output-bag", "--params", str(path)]) == 0
    stamps, xyt = trajectory_io.read_tum_xyt(out / "trajectory.tum")
    truth = bag.truth_enu_xyt[np.searchsorted(bag.stamps_ns, stamps)]
    assert np.array_equal(bag.stamps_ns[np.searchsorted(bag.stamps_ns, stamps)], stamps)
    return json.loads((out / "report.json").read_text()), xyt, truth


def _rmse(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((a[:, :2] - b[:, :2]) ** 2, axis=1))))


def _aligned_rmse(xyt: np.ndarray, truth: np.ndarray) -> float:
    rot, t, _ = metrics.umeyama_alignment(xyt[:, :2], truth[:, :2])
    return _rmse(xyt[:, :2] @ rot.T + t, truth)


GPS = {"gps_topic": "/gps/fix", "gps_datum": list(DATUM), "gps_lever_arm_xy": [0.8, 0.3]}


def test_fixes_put_the_map_in_enu_and_beat_odometry(gnss_bag, tmp_path):
    _, odom_xyt, truth = _replay(gnss_bag, tmp_path / "odom", {})
    report, xyt, truth_g = _replay(gnss_bag, tmp_path / "gps", GPS)
    # Without fixes the map is the odometry frame: tens of metres off the ENU truth.
    assert _rmse(odom_xyt, truth) > 30.0
    # With them the keyframes sit in ENU about the datum, better than one fix's sigma
    # (118 fixes of 0.4 m per axis, 0.57 m in the plane), without any alignment.
    assert _rmse(xyt, truth_g) < FIX_SIGMA_M
    # And better than the best rigid alignment of the drifting odometry.
    assert _rmse(xyt, truth_g) < 0.5 * _aligned_rmse(odom_xyt, truth)
    heading_err = np.abs(se2.wrap_angle(xyt[:, 2] - truth_g[:, 2]))
    assert np.degrees(heading_err.mean()) < 6.0
    assert report["graph"]["prior_factors"] >= 118


def test_lever_arm_is_applied(gnss_bag, tmp_path):
    """Ignoring the 0.85 m lever arm leaves the base biased by it along the heading."""
    _, with_lever, truth = _replay(gnss_bag, tmp_path / "lever", GPS)
    _, without, truth_n = _replay(
        gnss_bag, tmp_path / "nolever", {**GPS, "gps_lever_arm_xy": [0.0, 0.0]}
    )
    assert _rmse(with_lever, truth) < 0.8 * _rmse(without, truth_n)


def test_first_fix_datum_puts_the_origin_at_the_first_fix(gnss_bag, tmp_path):
    report, xyt, truth = _replay(
        gnss_bag, tmp_path / "first", {"gps_topic": "/gps/fix", "gps_lever_arm_xy": [0.8, 0.3]}
    )
    lat, lon, alt = report["inputs"]["gps_fix"]["datum"]
    assert lat != pytest.approx(DATUM[0], abs=1e-6)  # not the configured datum: the first fix
    # The first fix's ENU position about the bag's datum is the shift between the two maps.
    shift = gnss.geodetic_to_enu([lat], [lon], [alt], gnss.make_datum(*DATUM))[0, :2]
    assert np.hypot(*(shift - truth[0, :2])) < 3 * FIX_SIGMA_M + 0.9  # noise + lever arm
    shifted = xyt.copy()
    shifted[:, :2] += shift
    assert _rmse(shifted, truth) < FIX_SIGMA_M


def test_bad_fixes_are_dropped_with_a_reason_count(gnss_bag, tmp_path, caplog, capsys):
    caplog.set_level(logging.WARNING)
    report, _, _ = _replay(gnss_bag, tmp_path / "bad", GPS)
    assert (
        "gps fixes: 120 seen, 118 passed as x/y priors (pose_prior accepted 118), "
        "2 dropped (no_fix 1, nonfinite_fix 1)"
    ) in capsys.readouterr().out
    fixes = report["inputs"]["gps_fix"]
    assert fixes["seen"] == 120
    assert fixes["rejected"] == {"no_fix": 1, "nonfinite_fix": 1}
    assert fixes["to_prior"] == 118
    assert report["inputs"]["pose_prior"]["accepted"] == 118
    text = caplog.text
    assert "dropped gps_fix (no_fix)" in text and "status -1" in text
    assert "dropped gps_fix (nonfinite_fix)" in text and "nan" in text


def test_gps_topic_off_by_default(gnss_bag, tmp_path):
    report, _, _ = _replay(gnss_bag, tmp_path / "off", {})
    assert "gps_fix" not in report["inputs"]
    assert report["graph"]["prior_factors"] == 1  # only the first-pose prior


def test_replay_exits_3_when_no_fix_was_taken_in(gnss_bag, tmp_path, capsys):
    """A fix topic with messages of which none became a prior is an input entirely rejected."""
    path = tmp_path / "strict.yaml"
    strict = {**GPS, "gps_max_sigma_m": 0.01}  # every fix of the bag is 0.4 m wide
    path.write_text(yaml.safe_dump({"/**": {"ros__parameters": strict}}))
    args = [str(gnss_bag.path), "--out", str(tmp_path / "out"), "--progress", "off", "--no-plot"]
    code = replay.main([*args, "--no-output-bag", "--params", str(path)])
    assert code == replay.EXIT_NOTHING_ACCEPTED
    assert "/gps/fix (gps_fix)" in capsys.readouterr().err
    # The same bag with the fixes taken in exits 0 (see _replay): the code is about the fixes.

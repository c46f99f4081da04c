"""Time: backwards clock jumps (reset | ignore), sim time 0, odometry gaps."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from test_backend import square_odometry, stamp, tick
from test_bad_input import graph_arrays

from posegraph_ros.backend import Backend
from posegraph_ros.backend import covariance as cv
from posegraph_ros.backend.config import Config
from posegraph_ros.core import se2
from posegraph_ros.core.graph import FactorKind

BASE = {"min_translation_m": 0.5, "min_rotation_rad": 0.5, "stamp_tolerance_sec": 0.001}


def make(**overrides) -> Backend:
    return Backend(Config.from_dict({**BASE, **overrides}))


def fed(n: int = 60, **overrides) -> Backend:
    b = make(**overrides)
    for k, pose in enumerate(square_odometry(n)):
        assert b.add_odometry(stamp(k), pose).accepted
    return b


# ------------------------------------------------------------ clock jumps
@pytest.mark.parametrize("action", ["reset", "ignore"])
def test_backwards_clock_jump_beyond_threshold_resets_or_is_ignored(action, caplog):
    b = fed(clock_jump_action=action, clock_jump_threshold_sec=1.0)
    assert b.add_loop_closure(stamp(2), stamp(55), np.zeros(3)).accepted
    b.optimize()
    before = graph_arrays(b)
    assert not b.handle_clock(stamp(60))
    assert not b.handle_clock(stamp(52))  # 0.8 s back: within the threshold
    assert graph_arrays(b) == before
    with caplog.at_level(logging.WARNING, logger="posegraph_ros.backend"):
        jumped = b.handle_clock(stamp(20))  # 3.2 s back: a looping bag
    events = b.diagnostics()["time_events"]
    assert [r.getMessage() for r in caplog.records if "clock jumped back 3.200 s" in r.getMessage()]
    if action == "reset":
        assert jumped
        assert b.num_poses == 0 and b.path()[0].size == 0
        assert b.diagnostics()["loop_queue"] == 0 and b.diagnostics()["resets"] == 1
        assert events == {"clock_jump_reset": 1}
        # The new run starts a fresh graph with its own first-pose prior.
        assert b.add_odometry(stamp(21), np.zeros(3)).keyframe
        kinds = b.graph_snapshot().factor_kind
        assert kinds.tolist() == [FactorKind.PRIOR]
    else:
        assert not jumped
        assert graph_arrays(b) == before
        assert events == {"clock_jump_ignored": 1}
        assert b.diagnostics()["resets"] == 0


@pytest.mark.parametrize("action", ["reset", "ignore"])
def test_odometry_stamp_jumping_back_resets_or_is_dropped(action):
    b = fed(clock_jump_action=action)
    before = graph_arrays(b)
    status = b.add_odometry(stamp(10), np.zeros(3))  # 4.9 s back
    if action == "reset":
        assert status.accepted and status.keyframe and b.num_poses == 1
        assert b.diagnostics()["time_events"] == {"odom_stamp_jump_reset": 1}
    else:
        assert not status.accepted and status.reason == "stamp_not_increasing"
        assert graph_arrays(b) == before
        assert b.diagnostics()["rejected"]["odometry"] == {"stamp_not_increasing": 1}


# ------------------------------------------------------------- sim time 0
def test_sim_time_zero_before_first_clock_is_no_time(tmp_path):
    path = tmp_path / "auto.g2o"
    b = fed(10, autosave_period_sec=1.0, save_path=str(path), optimize_period_sec=1.0)
    # /clock not received yet: the node clock reads 0.
    for _ in range(3):
        assert tick(b, 0) is None
        assert not b.handle_clock(0)
        assert not b.maybe_autosave(0)
    assert not path.exists()
    d = b.diagnostics()
    assert d["resets"] == 0 and d["solves"] == 0 and not d["time_events"]
    # A stamp of 0 from a publisher on sim time is dropped, not a clock jump.
    before = graph_arrays(b)
    assert b.add_odometry(0, np.zeros(3)).reason == "zero_stamp"
    assert graph_arrays(b) == before
    # The first real clock value starts the period; a solve follows one period later.
    assert tick(b, stamp(10)) is None
    assert path.exists()  # the first autosave with a real clock
    assert tick(b, stamp(20)) is not None
    assert not b.handle_clock(stamp(20))


# --------------------------------------------------------------- odometry gaps
def _gap_run(max_gap_sec: float, jump_xyt=(0.0, 0.0, 0.0), loops: bool = False) -> Backend:
    """Stamps 0..29, silence, 60..89 (3 s gap); the odom frame may jump during the gap."""
    truth = square_odometry(90, drift=(0.0, 0.0, 0.0))
    b = make(max_odom_gap_sec=max_gap_sec, covariance_mode="fixed")
    offset = np.asarray(jump_xyt, dtype=float)
    for k in [*range(30), *range(60, 90)]:
        # A driver restart during the gap moves the odom frame: odom = offset * truth.
        pose = truth[k] if k < 30 else se2.compose(offset, truth[k])
        assert b.add_odometry(stamp(k), pose).accepted
    if loops:
        # A front end relating poses after the gap to poses before it (true relative poses).
        for i, j in [(5, 70), (20, 80), (25, 89), (0, 65)]:
            z = se2.between(truth[i], truth[j])
            assert b.add_loop_closure(stamp(i), stamp(j), z, np.diag([1e-4, 1e-4, 1e-5])).accepted
    return b


def _factor_between(b: Backend, stamp_i: int, stamp_j: int) -> int:
    g = b.graph_snapshot()
    fi, fj = g.stamps_ns[g.factor_i], g.stamps_ns[g.factor_j]
    hits = np.flatnonzero(
        (fi == stamp_i) & (fj == stamp_j) & (g.factor_kind == FactorKind.ODOMETRY)
    )
    assert len(hits) == 1
    return int(hits[0])


def test_gap_is_reported_and_bridged_by_a_weak_factor(caplog):
    with caplog.at_level(logging.WARNING, logger="posegraph_ros.backend"):
        b = _gap_run(2.0)
    assert b.diagnostics()["time_events"] == {"odom_gap": 1}
    assert any("odometry silent for 3.100 s" in r.getMessage() for r in caplog.records)
    stamps = b.graph_snapshot().stamps_ns
    # Both sides of the gap are keyframes; the factor between them is the weak one.
    assert stamp(29) in stamps and stamp(60) in stamps
    g = b.graph_snapshot()
    f = _factor_between(b, stamp(29), stamp(60))
    cfg = b.config
    weak_cov = cv.fixed_covariance(cfg) + np.diag(
        [cfg.odom_gap_sigma_xy_m**2, cfg.odom_gap_sigma_xy_m**2, cfg.odom_gap_sigma_yaw_rad**2]
    )
    t = cv.rotation_block(g.factor_z_xyt[f, 2])
    want = np.linalg.inv(t.T @ weak_cov @ t)
    np.testing.assert_allclose(g.factor_info[f], want, rtol=1e-9, atol=1e-12 * want.max())
    # Every other odometry factor has the ordinary information.
    odo = np.flatnonzero(g.factor_kind == FactorKind.ODOMETRY)
    strong = np.linalg.inv(cv.fixed_covariance(cfg))
    for other in odo[odo != f]:
        assert g.factor_info[other][2, 2] == pytest.approx(strong[2, 2])
    # Connected: the solver succeeds on it.
    result = b.optimize()
    assert result is not None and result.success and np.isfinite(result.final_chi2)


def test_short_silence_or_gap_check_off_is_not_a_gap():
    assert not _gap_run(5.0).diagnostics()["time_events"]
    assert not _gap_run(0.0).diagnostics()["time_events"]


def test_odom_jump_across_gap_does_not_become_a_constraint():
    """The odom frame moved during the gap; closures across it give the truth."""
    jump = (4.0, -3.0, 1.0)
    truth = square_odometry(90, drift=(0.0, 0.0, 0.0))

    def relative_error(b: Backend) -> float:
        assert b.optimize().success
        g = b.graph_snapshot()
        by_stamp = dict(zip(g.stamps_ns.tolist(), g.poses_xyt, strict=True))
        err = se2.between(by_stamp[stamp(0)], by_stamp[stamp(89)])
        return float(np.abs(err - se2.between(truth[0], truth[89])).max())

    # The weak factor gives way to the closures: the estimate is the truth.
    assert relative_error(_gap_run(2.0, jump, loops=True)) < 1e-2
    # Without gap handling the bogus jump is a full-weight constraint and bends the result.
    assert relative_error(_gap_run(0.0, jump, loops=True)) > 0.1

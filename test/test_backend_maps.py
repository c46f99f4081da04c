"""Back end maps: load replace/append with an initial pose, localization window, save/load."""

import threading

import numpy as np
import pytest
from test_backend import graph_state, loop_backend, make, square_odometry, stamp

from posegraph_ros.backend import covariance as cv
from posegraph_ros.backend import maps as backend_maps
from posegraph_ros.backend.backend import Backend, PersistenceError
from posegraph_ros.backend.solve import PoseGraphSolver
from posegraph_ros.core import marginals, se2
from posegraph_ros.core.graph import FactorKind, PoseGraph
from posegraph_ros.core.solver import Solver, SolverOptions

RADIUS = 5.0
STEP = 0.1
LAP = round(2 * np.pi * RADIUS / STEP)  # steps per lap of the circle
SESSION2_START = 100_000  # session 2 stamps start this many steps after session 1's
CLOSURE_COV = np.diag([0.02**2, 0.02**2, 0.01**2])  # a scan matcher's closures
GUESS_COV = np.diag([0.25, 0.25, 0.01])  # of the initial pose


def circle(n: int, start: int = 0) -> np.ndarray:
    """(n, 3) ground truth on a circle of RADIUS, counter-clockwise, from step ``start``."""
    a = (start + np.arange(n)) * STEP / RADIUS
    return np.column_stack([RADIUS * np.sin(a), RADIUS * (1 - np.cos(a)), se2.wrap_angle(a)])


def drifting_odometry(truth: np.ndarray, bias=(0.004, 0.0, 0.0015)) -> np.ndarray:
    """(n, 3) odometry starting at the origin: the true increments plus a bias per step."""
    odom = np.zeros_like(truth)
    for k in range(1, len(truth)):
        step = se2.between(truth[k - 1], truth[k]) + np.asarray(bias)
        odom[k] = se2.compose(odom[k - 1], step)
    return odom


def mapped(tmp_path, **overrides):
    """A map of one lap driven with exact odometry (so the map is the ground truth), saved."""
    b = make(**overrides)
    truth = circle(LAP)
    for k, pose in enumerate(truth):
        assert b.add_odometry(stamp(k), pose).accepted
    b.optimize()
    path = tmp_path / "maps" / "lap.g2o"
    b.save(path)
    stamps, poses = b.path()
    return path, stamps[:-1], poses[:-1]


def localize(b, map_stamps, map_poses, steps, start, closures=True, check=None):
    """Drive session 2 from ground-truth step ``start``; a closure to the map every second.

    ``closures``: True, False, or the number of steps that get closures.

    Returns ``(position error m, |yaw error| rad)`` of the final latest pose.
    """
    truth = circle(steps, start)
    odom = drifting_odometry(truth)
    for k in range(steps):
        s = stamp(SESSION2_START + k)
        assert b.add_odometry(s, odom[k]).accepted
        if k % 10 == 9:
            if closures is True or (closures is not False and k < closures):
                m = int(np.argmin(np.hypot(*(map_poses[:, :2] - truth[k, :2]).T)))
                z = se2.between(map_poses[m], truth[k])
                assert b.add_loop_closure(int(map_stamps[m]), s, z, CLOSURE_COV).accepted
            b.optimize()
            if check is not None:
                check(b)
    _, pose, _ = b.latest_pose()
    err = se2.between(truth[-1], pose)
    return np.array([np.hypot(err[0], err[1]), abs(err[2])])


def test_localization_converges_keeps_map_fixed_and_stays_bounded(tmp_path):
    window = 8
    path, map_stamps, map_poses = mapped(tmp_path, localization_window_keyframes=window)
    b = make(localization_window_keyframes=window)
    start = LAP // 3
    guess = se2.compose(circle(1, start)[0], np.array([0.3, -0.2, 0.05]))
    b.set_mode("localization")
    n_map = b.load(path, mode="replace", initial_pose=guess, initial_cov=GUESS_COV)
    loaded = b.graph_snapshot()
    assert b.diagnostics()["map_poses"] == n_map == loaded.num_poses
    map_factors = loaded.num_factors
    sizes = []

    def check(backend):
        d = backend.diagnostics()
        sizes.append((d["poses"], d["factors"], d["keyframes"]))
        g = backend.graph_snapshot()
        # The map never moves, and it is what the solver holds fixed.
        np.testing.assert_array_equal(g.poses_xyt[:n_map], loaded.poses_xyt)
        np.testing.assert_array_equal(g.stamps_ns[:n_map], loaded.stamps_ns)
        assert g.fixed[:n_map].all() and not g.fixed[n_map:].any()

    err = localize(b, map_stamps, map_poses, 600, start, check=check)
    assert err[0] < 0.05 and err[1] < 0.02, err
    # Bounded: after every solve the live chain is the window; poses and factors do not grow.
    assert all(k <= window for _, _, k in sizes)
    assert max(p for p, _, _ in sizes) <= n_map + window
    assert max(f for _, f, _ in sizes) <= map_factors + 3 * window
    assert len(b._inputs.seen) <= 3 * window

    # The same drive without closures stays off by the odometry drift: the closures did it.
    drift = make(localization_window_keyframes=window)
    drift.set_mode("localization")
    drift.load(path, mode="replace", initial_pose=guess, initial_cov=GUESS_COV)
    err_drift = localize(drift, map_stamps, map_poses, 600, start, closures=False)
    assert err_drift[0] > 1.0


def test_mapping_grows_without_bound_where_localization_prunes(tmp_path):
    path, map_stamps, map_poses = mapped(tmp_path)
    b = make(localization_window_keyframes=5)
    b.load(path, mode="replace", initial_pose=circle(1, 40)[0])
    localize(b, map_stamps, map_poses, 300, 40)
    grown = b.diagnostics()["keyframes"]
    assert grown > 30  # mapping keeps every keyframe
    # Entering localization: all but the newest live keyframe join the map, fixed.
    n_map = b.diagnostics()["map_poses"]
    message = b.set_mode("localization")
    assert "localization" in message
    assert b.diagnostics()["map_poses"] == n_map + grown - 1
    assert b.diagnostics()["keyframes"] == 1
    # Back to mapping: nothing is removed, the map is released.
    before = graph_state(b)
    b.set_mode("mapping")
    g = b.graph_snapshot()
    assert not g.fixed.any()
    for a, c in zip(before, graph_state(b), strict=True):
        np.testing.assert_array_equal(a, c)


def test_localization_rejects_inputs_on_the_map_only(tmp_path):
    path, map_stamps, _ = mapped(tmp_path)
    b = make()
    b.load(path)  # replace, no initial pose: resumes the mapping run
    b.set_mode("localization")
    status = b.add_loop_closure(int(map_stamps[1]), int(map_stamps[5]), np.zeros(3))
    assert not status.accepted and status.reason == "map_fixed"
    assert b.diagnostics()["rejected"]["loop_closure"]["map_fixed"] == 1
    b.set_mode("mapping")
    assert b.add_loop_closure(int(map_stamps[1]), int(map_stamps[5]), np.zeros(3)).accepted


def test_append_without_initial_pose_shares_the_map_frame_until_a_closure(tmp_path):
    path, map_stamps, _ = mapped(tmp_path)
    b, _ = loop_backend()
    b.optimize()
    live_stamps, live_poses = b.path()
    n_live = b.num_poses
    n = b.load(path, mode="append")
    saved = Backend(b.config)
    saved.load(path)
    assert n == n_live + saved.num_poses
    assert b.diagnostics()["map_poses"] == saved.num_poses
    g = b.graph_snapshot()
    np.testing.assert_array_equal(g.poses_xyt[n_live:], saved.graph_snapshot().poses_xyt)
    # The live trajectory and its outputs are as they were; both parts keep their priors.
    for a, c in zip((live_stamps, live_poses), b.path(), strict=True):
        np.testing.assert_array_equal(a, c)
    assert np.count_nonzero(g.factor_kind == FactorKind.PRIOR) == 2
    b.optimize()
    np.testing.assert_allclose(
        b.graph_snapshot().poses_xyt[n_live:], g.poses_xyt[n_live:], atol=1e-9
    )
    # A closure names a map pose by a stamp outside the live span and connects the two;
    # inside the live span (the sessions' stamps overlap here) the live pose is meant.
    n_map = saved.num_poses
    assert map_stamps[-1] > stamp(79) and map_stamps[3] < stamp(79)
    assert b.add_loop_closure(int(map_stamps[-1]), stamp(79), np.zeros(3)).accepted
    assert b.add_loop_closure(int(map_stamps[3]), stamp(79), np.zeros(3)).accepted
    g = b.graph_snapshot()
    (to_map, in_live) = np.flatnonzero(g.factor_kind == FactorKind.LOOP)[-2:]
    live_79 = g.factor_j[to_map]
    assert g.stamps_ns[live_79] == stamp(79) and not n_live <= live_79 < n_live + n_map
    assert n_live <= g.factor_i[to_map] < n_live + n_map
    assert g.stamps_ns[g.factor_i[to_map]] == map_stamps[-1]
    assert not n_live <= g.factor_i[in_live] < n_live + n_map


def test_append_with_initial_pose_moves_the_live_chain_onto_the_map(tmp_path):
    path, _, _ = mapped(tmp_path)
    b = make()
    odom = square_odometry(30)
    for k, pose in enumerate(odom):
        b.add_odometry(stamp(SESSION2_START + k), pose)
    b.optimize()
    n_live = b.num_poses
    initial = np.array([2.0, 3.0, 0.7])
    b.load(path, mode="append", initial_pose=initial)
    latest_stamp, pose, _ = b.latest_pose()
    assert latest_stamp == stamp(SESSION2_START + 29)
    np.testing.assert_allclose(pose, initial, atol=1e-12)
    np.testing.assert_allclose(
        b.map_to_odom(), se2.compose(initial, se2.inverse(odom[-1])), atol=1e-12
    )
    g = b.graph_snapshot()
    priors = np.flatnonzero(g.factor_kind == FactorKind.PRIOR)
    # The live chain's first-keyframe prior is gone; its prior is now the initial pose.
    n_map = b.diagnostics()["map_poses"]
    on_map = (g.factor_i[priors] >= n_live) & (g.factor_i[priors] < n_live + n_map)
    live_priors, map_priors = priors[~on_map], priors[on_map]
    assert len(live_priors) == 1 and len(map_priors) == 1
    np.testing.assert_allclose(g.factor_z_xyt[live_priors[0]], initial)
    b.optimize()
    np.testing.assert_allclose(b.latest_pose()[1], initial, atol=1e-6)


def test_append_with_initial_pose_before_odometry_places_the_first_keyframe(tmp_path):
    path, _, _ = mapped(tmp_path)
    b = make()
    initial = np.array([-1.0, 4.0, 2.0])
    b.load(path, mode="append", initial_pose=initial)
    b.add_odometry(stamp(SESSION2_START), np.array([10.0, 10.0, 0.0]))
    np.testing.assert_allclose(b.latest_pose()[1], initial)
    assert b.diagnostics()["keyframes"] == 1


def test_save_to_a_given_name_round_trips_map_and_window(tmp_path):
    path, map_stamps, map_poses = mapped(tmp_path)
    b = make(localization_window_keyframes=6)
    b.set_mode("localization")
    b.load(path, mode="replace", initial_pose=circle(1, 10)[0])
    localize(b, map_stamps, map_poses, 200, 10)
    target = tmp_path / "elsewhere" / "session2.g2o"
    b.save(target)
    assert target.exists() and (tmp_path / "elsewhere" / "session2.g2o.json").exists()
    again = make(localization_window_keyframes=6)
    again.load(target)
    for a, c in zip(graph_state(b), graph_state(again), strict=True):
        np.testing.assert_array_equal(a, c)
    for a, c in zip(b.path(), again.path(), strict=True):
        np.testing.assert_array_equal(a, c)
    assert again.diagnostics()["map_poses"] == b.diagnostics()["map_poses"]
    assert again.diagnostics()["keyframes"] == b.diagnostics()["keyframes"]
    # Its mode is the loading back end's (mapping here): the map comes back free.
    assert again.mode == "mapping" and not again.graph_snapshot().fixed.any()


@pytest.mark.parametrize("mode", ["replace", "append"])
def test_bad_load_leaves_the_state_unchanged(tmp_path, mode):
    path, _, _ = mapped(tmp_path)
    b, _ = loop_backend()
    b.optimize()
    before = graph_state(b)
    truncated = tmp_path / "bad.g2o"
    (tmp_path / "bad.g2o.json").write_text(path.with_name("lap.g2o.json").read_text()[:200])
    with pytest.raises(PersistenceError, match="truncated or corrupted"):
        b.load(truncated, mode=mode)
    with pytest.raises(PersistenceError, match="cannot read"):
        b.load(tmp_path / "missing.g2o", mode=mode)
    with pytest.raises(ValueError, match="initial pose"):
        b.load(path, mode=mode, initial_pose=[np.nan, 0.0, 0.0])
    with pytest.raises(ValueError, match="covariance"):
        b.load(path, mode=mode, initial_pose=[0.0, 0.0, 0.0], initial_cov=np.full((3, 3), np.nan))
    with pytest.raises(ValueError, match="load mode"):
        b.load(path, mode="merge")
    with pytest.raises(ValueError, match="mode"):
        b.set_mode("slam")
    for a, c in zip(before, graph_state(b), strict=True):
        np.testing.assert_array_equal(a, c)
    assert b.mode == "mapping" and b.diagnostics()["map_poses"] == 0


def test_window_prior_is_the_marginal_of_the_dropped_chain():
    # Fixed pose 0 -> 1 -> 2 by odometry, plus a closure from 0 to 1: dropping 1 must
    # leave on 2 exactly what the graph says about it (its marginal), in prior form.
    g = PoseGraph()
    g.add_poses([[0.0, 0.0, 0.0], [1.0, 0.2, 0.3], [2.0, 0.9, 0.8]])
    g.set_fixed([0])
    cov_a, cov_b = np.diag([0.01, 0.04, 0.002]), np.diag([0.09, 0.01, 0.005])
    for i, j, cov in ((0, 1, cov_a), (1, 2, cov_b), (0, 1, 2 * cov_a)):
        z = se2.between(g.poses_xyt[i], g.poses_xyt[j])
        g.add_factor(i, j, z, cv.information_from_covariance(cov, z[2]), FactorKind.ODOMETRY)
    expected = marginals.pose_marginal(g, g.poses_xyt, 2)
    z, info = backend_maps.window_prior(g, np.array([1]), 2)
    prior = PoseGraph()
    prior.add_poses(g.poses_xyt[2:])
    prior.add_prior(0, z, info)
    np.testing.assert_allclose(
        marginals.pose_marginal(prior, prior.poses_xyt, 0), expected, rtol=1e-9
    )
    # Nothing anchors a dropped pose that only links to the head: no prior at all.
    loose = PoseGraph()
    loose.add_poses([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    loose.add_factor(0, 1, [1.0, 0.0, 0.0], np.eye(3), FactorKind.ODOMETRY)
    assert backend_maps.window_prior(loose, np.array([0]), 1) is None


def test_window_prior_keeps_estimate_and_uncertainty_when_closures_stop(tmp_path):
    # 200 steps with closures, then 150 without (30 keyframes, beyond the window of 8):
    # the pruned window must still solve, and agree with the unpruned graph on the
    # robot's pose and its covariance, because the prior stands for what was dropped.
    path, map_stamps, map_poses = mapped(tmp_path)
    results = []
    for window in (8, 100_000):
        b = make(localization_window_keyframes=window)
        b.set_mode("localization")
        b.load(path, mode="replace", initial_pose=circle(1, 50)[0], initial_cov=GUESS_COV)
        localize(b, map_stamps, map_poses, 350, 50, closures=200)
        d = b.diagnostics()
        assert d["solve_failures"] == 0
        results.append((b.latest_pose(), d["keyframes"]))
    (_, pose_w, cov_w), kept_w = results[0]
    (_, pose_all, cov_all), kept_all = results[1]
    assert kept_w <= 8 < kept_all
    np.testing.assert_allclose(pose_w, pose_all, atol=1e-5)
    np.testing.assert_allclose(cov_w, cov_all, rtol=1e-3, atol=1e-9)


class HeldSolver(PoseGraphSolver):
    """The real solver, held at the start of each solve until the test lets it go."""

    def __init__(self) -> None:
        self.inner = Solver(SolverOptions())
        self.started, self.go = threading.Event(), threading.Event()

    def solve(self, graph, initial_xyt=None):
        self.started.set()
        assert self.go.wait(60.0)  # bounds a hang only: the test lets it go
        return self.inner.solve(graph, initial_xyt)

    def pose_marginal(self, index, relinearize=False):
        return self.inner.pose_marginal(index, relinearize)


def test_a_solve_in_flight_does_not_move_the_map_frozen_meanwhile(tmp_path):
    # Mapping with a closure to solve; localization starts while the solve runs: the
    # solve's result (poses free when it started) must not be written over the frozen map.
    solver = HeldSolver()
    b = Backend(make().config, solver=solver)
    for k, pose in enumerate(square_odometry(80)):
        b.add_odometry(stamp(k), pose)
    assert b.add_loop_closure(stamp(0), stamp(78.5), np.zeros(3)).accepted
    before = b.graph_snapshot().poses_xyt.copy()
    worker = threading.Thread(target=b.optimize)
    worker.start()
    assert solver.started.wait(60.0)
    b.set_mode("localization")
    solver.go.set()
    worker.join(60.0)
    g = b.graph_snapshot()
    np.testing.assert_array_equal(g.poses_xyt[g.fixed], before[g.fixed])
    assert g.fixed.sum() == b.num_poses - 1
    # The next solve runs with the map fixed.
    assert b.optimize() is not None
    np.testing.assert_array_equal(b.graph_snapshot().poses_xyt[g.fixed], before[g.fixed])


@pytest.mark.parametrize("with_pose", [False, True])
def test_replace_while_odometry_runs_keeps_the_robot_moving_on(tmp_path, with_pose):
    # A runtime replace does not resume the file's odometry: the newest live message
    # becomes the first keyframe, at the initial pose or where the estimate had it.
    path, _, _ = mapped(tmp_path)
    b, odom = loop_backend()
    b.optimize()
    latest_stamp, before, _ = b.latest_pose()
    initial = np.array([1.0, -2.0, 0.4]) if with_pose else None
    n = b.load(path, mode="replace", initial_pose=initial)
    n_map = b.diagnostics()["map_poses"]
    assert n == n_map + 1 and b.diagnostics()["keyframes"] == 1
    stamp_now, pose, _ = b.latest_pose()
    assert stamp_now == latest_stamp
    np.testing.assert_allclose(pose, before if initial is None else initial, atol=1e-12)
    # Odometry goes on from the live message, in the live odom frame.
    step = se2.compose(odom[-1], [0.3, 0.0, 0.0])
    assert b.add_odometry(stamp(80), step).accepted
    np.testing.assert_allclose(b.latest_pose()[1], se2.compose(pose, [0.3, 0.0, 0.0]), atol=1e-12)
    b.optimize()
    np.testing.assert_allclose(b.latest_pose()[1], se2.compose(pose, [0.3, 0.0, 0.0]), atol=1e-6)

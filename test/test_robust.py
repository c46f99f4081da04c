"""False loop closures: robust kernels, chi2 gating and the robustness benchmark."""

from __future__ import annotations

import numpy as np
import pytest

from posegraph_ros.bench import robust as bench_robust
from posegraph_ros.core import gating, se2
from posegraph_ros.core.g2o import compose_chain
from posegraph_ros.core.graph import FactorKind, PoseGraph
from posegraph_ros.core.solver import Solver, SolverOptions, robust_weights
from posegraph_ros.offline.simulate import simulate_manhattan

# The robust scale the benchmark recommends for each kernel.
SCALES = bench_robust.DEFAULT_SCALES
WEIGHT_THRESHOLD = bench_robust.WEIGHT_THRESHOLD


# ------------------------------------------------------------------ kernels
@pytest.mark.parametrize("kernel", ["huber", "cauchy", "dcs"])
def test_kernel_weight_is_one_for_small_residuals(kernel: str) -> None:
    scale = SCALES[kernel]
    weights, _ = robust_weights(np.array([0.0, 1e-10, 1e-6]), kernel, scale)
    np.testing.assert_allclose(weights, 1.0, rtol=0, atol=1e-6)


@pytest.mark.parametrize("kernel", ["huber", "dcs"])
def test_kernel_weight_exactly_one_inside_its_width(kernel: str) -> None:
    scale = SCALES[kernel]
    # Huber's width is in sqrt(chi2) units, DCS's Phi in chi2 units.
    inside_chi2 = 0.99 * (scale**2 if kernel == "huber" else scale)
    weights, costs = robust_weights(np.array([inside_chi2]), kernel, scale)
    assert weights[0] == 1.0
    assert costs[0] == pytest.approx(inside_chi2)


@pytest.mark.parametrize("kernel", ["cauchy", "dcs"])
def test_redescending_kernel_weight_vanishes_for_huge_residuals(kernel: str) -> None:
    chi2 = np.logspace(-3, 12, 200)
    weights, _ = robust_weights(chi2, kernel, SCALES[kernel])
    assert np.all(np.diff(weights) <= 0.0)
    assert weights[-1] < 1e-9
    assert np.all((weights > 0.0) & (weights <= 1.0))


def test_huber_weight_decays_as_inverse_residual_norm() -> None:
    scale = SCALES["huber"]
    chi2 = np.array([4.0, 100.0, 1e6]) * scale**2
    weights, _ = robust_weights(chi2, "huber", scale)
    np.testing.assert_allclose(weights, scale / np.sqrt(chi2))


@pytest.mark.parametrize(
    "kernel",
    [
        "huber",
        "cauchy",
        "dcs",
    ],
)
def test_kernel_weight_is_the_derivative_of_its_cost(kernel: str) -> None:
    """IRLS minimizes sum rho(chi2) only if the weight is rho'(chi2)."""
    scale = SCALES[kernel]
    chi2 = np.logspace(-1, 4, 40)
    h = 1e-6 * chi2
    _, cost_hi = robust_weights(chi2 + h, kernel, scale)
    _, cost_lo = robust_weights(chi2 - h, kernel, scale)
    weights, _ = robust_weights(chi2, kernel, scale)
    np.testing.assert_allclose((cost_hi - cost_lo) / (2 * h), weights, rtol=1e-4, atol=1e-12)


# -------------------------------------------------- robust solve, simulated
@pytest.fixture(scope="module")
def corrupted_sim():
    """400 poses, 30% false closures, and the optimum without them."""
    sim = simulate_manhattan(400, seed=7, false_fraction=0.3)
    clean = sim.to_graph()
    clean.remove_factors(~sim.is_false)
    clean_xyt = Solver(SolverOptions(max_iterations=50)).solve(clean).poses_xyt
    return sim, clean_xyt


def _solve_corrupted(sim, kernel: str):
    options = SolverOptions(max_iterations=200, robust_kernel=kernel, robust_scale=SCALES[kernel])
    return Solver(options).solve(sim.to_graph(), sim.poses_init_xyt)


def test_simulated_graph_has_the_intended_outliers(corrupted_sim) -> None:
    sim, _ = corrupted_sim
    n_false = int(sim.is_false.sum())
    n_true = int((sim.loop_mask & ~sim.is_false).sum())
    assert n_false == round(0.3 * n_true) and n_false >= 20


def test_without_kernel_false_closures_wreck_the_estimate(corrupted_sim) -> None:
    sim, clean_xyt = corrupted_sim
    result = _solve_corrupted(sim, "none")
    odometry_rmse = bench_robust.pose_rmse(sim.poses_init_xyt, clean_xyt)
    # Far worse than the 5% target: the least-squares result is no better than odometry.
    assert bench_robust.pose_rmse(result.poses_xyt, clean_xyt) > 0.5 * odometry_rmse


def test_dcs_rejects_false_keeps_true_and_reaches_clean_optimum(corrupted_sim) -> None:
    sim, clean_xyt = corrupted_sim
    result = _solve_corrupted(sim, "dcs")
    loops = sim.loop_mask
    rejected = loops & (result.loop_weights < WEIGHT_THRESHOLD)
    assert rejected[sim.is_false].mean() >= 0.95
    assert (~rejected[loops & ~sim.is_false]).mean() >= 0.95
    odometry_rmse = bench_robust.pose_rmse(sim.poses_init_xyt, clean_xyt)
    assert bench_robust.pose_rmse(result.poses_xyt, clean_xyt) < 0.05 * odometry_rmse


def test_online_gating_meets_the_target_on_a_calibrated_simulation(corrupted_sim) -> None:
    """Closures gated window by window against the estimate, as the node meets them."""
    sim, clean_xyt = corrupted_sim
    graph = sim.to_graph()
    problem = bench_robust.Problem(
        "sim", 0.3, graph, sim.is_false, clean_xyt, sim.poses_init_xyt.copy()
    )
    gate = gating.chi2_threshold(bench_robust.GATE_PROBABILITY)
    outcome = bench_robust.run_online(problem, "none", 1.0, 100, gate, WEIGHT_THRESHOLD)
    score = bench_robust.score(problem, outcome)
    assert score.false_rejected >= 0.95 and score.true_kept >= 0.95
    assert score.rmse_ratio < 0.05


# ------------------------------------------------------------------- gating
def _chain_graph(steps_xyt: np.ndarray, sigma_xyt: np.ndarray) -> tuple[PoseGraph, np.ndarray]:
    poses = compose_chain(np.zeros(3), steps_xyt)
    graph = PoseGraph()
    graph.add_poses(poses)
    m = steps_xyt.shape[0]
    info = np.broadcast_to(np.diag(1.0 / sigma_xyt**2), (m, 3, 3)).copy()
    kinds = np.full(m, FactorKind.ODOMETRY, dtype=np.int8)
    graph.add_factors(np.arange(m), np.arange(1, m + 1), steps_xyt, info, kinds)
    return graph, poses


def test_relative_covariance_matches_monte_carlo_on_a_chain() -> None:
    n, i, j = 25, 4, 20
    steps = np.tile([1.0, 0.0, 0.08], (n - 1, 1))
    sigma = np.array([0.02, 0.01, 0.01])
    graph, poses = _chain_graph(steps, sigma)
    z = se2.between(poses[i], poses[j])[None]
    joint = gating.joint_marginals(graph, poses, [i], [j])
    _, cov = gating.relative_residual_covariance(poses, np.array([i]), np.array([j]), z, joint)

    # Sample the odometry noise, re-chain, and look at the same residual.
    rng = np.random.default_rng(0)
    samples = 4000
    chained = np.zeros((samples, 3))
    at_i = None
    for k in range(n - 1):
        noise = rng.normal(size=(samples, 3)) * sigma
        chained = se2.compose(chained, se2.compose(np.broadcast_to(steps[k], (samples, 3)), noise))
        if k + 1 == i:
            at_i = chained.copy()
        if k + 1 == j:
            break
    e = se2.edge_error(at_i, chained, np.broadcast_to(z, (samples, 3)))
    sample_cov = np.cov(e.T)
    std_lin, std_mc = np.sqrt(np.diag(cov[0])), np.sqrt(np.diag(sample_cov))
    # 4000 samples: a standard deviation is known to ~1.1%; allow 5 of those.
    np.testing.assert_allclose(std_lin, std_mc, rtol=0.055)
    corr_lin = cov[0] / np.outer(std_lin, std_lin)
    corr_mc = sample_cov / np.outer(std_mc, std_mc)
    np.testing.assert_allclose(corr_lin, corr_mc, atol=0.05)


@pytest.fixture(scope="module")
def solved_sim():
    """A clean simulated graph solved without its last true closure (the candidate)."""
    sim = simulate_manhattan(300, seed=3)
    loops = np.flatnonzero(sim.loop_mask)
    candidate = loops[-1]
    graph = sim.to_graph()
    keep = np.ones(graph.num_factors, dtype=bool)
    keep[candidate] = False
    graph.remove_factors(keep)
    poses = Solver(SolverOptions(max_iterations=50)).solve(graph).poses_xyt
    return sim, graph, poses, candidate


def test_gate_accepts_a_true_closure(solved_sim) -> None:
    sim, graph, poses, k = solved_sim
    threshold = gating.chi2_threshold(0.999)
    accepted, chi2 = gating.gate_loop_closure(
        graph,
        poses,
        sim.factor_i[k],
        sim.factor_j[k],
        sim.factor_z_xyt[k],
        sim.factor_info[k],
        threshold,
    )
    assert accepted and chi2 < threshold


def test_gate_rejects_an_obviously_false_closure(solved_sim) -> None:
    sim, graph, poses, _ = solved_sim
    # Two poses truly > 3 m apart, claimed to be the same place.
    distance = np.linalg.norm(sim.poses_gt_xyt[:, None, :2] - sim.poses_gt_xyt[None, :, :2], axis=2)
    i, j = np.argwhere(np.triu(distance > 3.0, k=20))[0]
    accepted, chi2 = gating.gate_loop_closure(
        graph, poses, i, j, np.zeros(3), sim.factor_info[-1], gating.chi2_threshold(0.999)
    )
    assert not accepted and chi2 > 100.0


def test_gate_accounts_for_drift_of_an_uncorrected_chain() -> None:
    """A true closure after a long open chain is far off in measurement units only."""
    sim = simulate_manhattan(200, seed=5, odom_sigma_xyt=(0.05, 0.05, 0.02))
    odometry = sim.factor_kind == FactorKind.ODOMETRY
    graph = sim.to_graph()
    graph.remove_factors(odometry)
    i, j = 0, sim.num_poses - 1
    z = se2.between(sim.poses_gt_xyt[i], sim.poses_gt_xyt[j])
    info = np.diag(1.0 / np.square([0.05, 0.05, 0.01]))
    e = se2.edge_error(sim.poses_init_xyt[i][None], sim.poses_init_xyt[j][None], z[None])[0]
    threshold = gating.chi2_threshold(0.999)
    assert e @ info @ e > threshold  # precondition: a gate on Omega_z alone would reject it
    accepted, _ = gating.gate_loop_closure(graph, sim.poses_init_xyt, i, j, z, info, threshold)
    assert accepted


def test_gate_uses_the_cross_covariance_of_the_two_poses() -> None:
    """Two nearby poses at the end of a long chain: each is uncertain, their relation is not."""
    n = 200
    steps = np.tile([1.0, 0.0, 0.02], (n - 1, 1))
    sigma = np.array([0.05, 0.05, 0.02])
    graph, poses = _chain_graph(steps, sigma)
    i, j = n - 3, n - 1
    joint = gating.joint_marginals(graph, poses, [i], [j])[0]
    # A 1 m error on a 2-step relation (~0.1 m sigma) is a false closure ...
    z = se2.compose(se2.between(poses[i], poses[j]), np.array([1.0, 0.0, 0.0]))
    info = np.diag(1.0 / np.array([0.05, 0.05, 0.02]) ** 2)
    threshold = gating.chi2_threshold(0.999)
    accepted, _ = gating.gate_loop_closure(graph, poses, i, j, z, info, threshold)
    assert not accepted
    # ... which independent marginals (cross-covariance dropped) would have accepted.
    no_cross = joint.copy()
    no_cross[:3, 3:] = no_cross[3:, :3] = 0.0
    e, cov = gating.relative_residual_covariance(
        poses, np.array([i]), np.array([j]), z[None], no_cross[None]
    )
    assert gating.mahalanobis_chi2(e, info[None], cov)[0] < threshold


def test_gate_is_vectorized_and_matches_single_calls(solved_sim) -> None:
    sim, graph, poses, _ = solved_sim
    loops = np.flatnonzero(sim.loop_mask)[:5]
    threshold = gating.chi2_threshold(0.99)
    batch = gating.gate_loop_closures(
        graph,
        poses,
        sim.factor_i[loops],
        sim.factor_j[loops],
        sim.factor_z_xyt[loops],
        sim.factor_info[loops],
        threshold,
    )
    single = [
        gating.gate_loop_closure(
            graph,
            poses,
            sim.factor_i[k],
            sim.factor_j[k],
            sim.factor_z_xyt[k],
            sim.factor_info[k],
            threshold,
        )[1]
        for k in loops
    ]
    np.testing.assert_allclose(batch.chi2, single, rtol=1e-9)
    assert batch.used_marginals


def test_chi2_threshold_is_the_chi2_quantile() -> None:
    # Table value of the 3-dof chi-square distribution at 0.999.
    assert gating.chi2_threshold(0.999) == pytest.approx(16.266, abs=1e-3)
    with pytest.raises(ValueError):
        gating.chi2_threshold(1.0)


def test_gate_rejects_bad_indices_and_non_finite_input(solved_sim) -> None:
    _, graph, poses, _ = solved_sim
    info = np.eye(3)
    with pytest.raises(ValueError, match="different poses"):
        gating.gate_loop_closure(graph, poses, 3, 3, np.zeros(3), info, 10.0)
    with pytest.raises(ValueError, match="out of range"):
        gating.gate_loop_closure(graph, poses, 0, graph.num_poses, np.zeros(3), info, 10.0)
    accepted, chi2 = gating.gate_loop_closure(
        graph, poses, 0, 30, np.array([np.nan, 0.0, 0.0]), info, 10.0
    )
    assert not accepted and chi2 == np.inf
    accepted, chi2 = gating.gate_loop_closure(
        graph, poses, 0, 30, np.zeros(3), np.zeros((3, 3)), 10.0
    )
    assert not accepted and chi2 == np.inf


def test_gate_without_pose_covariance_falls_back_to_the_measurement() -> None:
    """A pose with no factor makes the information singular: no crash, stricter gate."""
    graph, poses = _chain_graph(np.tile([1.0, 0.0, 0.0], (5, 1)), np.array([0.1, 0.1, 0.1]))
    graph.add_pose([10.0, 0.0, 0.0])
    poses = np.vstack([poses, [10.0, 0.0, 0.0]])
    before = graph.num_factors
    result = gating.gate_loop_closures(
        graph, poses, [0], [3], [[3.0, 0.0, 0.0]], [np.eye(3) * 100.0], 16.0
    )
    assert not result.used_marginals and result.accepted[0]
    assert graph.num_factors == before


# ---------------------------------------------------------------- benchmark
def test_injected_false_closures_are_far_apart_and_labelled(solved_sim) -> None:
    _, graph, poses, _ = solved_sim
    corrupted, is_false = bench_robust.inject_false_closures(
        graph, poses, 0.5, np.random.default_rng(1)
    )
    n_loops = int((graph.factor_kind == FactorKind.LOOP).sum())
    added = corrupted.num_factors - graph.num_factors
    assert added == round(0.5 * n_loops) == int(is_false.sum())
    assert not is_false[: graph.num_factors].any()
    i, j = corrupted.factor_i[is_false], corrupted.factor_j[is_false]
    assert np.all(corrupted.factor_kind[is_false] == FactorKind.LOOP)
    assert np.all(
        np.linalg.norm(poses[i, :2] - poses[j, :2], axis=1)
        >= 0.1 * np.ptp(poses[:, :2], axis=0).max()
    )


def test_benchmark_runs_and_prints_a_table(capsys) -> None:
    code = bench_robust.main(
        [
            "--datasets",
            "manhattan",
            "--manhattan-poses",
            "200",
            "--fractions",
            "0.3",
            "--methods",
            "init:chordal,batch:none:odometry,online:cauchy:gate",
            "--window",
            "100",
        ]
    )
    out = capsys.readouterr().out
    assert code == 0
    rows = [line for line in out.splitlines() if line.startswith("| manhattan")]
    assert len(rows) == 3 and "online:cauchy:gate" in rows[2]


def test_benchmark_rejects_a_bad_method() -> None:
    assert bench_robust.main(["--methods", "batch:dcs"]) == 2
    assert bench_robust.main(["--methods", "init:magic"]) == 2
    with pytest.raises(ValueError):
        bench_robust.validate_method("online:tukey")

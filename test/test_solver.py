"""Sparse GN/LM solver: exact linearization, gauge, LM safeguard, failures, back ends."""

from __future__ import annotations

import dataclasses
import json
import logging
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp

from posegraph_ros.core import factors, g2o, linear, se2, solver, sparsity
from posegraph_ros.core.graph import FactorKind, PoseGraph
from posegraph_ros.core.solver import DisconnectedGraphError, Solver, SolverOptions

RNG_SEED = 7
GRAPHS_DIR = Path(__file__).parent / "data" / "graphs"


def _random_info(rng: np.random.Generator, count: int) -> np.ndarray:
    """Random SPD 3x3 information matrices with cross terms."""
    a = rng.normal(size=(count, 3, 3))
    return a @ a.transpose(0, 2, 1) + 0.5 * np.eye(3)


def _mixed_graph() -> PoseGraph:
    """Small graph with every case the scatter map must handle.

    Odometry, loop closures stored both ways, a duplicate (parallel) factor, a
    prior, a fixed pose, a self-loop, and headings near +-pi.
    """
    rng = np.random.default_rng(RNG_SEED)
    graph = PoseGraph()
    poses = np.column_stack([rng.normal(size=(6, 2)) * 3.0, rng.uniform(-np.pi, np.pi, 6)])
    poses[2, 2] = np.pi - 1e-3
    graph.add_poses(poses)
    pairs = [(0, 1), (1, 2), (2, 3), (3, 4), (4, 5), (5, 1), (4, 0), (2, 3)]
    z = se2.between(poses[[p[0] for p in pairs]], poses[[p[1] for p in pairs]])
    z += rng.normal(scale=0.2, size=z.shape)
    graph.add_factors([p[0] for p in pairs], [p[1] for p in pairs], z, _random_info(rng, 8))
    graph.add_prior(3, poses[3] + 0.1, _random_info(rng, 1)[0])
    graph.add_factor(2, 2, [0.1, 0.0, 0.05], np.eye(3))
    graph.set_fixed([5])
    # Perturb so residuals are far from zero.
    graph.set_poses(poses + rng.normal(scale=0.3, size=poses.shape))
    return graph


def _residual_vector(graph: PoseGraph, poses: np.ndarray) -> np.ndarray:
    """All residuals stacked, ``(3M,)``, from se2 directly (not the solver)."""
    prior = graph.factor_kind == FactorKind.PRIOR
    xi = np.where(prior[:, None], 0.0, poses[graph.factor_i])
    return se2.edge_error(xi, poses[graph.factor_j], graph.factor_z_xyt).ravel()


def _numeric_normal_equations(graph: PoseGraph, free: np.ndarray):
    """``J^T Omega J`` and ``J^T Omega e`` with J from central differences."""
    poses = graph.poses_xyt.copy()
    e = _residual_vector(graph, poses)
    step = 1e-6
    columns = []
    for pose in free:
        for axis in range(3):
            plus, minus = poses.copy(), poses.copy()
            plus[pose, axis] += step
            minus[pose, axis] -= step
            # Differences of residuals, not of wrapped angles at the seam.
            diff = _residual_vector(graph, plus) - _residual_vector(graph, minus)
            diff = diff.reshape(-1, 3)
            diff[:, 2] = se2.wrap_angle(diff[:, 2])
            columns.append(diff.ravel() / (2 * step))
    jac = np.column_stack(columns)
    m = graph.num_factors
    omega = np.zeros((3 * m, 3 * m))
    for k in range(m):
        omega[3 * k : 3 * k + 3, 3 * k : 3 * k + 3] = graph.factor_info[k]
    return jac.T @ omega @ jac, jac.T @ omega @ e


def _assembled(graph: PoseGraph):
    """The solver's assembled (H, g) at the graph's poses, H densified."""
    s = Solver(SolverOptions(max_iterations=0))
    s.solve(graph)
    st = s._structure
    poses_ext = np.vstack([graph.poses_xyt, np.zeros((1, 3))])
    lin = factors.linearize(st, graph, poses_ext, s.options)
    data, grad = sparsity.assemble(st, lin)
    backend = st.backend
    lower = np.zeros((st.n, st.n))
    cols = np.repeat(np.arange(st.n), np.diff(np.array(backend._matrix.CCS[0]).ravel()))
    rows = np.array(backend._matrix.CCS[1]).ravel()
    lower[rows, cols] = data
    full = lower + lower.T - np.diag(np.diag(lower))
    return full, grad, st


# ------------------------------------------------------------------ Jacobians
def test_edge_jacobians_match_central_differences():
    rng = np.random.default_rng(1)
    xi = np.column_stack([rng.normal(size=(20, 2)), rng.uniform(-3, 3, 20)])
    xj = np.column_stack([rng.normal(size=(20, 2)), rng.uniform(-3, 3, 20)])
    z = np.column_stack([rng.normal(size=(20, 2)), rng.uniform(-3, 3, 20)])
    _, ji, jj = factors.edge_error_jacobians(xi, xj, z)
    h = 1e-6
    for axis in range(3):
        d = np.zeros((20, 3))
        d[:, axis] = h
        for which, analytic in (("i", ji), ("j", jj)):
            if which == "i":
                plus = se2.edge_error(se2.retract(xi, d), xj, z)
                minus = se2.edge_error(se2.retract(xi, -d), xj, z)
            else:
                plus = se2.edge_error(xi, se2.retract(xj, d), z)
                minus = se2.edge_error(xi, se2.retract(xj, -d), z)
            diff = plus - minus
            diff[:, 2] = se2.wrap_angle(diff[:, 2])
            np.testing.assert_allclose(diff / (2 * h), analytic[:, :, axis], atol=1e-7)


def test_prior_jacobian_matches_central_differences():
    rng = np.random.default_rng(2)
    x = np.column_stack([rng.normal(size=(20, 2)), rng.uniform(-3, 3, 20)])
    z = np.column_stack([rng.normal(size=(20, 2)), rng.uniform(-3, 3, 20)])
    _, jac = factors.prior_error_jacobian(x, z)
    h = 1e-6
    for axis in range(3):
        d = np.zeros((20, 3))
        d[:, axis] = h
        diff = se2.between(z, se2.retract(x, d)) - se2.between(z, se2.retract(x, -d))
        diff[:, 2] = se2.wrap_angle(diff[:, 2])
        np.testing.assert_allclose(diff / (2 * h), jac[:, :, axis], atol=1e-7)


def test_fast_wrap_matches_se2_wrap_angle():
    rng = np.random.default_rng(3)
    edges = np.pi * np.array([1.0, -1.0, 3.0, -3.0, 0.0, 2.0, -2.0, 1.0 - 1e-15, -1.0 + 1e-15])
    theta = np.concatenate([rng.uniform(-20.0, 20.0, 2000), edges])
    wrapped = factors._wrap(theta.copy())
    assert np.all(wrapped > -np.pi) and np.all(wrapped <= np.pi)
    reference = se2.wrap_angle(theta)
    # Same angle (2 pi apart at most at the seam), same value elsewhere.
    np.testing.assert_allclose(se2.wrap_angle(wrapped - reference), 0.0, atol=1e-12)
    np.testing.assert_allclose(wrapped[:2000], reference[:2000], atol=1e-12)
    np.testing.assert_array_equal(factors._wrap(edges[:2].copy()), [np.pi, np.pi])


def _spinning_graph() -> tuple[PoseGraph, np.ndarray]:
    """A robot turning on the spot many times: true headings cross +-pi often.

    Pose 0 is fixed with an unwrapped heading (7.0 rad), which must come back
    unchanged; the start of the free poses is perturbed across the seam.
    """
    rng = np.random.default_rng(RNG_SEED)
    n = 40
    truth = np.column_stack([np.cos(np.arange(n)), np.sin(np.arange(n)), 0.9 * np.arange(n)])
    truth[:, 2] = se2.wrap_angle(truth[:, 2])
    graph = PoseGraph()
    start = truth + rng.normal(scale=0.2, size=truth.shape)
    start[0] = [truth[0, 0], truth[0, 1], 7.0]
    graph.add_poses(start)
    i = np.concatenate([np.arange(n - 1), np.arange(0, n - 5, 5)])
    j = np.concatenate([np.arange(1, n), np.arange(5, n, 5)])
    truth_for_z = truth.copy()
    truth_for_z[0, 2] = 7.0
    z = se2.between(truth_for_z[i], truth_for_z[j]) + rng.normal(scale=0.01, size=(i.size, 3))
    graph.add_factors(i, j, z, np.tile(np.eye(3) * 100.0, (i.size, 1, 1)))
    graph.set_fixed([0])
    return graph, start


def test_returned_angles_are_wrapped_like_se2_and_fixed_poses_untouched():
    graph, start = _spinning_graph()
    # The graph stores wrapped headings; an explicit start keeps pose 0 at 7.0.
    result = Solver().solve(graph, start)
    assert result.success and result.iterations > 0
    free = result.poses_xyt[1:, 2]
    assert np.all(free > -np.pi) and np.all(free <= np.pi)
    # Exactly se2.wrap_angle's values (idempotent), so a save/load re-wrap is a no-op.
    assert np.array_equal(free, se2.wrap_angle(free))
    assert result.poses_xyt[0].tolist() == start[0].tolist()
    # The reported cost belongs to the returned (wrapped) poses.
    assert result.final_chi2 == pytest.approx(solver.chi2(graph, result.poses_xyt), rel=1e-12)
    assert result.final_chi2 < 1e-2 * result.initial_chi2


def test_zero_iterations_return_the_initial_values_unchanged():
    graph, start = _spinning_graph()
    start[5, 2] = 9.0  # unwrapped on purpose: no step, no rewrap
    result = Solver(SolverOptions(max_iterations=0)).solve(graph, start)
    assert np.array_equal(result.poses_xyt, start)


def test_assembled_normal_equations_match_numeric_jacobian():
    graph = _mixed_graph()
    h_solver, g_solver, st = _assembled(graph)
    h_numeric, g_numeric = _numeric_normal_equations(graph, st.free_rows)
    scale = np.abs(h_numeric).max()
    np.testing.assert_allclose(h_solver, h_numeric, atol=1e-6 * scale)
    np.testing.assert_allclose(g_solver, g_numeric, atol=1e-6 * np.abs(g_numeric).max())


def test_linearized_cost_equals_chi2():
    graph = _mixed_graph()
    result = Solver(SolverOptions(max_iterations=0)).solve(graph)
    expected = sum(
        float(e @ info @ e)
        for e, info in zip(
            _residual_vector(graph, graph.poses_xyt).reshape(-1, 3), graph.factor_info, strict=True
        )
    )
    assert result.initial_chi2 == pytest.approx(expected, rel=1e-12)
    assert solver.chi2(graph) == pytest.approx(expected, rel=1e-12)


# -------------------------------------------------------------- convergence
def test_mixed_graph_converges_to_stationary_point():
    graph = _mixed_graph()
    result = Solver(SolverOptions(rel_chi2_tol=1e-12)).solve(graph)
    assert result.success
    assert result.final_chi2 < result.initial_chi2
    polished = graph.copy()
    polished.set_poses(result.poses_xyt)
    _, grad, _ = _assembled(polished)
    _, grad0, _ = _assembled(graph)
    assert np.abs(grad).max() < 1e-6 * np.abs(grad0).max()


@pytest.mark.parametrize("fixed", [[5], [2], [0, 3]])
def test_stationary_point_with_fixed_poses_anywhere(fixed):
    # Consecutive free poses are indexed by a slice, others by an index array.
    graph = _mixed_graph()
    graph.set_fixed(fixed)
    start = graph.poses_xyt.copy()
    result = Solver(SolverOptions(rel_chi2_tol=1e-12)).solve(graph)
    assert result.success and result.final_chi2 < result.initial_chi2
    np.testing.assert_array_equal(result.poses_xyt[fixed], start[fixed])
    polished = graph.copy()
    polished.set_poses(result.poses_xyt)
    _, grad, _ = _assembled(polished)
    _, grad0, _ = _assembled(graph)
    assert np.abs(grad).max() < 1e-6 * np.abs(grad0).max()


def test_solve_does_not_mutate_graph_and_keeps_fixed_poses():
    graph = _mixed_graph()
    before = graph.poses_xyt.copy()
    version = graph.structure_version
    result = Solver().solve(graph)
    np.testing.assert_array_equal(graph.poses_xyt, before)
    assert graph.structure_version == version
    np.testing.assert_array_equal(result.poses_xyt[5], before[5])


def test_no_prior_anchors_pose0_and_warns_once(caplog):
    rng = np.random.default_rng(3)
    truth = np.column_stack([np.arange(5.0), np.zeros(5), np.zeros(5)])
    graph = PoseGraph()
    graph.add_poses(truth + rng.normal(scale=0.1, size=truth.shape))
    z = se2.between(truth[:-1], truth[1:])
    graph.add_factors(np.arange(4), np.arange(1, 5), z, np.tile(np.eye(3), (4, 1, 1)))
    graph.add_factor(0, 4, se2.between(truth[0], truth[4]), np.eye(3))
    s = Solver()
    with caplog.at_level(logging.WARNING, logger="posegraph_ros.core.solver"):
        first = s.solve(graph)
        s.solve(graph)
    assert first.anchored_pose0
    np.testing.assert_array_equal(first.poses_xyt[0], graph.poses_xyt[0])
    warnings = [r for r in caplog.records if "pose 0" in r.getMessage()]
    assert len(warnings) == 1
    # Measurements are exact: the optimum is the truth moved rigidly with pose 0.
    moved = se2.compose(se2.compose(graph.poses_xyt[0], se2.inverse(truth[0])), truth)
    np.testing.assert_allclose(first.poses_xyt, moved, atol=1e-8)
    assert first.final_chi2 < 1e-12


def test_prior_fixes_gauge_without_anchoring_pose0():
    truth = np.array([[1.0, 2.0, 0.5], [2.0, 2.5, 0.7], [2.5, 3.5, 1.0]])
    graph = PoseGraph()
    graph.add_poses(np.zeros((3, 3)))
    graph.add_factors(
        [0, 1], [1, 2], se2.between(truth[:2], truth[1:]), np.tile(np.eye(3), (2, 1, 1))
    )
    graph.add_prior(0, truth[0], np.eye(3) * 100.0)
    result = Solver().solve(graph)
    assert not result.anchored_pose0
    np.testing.assert_allclose(result.poses_xyt, truth, atol=1e-9)


def test_disconnected_graph_raises_quickly():
    graph = PoseGraph()
    graph.add_poses(np.zeros((6, 3)))
    eye = np.tile(np.eye(3), (4, 1, 1))
    graph.add_factors([0, 1, 3, 4], [1, 2, 4, 5], np.tile([1.0, 0, 0], (4, 1)), eye)
    start = time.perf_counter()
    with pytest.raises(DisconnectedGraphError, match="3 of 6 poses"):
        Solver().solve(graph)
    assert time.perf_counter() - start < 5.0  # "no hang", not a benchmark
    # Priors on both components make it solvable (with a prior, pose 0 is no
    # longer held implicitly, so the first component needs one too).
    graph.add_prior(0, [0.0, 0.0, 0.0], np.eye(3))
    graph.add_prior(3, [0.0, 5.0, 0.0], np.eye(3))
    assert Solver().solve(graph).success


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_component_roots_partition_as_scipy_does(seed):
    # The union-find behind check_connected against scipy's connected_components: the same
    # partition of the nodes (labels differ, so compare which nodes share one).
    from scipy.sparse.csgraph import connected_components

    rng = np.random.default_rng(seed)
    n, m = 300, 240  # sparse enough for many components, with self-loops and repeats
    a, b = rng.integers(0, n, m), rng.integers(0, n, m)
    roots = sparsity.component_roots(n, a.astype(np.int64), b.astype(np.int64))
    adjacency = sp.coo_matrix((np.ones(m), (a, b)), shape=(n, n)).tocsr()
    count, labels = connected_components(adjacency, directed=False)
    assert np.unique(roots).size == count > 1
    same_ours = roots[:, None] == roots[None, :]
    same_scipy = labels[:, None] == labels[None, :]
    assert np.array_equal(same_ours, same_scipy)
    assert np.all(roots[roots] == roots)  # each representative is its own


def _overshooting_graph() -> PoseGraph:
    """Pose 1 between two fixed poses, heading -2.5 rad off (see the LM test below)."""
    truth = np.array([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    graph = PoseGraph()
    graph.add_poses([[0.0, 0.0, 0.0], [5.0, 0.0, -2.5], [10.0, 0.0, 0.0]])
    info = np.array([np.diag([1.0, 1.0, 100.0]), np.diag([100.0, 100.0, 100.0])])
    graph.add_factors([0, 1], [1, 2], se2.between(truth[:2], truth[1:]), info)
    graph.set_fixed([0, 2])
    return graph


def test_overshooting_gauss_newton_step_is_halved_before_damping():
    graph = _overshooting_graph()
    # Precondition, without the solver: the GN step raises chi2, half of it lowers it.
    h, g = _numeric_normal_equations(graph, np.array([1]))
    step = np.linalg.solve(h, -g).reshape(1, 3)
    chi2_at = {}
    for fraction in (1.0, 0.5):
        poses = graph.poses_xyt.copy()
        poses[1] = se2.retract(poses[1:2], fraction * step)[0]
        chi2_at[fraction] = solver.chi2(graph, poses)
    assert chi2_at[1.0] > solver.chi2(graph) > chi2_at[0.5]

    result = Solver(SolverOptions(max_iterations=1)).solve(graph)
    # One factorization; the start, the full and the half step evaluated.
    assert (result.factorizations, result.linearizations, result.rejected_steps) == (1, 3, 1)
    assert result.final_chi2 == pytest.approx(chi2_at[0.5], rel=1e-6)
    # Without backtracking the same iteration needs damped refactorizations.
    damped = Solver(SolverOptions(max_iterations=1, backtrack_factor=0.0)).solve(graph)
    assert damped.factorizations > 1


def test_backtracking_lets_lm_converge_from_mit_file_values():
    # MIT's file values are far off (chi2 4.4e9). Marquardt-damped steps
    # creep along the long chain; the halved GN step keeps its direction.
    graph = g2o.read_graph(GRAPHS_DIR / "mit.g2o").graph
    graph.set_fixed([0])
    halved = Solver().solve(graph)
    damped_only = Solver(SolverOptions(backtrack_factor=0.0)).solve(graph)
    assert damped_only.reason == "max_iterations"
    assert halved.reason == "rel_chi2"
    assert halved.factorizations < damped_only.factorizations / 4
    assert halved.final_chi2 < damped_only.final_chi2


@pytest.mark.parametrize("factor", [-0.5, 1.0, 2.0])
def test_backtrack_factor_out_of_range_is_refused(factor):
    with pytest.raises(ValueError, match="backtrack_factor"):
        SolverOptions(backtrack_factor=factor)


def test_lm_rejects_a_chi2_raising_step():
    # Pose 1 lies between two fixed poses on a straight line but starts
    # heading -2.5 rad off; its heading rotates a 5 m lever arm in the strong
    # 1 -> 2 factor, so the linearization is poor and the undamped
    # Gauss-Newton step overshoots.
    truth = np.array([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    graph = _overshooting_graph()
    # Precondition, computed without the solver: the pure GN step raises chi2.
    h, g = _numeric_normal_equations(graph, np.array([1]))
    stepped = graph.poses_xyt.copy()
    stepped[1] = se2.retract(stepped[1:2], np.linalg.solve(h, -g).reshape(1, 3))[0]
    assert solver.chi2(graph, stepped) > solver.chi2(graph)
    result = Solver(SolverOptions(max_iterations=1)).solve(graph)
    assert result.rejected_steps >= 1
    assert result.final_chi2 < result.initial_chi2
    full = Solver().solve(graph)
    assert full.final_chi2 < 1e-10
    np.testing.assert_allclose(full.poses_xyt, truth, atol=1e-6)


_NON_FINITE_CASES = [
    ("z", (0,), np.nan),
    ("z", (1,), np.inf),
    ("z", (0,), -np.inf),
    ("z", (2,), np.inf),
    ("z", (2,), np.nan),
    ("info", (0, 0), np.nan),
    ("info", (0, 1), np.inf),
    ("info", (1, 2), -np.inf),
    ("info", (2, 2), np.inf),
]


@pytest.mark.parametrize(("field", "index", "value"), _NON_FINITE_CASES)
def test_non_finite_factor_fails_cleanly(field, index, value):
    graph = PoseGraph()
    graph.add_poses(np.zeros((3, 3)))
    graph.add_factor(0, 1, [1.0, 0.0, 0.0], np.eye(3))
    z, info = np.array([1.0, 0.5, 0.1]), np.eye(3)
    if field == "z":
        z[index] = value
    else:  # both triangles, as a symmetric matrix is stored
        info[index] = info[index[::-1]] = value
    graph.add_factor(1, 2, z, info)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no RuntimeWarning from cos(inf) either
        result = Solver().solve(graph)
    assert not result.success and result.reason == "error: non-finite poses or factors"
    np.testing.assert_array_equal(result.poses_xyt, graph.poses_xyt)


def test_non_finite_start_fails_cleanly():
    graph = PoseGraph()
    graph.add_poses(np.zeros((2, 3)))
    graph.add_factor(0, 1, [1.0, 0.0, 0.0], np.eye(3))
    start = np.zeros((2, 3))
    start[1, 2] = np.inf
    result = Solver().solve(graph, start)
    assert not result.success and result.reason.startswith("error")


def test_singular_system_is_damped_not_nan():
    # Pose 2 is tied only by a factor without heading information: H is
    # singular in its heading; damping must make it solvable, never NaN.
    graph = PoseGraph()
    graph.add_poses([[0.0, 0.0, 0.0], [1.0, 0.1, 0.1], [2.0, 0.0, 0.3]])
    graph.add_factor(0, 1, [1.0, 0.0, 0.0], np.eye(3))
    graph.add_factor(1, 2, [1.0, 0.0, 0.0], np.diag([1.0, 1.0, 0.0]))
    result = Solver().solve(graph)
    assert np.isfinite(result.poses_xyt).all()
    assert result.final_chi2 <= result.initial_chi2
    assert result.final_chi2 < 1e-3 * result.initial_chi2


def test_non_positive_definite_everywhere_fails_cleanly(monkeypatch):
    graph = _mixed_graph()

    def refuse(self):
        raise linear.NotPositiveDefiniteError("forced")

    monkeypatch.setattr(linear.CholmodCholesky, "factorize", refuse)
    monkeypatch.setattr(linear.ScipyCholesky, "factorize", refuse)
    result = Solver().solve(graph)
    assert not result.success and "positive definite" in result.reason
    np.testing.assert_array_equal(result.poses_xyt, graph.poses_xyt)


def test_structure_is_reused_until_it_changes():
    graph = _mixed_graph()
    s = Solver()
    s.solve(graph)
    first = s._structure
    s.solve(graph.copy())
    assert s._structure is first
    graph.add_factor(0, 3, [0.0, 0.0, 0.0], np.eye(3) * 1e-3)
    s.solve(graph)
    assert s._structure is not first


def test_no_factors_and_all_fixed():
    graph = PoseGraph()
    graph.add_poses(np.ones((2, 3)))
    assert Solver().solve(graph).reason == "no_factors"
    graph.add_factor(0, 1, [0.0, 0.0, 0.0], np.eye(3))
    graph.set_fixed([0, 1])
    result = Solver().solve(graph)
    assert result.reason == "no_free_poses" and result.success


# ---------------------------------------------------------- back ends, kernels
@pytest.fixture(scope="module")
def intel():
    return g2o.read_graph(GRAPHS_DIR / "intel.g2o").graph


@pytest.mark.skipif(not linear.HAVE_CHOLMOD, reason="cvxopt not importable")
def test_scipy_fallback_matches_cholmod(intel):
    a = Solver(SolverOptions(linear_solver="cholmod")).solve(intel)
    b = Solver(SolverOptions(linear_solver="scipy")).solve(intel)
    assert (a.linear_solver, b.linear_solver) == ("cholmod", "scipy")
    assert a.iterations == b.iterations
    assert b.final_chi2 == pytest.approx(a.final_chi2, rel=1e-10)
    np.testing.assert_allclose(b.poses_xyt, a.poses_xyt, atol=1e-8)


@pytest.mark.skipif(not linear.HAVE_CHOLMOD, reason="cvxopt not importable")
def test_supernodal_and_automatic_cholmod_factors_agree(intel, monkeypatch):
    from cvxopt import cholmod

    before = dict(cholmod.options)
    auto = Solver(SolverOptions(linear_solver="cholmod")).solve(intel)
    assert dict(cholmod.options) == before  # the mode is set for the analysis only
    monkeypatch.setattr(linear, "SUPERNODAL_ALWAYS_FROM", 0)
    supernodal = Solver(SolverOptions(linear_solver="cholmod")).solve(intel)
    assert supernodal.iterations == auto.iterations
    assert supernodal.final_chi2 == pytest.approx(auto.final_chi2, rel=1e-10)
    np.testing.assert_allclose(supernodal.poses_xyt, auto.poses_xyt, atol=1e-8)


def _openblas_thread_counts() -> dict[str, int]:
    """Threads each loaded OpenBLAS reports, by path."""
    import ctypes
    import os

    counts = {}
    for path in linear._loaded_openblas_paths():
        library = ctypes.CDLL(path, mode=os.RTLD_NOLOAD)
        for name in ("openblas_get_num_threads", "scipy_openblas_get_num_threads64_"):
            getter = getattr(library, name, None)
            if getter is not None:
                counts[path] = int(getter())
                break
    return counts


@pytest.mark.skipif(not linear._loaded_openblas_paths(), reason="no OpenBLAS mapped here")
def test_limit_blas_threads_sets_every_loaded_openblas():
    changed = linear.limit_blas_threads(1, force=True)
    counts = _openblas_thread_counts()
    assert changed and set(counts) <= set(changed)
    assert counts and all(count == 1 for count in counts.values())


def test_limit_blas_threads_respects_the_environment(monkeypatch):
    monkeypatch.setattr(linear, "_blas_threads_limited", False)
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "2")
    assert linear.limit_blas_threads() == []


def test_scipy_backend_solves_spd_system():
    rng = np.random.default_rng(4)
    a = rng.normal(size=(30, 30))
    a = a @ a.T + 30 * np.eye(30)
    a[np.abs(a) < 5.0] = 0.0  # sparse-ish, still SPD (diagonally dominant)
    a = a + np.diag(np.abs(a).sum(1))
    b = rng.normal(size=30)
    columns = rng.normal(size=(30, 4))
    for kind in linear.available_backends():
        np.testing.assert_allclose(
            linear.solve_spd(sp.csc_matrix(a), b, kind),
            np.linalg.solve(a, b),
            rtol=1e-10,
        )
        # Several right-hand sides in one call (solve_columns).
        np.testing.assert_allclose(
            linear.solve_spd(sp.csc_matrix(a), columns, kind),
            np.linalg.solve(a, columns),
            rtol=1e-10,
        )


def _chain_with_outlier():
    truth = np.column_stack([np.arange(10.0), np.zeros(10), np.zeros(10)])
    graph = PoseGraph()
    graph.add_poses(truth)
    eye = np.tile(np.eye(3) * 100.0, (9, 1, 1))
    graph.add_factors(
        np.arange(9), np.arange(1, 10), se2.between(truth[:-1], truth[1:]), eye, FactorKind.ODOMETRY
    )
    graph.add_factor(0, 9, se2.between(truth[0], truth[9]), np.eye(3) * 100.0)
    graph.add_factor(2, 8, [0.0, 4.0, 1.0], np.eye(3) * 100.0)  # a false loop closure
    return graph, truth


@pytest.mark.parametrize("kernel", ["huber", "cauchy", "dcs"])
def test_robust_kernel_downweights_outlier_loop(kernel):
    graph, truth = _chain_with_outlier()
    plain = Solver().solve(graph)
    robust = Solver(SolverOptions(robust_kernel=kernel, robust_scale=1.0)).solve(graph)
    assert plain.loop_weights is None
    weights = robust.loop_weights
    assert weights.shape == (graph.num_factors,)
    np.testing.assert_array_equal(weights[:9], 1.0)  # odometry never reweighted
    assert weights[10] < 0.1 * weights[9]
    err_plain = np.abs(plain.poses_xyt - truth).max()
    err_robust = np.abs(robust.poses_xyt - truth).max()
    # Huber only bounds an outlier's influence; the redescending kernels
    # (Cauchy, DCS) all but remove it.
    assert err_robust < (0.5 if kernel == "huber" else 0.05) * err_plain


def test_robust_weights_values():
    s = np.array([0.0, 0.25, 4.0, 100.0])
    w, cost = solver.robust_weights(s, "huber", 1.0)
    np.testing.assert_allclose(w, [1.0, 1.0, 0.5, 0.1])
    np.testing.assert_allclose(cost, [0.0, 0.25, 3.0, 19.0])
    w, cost = solver.robust_weights(s, "cauchy", 2.0)
    np.testing.assert_allclose(w, 1.0 / (1.0 + s / 4.0))
    w, _ = solver.robust_weights(s, "dcs", 1.0)
    np.testing.assert_allclose(w, [1.0, 1.0, 0.16, (2.0 / 101.0) ** 2])


def test_result_to_dict_is_json():
    graph, _ = _chain_with_outlier()
    result = Solver(SolverOptions(robust_kernel="huber")).solve(graph)
    record = json.loads(json.dumps(result.to_dict()))
    for key in ("iterations", "initial_chi2", "final_chi2", "reason", "time_s", "time_factorize_s"):
        assert key in record
    assert "poses_xyt" not in record
    # The timers are one nested record in the result, flat in the record.
    assert record["time_s"] == result.timers.total_s > 0.0
    assert record["time_factorize_s"] == result.timers.factorize_s > 0.0
    full = json.loads(json.dumps(result.to_dict(include_arrays=True)))
    assert len(full["poses_xyt"]) == graph.num_poses
    assert len(full["loop_weights"]) == graph.num_factors
    with pytest.raises(dataclasses.FrozenInstanceError):
        result.reason = "edited"  # type: ignore[misc]


def test_options_are_validated():
    with pytest.raises(ValueError):
        SolverOptions(robust_kernel="tukey")
    with pytest.raises(ValueError):
        SolverOptions(linear_solver="umfpack")


def test_chord_step_saves_a_factorization_without_changing_the_answer(intel):
    start = g2o.odometry_chain(intel)
    fresh = Solver(SolverOptions(reuse_factorization=False)).solve(intel, start)
    reused = Solver().solve(intel, start)
    assert fresh.chord_steps == 0 and fresh.factorizations == fresh.iterations
    assert reused.chord_steps >= 1
    assert reused.factorizations == reused.iterations - reused.chord_steps
    assert reused.final_chi2 == pytest.approx(fresh.final_chi2, rel=1e-9)
    polished = Solver(SolverOptions(rel_chi2_tol=1e-15, step_tol=1e-14)).solve(
        intel, reused.poses_xyt
    )
    assert (reused.final_chi2 - polished.final_chi2) / polished.final_chi2 < 1e-9
    # The stop rule is on chi2; along weakly constrained directions poses are
    # only determined to about sqrt(chi2 gap / smallest eigenvalue), here
    # well below a millimetre.
    np.testing.assert_allclose(reused.poses_xyt, polished.poses_xyt, atol=1e-3)


# ------------------------------------------------------------ marginals
@pytest.mark.parametrize("kernel", ["none", "cauchy"])
# Reusing the last factorization: H of the iterate one converged step back,
# 2e-5 relative off here; rebuilding it at the result: equal to round-off.
@pytest.mark.parametrize(("relinearize", "rtol"), [(True, 1e-9), (False, 1e-4)])
def test_pose_marginal_equals_the_reference_built_from_se2_jacobians(kernel, relinearize, rtol):
    from posegraph_ros.core import marginals

    graph = _mixed_graph()
    # The back end's stopping tolerance.
    options = SolverOptions(robust_kernel=kernel, robust_scale=2.0, rel_chi2_tol=1e-10)
    solver_ = Solver(options)
    result = solver_.solve(graph)
    assert result.success and result.reason in ("rel_chi2", "step")
    for index in range(graph.num_poses):
        reference = marginals.pose_marginal(graph, result.poses_xyt, index, result.loop_weights)
        ours = solver_.pose_marginal(index, relinearize=relinearize)
        if reference is None:  # the held pose 5
            assert ours is None and graph.fixed[index]
            continue
        np.testing.assert_allclose(ours, reference, rtol=rtol, atol=rtol * np.abs(reference).max())


def test_pose_marginal_without_convergence_is_taken_at_the_result():
    from posegraph_ros.core import marginals

    graph = _mixed_graph()
    solver_ = Solver(SolverOptions(max_iterations=1))
    result = solver_.solve(graph)
    assert result.reason == "max_iterations"
    reference = marginals.pose_marginal(graph, result.poses_xyt, 1, None)
    np.testing.assert_allclose(solver_.pose_marginal(1), reference, rtol=1e-9)


def test_pose_marginal_is_none_before_a_solve_and_out_of_range():
    graph = _mixed_graph()
    fresh = Solver()
    assert fresh.pose_marginal(1) is None
    fresh.solve(graph)
    assert fresh.pose_marginal(graph.num_poses) is None
    assert fresh.pose_marginal(-1) is None
    assert fresh.pose_marginal(1) is not None


def test_time_budget_stops_between_iterations_with_the_last_accepted_poses():
    graph = g2o.read_graph(GRAPHS_DIR / "mit.g2o").graph
    graph.set_fixed([0])
    unlimited = Solver().solve(graph)
    assert unlimited.iterations > 1
    limited = Solver(SolverOptions(max_time_s=1e-9)).solve(graph)
    # One iteration always runs; then the budget is spent.
    assert limited.reason == "time_limit" and limited.success and limited.iterations == 1
    assert limited.final_chi2 < limited.initial_chi2
    assert limited.final_chi2 == pytest.approx(solver.chi2(graph, limited.poses_xyt), rel=1e-12)
    # Going on from there continues the descent.
    resumed = Solver().solve(graph, limited.poses_xyt)
    assert resumed.final_chi2 < limited.final_chi2


def test_negative_time_budget_is_refused():
    with pytest.raises(ValueError, match="max_time_s"):
        SolverOptions(max_time_s=-1.0)

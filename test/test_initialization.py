"""Initializations: exact recovery on noise-free graphs, anchors, errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from posegraph_ros.core import g2o, se2, solver
from posegraph_ros.core.graph import FactorKind, PoseGraph
from posegraph_ros.core.initialization import (
    DEFAULT_INIT,
    INIT_METHODS,
    init_chordal,
    init_incremental,
    initialize,
)
from posegraph_ros.core.solver import DisconnectedGraphError

DATA_DIR = Path(__file__).parent / "data"


def _spinning_truth(n: int = 40) -> np.ndarray:
    """A trajectory turning several full circles (headings far beyond +-pi)."""
    heading = np.cumsum(np.full(n, 0.7))
    xy = np.cumsum(np.column_stack([np.cos(heading), np.sin(heading)]), axis=0)
    return np.column_stack([xy, se2.wrap_angle(heading)])


def _exact_graph(truth: np.ndarray, loops: list[tuple[int, int]]) -> PoseGraph:
    """Odometry + given loop closures, measurements exact, poses scrambled."""
    n = truth.shape[0]
    rng = np.random.default_rng(0)
    graph = PoseGraph()
    start = truth + rng.normal(scale=2.0, size=truth.shape)
    start[0] = truth[0]
    graph.add_poses(start)
    rng_info = np.diag([50.0, 20.0, 300.0])
    graph.add_factors(
        np.arange(n - 1),
        np.arange(1, n),
        se2.between(truth[:-1], truth[1:]),
        np.tile(rng_info, (n - 1, 1, 1)),
        FactorKind.ODOMETRY,
    )
    i, j = np.array(loops).T
    graph.add_factors(i, j, se2.between(truth[i], truth[j]), np.tile(rng_info, (len(loops), 1, 1)))
    return graph


def _assert_same_poses(actual: np.ndarray, expected: np.ndarray, atol: float) -> None:
    diff = actual - expected
    diff[:, 2] = se2.wrap_angle(diff[:, 2])
    assert np.abs(diff).max() < atol


@pytest.mark.parametrize("method", ["chordal", "incremental"])
def test_noise_free_graph_is_recovered_exactly(method):
    truth = _spinning_truth()
    # Loops stored both ways, across many turns.
    graph = _exact_graph(truth, [(0, 20), (35, 5), (10, 39), (12, 13 + 20)])
    poses = initialize(graph, method)
    _assert_same_poses(poses, truth, 1e-8)


def test_chordal_with_priors_and_fixed_poses():
    truth = _spinning_truth(20)
    graph = _exact_graph(truth, [(0, 10), (5, 19)])
    graph.add_prior(4, truth[4], np.eye(3) * 10.0)
    graph.set_fixed([19])
    poses = init_chordal(graph)
    np.testing.assert_array_equal(poses[19], graph.poses_xyt[19])
    # Pose 19 was scrambled, so the rest is a compromise; with pose 19 at its
    # truth the answer is exact.
    graph.set_poses(np.where(np.arange(20)[:, None] == 19, truth, graph.poses_xyt))
    _assert_same_poses(init_chordal(graph), truth, 1e-8)


def test_chordal_holds_pose0_without_anchor():
    truth = _spinning_truth(15)
    graph = _exact_graph(truth, [(0, 14)])
    start0 = np.array([3.0, -2.0, 1.0])
    graph.set_poses(np.vstack([start0, graph.poses_xyt[1:]]))
    poses = init_chordal(graph)
    np.testing.assert_allclose(poses[0], start0, atol=1e-12)
    moved = se2.compose(se2.compose(start0, se2.inverse(truth[0])), truth)
    _assert_same_poses(poses, moved, 1e-8)


def test_chordal_ignores_self_loops_and_uses_heading_weights():
    truth = _spinning_truth(10)
    graph = _exact_graph(truth, [(0, 9)])
    graph.add_factor(3, 3, [0.5, 0.0, 0.2], np.eye(3))
    _assert_same_poses(init_chordal(graph), truth, 1e-8)


def test_chordal_rejects_disconnected_graph():
    graph = PoseGraph()
    graph.add_poses(np.zeros((4, 3)))
    graph.add_factors([0, 2], [1, 3], np.zeros((2, 3)), np.tile(np.eye(3), (2, 1, 1)))
    with pytest.raises(DisconnectedGraphError):
        init_chordal(graph)


def test_odometry_and_file_inits():
    truth = _spinning_truth(12)
    graph = _exact_graph(truth, [(0, 11)])
    _assert_same_poses(initialize(graph, "odometry"), truth, 1e-9)
    file_poses = initialize(graph, "file")
    np.testing.assert_array_equal(file_poses, graph.poses_xyt)
    file_poses[0] += 1.0
    assert not np.array_equal(file_poses, graph.poses_xyt)  # a copy


def test_unknown_init_is_an_error():
    with pytest.raises(ValueError, match="chordal"):
        initialize(PoseGraph(), "magic")


def test_registry_and_default():
    assert {"file", "odometry", "chordal", "incremental"} <= set(INIT_METHODS)
    assert DEFAULT_INIT in INIT_METHODS


def test_chordal_on_mit_is_in_the_best_basin():
    # The linear initialization alone is already within 2x of the best-known
    # minimum (41.1633); odometry starts at chi2 4e9.
    graph = g2o.read_graph(DATA_DIR / "graphs" / "mit.g2o").graph
    poses = init_chordal(graph)
    assert solver.chi2(graph, poses) < 2.0 * 41.1633


def test_incremental_on_mit_reaches_best_minimum():
    graph = g2o.read_graph(DATA_DIR / "graphs" / "mit.g2o").graph
    poses = init_incremental(graph)
    result = solver.Solver().solve(graph, poses)
    assert result.final_chi2 == pytest.approx(41.1633, abs=5e-5)


def test_rotation_precision_is_marginal_heading_precision():
    from posegraph_ros.core.initialization import _rotation_precision

    rng = np.random.default_rng(5)
    a = rng.normal(size=(10, 3, 3))
    info = a @ a.transpose(0, 2, 1) + 0.1 * np.eye(3)
    np.testing.assert_allclose(_rotation_precision(info), 1.0 / np.linalg.inv(info)[:, 2, 2])
    singular_t = np.diag([0.0, 0.0, 4.0])[None]
    np.testing.assert_allclose(_rotation_precision(singular_t), [4.0])


def test_chordal_singular_system_is_a_clear_error():
    from posegraph_ros.core.solver import SolverError

    graph = PoseGraph()
    graph.add_poses(np.zeros((3, 3)))
    graph.add_factor(0, 1, [1.0, 0.0, 0.0], np.eye(3))
    graph.add_factor(1, 2, [1.0, 0.0, 0.0], np.diag([1.0, 1.0, 0.0]))  # no heading for pose 2
    with pytest.raises(SolverError, match="singular"):
        init_chordal(graph)

"""The default initialization + solver reach the best-known optima.

Shared datasets: reference chi2 (g2o residual, pose 0 fixed, no prior) from
the datasets README, which gives them to 6 significant digits. We polish our
solution to full convergence, check the polished value rounds to the
published digits, and check the default run is within a relative 1e-6 of it,
from both the file's values and the odometry chain.

Small graphs: GTSAM 4.3.0 optima (``*.gtsam_reference.json``). GTSAM's
residual is ``Logmap(Z^-1 Xi^-1 Xj)``, ours ``t2v(Z^-1 Xi^-1 Xj)``; they differ
by terms of order ``|e_theta| * |e_t|``, so the two optima are close but not
equal: poses are compared to 5e-4 (residual angles here reach 0.09 rad), the
chi2 only loosely; exactly, ours must not exceed our objective at GTSAM's poses.
"""

from __future__ import annotations

import json
from decimal import Decimal
from pathlib import Path

import numpy as np
import pytest
import se2_lie

from posegraph_ros.core import g2o, se2, solver
from posegraph_ros.core.initialization import DEFAULT_INIT, initialize
from posegraph_ros.core.solver import Solver, SolverOptions

# Reference values computed on other machines (run again by test/other_cpu.py).
pytestmark = pytest.mark.reproducibility

DATA_DIR = Path(__file__).parent / "data"
# Best-known minima, g2o residual (../shared/datasets/README.md).
REFERENCE_CHI2 = {"mit": "41.1633", "csail": "40.5551", "intel": "45.0047", "m3500": "137.913"}
POLISH = SolverOptions(rel_chi2_tol=1e-13, step_tol=1e-13, max_iterations=50)


def _half_unit_in_last_digit(text: str) -> float:
    return 0.5 * 10.0 ** Decimal(text).as_tuple().exponent


@pytest.fixture(scope="module", params=sorted(REFERENCE_CHI2))
def dataset(request):
    return request.param, g2o.read_graph(DATA_DIR / "graphs" / f"{request.param}.g2o").graph


@pytest.mark.parametrize("start", ["file", "odometry"])
def test_default_init_reaches_best_known_minimum(dataset, start):
    name, graph = dataset
    graph = graph.copy()
    if start == "odometry":
        graph.set_poses(g2o.odometry_chain(graph))
    result = Solver().solve(graph, initialize(graph, DEFAULT_INIT))
    assert result.success, result.reason
    polished = Solver(POLISH).solve(graph, result.poses_xyt)
    reference = REFERENCE_CHI2[name]
    assert abs(polished.final_chi2 - float(reference)) <= _half_unit_in_last_digit(reference)
    assert polished.final_chi2 <= result.final_chi2
    assert (result.final_chi2 - polished.final_chi2) / polished.final_chi2 <= 1e-6


def test_mit_needs_a_better_basin_than_odometry():
    # The reason for the default: started from odometry, Gauss-Newton/LM stops
    # in a poor minimum far above the best known one.
    graph = g2o.read_graph(DATA_DIR / "graphs" / "mit.g2o").graph
    from_odometry = Solver(SolverOptions(max_iterations=30)).solve(graph, g2o.odometry_chain(graph))
    assert from_odometry.final_chi2 > 10 * float(REFERENCE_CHI2["mit"])


def _gtsam_chi2(graph, poses: np.ndarray) -> float:
    """sum e^T Omega e with GTSAM's residual Logmap(Z^-1 Xi^-1 Xj)."""
    relative = se2.between(poses[graph.factor_i], poses[graph.factor_j])
    e = se2_lie.logmap(se2.between(graph.factor_z_xyt, relative))
    return float(np.einsum("mi,mij,mj->", e, graph.factor_info, e))


@pytest.mark.parametrize("name", ["pose2example.txt", "noisyToyGraph.txt", "w100.graph"])
def test_small_graphs_match_gtsam_optimum(name):
    data = g2o.read_graph(DATA_DIR / name)
    reference = json.loads((DATA_DIR / f"{name}.gtsam_reference.json").read_text())
    best = reference["solutions"][reference["best_solution"]]
    gtsam_poses = np.array([best["poses"][str(i)] for i in data.ids.tolist()])
    # The reference is self-consistent under GTSAM's residual.
    assert _gtsam_chi2(data.graph, gtsam_poses) == pytest.approx(best["chi2_final"], rel=1e-6)

    result = Solver(POLISH).solve(data.graph, initialize(data.graph, DEFAULT_INIT))
    assert result.success
    diff = result.poses_xyt - gtsam_poses
    diff[:, 2] = se2.wrap_angle(diff[:, 2])
    assert np.abs(diff).max() < 5e-4
    # Ours minimizes the g2o objective: never above it at GTSAM's optimum.
    assert result.final_chi2 <= solver.chi2(data.graph, gtsam_poses) * (1 + 1e-12)
    assert result.final_chi2 == pytest.approx(best["chi2_final"], rel=1e-3)

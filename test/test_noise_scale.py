"""Suggested odometry noise scale from closure disagreements (``noise_scale``).

A chain whose odometry noise is ``s_true`` times the declared sigmas, with
accurate closures: the suggestion recovers ``s_true``; a minority of false
closures does not move it (median).
"""

import numpy as np
import pytest

from posegraph_ros.backend import covariance as cv
from posegraph_ros.backend import noise_scale
from posegraph_ros.core import se2
from posegraph_ros.core.graph import FactorKind, PoseGraph

DECLARED = np.diag([0.02**2, 0.02**2, 0.01**2])  # per step, frame of the older pose
LOOP_COV = np.diag([0.01**2, 0.01**2, 0.002**2])


def chain_with_closures(
    s_true: float, n: int = 600, loops: int = 300, false: int = 0, seed=0, s_yaw=None
):
    rng = np.random.default_rng(seed)
    s_yaw = s_true if s_yaw is None else s_yaw
    actual = np.diag([s_true, s_true, s_yaw]) @ DECLARED @ np.diag([s_true, s_true, s_yaw])
    truth = np.zeros((n, 3))
    odom = np.zeros((n, 3))
    g = PoseGraph()
    g.add_poses(np.zeros((n, 3)), np.arange(n, dtype=np.int64))
    g.add_prior(0, np.zeros(3), np.eye(3) * 1e6)
    for k in range(1, n):
        step = np.array([0.2, 0.0, 0.3 * np.sin(k / 40.0)])
        truth[k] = se2.compose(truth[k - 1], step)
        z = step + rng.multivariate_normal(np.zeros(3), actual)
        odom[k] = se2.compose(odom[k - 1], z)
        g.add_factor(
            k - 1, k, z, cv.information_from_covariance(DECLARED, z[2]), FactorKind.ODOMETRY
        )
    for m in range(loops):
        i = int(rng.integers(0, n - 60))
        j = int(i + rng.integers(5, 60))
        z = se2.between(truth[i], truth[j]) + rng.multivariate_normal(np.zeros(3), LOOP_COV)
        if m < false:
            z = z + np.array([2.0, -1.5, 0.8])
        g.add_factor(i, j, z, cv.information_from_covariance(LOOP_COV, z[2]), FactorKind.LOOP)
    return g, np.arange(n, dtype=np.int64), odom


@pytest.mark.parametrize("s_true", [0.5, 1.0, 3.0])
def test_scale_of_the_odometry_noise_is_recovered(s_true):
    g, order, odom = chain_with_closures(s_true)
    result = noise_scale.suggest_scale(g, order, odom)
    assert result.closures_used == 300
    assert result.suggested_scale == pytest.approx(s_true, rel=0.15)


def test_a_minority_of_false_closures_does_not_move_it():
    g, order, odom = chain_with_closures(2.0, false=60)
    result = noise_scale.suggest_scale(g, order, odom)
    assert result.suggested_scale == pytest.approx(2.0, rel=0.25)


def test_no_closures_no_suggestion():
    g, order, odom = chain_with_closures(1.0, loops=0)
    result = noise_scale.suggest_scale(g, order, odom)
    assert result.suggested_scale is None and result.closures_used == 0


def test_translation_and_yaw_scales_apart():
    """Yaw sigmas 3x too tight, translation ones right: the yaw scale says so.

    Closures of one short chain share its yaw random walk, so the yaw-only median needs a
    long chain (4000 poses: within 6 % over seeds 0-3) to be tight.
    """
    g, order, odom = chain_with_closures(1.0, n=4000, loops=1000, s_yaw=3.0)
    result = noise_scale.suggest_scale(g, order, odom)
    assert result.yaw_scale == pytest.approx(3.0, rel=0.1)
    assert result.translation_scale == pytest.approx(1.0, rel=0.1)
    assert result.suggested_scale > 1.5  # one scale for both must grow too

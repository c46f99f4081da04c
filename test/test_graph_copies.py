"""PoseGraph.copy: a snapshot that shares the factor columns until one side rewrites them."""

from __future__ import annotations

import numpy as np
import pytest

from posegraph_ros.core.graph import FactorKind, PoseGraph


def _chain(n: int = 6) -> PoseGraph:
    g = PoseGraph()
    g.add_poses(np.column_stack([np.arange(n, dtype=float), np.zeros(n), np.zeros(n)]))
    g.add_factors(
        np.arange(n - 1), np.arange(1, n), np.tile([1.0, 0.0, 0.0], (n - 1, 1)),
        np.tile(np.eye(3), (n - 1, 1, 1)), FactorKind.ODOMETRY,
    )  # fmt: skip
    return g


def _columns(g: PoseGraph) -> tuple[np.ndarray, ...]:
    return tuple(
        a.copy() for a in (g.factor_i, g.factor_j, g.factor_z_xyt, g.factor_info, g.factor_kind)
    )


def _assert_columns(g: PoseGraph, expected: tuple[np.ndarray, ...]) -> None:
    got = (g.factor_i, g.factor_j, g.factor_z_xyt, g.factor_info, g.factor_kind)
    for a, b in zip(got, expected, strict=True):
        np.testing.assert_array_equal(a, b)


def test_a_copy_shares_the_factor_columns_and_copies_the_poses():
    g = _chain()
    c = g.copy()
    assert np.shares_memory(c.factor_info, g.factor_info)
    assert not np.shares_memory(c.poses_xyt, g.poses_xyt)


@pytest.mark.parametrize(
    "change",
    [
        lambda g: g.add_factor(0, 5, [5.0, 0.0, 0.0], np.eye(3), FactorKind.LOOP),
        lambda g: g.set_factor(1, j=4, z_xyt=[3.0, 0.0, 0.1], info=2.0 * np.eye(3)),
        lambda g: g.remove_factors(np.array([True, False, True, True, False])),
        lambda g: g.remove_poses(np.array([True, True, False, True, True, True])),
        lambda g: g.set_poses(np.ones((6, 3))),
        lambda g: (g.remove_factors(np.array([True, False, True, True, True])),
                   g.add_factor(0, 2, [2.0, 0.0, 0.0], 3.0 * np.eye(3))),
    ],
)  # fmt: skip
def test_a_change_on_either_side_leaves_the_other_as_it_was(change):
    g = _chain()
    c = g.copy()
    before_cols, before_poses = _columns(g), g.poses_xyt.copy()
    change(g)
    _assert_columns(c, before_cols)
    np.testing.assert_array_equal(c.poses_xyt, before_poses)
    # And the other way round: the copy changed, the original kept.
    g = _chain()
    c = g.copy()
    change(c)
    _assert_columns(g, before_cols)
    np.testing.assert_array_equal(g.poses_xyt, before_poses)


def test_set_factor_rewrites_one_factor_and_checks_its_indices():
    g = _chain()
    version = g.structure_version
    g.set_factor(2, j=5, z_xyt=[1.0, 2.0, 0.3], info=4.0 * np.eye(3))
    assert g.factor_j[2] == 5 and g.structure_version > version
    np.testing.assert_array_equal(g.factor_z_xyt[2], [1.0, 2.0, 0.3])
    np.testing.assert_array_equal(g.factor_info[2], 4.0 * np.eye(3))
    with pytest.raises(IndexError):
        g.set_factor(9, info=np.eye(3))
    with pytest.raises(IndexError):
        g.set_factor(0, j=6)


def test_a_copy_wraps_the_angles_as_wrap_angle_does_bit_for_bit():
    # The copy wraps in one compiled pass; its bits must be se2.wrap_angle's, in range
    # (where (a + pi) - pi may still round) and out of it, at -pi and +pi, NaN and inf.
    from posegraph_ros.core import se2

    rng = np.random.default_rng(5)
    angles = np.concatenate(
        [
            rng.uniform(-np.pi, np.pi, 200_000),
            rng.uniform(-60.0, 60.0, 200_000),
            rng.normal(0.0, 1e-12, 1000),
            [np.pi, -np.pi, np.nextafter(-np.pi, 0.0), np.nextafter(np.pi, 4.0), 0.0, -0.0],
            [3 * np.pi, -3 * np.pi, 1e12, -1e12, np.nan, np.inf, -np.inf],
        ]
    )
    g = _chain(angles.shape[0])
    xy = rng.normal(size=(angles.shape[0], 2))
    g.poses_xyt[:, :2] = xy
    g.poses_xyt[:, 2] = angles  # through the view: unwrapped, as a solver result may be
    with np.errstate(invalid="ignore"):
        want = se2.wrap_angle(angles)
    c = g.copy()
    np.testing.assert_array_equal(c.poses_xyt[:, 2], want)
    np.testing.assert_array_equal(c.poses_xyt[:, :2], xy)
    assert np.isnan(c.poses_xyt[-3, 2])  # a NaN stays NaN (and inf becomes NaN), not 0

"""The incremental solver's numba chi2 and block kernels against the numpy evaluation."""

from __future__ import annotations

import numpy as np
import pytest

from posegraph_ros.core import factors, incremental_kernels
from posegraph_ros.core.graph import FactorKind, PoseGraph
from posegraph_ros.core.incremental_blocks import (
    linearize_subset,
    measurement_columns,
    subset_chi2,
    subset_measurements,
)
from posegraph_ros.core.solver import SolverOptions

RTOL = 1e-12  # the same arithmetic operation for operation (bit-equal where libm is numpy's)


def _graph(seed: int = 0, n: int = 60, m: int = 150) -> tuple[PoseGraph, np.ndarray]:
    """Random relative factors, some priors, angles near +-pi; ``(graph, poses_ext)``."""
    rng = np.random.default_rng(seed)
    g = PoseGraph()
    poses = np.column_stack([rng.normal(0, 5, n), rng.normal(0, 5, n), rng.uniform(-20, 20, n)])
    poses[:5, 2] = [np.pi, -np.pi, np.nextafter(np.pi, 0), 3.0, -3.1]
    g.add_poses(poses)
    i = rng.integers(0, n, m)
    j = rng.integers(0, n, m)
    kind = np.where(rng.random(m) < 0.1, FactorKind.PRIOR, FactorKind.LOOP).astype(np.int8)
    j = np.where(kind == FactorKind.PRIOR, i, j)
    z = np.column_stack([rng.normal(0, 2, m), rng.normal(0, 2, m), rng.uniform(-4, 4, m)])
    a = rng.normal(size=(m, 3, 3))
    info = a @ a.transpose(0, 2, 1) + 0.5 * np.eye(3)
    g.add_factors(i, j, z, info, kind)
    ext = np.vstack([poses, np.zeros((1, 3))])
    # The solver's poses: not the graph's wrapped angles, anything the step made.
    ext[:n, 2] = poses[:, 2]
    return g, ext


def _ends(g: PoseGraph) -> tuple[np.ndarray, np.ndarray]:
    fi = np.where(g.factor_kind == FactorKind.PRIOR, g.num_poses, g.factor_i).astype(np.int64)
    return fi, g.factor_j.copy()


def test_subset_chi2_is_the_evaluation_of_those_factors():
    g, ext = _graph()
    fi, fj = _ends(g)
    meas = factors.measurements_of(g)
    options = SolverOptions()
    idx = np.arange(3, g.num_factors, 4)
    out = np.full(g.num_factors, -1.0)
    subset_chi2(idx, fi, fj, meas, ext, out)

    class Ends:
        fi, fj, loop_mask = _ends(g)[0][idx], _ends(g)[1][idx], np.zeros(idx.size, bool)

    expected = factors.evaluate(Ends(), subset_measurements(meas, idx), ext, options)
    np.testing.assert_allclose(out[idx], expected.factor_chi2, rtol=RTOL, atol=0)
    untouched = np.setdiff1d(np.arange(g.num_factors), idx)
    assert np.all(out[untouched] == -1.0)  # only the subset is written


class _Linearized:
    """``linearize_into`` of factors ``fs`` into rows ``tf`` (-1: none) of a 2k-row tree store."""

    def __init__(self, fs, fi, fj, meas, ext, weights, i_first, tf):
        k, m = fs.size, fi.size
        n_rows = 2 * k
        self.values = [np.full((n_rows, 3, 3), -7.0) for _ in range(3)]
        self.values += [np.full((n_rows, 3), -7.0) for _ in range(2)]
        self.chi2, self.weights = np.full(m, -1.0), np.full(m, -1.0)
        # Every pose its own variable; a tree factor's first variable is pose i where
        # i_first, else a variable no pose has (the factor is then unary on pose j).
        var_of = np.arange(ext.shape[0], dtype=np.int64)
        fa = np.full(n_rows, -5, dtype=np.int64)
        fa[tf[tf >= 0]] = np.where(i_first, fi[fs], -5)[tf >= 0]
        tree_factor = np.full(m, -1, dtype=np.int64)
        tree_factor[fs] = tf
        self.tf = np.full(k, -3, dtype=np.int64)
        self.k, self.finite = incremental_kernels.linearize_into(
            fs, tree_factor, fi, fj, var_of, fa, ext, *measurement_columns(meas), weights,
            self.chi2, self.weights, *self.values, self.tf,
        )  # fmt: skip


@pytest.mark.parametrize("kernel", ["none", "cauchy", "dcs"])
def test_linearize_into_writes_the_numpy_blocks_in_the_tree_orientation(kernel):
    g, ext = _graph(seed=1)
    fi, fj = _ends(g)
    meas = factors.measurements_of(g)
    options = SolverOptions(robust_kernel=kernel, robust_scale=1.0)
    fs = np.arange(0, g.num_factors, 2)
    loops = g.factor_kind[fs] == FactorKind.LOOP
    ref = linearize_subset(fi[fs], fj[fs], loops, subset_measurements(meas, fs), ext, options)
    rng = np.random.default_rng(2)
    i_first = rng.random(fs.size) < 0.7
    tf = rng.permutation(2 * fs.size)[: fs.size]  # the tree rows, in no order
    tf[::9] = -1  # factors with no tree factor (on held poses only): skipped
    got = _Linearized(fs, fi, fj, meas, ext, ref.weights, i_first, tf)
    assert got.finite
    if kernel != "none":
        assert np.any(ref.weights < 0.99)  # the weights do scale some factors
    ok = tf >= 0
    assert got.k == ok.sum() and np.array_equal(got.tf[: got.k], tf[ok])  # written, in order
    first = i_first[ok, None, None]
    zero = np.zeros_like(ref.hii[ok])
    haa, hbb, hab, ga, gb = (v[tf[ok]] for v in got.values)
    for value, expected in (
        (haa, np.where(first, ref.hii[ok], ref.hjj[ok])),
        (hbb, np.where(first, ref.hjj[ok], zero)),
        (hab, np.where(first, ref.hij[ok], zero)),
        (ga, np.where(i_first[ok, None], ref.gi[ok], ref.gj[ok])),
        (gb, np.where(i_first[ok, None], ref.gj[ok], 0.0)),
    ):
        scale = np.abs(expected).max()
        np.testing.assert_allclose(value, expected, rtol=RTOL, atol=RTOL * scale)
    # The chi2 at the poses (unweighted) and the weights, at the graph factors' rows.
    np.testing.assert_allclose(got.chi2[fs[ok]], ref.chi2[ok], rtol=RTOL, atol=0)
    assert np.array_equal(got.weights[fs[ok]], ref.weights[ok])
    others = np.setdiff1d(np.arange(fi.size), fs[ok])
    assert np.all(got.chi2[others] == -1.0) and np.all(got.weights[others] == -1.0)
    untouched = np.setdiff1d(np.arange(2 * fs.size), tf[ok])
    assert all(np.all(v[untouched] == -7.0) for v in got.values)  # only rows tf written


def test_linearize_into_without_weights_is_unweighted():
    g, ext = _graph(seed=4)
    fi, fj = _ends(g)
    meas = factors.measurements_of(g)
    fs = np.arange(g.num_factors)
    first, tf = np.ones(fs.size, dtype=bool), np.arange(fs.size)
    weighted = _Linearized(fs, fi, fj, meas, ext, np.ones(fs.size), first, tf)
    plain = _Linearized(fs, fi, fj, meas, ext, np.zeros(0), first, tf)
    assert all(np.array_equal(a, b) for a, b in zip(weighted.values, plain.values, strict=True))
    assert np.all(plain.weights == 1.0)


def test_linearize_into_reports_a_non_finite_factor():
    g, ext = _graph(seed=3)
    fi, fj = _ends(g)
    info = g.factor_info[7].copy()
    info[0, 0] = np.inf
    g.set_factor(7, info=info)
    meas = factors.measurements_of(g)
    fs = np.arange(g.num_factors)
    ones, first = np.ones(fs.size), np.ones(fs.size, dtype=bool)
    assert not _Linearized(fs, fi, fj, meas, ext, ones, first, fs).finite
    others = fs[fs != 7]
    assert _Linearized(others, fi, fj, meas, ext, ones[1:], first[1:], others).finite


def test_measurements_into_writes_the_columns_of_measurements_from_bit_for_bit():
    g, _ = _graph(seed=5)
    m, lo = g.num_factors, 40
    cols = np.full((10, m + 7), -3.0)
    assert incremental_kernels.measurements_into(g.factor_z_xyt, g.factor_info, lo, cols)
    expected = factors.measurements_from(g.factor_z_xyt[lo:], g.factor_info[lo:])
    rows = (expected.z2, expected.zr0, expected.zr1, expected.neg_zr0, *expected.omega6)
    for r, values in enumerate(rows):
        assert np.array_equal(cols[r, lo:m], values), r
    assert np.all(cols[:, :lo] == -3.0) and np.all(cols[:, m:] == -3.0)  # only lo..M-1


@pytest.mark.parametrize(
    ("where", "finite"),
    # z's x, y, angle; the information's upper triangle; its lower (not used: not checked).
    [((0,), False), ((1,), False), ((2,), False), ((0, 0), False), ((1, 2), False),
     ((2, 2), False), ((2, 0), True), ((1, 0), True)],
)  # fmt: skip
def test_measurements_into_reports_a_non_finite_used_value(where, finite):
    g, _ = _graph(seed=6)
    z, info = g.factor_z_xyt.copy(), g.factor_info.copy()
    if len(where) == 1:
        z[9, where[0]] = np.inf
    else:
        info[9][where] = np.nan
    cols = np.zeros((10, g.num_factors))
    assert bool(incremental_kernels.measurements_into(z, info, 0, cols)) is finite
    # A factor before lo is not read.
    assert incremental_kernels.measurements_into(z, info, 10, cols)


def test_factor_ends_into_puts_priors_on_the_world_row_and_moves_the_kept_ones():
    g, _ = _graph(seed=7)
    m, n = g.num_factors, g.num_poses
    kind = g.factor_kind
    prior, loop = int(FactorKind.PRIOR), int(FactorKind.LOOP)
    fi_ext, is_loop = np.full(m, -9, dtype=np.int64), np.zeros(m, dtype=bool)
    lo = 70
    first = incremental_kernels.factor_ends_into(
        g.factor_i[:lo], kind[:lo], 0, n - 5, prior, loop, fi_ext, is_loop, np.zeros(0, np.int64)
    )
    assert np.array_equal(first, np.flatnonzero(kind[:lo] == prior))
    assert np.all(fi_ext[first] == n - 5) and np.all(fi_ext[lo:] == -9)
    # The rest appended with five more poses: the kept priors move to the new world row.
    new = incremental_kernels.factor_ends_into(
        g.factor_i, kind, lo, n, prior, loop, fi_ext, is_loop, first
    )
    assert np.array_equal(new, np.flatnonzero(kind == prior)[first.size :])
    assert np.array_equal(fi_ext, np.where(kind == prior, n, g.factor_i))
    assert np.array_equal(is_loop, kind == loop)


def test_move_refs_moves_the_listed_rows_to_the_estimate():
    rng = np.random.default_rng(9)
    ref, delta = rng.normal(size=(50, 3)), rng.normal(size=(50, 3))
    poses = np.array([0, 7, 8, 31, 49], dtype=np.int64)
    want_ref, want_delta = ref.copy(), delta.copy()
    want_ref[poses] += want_delta[poses]
    want_delta[poses] = 0.0
    incremental_kernels.move_refs(poses, ref, delta)
    assert np.array_equal(ref, want_ref) and np.array_equal(delta, want_delta)

"""The numeric front kernels against dense numpy linear algebra computed here."""

from __future__ import annotations

import numpy as np
import pytest

from posegraph_ros.core import front_kernels as fk

# (scalars in the front, frontal scalars): small fronts up to the 300-450-row fronts near the
# root of the 10,000-pose stream.
SIZES = [
    (6, 3),
    (24, 6),
    (60, 9),
    (150, 30),
    (200, 65),
    (330, 90),
    (450, 150),
    (700, 333),
    (450, 447),
]


def _spd(rng: np.random.Generator, d: int) -> np.ndarray:
    a = rng.standard_normal((d, d + 3))
    return a @ a.T / d + 0.1 * np.eye(d)


PAD = 64  # guard scalars each side of a packed front inside its pool
GUARD = 12345.0


def _in_pool(h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``h``'s packed lower triangle as a view into a pool guarded each side; (view, pool).

    The kernels do not check bounds: a read past the front would bring a guard value
    into the results, a write past it would change a guard.
    """
    packed = fk.pack_lower(h)
    pool = np.full(packed.shape[0] + 2 * PAD, GUARD)
    pool[PAD:-PAD] = packed
    return pool[PAD:-PAD], pool


def _guards_intact(pool: np.ndarray) -> bool:
    return bool((pool[:PAD] == GUARD).all() and (pool[-PAD:] == GUARD).all())


@pytest.mark.parametrize(("d", "nf"), SIZES)
def test_partial_cholesky_matches_numpy(d: int, nf: int) -> None:
    rng = np.random.default_rng(d + nf)
    h_full = _spd(rng, d)
    b_full = rng.standard_normal(d)
    l_ff = np.linalg.cholesky(h_full[:nf, :nf])
    l_sf = np.linalg.solve(l_ff, h_full[:nf, nf:]).T
    u = h_full[nf:, nf:] - l_sf @ l_sf.T
    y_f = np.linalg.solve(l_ff, b_full[:nf])
    # Only the packed lower triangle is read: garbage above the diagonal must not matter.
    packed, pool = _in_pool(h_full + np.triu(rng.standard_normal((d, d)), 1))
    b = b_full.copy()
    assert fk.partial_cholesky(packed, b, nf)
    assert _guards_intact(pool)
    h = fk.unpack_lower(packed, d)
    np.testing.assert_allclose(h[:nf, :nf], l_ff, rtol=0, atol=1e-11)
    np.testing.assert_allclose(h[nf:, :nf], l_sf, rtol=0, atol=1e-11)
    np.testing.assert_allclose(h[nf:, nf:], np.tril(u), rtol=0, atol=1e-10)
    np.testing.assert_allclose(b[:nf], y_f, rtol=0, atol=1e-10)
    np.testing.assert_allclose(b[nf:], b_full[nf:] - l_sf @ y_f, rtol=0, atol=1e-10)
    # Back-substitution of the frontal part given a separator solution.
    x_s = rng.standard_normal(d - nf)
    x_f = fk.back_substitute(packed, b, nf, x_s)
    np.testing.assert_allclose(x_f, np.linalg.solve(l_ff.T, y_f - l_sf.T @ x_s), atol=1e-9)


@pytest.mark.parametrize("bad", [-1.0, np.nan])
def test_partial_cholesky_rejects_indefinite_and_nan(bad: float) -> None:
    rng = np.random.default_rng(1)
    h = _spd(rng, 60)
    h[20, :] = h[:, 20] = 0.0
    h[20, 20] = bad
    assert not fk.partial_cholesky(fk.pack_lower(h), np.zeros(60), 30)


@pytest.mark.parametrize(("d", "nf"), SIZES[:-1])
def test_front_covariance_matches_inverse(d: int, nf: int) -> None:
    rng = np.random.default_rng(7 * d + nf)
    h_full = _spd(rng, d)
    sigma = np.linalg.inv(h_full)
    h, pool = _in_pool(h_full)
    assert fk.partial_cholesky(h, np.zeros(d), nf)
    s_ss = np.ascontiguousarray(sigma[nf:, nf:])
    cov = fk.front_covariance(h, nf, s_ss)
    assert _guards_intact(pool)
    np.testing.assert_allclose(cov, sigma, rtol=0, atol=1e-8 * np.abs(sigma).max())


@pytest.mark.parametrize("d", [3, 12, 48, 150])
def test_trailing_marginal_of_a_root_front_matches_inverse(d: int) -> None:
    rng = np.random.default_rng(11 * d)
    h_full = _spd(rng, d)
    sigma = np.linalg.inv(h_full)
    h, pool = _in_pool(h_full)
    assert fk.partial_cholesky(h, np.zeros(d), d)  # a root: every scalar frontal
    for r0 in sorted({0, 3 * (d // 6), d - 3}):
        block = fk.trailing_marginal(h, d, r0)
        want = sigma[r0 : r0 + 3, r0 : r0 + 3]
        np.testing.assert_allclose(block, want, rtol=0, atol=1e-9 * np.abs(want).max())
    assert _guards_intact(pool)


@pytest.mark.parametrize(("n_child", "n_sep"), [(1, 2), (3, 5), (10, 40), (30, 100)])
def test_eliminate_and_solve_two_cliques(n_child: int, n_sep: int) -> None:
    """A child clique (its separator in shuffled order, as an orphan's can be) under a root.

    The tree's solution must be the dense system's ``H x = -g``: it fails on a wrong
    scatter of the factors or of the child's Schur complement.
    """
    rng = np.random.default_rng(n_child * 1000 + n_sep)
    n = n_child + n_sep
    child_frontal = np.arange(n_child)
    sep = rng.permutation(np.arange(n_child, n))
    root_frontal = np.arange(n_child, n)
    # Factors: a unary one on every variable, pairs child-separator and among the separator.
    near = [rng.choice(sep, min(4, n_sep), replace=False) for _ in child_frontal]
    pairs = [(int(v), int(u)) for v, us in zip(child_frontal, near, strict=True) for u in us]
    pairs += [(int(a), int(b)) for a, b in rng.integers(n_child, n, (3 * n_sep, 2)) if a != b]
    fa = np.concatenate([np.arange(n), [p[0] for p in pairs]]).astype(np.int64)
    fb = np.concatenate([np.full(n, -1), [p[1] for p in pairs]]).astype(np.int64)
    t = fa.shape[0]
    blocks = rng.standard_normal((t, 3, 6))  # each factor's whitened Jacobian
    jtj = np.einsum("tri,trj->tij", blocks, blocks)  # (t, 6, 6) PSD per factor
    jtj[:n, :3, :3] += np.eye(3)  # the unary ones make H positive definite
    haa = np.ascontiguousarray(jtj[:, :3, :3])
    hbb = np.ascontiguousarray(jtj[:, 3:, 3:])
    hab = np.ascontiguousarray(jtj[:, :3, 3:])
    ga, gb = rng.standard_normal((t, 3)), rng.standard_normal((t, 3))
    h_dense = np.zeros((3 * n, 3 * n))
    g_dense = np.zeros(3 * n)
    for f in range(t):
        a, b = 3 * fa[f], 3 * fb[f]
        h_dense[a : a + 3, a : a + 3] += haa[f]
        g_dense[a : a + 3] += ga[f]
        if fb[f] >= 0:
            h_dense[b : b + 3, b : b + 3] += hbb[f]
            h_dense[a : a + 3, b : b + 3] += hab[f]
            h_dense[b : b + 3, a : a + 3] += hab[f].T
            g_dense[b : b + 3] += gb[f]
    expected = np.linalg.solve(h_dense, -g_dense).reshape(n, 3)

    nf = np.array([n_child, n_sep], dtype=np.int64)
    ns = np.array([n_sep, 0], dtype=np.int64)
    vpool = np.concatenate([child_frontal, sep, root_frontal]).astype(np.int64)
    voff = np.array([0, n], dtype=np.int64)
    d = 3 * (nf + ns)
    size = d * (d + 1) // 2  # packed lower triangles
    off = np.array([0, size[0]], dtype=np.int64)
    span = np.array([fk.rhs_span(int(a), int(b)) for a, b in zip(nf, nf + ns, strict=True)])
    roff = np.array([0, span[0]], dtype=np.int64)  # each right-hand side, then its conditional
    pool = np.full(int(size.sum()), np.nan)  # stale values must be overwritten
    rpool = np.full(int(span.sum()), np.nan)
    in_child = (fa < n_child) | ((fb >= 0) & (fb < n_child))
    fac_ids = np.concatenate([np.flatnonzero(in_child), np.flatnonzero(~in_child)]).astype(np.int64)
    fac_ptr = np.array([0, in_child.sum(), t], dtype=np.int64)
    child_ptr = np.array([0, 0, 1], dtype=np.int64)
    child_ids = np.array([0], dtype=np.int64)
    slot = np.full(n, -1, dtype=np.int64)
    bad, flops = fk.eliminate_cliques(
        np.arange(2), nf, ns, voff, off, roff, vpool, pool, rpool, child_ptr, child_ids,
        fac_ptr, fac_ids, fa, fb, haa, hbb, hab, ga, gb, slot,
    )  # fmt: skip
    assert bad == -1
    f, s = 3.0 * nf, 3.0 * ns  # Cholesky f^3/6, separator solve s f^2/2, Schur s^2 f/2
    assert flops == pytest.approx(float((f**3 / 6 + s * f**2 / 2 + s**2 * f / 2).sum()))
    assert (slot == -1).all()
    delta = np.zeros((n, 3))
    alive = np.ones(2, dtype=np.bool_)
    forced = np.zeros(2, dtype=np.bool_)
    changed = np.full(n, -1, dtype=np.int64)
    solved, n_changed = fk.solve_tree(
        2, 0, alive, nf, ns, voff, roff, vpool, rpool, delta, 1e-4, forced, changed,
        np.array([1, -1], dtype=np.int64),
    )  # fmt: skip
    assert solved == 2
    # Every variable moved from zero, each listed once.
    assert sorted(changed[:n_changed].tolist()) == list(range(n))
    np.testing.assert_allclose(delta, expected, rtol=0, atol=1e-9 * np.abs(expected).max())

"""SE(2) against published expected values (GTSAM testPose2, manif) and GTSAM 4.3.0 output."""

import json
from pathlib import Path

import numpy as np
import pytest
import se2_lie

from posegraph_ros.core import factors, se2

# Reference values computed on other machines (run again by test/other_cpu.py).
pytestmark = pytest.mark.reproducibility

DATA = Path(__file__).parent / "data"
PUBLISHED = json.loads((DATA / "se2_published_cases.json").read_text())["cases"]
REFERENCE = json.loads((DATA / "se2_gtsam_reference_seed0.json").read_text())["cases"]


def assert_pose_close(actual, expected, tol):
    """Poses equal with angles compared modulo 2*pi (cases sit at +-pi)."""
    actual, expected = np.asarray(actual, float), np.asarray(expected, float)
    scale = max(1.0, float(np.abs(expected[..., :2]).max()))
    np.testing.assert_allclose(actual[..., :2], expected[..., :2], atol=tol * scale, rtol=0)
    dtheta = se2.wrap_angle(actual[..., 2] - expected[..., 2])
    np.testing.assert_allclose(dtheta, 0.0, atol=tol)


def _published_value(case):
    op = case["op"]
    a = np.asarray(case.get("a", [0, 0, 0]), float)
    if op == "retract":
        return se2_lie.lie_retract(a, np.asarray(case["xi"]))[0]
    if op == "Expmap":
        return se2_lie.expmap(np.asarray(case["xi"]))[0]
    if op == "Logmap":
        return se2_lie.logmap(a)[0]
    if op == "localCoordinates":
        return se2_lie.local_coordinates(a, np.asarray(case["b"]))[0]
    if op in ("transformFrom", "transformTo"):
        fn = se2_lie.transform_from if op == "transformFrom" else se2_lie.transform_to
        return fn(a, np.asarray(case["point"], float))
    if op == "inverse_then_transformFrom":
        return se2_lie.transform_from(se2.inverse(a), np.asarray(case["point"], float))[0][0]
    if op == "matrix_of_inverse":
        return se2.v2t(se2.inverse(a))
    if op == "inverse":
        return se2.inverse(a)
    b = case["b"]
    if isinstance(b, str):  # "compose(a,[dx,dy,dth])"
        b = se2.compose(a, json.loads(b.split(",", 1)[1].rstrip(")")))
    b = np.asarray(b, float)
    return se2.compose(a, b) if op == "compose" else se2.between(a, b)


@pytest.mark.parametrize("case", PUBLISHED, ids=lambda c: f"{c['op']}:{c['test'][:30]}")
def test_published_cases(case):
    value = _published_value(case)
    tol = case["tol"]
    op = case["op"]
    if "expected_angle_only" in case:
        assert abs(se2.wrap_angle(value[2] - case["expected_angle_only"])) < tol
    elif op in ("transformFrom", "transformTo"):
        q, h_pose, h_point = value
        np.testing.assert_allclose(q[0], case["expected"], atol=tol)
        if "H_pose" in case:
            np.testing.assert_allclose(h_pose[0], case["H_pose"], atol=tol)
            np.testing.assert_allclose(h_point[0], case["H_point"], atol=tol)
    elif op in ("inverse_then_transformFrom", "matrix_of_inverse"):
        np.testing.assert_allclose(value, case["expected"], atol=tol)
    else:
        assert_pose_close(value, case["expected"], tol)
    if "H1" in case:
        a, b = np.asarray(case["a"], float), np.asarray(case["b"], float)
        jac = se2_lie.compose_jacobians if op == "compose" else se2_lie.between_jacobians
        h1, h2 = jac(a, b)
        np.testing.assert_allclose(h1[0], case["H1"], atol=tol)
        np.testing.assert_allclose(h2[0], case["H2"], atol=tol)


def _stack(key):
    return np.array([c[key] for c in REFERENCE], dtype=float)


A, B, XI, Z = _stack("a"), _stack("b"), _stack("xi"), _stack("z")
POINTS = _stack("point")
# GTSAM's own Exp/Log lose ~3e-8 for tiny omega (its suggested tolerance note); scale by |t|.
SCALE = np.maximum(1.0, np.abs(np.concatenate([A[:, :2], B[:, :2]], 1)).max(1))
TOL = np.where(np.abs(XI[:, 2]) < 1e-6, 1e-7, 1e-9)[:, None] * SCALE[:, None]


def _assert_batch(actual, key, tol=TOL, angle_col=True):
    expected = _stack(key)
    diff = actual - expected
    if angle_col:
        diff[:, 2] = se2.wrap_angle(diff[:, 2])
    bad = np.abs(diff) > tol
    assert not bad.any(), f"{key}: {np.argwhere(bad)[:5]} max {np.abs(diff).max()}"


def test_reference_group_operations():
    _assert_batch(se2.compose(A, B), "compose")
    _assert_batch(se2.between(A, B), "between")
    _assert_batch(se2.inverse(A), "inverse_a")
    _assert_batch(se2_lie.logmap(A), "logmap_a")
    _assert_batch(se2_lie.expmap(XI), "expmap_xi")
    _assert_batch(se2_lie.local_coordinates(A, B), "local_coordinates_a_b")
    _assert_batch(se2_lie.lie_retract(A, XI), "retract_a_xi")


def test_reference_transforms_and_adjoint():
    q_from, h_pose_from, h_point_from = se2_lie.transform_from(A, POINTS)
    q_to, h_pose_to, h_point_to = se2_lie.transform_to(A, POINTS)
    tol = 1e-9 * SCALE[:, None] * 10
    _assert_batch(q_from, "transform_from_a_point", tol, angle_col=False)
    _assert_batch(q_to, "transform_to_a_point", tol, angle_col=False)
    for actual, key in [
        (h_pose_from, "transform_from_H_pose"),
        (h_point_from, "transform_from_H_point"),
        (h_pose_to, "transform_to_H_pose"),
        (h_point_to, "transform_to_H_point"),
        (se2_lie.adjoint_map(A), "adjoint_map_a"),
    ]:
        np.testing.assert_allclose(actual, _stack(key), atol=1e-7 * SCALE.max(), err_msg=key)


def test_reference_jacobians():
    jac_tol = 1e-7
    h1, h2 = se2_lie.compose_jacobians(A, B)
    np.testing.assert_allclose(h1, _stack("compose_H1"), atol=jac_tol * SCALE.max())
    np.testing.assert_allclose(h2, _stack("compose_H2"), atol=jac_tol)
    h1, h2 = se2_lie.between_jacobians(A, B)
    np.testing.assert_allclose(h1, _stack("between_H1"), atol=jac_tol * SCALE.max())
    np.testing.assert_allclose(h2, _stack("between_H2"), atol=jac_tol)
    # GTSAM drops the O(omega * |v|) terms for |omega| < 1e-4 (ours agree with central
    # differences there: test_lie_jacobians_central_differences).
    big = np.abs(XI[:, 2]) > 1e-4
    np.testing.assert_allclose(
        se2_lie.expmap_derivative(XI)[big], _stack("expmap_xi_H")[big], atol=jac_tol
    )
    # Log's Jacobian is singular at +-pi; for |omega| < 1e-4 GTSAM switches to a
    # first-order approximation that is off by up to 1e-4 (our values agree with
    # central differences there, checked in test_lie_jacobians_central_differences).
    ok = (np.abs(A[:, 2]) < np.pi - 1e-3) & (np.abs(A[:, 2]) > 1e-4)
    np.testing.assert_allclose(
        se2_lie.logmap_derivative(A)[ok], _stack("logmap_a_H")[ok], atol=1e-6 * SCALE.max()
    )


def test_reference_between_factor():
    r, h_a, h_b = se2_lie.between_factor_error(A, B, Z)
    _assert_batch(r, "between_factor_residual")
    ok = np.abs(r[:, 2]) > 1e-4  # GTSAM's small-angle LogmapDerivative, see above
    np.testing.assert_allclose(h_a[ok], _stack("between_factor_H_a")[ok], atol=1e-6 * SCALE.max())
    np.testing.assert_allclose(h_b[ok], _stack("between_factor_H_b")[ok], atol=1e-6)
    np.testing.assert_allclose(
        0.5 * (r**2).sum(1), _stack("between_factor_error_0.5_r2"), rtol=1e-6, atol=1e-12
    )


def test_wrap_angle_range_and_pi():
    theta = np.linspace(-20, 20, 10001)
    w = se2.wrap_angle(theta)
    assert np.all(w > -np.pi) and np.all(w <= np.pi)
    np.testing.assert_allclose(np.sin(w), np.sin(theta), atol=1e-12)
    assert se2.wrap_angle(np.pi) == pytest.approx(np.pi)
    assert se2.wrap_angle(-np.pi) == pytest.approx(np.pi)


def test_wrap_angle_fast_path_gives_the_bits_of_the_mod_formula():
    """Angles already in range skip np.mod; every result is still the formula's, bit for bit."""

    def formula(theta):
        wrapped = np.mod(theta + np.pi, 2.0 * np.pi) - np.pi
        return np.where(wrapped <= -np.pi, wrapped + 2.0 * np.pi, wrapped)

    rng = np.random.default_rng(5)
    edges = [0.0, -0.0, np.pi, -np.pi, 1e-300, -1e-17, np.nextafter(np.pi, 0.0)]
    edges += [np.nextafter(-np.pi, 0.0), np.nextafter(np.pi, 4.0), np.nextafter(-np.pi, -4.0)]
    cases = [
        rng.uniform(-np.pi, np.pi, 5000),  # in range, not yet wrapped once
        formula(rng.uniform(-30.0, 30.0, 5000)),  # wrapped already (a solver's estimate)
        rng.uniform(-np.pi, np.pi, 5000) * rng.choice([1e-18, 1e-9, 1.0], 5000),
        np.concatenate([rng.uniform(-np.pi, np.pi, 100), edges]),
        np.array([0.5, np.nan, -0.5]),
        np.concatenate([rng.uniform(-np.pi, np.pi, 3000), [7.0, -9.5, 40.0]]),  # a few out
        rng.uniform(-30.0, 30.0, (40, 3)),
    ]
    for theta in cases:
        got = se2.wrap_angle(theta)
        assert got.shape == theta.shape
        np.testing.assert_array_equal(got.view(np.int64), formula(theta).view(np.int64))


def test_v2t_t2v_and_group_identities():
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=(50, 3)) * 3, rng.normal(size=(50, 3)) * 3
    a[:, 2], b[:, 2] = se2.wrap_angle(a[:, 2]), se2.wrap_angle(b[:, 2])
    assert_pose_close(se2.t2v(se2.v2t(a)), a, 1e-12)
    assert_pose_close(se2.t2v(se2.v2t(a) @ se2.v2t(b)), se2.compose(a, b), 1e-12)
    assert_pose_close(se2.compose(a, se2.inverse(a)), np.zeros_like(a), 1e-12)
    assert_pose_close(se2.compose(a, se2.between(a, b)), b, 1e-12)
    assert_pose_close(se2_lie.expmap(se2_lie.logmap(a)), a, 1e-12)


def _central_difference(fn, x, h=1e-6):
    cols = []
    for k in range(3):
        d = np.zeros(3)
        d[k] = h
        diff = fn(x + d) - fn(x - d)
        diff[:, 2] = se2.wrap_angle(diff[:, 2])
        cols.append(diff / (2 * h))
    return np.stack(cols, axis=2)


def test_edge_jacobians_match_central_differences():
    rng = np.random.default_rng(7)
    xi, xj, z = (rng.normal(size=(200, 3)) * [5, 5, 3] for _ in range(3))
    e, ji, jj = factors.edge_error_jacobians(xi, xj, z)
    np.testing.assert_allclose(e, se2.edge_error(xi, xj, z), atol=1e-12)
    num_i = _central_difference(lambda x: se2.edge_error(x, xj, z), xi)
    num_j = _central_difference(lambda x: se2.edge_error(xi, x, z), xj)
    np.testing.assert_allclose(ji, num_i, atol=1e-6)
    np.testing.assert_allclose(jj, num_j, atol=1e-6)


def test_prior_jacobian_matches_central_differences():
    rng = np.random.default_rng(8)
    x, z = (rng.normal(size=(100, 3)) * [5, 5, 3] for _ in range(2))
    e, jac = factors.prior_error_jacobian(x, z)
    np.testing.assert_allclose(e, se2.between(z, x), atol=1e-12)
    num = _central_difference(lambda p: se2.between(z, p), x)
    np.testing.assert_allclose(jac, num, atol=1e-6)


def test_interpolate_endpoints_and_short_arc():
    a = np.array([[0.0, 0.0, np.pi - 0.1]])
    b = np.array([[2.0, 4.0, -np.pi + 0.1]])
    assert_pose_close(se2.interpolate(a, b, [0.0]), a, 1e-12)
    assert_pose_close(se2.interpolate(a, b, [1.0]), b, 1e-12)
    mid = se2.interpolate(a, b, [0.5])
    assert_pose_close(mid, [[1.0, 2.0, np.pi]], 1e-12)


def _lie_central_difference(fn, x, h=1e-6):
    """Right-Jacobian by central differences: d fn(x * Exp(d)) / d d."""
    cols = []
    for k in range(3):
        d = np.zeros((len(x), 3))
        d[:, k] = h
        diff = se2_lie.local_coordinates(
            fn(se2_lie.lie_retract(x, -d)), fn(se2_lie.lie_retract(x, d))
        )
        cols.append(diff / (2 * h))
    return np.stack(cols, axis=2)


def test_lie_jacobians_central_differences():
    rng = np.random.default_rng(11)
    a, b, z = (rng.normal(size=(100, 3)) * [3, 3, 1] for _ in range(3))
    a[:5, 2] = [0.0, 1e-9, 1e-7, -1e-5, 3e-5]  # small-angle branches
    h1, h2 = se2_lie.between_jacobians(a, b)
    np.testing.assert_allclose(
        h1, _lie_central_difference(lambda x: se2.between(x, b), a), atol=1e-6
    )
    np.testing.assert_allclose(
        h2, _lie_central_difference(lambda x: se2.between(a, x), b), atol=1e-6
    )
    num = np.stack(
        [
            (se2_lie.logmap(se2_lie.lie_retract(a, d)) - se2_lie.logmap(se2_lie.lie_retract(a, -d)))
            / 2e-6
            for d in np.eye(3)[:, None, :] * 1e-6 * np.ones((1, len(a), 1))
        ],
        axis=2,
    )
    np.testing.assert_allclose(se2_lie.logmap_derivative(a), num, atol=1e-5)
    _r, h_a, _h_b = se2_lie.between_factor_error(a, b, z)
    res = lambda x, y: se2_lie.between_factor_error(x, y, z)[0]  # noqa: E731
    num_a = np.stack(
        [
            (res(se2_lie.lie_retract(a, d), b) - res(se2_lie.lie_retract(a, -d), b)) / 2e-6
            for d in np.eye(3)[:, None, :] * 1e-6 * np.ones((1, len(a), 1))
        ],
        axis=2,
    )
    np.testing.assert_allclose(h_a, num_a, atol=1e-5)


def test_expmap_derivative_central_differences():
    rng = np.random.default_rng(12)
    xi = rng.normal(size=(60, 3)) * [3, 3, 1]
    xi[:6, 2] = [0.0, 1e-9, 1e-7, -1e-5, 3e-4, -9e-4]  # both sides of the series switch
    base = se2_lie.expmap(xi)
    num = np.stack(
        [
            (
                se2_lie.local_coordinates(base, se2_lie.expmap(xi + d))
                - se2_lie.local_coordinates(base, se2_lie.expmap(xi - d))
            )
            / 2e-6
            for d in np.eye(3)[:, None, :] * 1e-6 * np.ones((1, len(xi), 1))
        ],
        axis=2,
    )
    np.testing.assert_allclose(se2_lie.expmap_derivative(xi), num, atol=1e-6)

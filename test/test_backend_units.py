"""Units under the Backend: odometry buffer, covariance helpers, keyframe chain."""

import math

import numpy as np
import pytest

from posegraph_ros.backend import covariance as cv
from posegraph_ros.backend import keyframes as kf
from posegraph_ros.backend.odom_buffer import OdomBuffer
from posegraph_ros.core import se2


def test_buffer_interpolates_exact_stamp_and_travel():
    buf = OdomBuffer(max_count=100)
    buf.append(100, np.array([0.0, 0.0, 0.0]))
    buf.append(200, np.array([1.0, 0.0, 0.5]))
    buf.append(300, np.array([1.0, 2.0, 0.5]))
    pose, travel = buf.lookup(250)
    np.testing.assert_allclose(pose, [1.0, 1.0, 0.5])
    np.testing.assert_allclose(travel, [2.0, 0.5])
    pose, travel = buf.lookup(200)
    np.testing.assert_array_equal(pose, [1.0, 0.0, 0.5])
    np.testing.assert_allclose(travel, [1.0, 0.5])
    assert buf.lookup(99) is None and buf.lookup(301) is None


def test_buffer_interpolates_by_the_time_fraction_off_centre():
    buf = OdomBuffer(max_count=10)
    buf.append(1_000, np.array([0.0, 0.0, 0.0]))
    buf.append(2_000, np.array([4.0, -2.0, 0.8]))
    # A quarter of the way in time: a quarter of the translation and of the turn.
    pose, travel = buf.lookup(1_250)
    np.testing.assert_allclose(pose, [1.0, -0.5, 0.2], rtol=0, atol=1e-12)
    np.testing.assert_allclose(travel, [0.25 * math.hypot(4.0, 2.0), 0.2], rtol=0, atol=1e-12)
    pose, _ = buf.lookup(1_900)
    np.testing.assert_allclose(pose, [3.6, -1.8, 0.72], rtol=0, atol=1e-12)


def test_buffer_heading_interpolates_along_short_arc():
    buf = OdomBuffer(max_count=10)
    buf.append(0 + 1, np.array([0.0, 0.0, math.pi - 0.1]))
    buf.append(100 + 1, np.array([0.0, 0.0, -math.pi + 0.1]))
    pose, travel = buf.lookup(51)
    assert abs(abs(pose[2]) - math.pi) < 1e-12
    assert travel[1] == pytest.approx(0.1)  # half of the 0.2 rad turned


def test_buffer_bounded_by_count_and_age_across_compaction():
    buf = OdomBuffer(max_count=50, max_age_ns=1000)
    for k in range(1, 1000):
        buf.append(k * 100, np.array([float(k), 0.0, 0.0]))
        assert len(buf) <= 50
    # Age limit: 1000 ns at 100 ns per message keeps 11 messages.
    assert len(buf) == 11
    assert buf.first_stamp_ns == 99_900 - 1000
    assert buf.lookup(98_800) is None
    np.testing.assert_allclose(buf.lookup(99_850)[0], [998.5, 0.0, 0.0])
    restored = OdomBuffer(max_count=50, max_age_ns=1000)
    restored.restore(buf.to_dict())
    assert len(restored) == len(buf)
    np.testing.assert_array_equal(restored.lookup(99_850)[0], buf.lookup(99_850)[0])


def test_information_and_covariance_are_inverse_and_rotate_translation():
    cov = np.array([[0.09, 0.01, 0.002], [0.01, 0.0004, 0.0001], [0.002, 0.0001, 0.0009]])
    theta = 1.1
    info = cv.information_from_covariance(cov, theta)
    np.testing.assert_allclose(cv.covariance_from_information(info, theta), cov, rtol=1e-10)
    r = np.eye(3)
    r[:2, :2] = se2.rot2(theta)
    np.testing.assert_allclose(np.linalg.inv(info), r.T @ cov @ r, rtol=1e-10)


def test_frame_rule_over_n_headings_is_the_one_heading_rule_per_row():
    rng = np.random.default_rng(11)
    theta = rng.uniform(-np.pi, np.pi, 20)
    a = rng.normal(size=(20, 3, 3))
    cov = a @ a.transpose(0, 2, 1) + 0.1 * np.eye(3)
    info = cv.information_from_covariance(cov, theta)
    back = cv.covariance_from_information(info, theta)
    assert info.shape == back.shape == (20, 3, 3)
    for k in range(20):
        np.testing.assert_allclose(
            info[k], cv.information_from_covariance(cov[k], float(theta[k])), rtol=1e-12
        )
        np.testing.assert_allclose(cv.rotation_blocks(theta)[k], cv.rotation_block(theta[k]))
    np.testing.assert_allclose(back, cov, rtol=1e-9)


def test_compound_covariance_matches_numeric_jacobians():
    a = np.array([0.5, -0.2, 0.7])
    b = np.array([1.2, 0.4, -0.3])
    cov_a = np.diag([0.01, 0.02, 0.003])
    cov_b = np.array([[0.02, 0.005, 0.0], [0.005, 0.01, 0.001], [0.0, 0.001, 0.004]])
    eps = 1e-7
    ja, jb = np.zeros((3, 3)), np.zeros((3, 3))
    for k in range(3):
        d = np.zeros(3)
        d[k] = eps
        ja[:, k] = (se2.compose(a + d, b) - se2.compose(a - d, b)) / (2 * eps)
        jb[:, k] = (se2.compose(a, b + d) - se2.compose(a, b - d)) / (2 * eps)
    expected = ja @ cov_a @ ja.T + jb @ cov_b @ jb.T
    np.testing.assert_allclose(cv.compound_covariance(a, cov_a, b, cov_b), expected, rtol=1e-6)


def test_sanitize_covariance_policy():
    floor = 1e-9
    assert cv.sanitize_covariance(None, floor) == (None, "")
    assert cv.sanitize_covariance(np.zeros((3, 3)), floor) == (None, "")
    assert cv.sanitize_covariance(np.diag([1.0, -1.0, 1.0]), floor) == (None, "")
    assert cv.sanitize_covariance(np.eye(2), floor)[1] == "malformed_covariance"
    assert cv.sanitize_covariance("nonsense", floor)[1] == "malformed_covariance"
    bad = np.eye(3)
    bad[1, 2] = np.inf
    assert cv.sanitize_covariance(bad, floor)[1] == "nonfinite_covariance"
    asym = np.array([[1.0, 0.2, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    cov, why = cv.sanitize_covariance(asym, floor)
    assert why == "" and np.array_equal(cov, cov.T) and cov[0, 1] == pytest.approx(0.1)
    # Indefinite (positive diagonal): eigenvalues raised to the floor.
    indefinite = np.array([[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    cov, why = cv.sanitize_covariance(indefinite, floor)
    assert why == "" and np.linalg.eigvalsh(cov).min() >= floor * (1 - 1e-6)
    # Tiny but positive definite: also floored, so the information stays bounded.
    tiny = np.diag([1e-15, 1.0, 1.0])
    cov, _ = cv.sanitize_covariance(tiny, floor)
    assert np.linalg.eigvalsh(cov).min() == pytest.approx(floor)
    good = np.diag([0.1, 0.2, 0.3])
    np.testing.assert_array_equal(cv.sanitize_covariance(good, floor)[0], good)


def test_split_fraction_by_motion_then_time():
    t = (np.array([0.0, 0.0]), np.array([1.0, 0.5]), np.array([3.0, 1.0]))
    assert kf.split_fraction(*t, 0, 10, 100) == pytest.approx(1.5 / 4.0)
    still = (np.zeros(2), np.zeros(2), np.zeros(2))
    assert kf.split_fraction(*still, 0, 25, 100) == pytest.approx(0.25)
    assert 0.0 < kf.split_fraction(*still, 0, 0, 100) < 0.01


def test_wrap_scalar_matches_vectorized_wrap():
    angles = np.concatenate([np.linspace(-20, 20, 2001), [math.pi, -math.pi, 3 * math.pi]])
    scalar = np.array([se2.wrap_scalar(float(a)) for a in angles])
    np.testing.assert_allclose(scalar, se2.wrap_angle(angles), atol=1e-12)
    assert se2.wrap_scalar(0.2) == 0.2  # in range: bit-exact


def test_keyframe_chain_insert_keeps_order():
    chain = kf.KeyframeChain()
    for k in range(100):
        chain.append(10 * k, k, k - 1)
    chain.insert(50, 495, 100, 777)
    assert len(chain) == 101
    assert np.all(np.diff(chain.stamps_ns) > 0)
    assert chain.indices[50] == 100 and chain.next_factor[50] == 777
    assert chain.indices[51] == 50 and chain.tail_index == 99

"""Pose priors in frames other than map_frame: moved by prior_frames, else refused by name."""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest

from posegraph_ros.backend import Backend
from posegraph_ros.backend.config import Config, ConfigError
from posegraph_ros.core.graph import FactorKind

T0 = 1_700_000_000_000_000_000
STEP = 100_000_000
EVERY = {"min_translation_m": 0.0, "min_rotation_rad": 0.0}


def _backend(**params) -> Backend:
    backend = Backend(Config.from_dict({**EVERY, **params}).backend_part(), logging.getLogger("t"))
    for k in range(6):
        backend.add_odometry(T0 + k * STEP, [0.5 * k, 0.0, 0.0])
    return backend


def _last_prior(backend: Backend) -> tuple[np.ndarray, np.ndarray]:
    graph = backend.graph_snapshot()
    k = np.flatnonzero(graph.factor_kind == FactorKind.PRIOR)[-1]
    return graph.factor_z_xyt[k], graph.factor_info[k]


def test_prior_in_a_listed_frame_is_moved_into_the_map() -> None:
    # Frame "gps" sits at (10, 5) in the map, turned by +90 deg.
    backend = _backend(prior_frames=[f"gps 10 5 {math.pi / 2}"])
    cov = np.diag([0.01, 0.04, 0.0])  # x/y known in gps axes, yaw unknown
    status = backend.add_pose_prior(T0 + 3 * STEP, [1.0, 0.0, 0.0], cov, frame_id="gps")
    assert status.accepted, status
    z, info = _last_prior(backend)
    # (1, 0) in gps is 1 m along gps x = map +y from (10, 5): (10, 6), heading pi/2.
    np.testing.assert_allclose(z, [10.0, 6.0, math.pi / 2], atol=1e-12)
    # Map-frame covariance: gps x variance now on map y and vice versa; yaw still free.
    # The factor's information is that of the map-frame position error d = p - z:
    # d^T Omega_xy d must equal d^T diag(1/0.04, 1/0.01) d.
    rng = np.random.default_rng(0)
    for d in rng.normal(size=(5, 2)):
        rot = np.array([[0.0, 1.0], [-1.0, 0.0]])  # R(z_theta)^T: the residual's frame
        e = rot @ d
        assert e @ info[:2, :2] @ e == pytest.approx(d @ np.diag([25.0, 100.0]) @ d)
    assert info[2, 2] == 0.0
    backend.optimize()
    stamps, poses = backend.path()
    k = int(np.flatnonzero(stamps == T0 + 3 * STEP)[0])
    np.testing.assert_allclose(poses[k, :2], [10.0, 6.0], atol=1e-3)


def test_prior_in_an_unlisted_frame_is_refused_naming_the_parameters(caplog) -> None:
    caplog.set_level(logging.WARNING)
    backend = _backend(prior_frames=["gps 0 0 0"])
    status = backend.add_pose_prior(T0 + 2 * STEP, [1.0, 0.0, 0.0], None, frame_id="utm")
    assert not status.accepted and status.reason == "wrong_frame"
    assert backend.diagnostics()["rejected"]["pose_prior"] == {"wrong_frame": 1}
    assert "map_frame" in caplog.text
    assert "prior_frames: ['utm X Y YAW']" in caplog.text
    # A prior in map_frame itself is untouched by prior_frames.
    assert backend.add_pose_prior(T0 + 2 * STEP, [1.0, 0.0, 0.0], None, frame_id="/map").accepted
    z, _ = _last_prior(backend)
    np.testing.assert_allclose(z, [1.0, 0.0, 0.0])


@pytest.mark.parametrize(
    ("entries", "fragment"),
    [
        (["gps 1 2"], "expected 'FRAME X Y YAW'"),
        (["gps 1 2 yaw"], "expected 'FRAME X Y YAW'"),
        (["map 0 0 0"], "names map_frame"),
        (["a 0 0 0", "/a 1 1 1"], "listed twice"),
        (["gps 1 nan 0"], "finite"),
    ],
)
def test_bad_prior_frames_entries_name_the_parameter(entries, fragment) -> None:
    with pytest.raises(ConfigError, match="prior_frames") as err:
        Config.from_dict({"prior_frames": entries})
    assert fragment in str(err.value)

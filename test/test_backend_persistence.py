"""Backend save/load: atomic files, exact round trip, resume, bad files."""

import json
import os

import numpy as np
import pytest
from test_backend import loop_backend, make, square_odometry, stamp, tick

from posegraph_ros.backend.backend import Backend, PersistenceError
from posegraph_ros.backend.config import Config
from posegraph_ros.core import g2o
from posegraph_ros.core.graph import FactorKind


def saved_backend(tmp_path):
    b, _ = loop_backend()
    b.optimize()
    # A closure still waiting for odometry must survive the save too.
    assert b.add_loop_closure(stamp(10), stamp(81), np.zeros(3)).queued
    path = tmp_path / "run.g2o"
    b.save(path)
    return b, path


def test_save_writes_g2o_and_sidecar_readable_by_g2o_reader(tmp_path):
    b, path = saved_backend(tmp_path)
    assert path.exists() and (tmp_path / "run.g2o.json").exists()
    data = g2o.read_graph(path)
    g = b.graph_snapshot()
    np.testing.assert_array_equal(data.graph.poses_xyt, g.poses_xyt)
    np.testing.assert_array_equal(data.graph.factor_z_xyt, g.factor_z_xyt)
    np.testing.assert_array_equal(data.graph.factor_info, g.factor_info)
    side = json.loads((tmp_path / "run.g2o.json").read_text())
    assert side["graph"]["stamps_ns"] == g.stamps_ns.tolist()
    assert side["parameters"] == b.config.to_dict()
    assert len(side["pending"]) == 1
    # No temporary files are left behind.
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.g2o", "run.g2o.json"]


def test_load_round_trip_is_exact(tmp_path):
    b, path = saved_backend(tmp_path)
    restored = Backend(b.config)
    restored.load(path)
    for a, c in zip(b.path(), restored.path(), strict=True):
        np.testing.assert_array_equal(a, c)
    np.testing.assert_array_equal(b.map_to_odom(), restored.map_to_odom())
    ga, gb = b.graph_snapshot(), restored.graph_snapshot()
    np.testing.assert_array_equal(ga.factor_kind, gb.factor_kind)
    np.testing.assert_array_equal(ga.stamps_ns, gb.stamps_ns)
    np.testing.assert_array_equal(b.odom_poses(), restored.odom_poses())
    assert restored.diagnostics()["loop_queue"] == 1
    assert restored.diagnostics()["received"] == b.diagnostics()["received"]


def test_resume_continues_like_uninterrupted_run(tmp_path):
    b, path = saved_backend(tmp_path)
    restored = Backend.from_file(path, b.config)
    more = square_odometry(120)[80:]
    for backend in (b, restored):
        for k, pose in enumerate(more):
            assert backend.add_odometry(stamp(80 + k), pose).accepted
        backend.add_loop_closure(stamp(20), stamp(100), np.zeros(3))
        backend.optimize()
    for a, c in zip(b.path(), restored.path(), strict=True):
        np.testing.assert_allclose(a, c, atol=1e-9)
    # The queued closure was applied in both.
    assert restored.diagnostics()["loop_factors"] == b.diagnostics()["loop_factors"] == 4
    assert restored.diagnostics()["loop_queue"] == 0


def test_load_path_parameter_resumes_and_bad_file_starts_clean(tmp_path):
    b, path = saved_backend(tmp_path)
    resumed = Backend(Config.from_dict({**b.config.to_dict(), "load_path": str(path)}))
    assert resumed.resume_from_load_path()
    assert resumed.num_poses == b.num_poses
    missing = Backend(Config(load_path=str(tmp_path / "nope.g2o")))
    assert not missing.resume_from_load_path()
    assert missing.num_poses == 0


@pytest.mark.parametrize(
    "damage", ["truncate", "garbage", "wrong_format", "inconsistent", "stamp_past_int64"]
)
def test_corrupted_save_raises_clear_error_and_keeps_state(tmp_path, damage):
    _, path = saved_backend(tmp_path)
    side = tmp_path / "run.g2o.json"
    text = side.read_text()
    if damage == "truncate":
        side.write_text(text[: len(text) // 2])
    elif damage == "garbage":
        side.write_bytes(os.urandom(200))
    elif damage == "wrong_format":
        side.write_text(json.dumps({"format": "something else"}))
    elif damage == "stamp_past_int64":  # found by the fuzz test: an OverflowError escaped
        record = json.loads(text)
        record["graph"]["stamps_ns"][0] = 10 * 2**63
        side.write_text(json.dumps(record))
    else:
        record = json.loads(text)
        record["chain_indices"] = record["chain_indices"][:-3]
        side.write_text(json.dumps(record))
    target = make()
    target.add_odometry(stamp(0), np.zeros(3))
    with pytest.raises(PersistenceError):
        target.load(path)
    assert target.num_poses == 1  # untouched


def test_failed_write_leaves_previous_save_intact(tmp_path, monkeypatch):
    b, path = saved_backend(tmp_path)
    before = (tmp_path / "run.g2o.json").read_bytes()
    b.add_odometry(stamp(81), square_odometry(82)[81])

    def broken(*_args, **_kwargs):
        raise OSError("disk full")

    monkeypatch.setattr("posegraph_ros.backend.persistence.json.dumps", broken)
    with pytest.raises(OSError):
        b.save(path)
    assert (tmp_path / "run.g2o.json").read_bytes() == before
    assert Backend.from_file(path, b.config).num_poses > 0


def test_autosave_in_tick(tmp_path):
    path = tmp_path / "auto.g2o"
    b = make(autosave_period_sec=2.0, save_path=str(path))
    poses = square_odometry(60)
    for k, pose in enumerate(poses):
        b.add_odometry(stamp(k), pose)
        tick(b, stamp(k))
    assert path.exists()
    saved = Backend.from_file(path, b.config)
    # Saved at most 2 s (20 messages) before the end.
    assert saved.diagnostics()["latest_stamp_ns"] >= stamp(59 - 20)
    kinds = saved.graph_snapshot().factor_kind
    assert kinds[0] == FactorKind.PRIOR

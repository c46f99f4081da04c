"""Crash safety: autosave, atomic writes, corrupted saves, and a kill in the middle of a stream.

Back-end level: the "kill" discards the Backend object right after some event;
the restart loads the last autosave. Process level: ``posegraph-node`` is
SIGKILLed while odometry and loop closures stream in over DDS, restarted with
``load_path`` and fed the rest.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_backend import square_odometry, stamp, tick

from posegraph_ros.backend import persistence
from posegraph_ros.backend.backend import Backend, PersistenceError
from posegraph_ros.backend.config import Config
from posegraph_ros.core import se2

STREAM_CONFIG = {
    "min_translation_m": 0.3,
    "min_rotation_rad": 0.3,
    "stamp_tolerance_sec": 0.001,
    "optimize_period_sec": 0.5,
    "autosave_period_sec": 1.0,
    "optimize_on_loop_closure": False,
}
LAP = 80  # square_odometry: 4 sides of 20 steps
LOOP_COV = np.diag([1e-3, 1e-3, 1e-4])


@dataclass(frozen=True)
class Event:
    """One input of a stream: odometry, a loop closure, or a timer tick (bag time)."""

    kind: str  # "odom" | "loop" | "tick"
    stamp_ns: int
    stamp_i_ns: int = 0
    value: tuple = ()


def make_stream(n: int = 260) -> list[Event]:
    """10 Hz odometry around a square, a closure per revisit, some sent ahead of odometry."""
    odom = square_odometry(n)
    truth = square_odometry(n, drift=(0.0, 0.0, 0.0))
    events: list[Event] = []
    for k in range(n):
        events.append(Event("odom", stamp(k), value=tuple(odom[k])))
        if k >= LAP and k % 7 == 0:
            z = se2.between(truth[k - LAP], truth[k])
            events.append(Event("loop", stamp(k), stamp(k - LAP), tuple(z)))
        if k >= LAP and k % 11 == 0 and k + 3 < n:
            # Ahead of odometry: waits in the queue for three messages.
            z = se2.between(truth[k + 3 - LAP], truth[k + 3])
            events.append(Event("loop", stamp(k + 3), stamp(k + 3 - LAP), tuple(z)))
        events.append(Event("tick", stamp(k)))
    return events


def apply(b: Backend, event: Event):
    if event.kind == "odom":
        return b.add_odometry(event.stamp_ns, np.array(event.value))
    if event.kind == "loop":
        return b.add_loop_closure(event.stamp_i_ns, event.stamp_ns, np.array(event.value), LOOP_COV)
    return tick(b, event.stamp_ns)


def structure(b: Backend) -> list[bytes]:
    """Stamps and factors (what was accepted), not the estimate (which solves change)."""
    g = b.graph_snapshot()
    arrays = (g.stamps_ns, g.factor_i, g.factor_j, g.factor_z_xyt, g.factor_info, g.factor_kind)
    return [np.ascontiguousarray(a).tobytes() for a in arrays]


def converge(b: Backend) -> None:
    """Solve until nothing changes (the last tick may leave new data unsolved)."""
    for _ in range(5):
        if b.optimize() is None:
            return


def sidecar_id(path: Path) -> tuple[int, int] | None:
    """Inode and mtime of the sidecar: a new one after every atomic save."""
    side = persistence.sidecar_path(path)
    if not side.exists():
        return None
    stat = side.stat()
    return stat.st_ino, stat.st_mtime_ns


# ====================================================================== autosave
def test_autosave_every_period_with_pending_queue(tmp_path):
    path = tmp_path / "auto.g2o"
    b = Backend(Config.from_dict({**STREAM_CONFIG, "save_path": str(path)}))
    saves: list[int] = []
    last_id = None
    odom = square_odometry(100)
    for k in range(100):
        b.add_odometry(stamp(k), odom[k])
        if k == 85:
            # A closure ahead of odometry: must be in the next autosave.
            assert b.add_loop_closure(stamp(10), stamp(99), np.zeros(3)).queued
        tick(b, stamp(k))
        now_id = sidecar_id(path)
        if now_id != last_id:
            saves.append(k)
            last_id = now_id
    # One save per autosave_period_sec (10 messages) of stamp time, from the first tick.
    assert saves == list(range(0, 100, 10))
    loaded = Backend.from_file(path, b.config)
    assert loaded.diagnostics()["loop_queue"] == 1
    assert loaded.diagnostics()["latest_stamp_ns"] == stamp(90)
    # The queued closure resumes waiting and applies once odometry covers it.
    for k in range(91, 100):
        loaded.add_odometry(stamp(k), odom[k])
    assert loaded.diagnostics()["loop_queue"] == 0
    assert loaded.diagnostics()["loop_factors"] == 1


def test_atomic_write_fsyncs_then_renames_and_crash_before_rename_keeps_old(tmp_path, monkeypatch):
    path = tmp_path / "run.g2o"
    b = Backend(Config.from_dict({**STREAM_CONFIG, "save_path": str(path)}))
    for event in make_stream(40):
        apply(b, event)
    b.save(path)
    old = persistence.sidecar_path(path).read_bytes()
    calls: list[str] = []
    real_fsync, real_replace = os.fsync, os.replace
    monkeypatch.setattr(os, "fsync", lambda fd: (calls.append("fsync"), real_fsync(fd))[1])
    monkeypatch.setattr(
        os, "replace", lambda a, c: (calls.append("replace"), real_replace(a, c))[1]
    )
    b.save(path)
    # Per file: data fsync'ed before the rename, then the directory.
    assert calls[:2] == ["fsync", "replace"] and calls.count("replace") == 2
    assert calls.index("replace") < len(calls) - 1

    def crash(*_args):
        raise OSError("power cut before the rename")

    apply(b, Event("odom", stamp(40), value=(9.0, 9.0, 0.0)))
    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(OSError):
        b.save(path)
    monkeypatch.setattr(os, "replace", real_replace)
    # The last good save is intact (its content did not change between the two saves).
    assert persistence.sidecar_path(path).read_bytes() == old
    assert Backend.from_file(path, b.config).num_poses > 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.g2o", "run.g2o.json"]


def test_autosave_failure_is_logged_and_ingestion_goes_on(tmp_path, caplog):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    path = blocker / "run.g2o"  # the parent is a file: every save fails
    b = Backend(Config.from_dict({**STREAM_CONFIG, "save_path": str(path)}))
    for event in make_stream(30):
        apply(b, event)
    assert b.num_poses > 0
    assert any("autosave" in r.getMessage() and "failed" in r.getMessage() for r in caplog.records)


def test_save_keeps_every_counter_and_gap_across_resume(tmp_path):
    path = tmp_path / "run.g2o"
    b = Backend(Config.from_dict({**STREAM_CONFIG, "save_path": str(path)}))
    odom = square_odometry(80)
    for k in [*range(30), *range(60, 80)]:  # a 3 s gap
        b.add_odometry(stamp(k), odom[k])
    b.add_odometry(0, np.zeros(3))  # zero stamp: dropped
    b.add_loop_closure(stamp(2), stamp(70), np.zeros(3), np.zeros((3, 3)))  # default covariance
    b.save(path)
    loaded = Backend.from_file(path, b.config)
    for key in ("received", "accepted", "rejected", "adjusted", "time_events"):
        assert loaded.diagnostics()[key] == b.diagnostics()[key], key
    assert loaded.diagnostics()["time_events"] == {"odom_gap": 1}
    # A closure inside the gap stays refused after the resume.
    assert loaded.add_loop_closure(stamp(45), stamp(75), np.zeros(3)).reason == "in_odom_gap"


# ================================================================ corrupted saves
def _saved(directory: Path) -> tuple[Path, str, Config]:
    path = directory / "run.g2o"
    config = Config.from_dict({**STREAM_CONFIG, "save_path": str(path)})
    b = Backend(config)
    for event in make_stream(120):
        apply(b, event)
    assert b.add_loop_closure(stamp(50), stamp(125), np.zeros(3)).queued
    b.save(path)
    return path, persistence.sidecar_path(path).read_text(), config


@pytest.fixture(scope="module")
def good_save(tmp_path_factory) -> str:
    """Sidecar text of a good save (with a queued closure), built once."""
    return _saved(tmp_path_factory.mktemp("good"))[1]


def _write_save(directory: Path, text: str) -> tuple[Path, Config]:
    path = directory / "run.g2o"
    persistence.sidecar_path(path).write_text(text)
    return path, Config.from_dict({**STREAM_CONFIG, "save_path": str(path)})


def _with(record: dict, dotted: str, value) -> dict:
    keys = dotted.split(".")
    node = record
    for key in keys[:-1]:
        node = node[int(key)] if isinstance(node, list) else node[key]
    last = keys[-1]
    if isinstance(node, list):
        node[int(last)] = value
    elif value is _DELETE:
        del node[last]
    else:
        node[last] = value
    return record


_DELETE = object()
_NAN = math.nan


def _setting(key: str, value):
    """A corruption that sets (or with ``_DELETE`` removes) one dotted key of the record."""
    return lambda text: json.dumps(_with(json.loads(text), key, value))


CORRUPTIONS = {
    "truncated_10": lambda text: text[:10],
    "truncated_half": lambda text: text[: len(text) // 2],
    "truncated_last_byte": lambda text: text[:-1],
    "empty": lambda text: "",
    "garbage": lambda text: "\x00\xff garbage \x13" * 20,
    "json_list": lambda text: "[1, 2, 3]",
    "wrong_format": lambda text: json.dumps({**json.loads(text), "format": "other"}),
    "wrong_version": lambda text: json.dumps({**json.loads(text), "version": 99}),
    "version_string": lambda text: json.dumps({**json.loads(text), "version": "1"}),
    **{
        f"missing_{key}": _setting(key, _DELETE)
        for key in (
            "graph",
            "graph.poses_xyt",
            "graph.factor_info",
            "odom_xyt",
            "travel",
            "chain_indices",
            "chain_next_factor",
            "odom_buffer",
            "odom_buffer.stamps_ns",
            "open_cov",
            "tail_cov",
        )
    },
    **{
        f"nan_in_{key}": _setting(key, _NAN)
        for key in (
            "graph.poses_xyt.3.0",
            "graph.factor_z_xyt.1.2",
            "graph.factor_info.0.4",
            "odom_xyt.2.1",
            "travel.1.0",
            "open_cov.0.0",
            "tail_cov.2.2",
            "odom_buffer.poses_xyt.5.2",
            "odom_buffer.total_distance_m",
            "latest.odom_xyt.0",
            "pending.0.z_xyt.1",
        )
    },
    "inf_in_poses": lambda text: text.replace('"poses_xyt":[[', '"poses_xyt":[[Infinity,', 1),
    "counters_not_a_mapping": lambda text: json.dumps(_with(json.loads(text), "counters", [1, 2])),
    "chain_points_to_a_loop_factor": lambda text: json.dumps(
        _with(
            json.loads(text), "chain_next_factor.0", len(json.loads(text)["graph"]["factor_i"]) - 1
        )
    ),
    "unknown_factor_kind": lambda text: json.dumps(
        _with(json.loads(text), "graph.factor_kind.1", 7)
    ),
    "indefinite_information": lambda text: json.dumps(
        _with(json.loads(text), "graph.factor_info.1", [-1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0])
    ),
    "pending_not_a_list": lambda text: json.dumps(_with(json.loads(text), "pending", 5)),
    "latest_stamp_null": lambda text: json.dumps(_with(json.loads(text), "latest.stamp_ns", None)),
    "deep_nesting": lambda text: "[" * 100000 + "]" * 100000,
}


@pytest.mark.parametrize("name", sorted(CORRUPTIONS))
def test_corrupted_save_gives_clear_error_and_clean_start(tmp_path, name, good_save, caplog):
    path, config = _write_save(tmp_path, CORRUPTIONS[name](good_save))
    with pytest.raises(PersistenceError) as err:
        Backend(config).load(path)
    # doc/backend.md: "a PersistenceError naming the file": the sidecar, the file that is corrupted.
    assert str(persistence.sidecar_path(path)) in str(err.value)
    # At start-up (load_path): an error naming the file, then an empty, working graph.
    resumed = Backend(config.replace(load_path=str(path)))
    assert not resumed.resume_from_load_path()
    assert any("cannot resume from load_path" in r.getMessage() for r in caplog.records)
    assert resumed.num_poses == 0
    for event in make_stream(30):
        apply(resumed, event)
    assert resumed.num_poses > 0 and resumed.diagnostics()["solve_failures"] == 0


def test_missing_save_file_starts_clean(tmp_path):
    b = Backend(Config(load_path=str(tmp_path / "never_written.g2o")))
    assert not b.resume_from_load_path() and b.num_poses == 0


@settings(
    max_examples=60,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
@given(
    edits=st.lists(
        st.tuples(st.floats(0.0, 1.0), st.sampled_from(list('0123456789-.,[]{}":naeINF '))),
        min_size=1,
        max_size=4,
    )
)
def test_fuzzed_save_loads_or_raises_persistence_error_only(tmp_path_factory, good_save, edits):
    chars = list(good_save)
    for where, char in edits:
        chars[min(int(where * len(chars)), len(chars) - 1)] = char
    target, _ = _write_save(tmp_path_factory.mktemp("fuzz"), "".join(chars))
    config = Config.from_dict(STREAM_CONFIG)
    b = Backend(config)
    try:
        b.load(target)
    except PersistenceError:
        assert b.num_poses == 0
        return
    # Loaded: the state must be usable, finite and solvable without raising.
    b.optimize()
    assert np.all(np.isfinite(b.graph_snapshot().poses_xyt))
    b.add_odometry(stamp(10_000), np.zeros(3))
    assert np.all(np.isfinite(b.path()[1]))


# =================================================== kill at back-end level
@pytest.mark.parametrize("kill_fraction", [0.45, 0.8])
def test_kill_after_autosave_loses_nothing_saved_and_resume_matches_uninterrupted(
    tmp_path, kill_fraction
):
    events = make_stream()
    path = tmp_path / "run.g2o"
    config = Config.from_dict({**STREAM_CONFIG, "save_path": str(path)})
    doomed = Backend(config)
    saved_at, saved_structure, saved_accepted, saved_queue = -1, None, None, None
    last_id = None
    kill_at = int(kill_fraction * len(events))
    for index, event in enumerate(events[:kill_at]):
        apply(doomed, event)
        now_id = sidecar_id(path)
        if now_id != last_id:  # an autosave happened in this event
            last_id = now_id
            saved_at, saved_structure = index, structure(doomed)
            saved_accepted = doomed.diagnostics()["accepted"]
            saved_queue = doomed.diagnostics()["loop_queue"]
    assert saved_at > 0 and saved_at < kill_at - 1, "the kill must come after an autosave"
    del doomed  # SIGKILL: nothing after the last autosave survives

    resumed = Backend(config.replace(load_path=str(path)))
    assert resumed.resume_from_load_path()
    # Nothing accepted before the last autosave is lost.
    assert structure(resumed) == saved_structure
    assert resumed.diagnostics()["loop_queue"] == saved_queue
    assert resumed.diagnostics()["accepted"] == saved_accepted
    assert saved_accepted["loop_closure"] > 3

    # The same data after the restart point, then compare with an uninterrupted run.
    for event in events[saved_at + 1 :]:
        apply(resumed, event)
    uninterrupted = Backend(config.replace(save_path=""))
    for event in events:
        apply(uninterrupted, event)
    converge(resumed)
    converge(uninterrupted)
    assert structure(resumed) == structure(uninterrupted)
    stamps_r, poses_r = resumed.path()
    stamps_u, poses_u = uninterrupted.path()
    np.testing.assert_array_equal(stamps_r, stamps_u)
    np.testing.assert_allclose(poses_r, poses_u, atol=1e-6)


# ====================================================== kill at process level
PROCESS_PARAMS = {
    "min_translation_m": 0.0,  # every message a keyframe: the graph is fixed by the data
    "min_rotation_rad": 0.0,
    "covariance_mode": "fixed",
    "optimize_period_sec": 0.2,
    "autosave_period_sec": 0.4,
    "optimize_on_loop_closure": False,
}
N_PROCESS = 240
KILL_AFTER = 150
SEND_PERIOD_SEC = 0.01
# Bound of the waits on the node process (start-up, discovery, a solve): several times
# their unloaded time on a loaded 2-core machine; it only ends a hopeless wait.
PROCESS_WAIT_SEC = 90.0


def _start_node(domain_id: int, params: dict) -> subprocess.Popen:
    from rclpy_helpers import start_node_process

    args = [arg for name, value in params.items() for arg in ("-p", f"{name}:={value}")]
    return start_node_process(domain_id, args, source_on_path=True)


def _process_stream() -> tuple[np.ndarray, np.ndarray, list[tuple[int, int, np.ndarray]]]:
    """Stamps and odometry of a drifting walk, closures (k - LAP, k) at revisits."""
    odom = square_odometry(N_PROCESS)
    truth = square_odometry(N_PROCESS, drift=(0.0, 0.0, 0.0))
    stamps = np.array([stamp(k) for k in range(N_PROCESS)], dtype=np.int64)
    loops = [(k - LAP, k, se2.between(truth[k - LAP], truth[k])) for k in range(LAP, N_PROCESS, 9)]
    return stamps, odom, loops


def _saved_record(path: Path) -> dict:
    return json.loads(persistence.sidecar_path(path).read_text())


def _saved_all(path: Path, last_stamp_ns: int, loops: set[tuple[int, int]]) -> bool:
    """True when the save at ``path`` ends at ``last_stamp_ns`` and holds exactly ``loops``."""
    try:
        record = _saved_record(path)
    except (OSError, ValueError):  # not written yet
        return False
    return record["latest"]["stamp_ns"] == last_stamp_ns and _loop_pairs(record) == loops


def _node_counts(diagnostics) -> tuple[int, int] | None:
    """(poses, loop factors) of the newest /diagnostics message in an Inbox, None before one."""
    last = diagnostics.last
    if last is None:
        return None
    values = {kv.key: kv.value for kv in last.status[0].values}
    return int(values["poses"]), int(values["loop_factors"])


def _loop_pairs(record: dict) -> set[tuple[int, int]]:
    graph = record["graph"]
    stamps = graph["stamps_ns"]
    return {
        (stamps[i], stamps[j])
        for i, j, kind in zip(
            graph["factor_i"], graph["factor_j"], graph["factor_kind"], strict=True
        )
        if kind == 1
    }


def _reader_gids(node, topic: str) -> set[bytes]:
    """Endpoint ids of the subscriptions on ``topic`` that ``node``'s participant knows."""
    return {bytes(info.endpoint_gid) for info in node.get_subscriptions_info_by_topic(topic)}


def _stop(proc: subprocess.Popen, sig: int) -> str:
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        out, _ = proc.communicate(timeout=PROCESS_WAIT_SEC)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    return out


def test_sigkill_mid_stream_then_resume_loses_nothing_and_matches_uninterrupted(tmp_path):
    pytest.importorskip("rclpy", reason="the node process needs rclpy")
    from diagnostic_msgs.msg import DiagnosticArray
    from nav_msgs.msg import Odometry
    from nav_msgs.msg import Path as PathMsg
    from rclpy_helpers import LATCHED, Inbox, RosEnv, next_domain_id, odometry, path_arrays
    from std_srvs.srv import Trigger

    import msg_adapters as ma
    from posegraph_msgs.msg import LoopClosure

    save = tmp_path / "run.g2o"
    params = {**PROCESS_PARAMS, "save_path": str(save)}
    stamps, odom, loops = _process_stream()
    loops_at = {j: (i, j, z) for i, j, z in loops}
    sent = {(int(stamps[i]), int(stamps[j])) for i, j, _ in loops if j <= KILL_AFTER - 1}
    last_sent_ns = int(stamps[KILL_AFTER - 1])
    domain = next_domain_id()

    def loop_msg(i: int, j: int, z: np.ndarray):
        return ma.typed_loop_closure_msg(
            LoopClosure, int(stamps[i]), int(stamps[j]), z, LOOP_COV, source="test"
        )

    with RosEnv(domain_id=domain) as env:
        driver = env.node("driver")
        odom_pub = driver.create_publisher(Odometry, "/odom", 100)
        loop_pub = driver.create_publisher(LoopClosure, "/loop_closures", 100)
        path_inbox = Inbox(driver, PathMsg, "/posegraph_node/path", LATCHED)
        diagnostics = Inbox(driver, DiagnosticArray, "/diagnostics")

        # ---- first run, killed mid-stream
        proc = _start_node(domain, params)
        try:
            assert env.spin_until(
                lambda: odom_pub.get_subscription_count() and loop_pub.get_subscription_count(),
                PROCESS_WAIT_SEC,
            ), "posegraph-node not discovered"
            for k in range(KILL_AFTER):
                odom_pub.publish(odometry(int(stamps[k]), odom[k]))
                if k in loops_at:
                    loop_pub.publish(loop_msg(*loops_at[k]))
                env.spin_for(SEND_PERIOD_SEC)
            # Kill once an autosave holds everything sent (waited on the file's content,
            # not on wall time: a loaded machine may take the messages in late).
            assert env.spin_until(lambda: _saved_all(save, last_sent_ns, sent), 60.0), (
                "no autosave came to hold every message sent"
            )
        finally:
            first_out = _stop(proc, signal.SIGKILL)
        assert proc.returncode == -signal.SIGKILL, first_out
        record = _saved_record(save)
        restart_ns = record["latest"]["stamp_ns"]
        restart = int(np.searchsorted(stamps, restart_ns))
        assert restart == KILL_AFTER - 1 and stamps[restart] == restart_ns
        # Nothing saved is lost by the SIGKILL: every odometry message up to the
        # restart point is a pose; the saved closures are exactly the ones sent.
        assert record["graph"]["stamps_ns"] == stamps[: restart + 1].tolist()
        saved_loops = _loop_pairs(record)
        assert saved_loops == sent

        # ---- restart from the save, then the data after the restart point
        path_inbox.messages.clear()  # only the restarted node's paths count from here
        killed_readers = _reader_gids(driver, "/loop_closures")
        proc = _start_node(domain, {**params, "load_path": str(save)})
        try:
            assert env.spin_until(
                lambda: path_inbox.last is not None and len(path_inbox.last.poses) == restart + 1,
                PROCESS_WAIT_SEC,
            ), "the restarted node did not publish the resumed path"
            # The killed node's reader lingers in discovery until its lease expires, so
            # matching cannot be read off the publisher: repeat the first message until
            # the node has it (the repeats are dropped as duplicate stamps).
            first = restart + 1

            def has_first() -> bool:
                return path_inbox.last is not None and len(path_inbox.last.poses) > first

            for _ in range(100):
                odom_pub.publish(odometry(int(stamps[first]), odom[first]))
                if env.spin_until(has_first, 0.2):
                    break
            assert has_first(), "the restarted node does not receive odometry"
            # Closures go to another reader of the new node: discovered on its own, so
            # wait for it (by its id: the killed node's reader may still be listed).
            assert env.spin_until(
                lambda: bool(_reader_gids(driver, "/loop_closures") - killed_readers),
                PROCESS_WAIT_SEC,
            ), "the restarted node's closure subscription was not discovered"
            if first in loops_at:
                loop_pub.publish(loop_msg(*loops_at[first]))
            for k in range(first + 1, N_PROCESS):
                odom_pub.publish(odometry(int(stamps[k]), odom[k]))
                if k in loops_at:
                    loop_pub.publish(loop_msg(*loops_at[k]))
                env.spin_for(SEND_PERIOD_SEC)
            client = driver.create_client(Trigger, "/posegraph_node/optimize")
            assert env.spin_until(
                lambda: path_inbox.last is not None and len(path_inbox.last.poses) == N_PROCESS,
                PROCESS_WAIT_SEC,
            )
            # Every closure in the graph before the final solve (the node's /diagnostics
            # counts, not a pause that a loaded machine may outlast).
            assert env.spin_until(
                lambda: _node_counts(diagnostics) == (N_PROCESS, len(loops)), PROCESS_WAIT_SEC
            ), f"the node's graph holds {_node_counts(diagnostics)} (poses, loop factors)"
            # ~/optimize is safe to repeat (a second one finds nothing new); repeating it
            # covers a response dropped before the node discovered this client.
            response = env.call(client, Trigger.Request(), PROCESS_WAIT_SEC, resend_sec=5.0)
            assert response.success, response.message
            expected = _uninterrupted_path(stamps, odom, loops)

            def final_path_matches() -> bool:
                got = path_inbox.last
                return got is not None and np.allclose(path_arrays(got)[1], expected, atol=1e-6)

            # Not asserted: the assertions below say what differs.
            env.spin_until(final_path_matches, PROCESS_WAIT_SEC)
            got_stamps, got_poses = path_arrays(path_inbox.last)
        finally:
            second_out = _stop(proc, signal.SIGINT)
    assert got_stamps.tolist() == stamps.tolist()
    np.testing.assert_allclose(got_poses, expected, atol=1e-6, err_msg=second_out[-2000:])


def _uninterrupted_path(stamps, odom, loops) -> np.ndarray:
    """The Path of one uninterrupted back end fed the same data, solved to convergence."""
    from posegraph_ros.core.solver import Solver, SolverOptions

    config = Config.from_dict(
        {k: v for k, v in PROCESS_PARAMS.items() if k not in ("autosave_period_sec",)}
    )
    b = Backend(config)
    loops_at = {j: (i, j, z) for i, j, z in loops}
    for k, stamp_ns in enumerate(stamps):
        assert b.add_odometry(int(stamp_ns), odom[k]).accepted
        if k in loops_at:
            i, j, z = loops_at[k]
            assert b.add_loop_closure(int(stamps[i]), int(stamps[j]), z, LOOP_COV).accepted
    graph = b.graph_snapshot()
    tight = SolverOptions(max_iterations=200, rel_chi2_tol=1e-15, step_tol=1e-13)
    solved = Solver(tight).solve(graph).poses_xyt
    order = np.argsort(graph.stamps_ns)
    return solved[order]

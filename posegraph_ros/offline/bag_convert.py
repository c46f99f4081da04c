"""Produce the bundled bags of ``bags/`` from their sources, reproducibly.

``python -m posegraph_ros.bag_convert all`` regenerates every bag (and its
README) from ``test/data/graphs`` and the robot bags of
``../shared/external/bags``; each subcommand makes one bag:

* ``g2o GRAPH OUT``: the sequential edges as ``/odom``, every other edge as
  a ``/loop_closures`` message (the compatibility convention of doc/node.md), fixed rate.
* ``jackal SRC OUT``: the Jackal's wheel odometry, copied byte for byte.
* ``turtlebot SRC OUT``: the Nav2 TurtleBot's ``/odom`` and ``/amcl_pose``,
  plus ``/loop_closures`` from AMCL revisits and ``/ground_truth`` (AMCL as
  ``nav_msgs/Odometry``).
* ``ardrone SRC OUT``: the first seconds of the AR.Drone's zero-pose odometry.
* ``simulate OUT``: a Manhattan-world simulation (``posegraph-simulate``).
* ``live OUT``: the simulator published over DDS into the running node,
  recorded by ``posegraph-record`` (subprocesses).

Robot bags are re-timed: each message's log time becomes its header stamp,
so bag time, ``/clock`` and the stamps the node sees share one clock (the
sources log wall time next to sim-time stamps). Message bytes are unchanged.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from posegraph_ros.core import se2
from posegraph_ros.core.g2o import read_graph
from posegraph_ros.offline import bags
from posegraph_ros.offline.topics import absolute_topic

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

REPO_ROOT = Path(__file__).resolve().parents[2]
DEFAULT_EXTERNAL = REPO_ROOT.parent / "shared" / "external" / "bags"
DEFAULT_START_NS = 1_700_000_000_000_000_000
LOOP_DELAY_NS = 1_000_000

JACKAL_SRC = "rl_test2_jackal/test2_ros2_mcap"
TURTLEBOT_SRC = "evo_nav2_turtlebot/nav2_turtlebot_rosbag2"
ARDRONE_SRC = "rl_test3_ardrone_2015/test3_2015_ros2_mcap"
JACKAL_ODOM = "/jackal_velocity_controller/odom"
ARDRONE_ODOM = "/ardrone/odometry/raw"


def _command_text(argv: Sequence[str]) -> str:
    return "python -m posegraph_ros.bag_convert " + " ".join(shlex.quote(a) for a in argv)


# ------------------------------------------------------------------ g2o
def convert_g2o(
    graph_path: Path,
    out: Path,
    *,
    rate_hz: float = 10.0,
    start_ns: int = DEFAULT_START_NS,
    loop_delay_ns: int = LOOP_DELAY_NS,
    typed: bool = False,
) -> bags.GraphStreams:
    """Write a g2o graph as an odometry stream plus loop closures.

    Pose k is stamped ``start_ns + k / rate_hz``; its odometry pose is the
    chain of sequential edges from (0, 0, 0) and its covariance that of edge
    k-1 -> k in frame k-1 (``T Omega^-1 T^T``, ``T = blockdiag(R(dth), 1)``).
    ``typed`` writes the closures as ``posegraph_msgs/LoopClosure`` (default:
    the ``nav_msgs/Odometry`` convention).
    """
    graph = read_graph(graph_path).graph
    period_ns = round(1e9 / rate_hz)
    stamps = start_ns + period_ns * np.arange(graph.num_poses, dtype=np.int64)
    streams = bags.graph_streams(
        stamps, graph.factor_i, graph.factor_j, graph.factor_z_xyt, graph.factor_info
    )
    writer = bags.BagWriter(out)
    writer.set_custom_data("posegraph_ros.source", graph_path.name)
    with writer:
        bags.write_streams(
            writer, bags.graph_stream_list(streams, loop_delay_ns=loop_delay_ns, typed=typed)
        )
    return streams


# --------------------------------------------------------- robot bags
@dataclass
class _RawTopic:
    """A topic copied from a source bag: raw bytes with their header stamps."""

    msgtype: str
    stamps_ns: list[int]
    data: list[bytes]


def _read_raw_with_stamps(
    src: Path, topics: Sequence[str], keep: Callable[[int], bool] | None = None
) -> dict[str, _RawTopic]:
    """Raw messages of ``topics`` and the header stamp of each (decoded for it alone)."""
    out: dict[str, _RawTopic] = {}
    for item in bags.read_messages(src, topics, raw=True):
        msg = bags.deserialize(item.msg, item.msgtype)
        stamp = int(msg.header.stamp.sec) * bags.NS_PER_SEC + int(msg.header.stamp.nanosec)
        if keep is not None and not keep(stamp):
            continue
        entry = out.setdefault(item.topic, _RawTopic(item.msgtype, [], []))
        entry.stamps_ns.append(stamp)
        entry.data.append(item.msg)
    return out


def _raw_stream(topic: str, raw: _RawTopic) -> bags.Stream:
    """A stream that writes the copied bytes at their header stamps (stable order)."""
    order = np.argsort(np.asarray(raw.stamps_ns, np.int64), kind="stable")
    logs = np.asarray(raw.stamps_ns, np.int64)[order]
    data = [raw.data[k] for k in order.tolist()]
    return bags.Stream(topic, raw.msgtype, logs, data.__getitem__)


def _write_raw_streams(out: Path, streams: Sequence[bags.Stream], source: str) -> None:
    writer = bags.BagWriter(out)
    writer.set_custom_data("posegraph_ros.source", source)
    with writer:
        bags.write_streams(writer, streams)


def convert_jackal(src: Path, out: Path) -> int:
    """Copy the Jackal's wheel odometry (IMU dropped), re-timed to its stamps."""
    raw = _read_raw_with_stamps(src, [JACKAL_ODOM])[JACKAL_ODOM]
    _write_raw_streams(out, [_raw_stream(JACKAL_ODOM, raw)], f"{src.name} ({JACKAL_ODOM})")
    return len(raw.data)


def convert_ardrone(src: Path, out: Path, *, seconds: float = 10.0) -> int:
    """Keep the first ``seconds`` of the AR.Drone odometry (IMU dropped)."""
    first = next(iter(bags.read_messages(src, [ARDRONE_ODOM]))).msg.header.stamp
    start = int(first.sec) * bags.NS_PER_SEC + int(first.nanosec)
    end = start + round(seconds * 1e9)
    raw = _read_raw_with_stamps(src, [ARDRONE_ODOM], keep=lambda t: t < end)[ARDRONE_ODOM]
    _write_raw_streams(out, [_raw_stream(ARDRONE_ODOM, raw)], f"{src.name} (first {seconds:g} s)")
    return len(raw.data)


@dataclass(frozen=True)
class Revisits:
    """Loop closures derived from revisits of a reference trajectory.

    Attributes:
        index_i: ``(M,)`` older reference index.
        index_j: ``(M,)`` newer reference index.
        stamps_i_ns: ``(M,)`` stamps of i.
        stamps_j_ns: ``(M,)`` stamps of j.
        z_xyt: ``(M, 3)`` reference pose j in the frame of reference pose i.
        covs_xyt: ``(M, 3, 3)`` first-order covariance of z in frame i.
    """

    index_i: IntArray
    index_j: IntArray
    stamps_i_ns: IntArray
    stamps_j_ns: IntArray
    z_xyt: FloatArray
    covs_xyt: FloatArray


def relative_pose_covariance(
    a_xyt: FloatArray, b_xyt: FloatArray, cov_a: FloatArray, cov_b: FloatArray
) -> FloatArray:
    """Covariance in frame a of ``between(a, b)`` for independent a, b (first order).

    Args:
        a_xyt: ``(M, 3)`` poses a; b_xyt the same for b.
        b_xyt: ``(M, 3)`` poses b.
        cov_a: ``(M, 3, 3)`` covariance of a in the world frame (x, y, yaw).
        cov_b: ``(M, 3, 3)`` covariance of b in the world frame.

    Returns:
        ``(M, 3, 3)`` ``J_a S_a J_a^T + J_b S_b J_b^T``.
    """
    rot_t = se2.rot2(a_xyt[:, 2]).transpose(0, 2, 1)
    d = b_xyt[:, :2] - a_xyt[:, :2]
    c, s = np.cos(a_xyt[:, 2]), np.sin(a_xyt[:, 2])
    ja = np.zeros((a_xyt.shape[0], 3, 3))
    ja[:, :2, :2] = -rot_t
    # d/dth_a of R(th_a)^T d.
    ja[:, 0, 2] = -s * d[:, 0] + c * d[:, 1]
    ja[:, 1, 2] = -c * d[:, 0] - s * d[:, 1]
    ja[:, 2, 2] = -1.0
    jb = np.zeros_like(ja)
    jb[:, :2, :2] = rot_t
    jb[:, 2, 2] = 1.0
    cov = ja @ cov_a @ ja.transpose(0, 2, 1) + jb @ cov_b @ jb.transpose(0, 2, 1)
    return 0.5 * (cov + cov.transpose(0, 2, 1))


def find_revisits(
    stamps_ns: IntArray,
    poses_xyt: FloatArray,
    covs_xyt: FloatArray,
    *,
    min_gap_ns: int,
    max_distance_m: float,
    window_ns: tuple[int, int] | None = None,
    nearest_only: bool = True,
) -> Revisits:
    """Pairs (i < j) at least ``min_gap_ns`` apart and within ``max_distance_m``.

    Args:
        stamps_ns: ``(N,)`` increasing stamps of the reference poses.
        poses_xyt: ``(N, 3)`` reference poses.
        covs_xyt: ``(N, 3, 3)`` their covariances (world frame).
        min_gap_ns: minimum time between the two visits.
        max_distance_m: maximum distance between the two positions.
        window_ns: keep only pairs with both stamps in ``[lo, hi]`` (the span
            the odometry covers, so the node can place both states).
        nearest_only: per newer pose j, keep only the closest such i.
    """
    gap = stamps_ns[None, :] - stamps_ns[:, None]
    dist = np.linalg.norm(poses_xyt[None, :, :2] - poses_xyt[:, None, :2], axis=-1)
    ok = (gap >= min_gap_ns) & (dist <= max_distance_m)
    if window_ns is not None:
        inside = (stamps_ns >= window_ns[0]) & (stamps_ns <= window_ns[1])
        ok &= inside[:, None] & inside[None, :]
    if nearest_only:
        # One closure per newer pose, to its closest earlier visit (a front end
        # matches a scan against its best candidate, not every candidate).
        masked = np.where(ok, dist, np.inf)
        jj = np.flatnonzero(ok.any(axis=0))
        ii = np.argmin(masked[:, jj], axis=0)
    else:
        ii, jj = np.nonzero(ok)
    order = np.lexsort((ii, stamps_ns[jj]))
    ii, jj = ii[order], jj[order]
    z = se2.between(poses_xyt[ii], poses_xyt[jj]).reshape(-1, 3)
    cov = relative_pose_covariance(poses_xyt[ii], poses_xyt[jj], covs_xyt[ii], covs_xyt[jj])
    return Revisits(ii, jj, stamps_ns[ii], stamps_ns[jj], z, cov)


def convert_turtlebot(
    src: Path,
    out: Path,
    *,
    min_gap_sec: float = 20.0,
    max_distance_m: float = 1.0,
    nearest_only: bool = True,
    typed: bool = False,
) -> Revisits:
    """The TurtleBot's odometry and AMCL, plus loop closures and ground truth from AMCL.

    A closure is logged ``LOOP_DELAY_NS`` after both its AMCL pose j and the
    first odometry message at or after stamp j are in the bag; ``typed`` as
    in :func:`convert_g2o`.
    """
    raw = _read_raw_with_stamps(src, ["/odom", "/amcl_pose"])
    amcl = bags.read_pose_stream(src, "/amcl_pose")
    order = np.argsort(amcl.stamps_ns, kind="stable")
    stamps, poses, covs = amcl.stamps_ns[order], amcl.poses_xyt[order], amcl.covs_xyt[order]
    odom_stamps = np.sort(np.asarray(raw["/odom"].stamps_ns, np.int64))
    revisits = find_revisits(
        stamps,
        poses,
        covs,
        min_gap_ns=round(min_gap_sec * 1e9),
        max_distance_m=max_distance_m,
        window_ns=(int(odom_stamps[0]), int(odom_stamps[-1])),
        nearest_only=nearest_only,
    )
    covering = odom_stamps[np.searchsorted(odom_stamps, revisits.stamps_j_ns)]
    loop_logs = np.maximum(covering, revisits.stamps_j_ns) + LOOP_DELAY_NS
    streams = [
        _raw_stream("/odom", raw["/odom"]),
        _raw_stream("/amcl_pose", raw["/amcl_pose"]),
        bags.loop_closure_stream(
            "/loop_closures",
            revisits.stamps_i_ns,
            revisits.stamps_j_ns,
            revisits.z_xyt,
            revisits.covs_xyt,
            log_times_ns=loop_logs,
            typed=typed,
        ),
        bags.odometry_stream("/ground_truth", stamps, poses, covs, frame_id="map"),
    ]
    _write_raw_streams(out, streams, f"{src.name} (+ loop closures from /amcl_pose revisits)")
    return revisits


# --------------------------------------------------------------- simulate
def convert_simulation(
    out: Path,
    *,
    poses: int = 500,
    seed: int = 0,
    false_fraction: float = 0.1,
    rate_hz: float = 10.0,
    typed: bool = False,
) -> Any:
    """Simulate (``simulate_manhattan``) and write the bag; returns the simulation."""
    from posegraph_ros.offline.simulate import simulate_manhattan

    sim = simulate_manhattan(poses, seed, false_fraction=false_fraction, rate_hz=rate_hz)
    bags.write_simulation_bag(sim, out, typed=typed)
    return sim


# ------------------------------------------------------------------ README
def write_readme(bag: Path, title: str, source: str, command: str, body: str) -> Path:
    """``bag/README.md``: source, command, topic table from the bag, and ``body``."""
    summary = bags.bag_summary(bag)
    size_kib = sum(f.stat().st_size for f in bag.iterdir()) / 1024
    rows = "\n".join(
        f"| `{topic}` | `{info.msgtype}` | {info.count} |"
        for topic, info in sorted(summary.topics.items())
    )
    span = (summary.end_ns - 1 - summary.start_ns) / 1e9
    text = (
        f"# {title}\n\n"
        f"**Source:** {source}\n\n"
        f"**Made with** (from the repository root):\n\n```\n{command}\n```\n\n"
        f"{summary.message_count} messages over {span:.2f} s of bag time "
        f"(first log time {summary.start_ns} ns), {size_kib:.0f} KiB, MCAP with zstd chunks.\n\n"
        f"| topic | type | messages |\n|---|---|---|\n{rows}\n\n{body.strip()}\n"
    )
    path = bag / "README.md"
    path.write_text(text)
    return path


def _fresh(out: Path) -> Path:
    """Remove a previous copy of a generated bag directory (only bag files)."""
    if out.exists():
        for f in out.iterdir():
            if f.suffix in {".mcap", ".yaml", ".md"}:
                f.unlink()
        out.rmdir()
    return out


# ------------------------------------------------------------------- live
@dataclass(frozen=True)
class LiveOptions:
    """The live recording: simulation, node parameters and DDS set-up.

    Attributes:
        poses: simulated poses.
        seed: simulation seed.
        false_fraction: false loop closures, fraction of the true ones.
        rate_hz: pose (odometry message) rate of the simulation.
        play_rate: playback rate of the simulated stream (1 = real time).
        domain_id: ROS_DOMAIN_ID of the three processes.
        node_params: ``-p name:=value`` overrides of the node (after the params file).
        settle_sec: wall time left to the node after the last input, before stopping.
    """

    poses: int = 300
    seed: int = 0
    false_fraction: float = 0.1
    rate_hz: float = 10.0
    play_rate: float = 1.0
    domain_id: int = 77
    node_params: tuple[str, ...] = ("use_sim_time:=true", "robust_kernel:=cauchy")
    settle_sec: float = 3.0


def _live_env(domain_id: int) -> dict[str, str]:
    import os

    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env["PYTHONPATH"] = str(REPO_ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    profile = REPO_ROOT / "tools" / "fastdds_profile.xml"
    if profile.is_file():
        env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(profile)
    return env


def _stop(proc: Any, timeout_sec: float = 20.0) -> int:
    """SIGINT a subprocess and wait for it; kill it when it does not stop."""
    import signal
    import subprocess

    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=timeout_sec)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


def record_live(out: Path, options: LiveOptions = LiveOptions()) -> dict[str, Any]:
    """Simulator over DDS -> running node -> ``posegraph-record``, as three processes.

    The simulation is written to a temporary bag and published by
    ``posegraph-play --clock`` (the simulator's stream over DDS, sim time);
    ``posegraph-node`` runs with ``config/posegraph.yaml`` and
    ``options.node_params``; ``posegraph-record`` (sim time) records the
    node's inputs, outputs and ``/clock`` into ``out``.

    Returns:
        Exit codes and output of the three processes.

    Raises:
        RuntimeError: a process failed (its output is in the message).
    """
    import subprocess
    import tempfile
    import time

    from posegraph_ros.offline.simulate import simulate_manhattan

    opts = options
    env = _live_env(opts.domain_id)
    py = sys.executable
    with tempfile.TemporaryDirectory() as tmp:
        sim = simulate_manhattan(
            opts.poses, opts.seed, false_fraction=opts.false_fraction, rate_hz=opts.rate_hz
        )
        # Typed closures, on the node's primary loop-closure topic.
        sim_bag = bags.write_simulation_bag(sim, Path(tmp) / "simulation", typed=True)
        logs = {name: open(Path(tmp) / f"{name}.log", "w+") for name in ("node", "record")}
        node_cmd = [py, "-m", "posegraph_ros.ros.node", "--ros-args", "--params-file"]
        node_cmd += [str(REPO_ROOT / "config" / "posegraph.yaml")]
        for param in opts.node_params:
            node_cmd += ["-p", param]
        # the recorder's default topics (ros.record.DEFAULT_TOPICS), named here without importing
        # the ros wing from offline
        topics = tuple(bags.NODE_TOPIC_TYPES)
        record_cmd = [py, "-m", "posegraph_ros.ros.record", str(out), "--topics", *topics]
        record_cmd += ["/clock", "--ros-args", "-p", "use_sim_time:=true"]
        play_cmd = [py, "-m", "posegraph_ros.ros.play", str(sim_bag), "--clock"]
        play_cmd += ["--rate", str(opts.play_rate), "--wait-subscribers", "60", "--wait-for"]
        # The node and the recorder both subscribe to the inputs; the recorder alone to
        # the ground truth.
        play_cmd += ["/odom=2", "/loop_closures=2", "/ground_truth=1"]
        start = dict(cwd=REPO_ROOT, env=env, stderr=subprocess.STDOUT, text=True)
        node = subprocess.Popen(node_cmd, stdout=logs["node"], **start)
        recorder = subprocess.Popen(record_cmd, stdout=logs["record"], **start)
        try:
            play = subprocess.run(play_cmd, capture_output=True, timeout=600, **_no_stderr(start))
            time.sleep(opts.settle_sec)
        finally:
            codes = {"record": _stop(recorder), "node": _stop(node)}
        codes["play"] = play.returncode
        text = {}
        for name, handle in logs.items():
            handle.seek(0)
            text[name] = handle.read()
            handle.close()
        text["play"] = play.stdout + play.stderr
    if any(codes.values()):
        raise RuntimeError(f"live recording failed: exit codes {codes}\n{text}")
    return {"exit_codes": codes, "output": text, "simulation": sim}


def _no_stderr(kwargs: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in kwargs.items() if k != "stderr"}


# ------------------------------------------------------------------ check
def check_bag(
    bag: Path,
    *,
    odom_topic: str = "/odom",
    loop_topic: str = "/loop_closures",
    gt_topic: str = "/ground_truth",
    params: dict[str, str] | None = None,
    params_file: Path | None = None,
) -> dict[str, Any]:
    """Feed a bag into a ``Backend`` in log-time order and summarize the outcome.

    A quick look at what a bag gives (the documented expected results); the
    full offline tool is ``posegraph-replay``. Driven by the same
    :class:`~posegraph_ros.driver.session.Session` as the replay, in bag time, with
    no outputs; one final solve at the end.

    Args:
        bag: the bag.
        odom_topic: odometry topic.
        loop_topic: loop-closure topic (``posegraph_msgs/LoopClosure`` or the
            ``nav_msgs/Odometry`` convention, told apart by message type).
        gt_topic: ground-truth topic (ATE when present).
        params: parameter overrides, ``{name: text}``, converted to each field's type.
        params_file: ROS 2 parameter file applied before ``params``.

    Returns:
        JSON-ready summary: counts, rejected by reason, chi2, ATE.
    """
    from posegraph_ros.backend import Backend
    from posegraph_ros.backend.config import Config
    from posegraph_ros.core import solver
    from posegraph_ros.driver import ingest
    from posegraph_ros.driver.session import Session
    from posegraph_ros.offline import metrics

    base = Config() if params_file is None else Config.from_yaml(params_file)
    overrides: dict[str, Any] = {}
    for name, text in (params or {}).items():
        kind = type(getattr(base, name))
        overrides[name] = (text.lower() in {"1", "true", "yes"}) if kind is bool else kind(text)
    backend = Backend(base.replace(**overrides).backend_part())
    session = Session(backend)
    undecodable = 0
    odom = absolute_topic(odom_topic)
    last_ns = 0
    for item in bags.read_messages(bag, [odom_topic, loop_topic]):
        last_ns = item.log_time_ns
        session.tick(last_ns)
        is_odometry = absolute_topic(item.topic) == odom
        # The node's intake: the same decoding and the same checks (frames, quaternion, tilt).
        if is_odometry:
            status = ingest.add_odometry_msg(backend, item.msg)
        elif item.msgtype == bags.LOOP_CLOSURE:
            status = ingest.add_typed_loop_closure_msg(backend, item.msg)
        else:
            status = ingest.add_loop_closure_msg(backend, item.msg)
        undecodable += not status.decoded
        session.after_input(last_ns, odometry=is_odometry)
    session.solve("final", last_ns)
    graph = backend.graph_snapshot()
    diag = backend.diagnostics()
    prior = graph.factor_i == graph.factor_j
    out: dict[str, Any] = {
        "bag": str(bag),
        "params": overrides,
        "poses": graph.num_poses,
        "loop_factors": diag["loop_factors"],
        "undecodable_messages": undecodable,
        "rejected": diag["rejected"],
        "chi2": float(solver.factor_chi2(graph)[~prior].sum()) if graph.num_factors else 0.0,
    }
    topics = bags.bag_summary(bag).topics
    if any(absolute_topic(t) == absolute_topic(gt_topic) for t in topics) and graph.num_poses > 1:
        gt = bags.read_pose_stream(bag, gt_topic)
        raw = bags.read_pose_stream(bag, odom_topic)
        stamps, path = backend.path()
        out["path_stamps_ns"], out["path_xyt"] = stamps.tolist(), path.tolist()
        out["ate_rmse_m"] = metrics.ate_se2(stamps, path, gt.stamps_ns, gt.poses_xyt)["rmse"]
        out["odometry_ate_rmse_m"] = metrics.ate_se2(
            raw.stamps_ns, raw.poses_xyt, gt.stamps_ns, gt.poses_xyt
        )["rmse"]
    return out


# -------------------------------------------------------------- the set
_COVARIANCE_NOTE = (
    "Covariances (`pose.covariance`, row-major 6x6, only x, y, yaw = rows/columns 0, 1, 5 "
    "set, the rest 0): an odometry message k carries the covariance of the motion k-1 -> k, "
    "expressed in the frame of pose k-1 (what `covariance_mode: message` reads); message 0 "
    "carries zeros. A loop closure carries the covariance of its measurement in frame i. Both "
    "are `Sigma = T Omega^-1 T^T`, `T = blockdiag(R(dtheta_z), 1)`, of the edge's g2o "
    "information `Omega`, so applying the covariance-frame rule `Omega = (T^T Sigma T)^-1` "
    '(posegraph_ros doc/backend.md, "Odometry covariance") gives the file\'s information back '
    "exactly."
)


def _g2o_body(name: str, streams: bags.GraphStreams, optimum: str) -> str:
    n, m = streams.odom_stamps_ns.shape[0], streams.loop_stamps_j_ns.shape[0]
    return f"""
## Contents

- `/odom` (`nav_msgs/Odometry`, `odom` -> `base_link`): {n} messages at 10 Hz from
  {DEFAULT_START_NS} ns. Pose k is the chain of the sequential edges 0->1, ..., k-1->k of
  `test/data/graphs/{name}.g2o` composed from (0, 0, 0) (every pose k has exactly one such
  edge, stored i < j).
- `/loop_closures` (`nav_msgs/Odometry`, the compatibility convention of posegraph_ros
  doc/node.md): the other {m} edges, each
  logged 1 ms after the odometry message of its newer pose (`header.stamp` = stamp j,
  `header.frame_id` / `child_frame_id` = stamps i / j in decimal ns).
- No ground truth (the data set has none).

{_COVARIANCE_NOTE}

## Expected result

Replayed with every odometry message a keyframe (`min_translation_m: 0.0`,
`min_rotation_rad: 0.0`, `max_interval_sec: 0.0`) and `covariance_mode: message`, the back end
builds exactly the graph of `{name}.g2o` ({n} poses, {n - 1 + m} edges) plus its gauge prior
on the first pose, so the final chi2 equals the batch optimum of `{name}.g2o`: {optimum}
(g2o residual; `posegraph-optimize test/data/graphs/{name}.g2o` prints the same), and the
optimized trajectory equals the batch solution up to the gauge.

Check:

```
python -m posegraph_ros.bag_convert check bags/{name} -p min_translation_m=0 \\
  -p min_rotation_rad=0 -p max_interval_sec=0 -p covariance_mode=message
```

prints `"chi2": {optimum}...` with {n} poses and {m} loop factors, nothing rejected.
"""


def _robot_readmes() -> dict[str, str]:
    return {
        "jackal": f"""
## Contents

- `{JACKAL_ODOM}` (`nav_msgs/Odometry`, `odom` -> `base_link`): the wheel odometry of a real
  Clearpath Jackal (robot_localization's regression bag 2), 50 Hz, 84.2 m of travel, from
  (0.16, 0.00, -0.003 rad) to (-9.13, 21.71, -2.05 rad). Pose covariance x = y = 1e-3 m^2,
  yaw 0.03 rad^2 (absolute-style, constant). Stamps start at 47.58 s (a sim-time clock).
  The IMU topic of the source is dropped. No loop closures, no ground truth.

Bytes are copied unchanged; only the log times were set to the header stamps.

## Expected result

Replay with `--odom-topic {JACKAL_ODOM}`. Odometry only: the optimized path equals the
integrated odometry at the keyframes (any keyframe thresholds) and the final chi2 is 0 (a chain
has no redundancy). Do not use `covariance_mode: message` here: the message covariance is the
absolute pose covariance, not a per-step one; use `motion_scaled` (the default).

Check: `python -m posegraph_ros.bag_convert check bags/jackal --odom-topic {JACKAL_ODOM}` (default
parameters): 406 keyframes, no loop factor, nothing rejected, chi2 3e-25 (zero).
""",
        "turtlebot": """
## Contents

- `/odom` (`nav_msgs/Odometry`, `odom` -> `base_link`): Gazebo TurtleBot under Nav2, 27 Hz,
  34.3 m; its covariance is all zeros ("unknown": the configured default applies).
- `/amcl_pose` (`geometry_msgs/PoseWithCovarianceStamped`, `map`): AMCL localisation, 135
  messages, copied unchanged.
- `/ground_truth` (`nav_msgs/Odometry`, `map` -> `base_link`): the AMCL poses again, as
  Odometry, with AMCL's covariance: the reference for ATE (as in the source's evo example).
- `/loop_closures`: for each AMCL pose j that revisits a place, one closure to the closest
  earlier AMCL pose i at least 20 s older and within 1.0 m (both stamps inside the odometry's
  time span; all such pairs would be 374, mostly redundant): measurement = AMCL pose j in
  the frame of AMCL pose i, stamps = the two AMCL stamps, covariance = first-order
  `J_i S_i J_i^T + J_j S_j J_j^T` of the two AMCL covariances (treated as independent) in
  frame i. Each is logged 1 ms after the first odometry message at or after stamp j.
  Stamps i and j fall between odometry messages, so the node interpolates (or snaps within
  `stamp_tolerance_sec`).

`/tf` and `/tf_static` of the source are dropped (the node publishes its own map -> odom).
Bytes of `/odom` and `/amcl_pose` are unchanged; log times were set to the header stamps (the
source logged wall time next to sim-time stamps).

## Expected result

With the loop closures the optimized trajectory is closer to `/ground_truth` than the raw
odometry: ATE after SE(2) alignment, odometry vs AMCL is 0.50 m RMSE (evo, the source's
baseline, `../shared/external/bags/evo_nav2_turtlebot/tum/baseline_odom_vs_amcl_evo.json`);
with the default parameters the optimized keyframes' ATE is 0.089 m RMSE against
`/ground_truth`, the raw odometry's 0.512 m (`posegraph_ros.offline.metrics.ate_se2`, SE(2) Umeyama
alignment, every odometry message): about 5.8 times lower. 256 keyframes, all 53 closures
accepted, final chi2 8.60.

Check: `python -m posegraph_ros.bag_convert check bags/turtlebot`.
""",
        "ardrone": f"""
## Contents

- `{ARDRONE_ODOM}` (`nav_msgs/Odometry`, `odom` -> `base_link`): the first 10 s of a real
  Parrot AR.Drone's odometry (robot_localization's 2015 test bag 3), 182 Hz. Its pose is
  always x = y = 0 with an all-zero quaternion (only z, the altitude, and the twist are
  filled); every covariance is zero. The IMU is dropped; bytes are copied unchanged; log times
  set to the header stamps.

## Expected result

An edge case that must not crash: the all-zero quaternion is not an orientation, so the node
rejects every message (reason: zero quaternion, logged throttled and counted in
`/diagnostics` / `report.json`); no pose enters the graph and the path stays empty. Velocity
is not integrated (the node takes poses, not twists).

Check: `python -m posegraph_ros.bag_convert check bags/ardrone --odom-topic {ARDRONE_ODOM}`:
`"undecodable_messages": 1991`, 0 poses, chi2 0.
""",
    }


def _simulation_body(sim: Any) -> str:
    n_false = int(sim.is_false.sum())
    n_loops = int(sim.loop_mask.sum())
    p = sim.params
    return f"""
## Contents

`posegraph_ros.offline.simulate.simulate_manhattan({p.num_poses}, seed={p.seed},
false_fraction={p.false_fraction}, rate_hz={p.rate_hz})` written with
`posegraph_ros.offline.bags.write_simulation_bag`:

- `/odom` (`odom` -> `base_link`): the noisy odometry integrated from (0, 0, 0), one message per
  pose at {p.rate_hz:g} Hz; covariance of each step in the previous frame (`diag(sigma^2)`,
  sigmas {p.odom_sigma_xyt}).
- `/loop_closures`: {n_loops} closures ({n_loops - n_false} true, {n_false} false: random pairs
  at least two cells apart measuring "same place"), logged 1 ms after their newer pose;
  covariance `diag(sigma^2)`, sigmas {p.loop_sigma_xyt}.
- `/ground_truth` (`map` -> `base_link`): the true poses, covariance zero.
- `metadata.yaml` custom_data: `posegraph_ros.simulation` (all parameters, JSON) and
  `posegraph_ros.false_loop_closures` (stamp pairs of the false closures).

## Expected result

With every message a keyframe and `covariance_mode: message`, the graph is the simulation's
own. Its false closures need the robust kernel or gating: with them, the optimized ATE
against `/ground_truth` is far below the odometry's; without (all closures accepted, no
kernel), the false ones distort the map. Measured with every message a keyframe and
`covariance_mode: message` (ATE RMSE after SE(2) alignment, all 500 poses):

| loop handling | ATE optimized | ATE odometry |
|---|---|---|
| `robust_kernel: cauchy` (`robust_scale: 1.0`) | 0.109 m | 1.254 m |
| `robust_kernel: none` | 2.127 m | 1.254 m |

Check:

```
python -m posegraph_ros.bag_convert check bags/simulated -p min_translation_m=0 \\
  -p min_rotation_rad=0 -p max_interval_sec=0 -p covariance_mode=message -p robust_kernel=cauchy
```
"""


def _live_body(options: LiveOptions, sim: Any) -> str:
    params = " ".join(f"-p {p}" for p in options.node_params)
    n_false = int(sim.is_false.sum())
    n_loops = int(sim.loop_mask.sum())
    return f"""
## How it was made

1. `simulate_manhattan({options.poses}, seed={options.seed},
   false_fraction={options.false_fraction}, rate_hz={options.rate_hz})` ({n_loops} loop
   closures, {n_false} of them false) written with `write_simulation_bag` to a temporary bag.
2. `python -m posegraph_ros.ros.node --ros-args --params-file config/posegraph.yaml {params}`.
3. `python -m posegraph_ros.ros.record OUT --topics <the node's inputs and outputs> /clock
   --ros-args -p use_sim_time:=true` (log time = receive time in sim time).
4. `python -m posegraph_ros.ros.play SIM_BAG --clock --rate {options.play_rate:g} --wait-for
   /odom=2 /loop_closures=2 /ground_truth=1` (the simulator's stream over DDS in real time).
5. {options.settle_sec:g} s after the player ends: SIGINT to the recorder, then to the node.

All in ROS domain {options.domain_id}, Fast DDS profile `tools/fastdds_profile.xml`.

## Contents

Inputs as the node received them (`/odom`, `/loop_closures`, `/ground_truth`, `/clock`) and
everything the node published (`/posegraph_node/path`, `pose`, `map_to_odom`,
`graph_markers`, `loop_closures/accepted|rejected`, `/tf`, `/diagnostics`). Message bytes
are as received; the input bytes equal the simulation's.

## Expected result

Live equals offline: feeding the inputs of this bag to the back end with the same
parameters (`config/posegraph.yaml` plus `robust_kernel: cauchy`) and one final solve gives
the same keyframe stamps as the last recorded `/posegraph_node/path` and the same poses
within 1 mm and 1 mrad (measured: 0.86 mm, 0.37 mrad; the live node's last solve ran before
its last inputs were all in). The optimized path is much closer to `/ground_truth` than the
odometry: ATE RMSE 0.105 m against 0.554 m (SE(2) alignment).

Check:

```
python -m posegraph_ros.bag_convert check bags/live_sim --params-file config/posegraph.yaml \\
  -p robust_kernel=cauchy
```
"""


def generate_all(bags_dir: Path, external: Path) -> list[Path]:
    """Regenerate every bundled bag (except ``live_sim``) and its README."""
    made = []
    optima = {"intel": "45.0047", "m3500": "137.913"}
    for name, optimum in optima.items():
        out = _fresh(bags_dir / name)
        graph = REPO_ROOT / "test" / "data" / "graphs" / f"{name}.g2o"
        streams = convert_g2o(graph, out)
        rel = f"test/data/graphs/{name}.g2o"
        write_readme(
            out,
            f"{name}: the {name.upper()} pose graph as odometry + loop closures",
            f"`{rel}` (copy of the shared data set; see `../shared/datasets/README.md`)",
            _command_text(["g2o", rel, f"bags/{name}"]),
            _g2o_body(name, streams, optimum),
        )
        made.append(out)
    bodies = _robot_readmes()
    robots: list[tuple[str, str, Callable[[Path, Path], Any]]] = [
        ("jackal", JACKAL_SRC, convert_jackal),
        ("turtlebot", TURTLEBOT_SRC, convert_turtlebot),
        ("ardrone", ARDRONE_SRC, convert_ardrone),
    ]
    for name, rel_src, convert in robots:
        out = _fresh(bags_dir / name)
        convert(external / rel_src, out)
        write_readme(
            out,
            f"{name}: converted robot bag",
            f"`../shared/external/bags/{rel_src}` (see `../shared/external/README.md` for its "
            "origin and licence)",
            _command_text([name, f"../shared/external/bags/{rel_src}", f"bags/{name}"]),
            bodies[name],
        )
        made.append(out)
    out = _fresh(bags_dir / "simulated")
    sim = convert_simulation(out)
    write_readme(
        out,
        "simulated: Manhattan world with false loop closures",
        "`posegraph_ros.offline.simulate` (generated, seed 0)",
        _command_text(["simulate", "bags/simulated"]),
        _simulation_body(sim),
    )
    made.append(out)
    return made


# ------------------------------------------------------------------ CLI
def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m posegraph_ros.bag_convert",
        description="Make the bundled bags of bags/ from their sources.",
    )
    sub = p.add_subparsers(dest="command", required=True)
    a = sub.add_parser("all", help="regenerate every bundled bag and README")
    a.add_argument("--bags-dir", type=Path, default=REPO_ROOT / "bags")
    a.add_argument("--external", type=Path, default=DEFAULT_EXTERNAL, help="shared bags folder")
    g = sub.add_parser("g2o", help="a g2o graph as /odom + /loop_closures")
    g.add_argument("graph", type=Path)
    g.add_argument("out", type=Path)
    g.add_argument("--rate", type=float, default=10.0, help="pose rate (Hz)")
    g.add_argument("--start-ns", type=int, default=DEFAULT_START_NS)
    for name in ("jackal", "turtlebot", "ardrone"):
        r = sub.add_parser(name, help=f"convert the {name} bag")
        r.add_argument("src", type=Path)
        r.add_argument("out", type=Path)
        if name == "turtlebot":
            turtlebot = r
    s = sub.add_parser("simulate", help="a simulated bag")
    s.add_argument("out", type=Path)
    s.add_argument("--poses", type=int, default=500)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--false-fraction", type=float, default=0.1)
    s.add_argument("--rate", type=float, default=10.0)
    for command in (g, turtlebot, s):
        command.add_argument(
            "--typed-closures",
            action="store_true",
            help="write /loop_closures as posegraph_msgs/LoopClosure (default: the "
            "nav_msgs/Odometry convention, as the bundled bags)",
        )
    lv = sub.add_parser("live", help="record the simulator -> node live over DDS (subprocesses)")
    lv.add_argument("out", type=Path)
    live_defaults = LiveOptions()
    lv.add_argument("--poses", type=int, default=live_defaults.poses)
    lv.add_argument("--seed", type=int, default=live_defaults.seed)
    lv.add_argument("--false-fraction", type=float, default=live_defaults.false_fraction)
    lv.add_argument("--rate", type=float, default=live_defaults.rate_hz, help="pose rate (Hz)")
    lv.add_argument("--play-rate", type=float, default=live_defaults.play_rate)
    lv.add_argument("--domain-id", type=int, default=live_defaults.domain_id)
    lv.add_argument("--readme", action="store_true", help="also write out/README.md")
    c = sub.add_parser("check", help="feed a bag into the back end and print the outcome")
    c.add_argument("bag", type=Path)
    c.add_argument("--odom-topic", default="/odom")
    c.add_argument("--loop-topic", default="/loop_closures")
    c.add_argument("--gt-topic", default="/ground_truth")
    c.add_argument("-p", "--param", action="append", default=[], metavar="NAME=VALUE")
    c.add_argument("--params-file", type=Path, help="ROS 2 parameter file (before -p)")
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point; see the module docstring."""
    args = _parser().parse_args(argv)
    try:
        if args.command == "all":
            for out in generate_all(args.bags_dir, args.external):
                print(f"wrote {out}")
            return 0
        if args.command == "check":
            params = dict(kv.split("=", 1) for kv in args.param)
            result = check_bag(
                args.bag,
                odom_topic=args.odom_topic,
                loop_topic=args.loop_topic,
                gt_topic=args.gt_topic,
                params=params,
                params_file=args.params_file,
            )
            result.pop("path_stamps_ns", None)
            result.pop("path_xyt", None)
            print(json.dumps(result, indent=1))
            return 0
        if args.command == "live":
            options = LiveOptions(
                poses=args.poses,
                seed=args.seed,
                false_fraction=args.false_fraction,
                rate_hz=args.rate,
                play_rate=args.play_rate,
                domain_id=args.domain_id,
            )
            result = record_live(args.out, options)
            if args.readme:
                write_readme(
                    args.out,
                    "live_sim: simulator -> posegraph_node -> posegraph-record, live over DDS",
                    "`posegraph_ros.offline.simulate` published by `posegraph-play --clock`, "
                    "the node running, `posegraph-record` capturing (three processes)",
                    _command_text(["live", str(args.out), "--readme"]),
                    _live_body(options, result["simulation"]),
                )
        elif args.command == "g2o":
            convert_g2o(
                args.graph,
                args.out,
                rate_hz=args.rate,
                start_ns=args.start_ns,
                typed=args.typed_closures,
            )
        elif args.command == "jackal":
            convert_jackal(args.src, args.out)
        elif args.command == "turtlebot":
            convert_turtlebot(args.src, args.out, typed=args.typed_closures)
        elif args.command == "ardrone":
            convert_ardrone(args.src, args.out)
        elif args.command == "simulate":
            convert_simulation(
                args.out,
                poses=args.poses,
                seed=args.seed,
                false_fraction=args.false_fraction,
                rate_hz=args.rate,
                typed=args.typed_closures,
            )
    except (OSError, ValueError) as err:
        print(f"bag_convert: {err}", file=sys.stderr)
        return 2
    print(
        json.dumps({"wrote": str(args.out), "messages": bags.bag_summary(args.out).message_count})
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())

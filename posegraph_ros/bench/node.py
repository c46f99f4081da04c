"""Benchmark of the live node: ingestion rate, per-tick solve time, loop-closure latency.

Run as ``python -m posegraph_ros.bench_node`` (``--help`` for sizes). Three parts:

1. Ingestion: the node in-process (own Context and DDS domain) receives
   odometry messages (raw CDR) at a paced rate, then as one burst as fast as
   the publisher goes, while its timer keeps solving a pre-loaded graph;
   reports messages/s and lost messages.
2. Per-tick solve time on a simulated 10,000-pose stream at 10 keyframes/s:
   the back end the node drives gets one second of stream (10 keyframes and
   their loop closures) per tick and solves, exactly as the optimize timer
   does; reports median and max solve times, overall and at the largest sizes.
3. Loop-closure latency: the node, pre-loaded with most of the stream, gets the
   rest live at 10 keyframes/s over DDS with immediate solves on accepted
   closures; for each closure, the time from its arrival in the node to the
   reception of the first Path published after a solve that includes it.

Timing numbers are printed (and optionally written as JSON), never asserted.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import rclpy
from nav_msgs.msg import Odometry, Path
from numpy.typing import NDArray
from rclpy.context import Context
from rclpy.executors import MultiThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message

import msg_adapters as ma
from posegraph_msgs.msg import LoopClosure
from posegraph_ros.backend import Backend
from posegraph_ros.backend import covariance as cv
from posegraph_ros.backend.config import Config
from posegraph_ros.core import se2
from posegraph_ros.core.graph import FactorKind
from posegraph_ros.offline.simulate import Simulation, simulate_manhattan
from posegraph_ros.ros.node import PoseGraphNode, wait_for_callbacks

FloatArray = NDArray[np.float64]
KEYFRAME_RATE_HZ = 10.0
EVERY_MESSAGE_A_KEYFRAME = {"min_translation_m": 0.0, "min_rotation_rad": 0.0}


# ------------------------------------------------------------------ streams
def spin_in_background(executor: MultiThreadedExecutor, name: str) -> threading.Thread:
    """Spin ``executor`` in a new (started, non-daemon) thread until it is shut down.

    The exception ``spin`` raises when the context is shut down under it ends
    the thread quietly: the harness is tearing down then.
    """

    def spin() -> None:
        try:
            executor.spin()
        except Exception:
            pass

    thread = threading.Thread(target=spin, name=name)
    thread.start()
    return thread


def poll_until(predicate: Callable[[], bool], timeout_sec: float) -> bool:
    """Poll ``predicate`` every 5 ms until true or ``timeout_sec`` passed; its last value."""
    deadline = time.monotonic() + timeout_sec
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.005)
    return predicate()


@dataclass
class Stream:
    """A simulated run as the node sees it: odometry poses and loop closures by stamp."""

    stamps_ns: NDArray[np.int64]
    odom_xyt: FloatArray
    loop_i: NDArray[np.int64]
    loop_j: NDArray[np.int64]
    loop_z_xyt: FloatArray
    loop_cov_xyt: FloatArray

    @classmethod
    def from_simulation(cls, sim: Simulation) -> Stream:
        """The stream of a simulation: integrated odometry, closures ordered by newer pose."""
        loops = sim.factor_kind == FactorKind.LOOP
        z = sim.factor_z_xyt[loops]
        cov = np.stack(
            [
                cv.covariance_from_information(info, zt[2])
                for info, zt in zip(sim.factor_info[loops], z, strict=True)
            ]
        ).reshape(-1, 3, 3)
        order = np.argsort(sim.factor_j[loops], kind="stable")
        return cls(
            stamps_ns=sim.stamps_ns,
            odom_xyt=sim.poses_init_xyt,
            loop_i=sim.factor_i[loops][order],
            loop_j=sim.factor_j[loops][order],
            loop_z_xyt=z[order],
            loop_cov_xyt=cov[order],
        )

    def loops_ending_in(self, lo: int, hi: int) -> NDArray[np.int64]:
        """Indices of closures whose newer pose is in ``[lo, hi)``."""
        return np.flatnonzero((self.loop_j >= lo) & (self.loop_j < hi))

    def feed(self, backend: Backend, lo: int, hi: int) -> None:
        """Poses ``[lo, hi)`` and their closures straight into a back end."""
        for k in range(lo, hi):
            backend.add_odometry(int(self.stamps_ns[k]), self.odom_xyt[k], None)
        for c in self.loops_ending_in(lo, hi):
            backend.add_loop_closure(
                int(self.stamps_ns[self.loop_i[c]]),
                int(self.stamps_ns[self.loop_j[c]]),
                self.loop_z_xyt[c],
                self.loop_cov_xyt[c],
            )


def simulated_stream(num_poses: int, seed: int) -> Stream:
    """A Manhattan-world stream at 10 keyframes/s."""
    return Stream.from_simulation(
        simulate_manhattan(num_poses, seed=seed, rate_hz=KEYFRAME_RATE_HZ)
    )


def odometry_cdr_batch(stamps_ns: NDArray[np.int64], poses_xyt: FloatArray) -> list[bytes]:
    """Serialized ``nav_msgs/Odometry`` messages, built by patching one template.

    Building rclpy messages costs about 110 us each; the bytes of one template
    with the stamp and planar pose written in place cost about 1 us.
    """
    template = ma.loop_closure_to_msg(Odometry, 0, 1, np.zeros(3))
    template.header.frame_id = "odom"
    template.child_frame_id = "base_link"
    # Sentinels locate the fields in the serialized template.
    template.header.stamp.sec, template.header.stamp.nanosec = 0x5A5A5A5A, 0x3C3C3C3C
    template.pose.pose.position.x = 1234.5678
    base = serialize_message(template)
    stamp_at = base.index(np.array([0x5A5A5A5A, 0x3C3C3C3C], "<u4").tobytes())
    pose_at = base.index(np.array([1234.5678], "<f8").tobytes())
    n = len(stamps_ns)
    buf = np.frombuffer(base * n, dtype=np.uint8).reshape(n, len(base)).copy()
    secs, nanos = np.divmod(np.asarray(stamps_ns, np.int64), ma.NS_PER_SEC)
    stamp = np.column_stack([secs, nanos]).astype("<u4")
    buf[:, stamp_at : stamp_at + 8] = stamp.view(np.uint8).reshape(n, 8)
    half = 0.5 * np.asarray(poses_xyt)[:, 2]
    pose7 = np.zeros((n, 7))
    pose7[:, :2] = np.asarray(poses_xyt)[:, :2]
    pose7[:, 5], pose7[:, 6] = np.sin(half), np.cos(half)
    buf[:, pose_at : pose_at + 56] = pose7.astype("<f8").view(np.uint8).reshape(n, 56)
    return [row.tobytes() for row in buf]


# ---------------------------------------------------------------- ROS setup
class LiveNode:
    """A PoseGraphNode and a driver node in their own context, spun in a background thread."""

    def __init__(self, params: dict[str, Any]) -> None:
        self.context = Context()
        rclpy.init(context=self.context, domain_id=10 + os.getpid() % 90)
        overrides = [Parameter(name, value=value) for name, value in params.items()]
        self.node = PoseGraphNode(context=self.context, parameter_overrides=overrides)
        self.driver = Node("bench_driver", context=self.context)
        self.executor = MultiThreadedExecutor(num_threads=4, context=self.context)
        self.executor.add_node(self.node)
        self.executor.add_node(self.driver)
        self._thread = spin_in_background(self.executor, "bench-spin")

    def wait_for(self, predicate: Callable[[], bool], timeout_sec: float) -> bool:
        """Poll ``predicate`` until true or timeout (the spinner thread does the work)."""
        return poll_until(predicate, timeout_sec)

    def close(self) -> None:
        """Stop spinning, wait for running callbacks, destroy everything."""
        self.executor.shutdown()
        wait_for_callbacks(self.executor, 60.0)
        self.context.try_shutdown()
        self._thread.join(timeout=60.0)
        self.node.destroy_node()
        self.driver.destroy_node()


@dataclass
class Recorder:
    """Wraps back-end methods to timestamp what the node does (monotonic seconds)."""

    backend: Backend
    ingested: list[float] = field(default_factory=list)
    closures: list[tuple[float, bool]] = field(default_factory=list)
    solves: list[tuple[float, float, float]] = field(default_factory=list)

    def __post_init__(self) -> None:
        add_odometry, add_loop, optimize = (
            self.backend.add_odometry,
            self.backend.add_loop_closure,
            self.backend.optimize,
        )

        def recorded_odometry(*args: Any, **kwargs: Any) -> Any:
            status = add_odometry(*args, **kwargs)
            self.ingested.append(time.monotonic())
            return status

        def recorded_loop(*args: Any, **kwargs: Any) -> Any:
            arrived = time.monotonic()
            status = add_loop(*args, **kwargs)
            self.closures.append((arrived, bool(status.accepted or status.queued)))
            return status

        def recorded_optimize(*args: Any, **kwargs: Any) -> Any:
            start = time.monotonic()
            result = optimize(*args, **kwargs)
            if result is not None:
                self.solves.append((start, time.monotonic(), float(result.timers.total_s)))
            return result

        self.backend.add_odometry = recorded_odometry
        self.backend.add_loop_closure = recorded_loop
        self.backend.optimize = recorded_optimize


def stats_ms(values_s: list[float]) -> dict[str, float]:
    """Median, 90th percentile and max of durations, in milliseconds."""
    if not values_s:
        return {"count": 0}
    ms = np.asarray(values_s) * 1e3
    return {
        "count": len(ms),
        "median_ms": round(float(np.median(ms)), 2),
        "p90_ms": round(float(np.percentile(ms, 90)), 2),
        "max_ms": round(float(ms.max()), 2),
    }


# ------------------------------------------------------------------ part 1
def bench_ingestion(
    num_messages: int, rate_hz: float, preload_poses: int, seed: int
) -> dict[str, Any]:
    """Odometry over DDS into the node while its timer solves a loaded graph.

    Args:
        num_messages: messages to send.
        rate_hz: send rate; 0 sends as fast as the publisher goes (then keep
            ``num_messages`` within the DDS reader's sample limit, about 5,000
            for Fast DDS, or a burst loses what the buffer cannot hold).
        preload_poses: size of the graph being solved meanwhile.
        seed: simulation seed.
    """
    stream = simulated_stream(preload_poses, seed)
    live = LiveNode(
        {
            "optimize_period_sec": 1.0,  # the default
            "optimize_on_loop_closure": False,
            "odom_qos_depth": num_messages,
        }
    )
    try:
        backend = live.node.backend
        stream.feed(backend, 0, preload_poses)
        backend.optimize()
        recorder = Recorder(backend)
        # Continue from the last pose in 1 cm steps at 1 kHz of stamps: a keyframe
        # every 0.2 m, so the graph keeps changing and the timer keeps solving.
        steps = np.tile([0.01, 0.0, 0.0005], (num_messages, 1))
        poses = np.empty((num_messages, 3))
        pose = stream.odom_xyt[-1]
        for k in range(num_messages):
            pose = se2.compose(pose, steps[k])
            poses[k] = pose
        last_stamp = int(stream.stamps_ns[-1])
        stamps = last_stamp + 1_000_000 * np.arange(1, num_messages + 1, dtype=np.int64)
        payloads = odometry_cdr_batch(stamps, poses)
        qos = QoSProfile(depth=num_messages, reliability=ReliabilityPolicy.RELIABLE)
        publisher = live.driver.create_publisher(Odometry, "odom", qos)
        live.wait_for(lambda: publisher.get_subscription_count() > 0, 10.0)
        solves_before = len(recorder.solves)
        started = time.monotonic()
        chunk = 25
        for first in range(0, num_messages, chunk):
            if rate_hz > 0:
                time.sleep(max(0.0, started + first / rate_hz - time.monotonic()))
            for payload in payloads[first : first + chunk]:
                publisher.publish(payload)
        published = time.monotonic()
        live.wait_for(lambda: len(recorder.ingested) >= num_messages, 30.0)
        done = recorder.ingested[-1] if recorder.ingested else time.monotonic()
        received = len(recorder.ingested)
        overlapping = [s for s in recorder.solves[solves_before:] if s[1] > started and s[0] < done]
        return {
            "messages": num_messages,
            "target_rate_msgs_per_s": rate_hz or "max",
            "preloaded_poses": preload_poses,
            "received": received,
            "lost": num_messages - received,
            "publish_rate_msgs_per_s": round(num_messages / (published - started)),
            "ingest_rate_msgs_per_s": round(received / (done - started)),
            "solves_during_ingestion": len(overlapping),
            "solve_time_during_ingestion": stats_ms([s[2] for s in overlapping]),
        }
    finally:
        live.close()


# ------------------------------------------------------------------ part 2
def bench_solve_ticks(num_poses: int, seed: int) -> dict[str, Any]:
    """One optimize per second of stream (10 keyframes + closures), as the timer does."""
    stream = simulated_stream(num_poses, seed)
    config = Config.from_dict({**EVERY_MESSAGE_A_KEYFRAME, "optimize_on_loop_closure": False})
    backend = Backend(config)
    per_tick = int(KEYFRAME_RATE_HZ)
    times: list[float] = []
    iterations: list[int] = []
    for lo in range(0, num_poses, per_tick):
        stream.feed(backend, lo, min(lo + per_tick, num_poses))
        result = backend.optimize()
        if result is not None:
            times.append(float(result.timers.total_s))
            iterations.append(int(result.iterations))
    tail = max(1, len(times) // 10)
    return {
        "poses": num_poses,
        "loop_closures": len(stream.loop_i),
        "ticks": len(times),
        "solve_time": stats_ms(times),
        "solve_time_last_10pct": stats_ms(times[-tail:]),
        "iterations_median": statistics.median(iterations) if iterations else 0,
    }


# ------------------------------------------------------------------ part 3
def bench_loop_latency(num_poses: int, live_seconds: float, seed: int) -> dict[str, Any]:
    """Closure arrival in the node -> first corrected Path received, live at 10 keyframes/s."""
    stream = simulated_stream(num_poses, seed)
    live_poses = int(live_seconds * KEYFRAME_RATE_HZ)
    preload = num_poses - live_poses
    live = LiveNode(
        {**EVERY_MESSAGE_A_KEYFRAME, "optimize_period_sec": 1.0, "optimize_on_loop_closure": True}
    )
    try:
        backend = live.node.backend
        stream.feed(backend, 0, preload)
        backend.optimize()
        recorder = Recorder(backend)
        path_received: list[float] = []
        live.driver.create_subscription(
            Path,
            "posegraph_node/path",
            lambda _raw: path_received.append(time.monotonic()),
            QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE),
            raw=True,  # a 10,000-pose Path takes 0.2 s to turn into objects
        )
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        odom_pub = live.driver.create_publisher(Odometry, "odom", qos)
        loop_pub = live.driver.create_publisher(LoopClosure, "loop_closures", qos)
        live.wait_for(
            lambda: odom_pub.get_subscription_count() > 0 and loop_pub.get_subscription_count() > 0,
            10.0,
        )
        payloads = odometry_cdr_batch(stream.stamps_ns[preload:], stream.odom_xyt[preload:])
        start = time.monotonic()
        for offset, payload in enumerate(payloads):
            k = preload + offset
            target = start + offset / KEYFRAME_RATE_HZ
            time.sleep(max(0.0, target - time.monotonic()))
            odom_pub.publish(payload)
            for c in stream.loops_ending_in(k, k + 1):
                msg = ma.typed_loop_closure_msg(
                    LoopClosure,
                    int(stream.stamps_ns[stream.loop_i[c]]),
                    int(stream.stamps_ns[stream.loop_j[c]]),
                    stream.loop_z_xyt[c],
                    stream.loop_cov_xyt[c],
                )
                loop_pub.publish(msg)
        live.wait_for(lambda: len(recorder.ingested) >= live_poses, 10.0)
        time.sleep(1.5)  # the last closures' solves and Paths
        latencies = closure_latencies(recorder, path_received)
        return {
            "preloaded_poses": preload,
            "live_poses": live_poses,
            "closures_accepted": sum(ok for _, ok in recorder.closures),
            "solves": len(recorder.solves),
            "solve_time": stats_ms([s[2] for s in recorder.solves]),
            "arrival_to_path": stats_ms(latencies),
        }
    finally:
        live.close()


def closure_latencies(recorder: Recorder, path_received: list[float]) -> list[float]:
    """Per accepted closure: first Path received after the first solve started after it."""
    solves = sorted(recorder.solves)
    paths = np.asarray(sorted(path_received))
    out = []
    for arrived, accepted in recorder.closures:
        if not accepted:
            continue
        solve = next((s for s in solves if s[0] >= arrived), None)
        if solve is None:
            continue
        after = paths[paths >= solve[1]]
        if after.size:
            out.append(float(after[0] - arrived))
    return out


# --------------------------------------------------------------------- CLI
def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m posegraph_ros.bench_node", description=__doc__.split("\n")[0]
    )
    parser.add_argument("--poses", type=int, default=10_000, help="simulated stream length")
    parser.add_argument("--ingest-messages", type=int, default=20_000, help="paced run size")
    parser.add_argument("--ingest-rate", type=float, default=5_000.0, help="paced send rate (Hz)")
    parser.add_argument("--burst-messages", type=int, default=4_000, help="max-rate burst size")
    parser.add_argument(
        "--ingest-preload", type=int, default=5_000, help="graph size to solve meanwhile"
    )
    parser.add_argument("--live-seconds", type=float, default=20.0, help="live part of part 3 (s)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--parts", default="ingest,ticks,latency", help="comma-separated subset")
    parser.add_argument("--json", help="also write the results to this file")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the selected parts and print one JSON document of results."""
    args = _parser().parse_args(argv)
    parts = set(args.parts.split(","))
    results: dict[str, Any] = {"machine_cpus": os.cpu_count()}
    if "ingest" in parts:
        results["ingestion"] = bench_ingestion(
            args.ingest_messages, args.ingest_rate, args.ingest_preload, args.seed
        )
        print(json.dumps({"ingestion": results["ingestion"]}, indent=2), flush=True)
        results["ingestion_burst"] = bench_ingestion(
            args.burst_messages, 0.0, args.ingest_preload, args.seed
        )
        print(json.dumps({"ingestion_burst": results["ingestion_burst"]}, indent=2), flush=True)
    if "ticks" in parts:
        results["solve_ticks"] = bench_solve_ticks(args.poses, args.seed)
        print(json.dumps({"solve_ticks": results["solve_ticks"]}, indent=2), flush=True)
    if "latency" in parts:
        results["loop_latency"] = bench_loop_latency(args.poses, args.live_seconds, args.seed)
        print(json.dumps({"loop_latency": results["loop_latency"]}, indent=2), flush=True)
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(results, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Benchmark of the live node: ingestion rate, per-tick solve time, loop-closure latency.

Run as ``python -m posegraph_ros.bench_node`` (``--help`` for sizes). Three parts:

1. Ingestion: the node in-process (own Context and DDS domain) receives
   odometry messages (raw CDR) at a paced rate, then as one burst as fast as
   the publisher goes, while it keeps solving a pre-loaded graph: loop
   closures between recent odometry stamps (``--ingest-closure-hz``) make its
   closure and timer solves real (chain growth alone leaves the estimate
   settled, and the timer then skips its solve), and ``~/optimize`` calls
   (``--ingest-optimize-hz``) add batch solves; reports messages/s, lost
   messages, and the solves that overlapped the ingestion, by trigger.
2. Per-tick solve time on a simulated 10,000-pose stream at 10 keyframes/s:
   the back end the node drives gets one second of stream (10 keyframes and
   their loop closures) per tick and solves, exactly as the optimize timer
   does; reports median and max solve times, overall and at the largest sizes.
3. Loop-closure latency: the node, pre-loaded with most of the stream (solved,
   its incremental state built, before the node spins), gets the
   rest live at 10 keyframes/s over DDS with immediate solves on accepted
   closures; for each closure, the time from its arrival in the node to the
   reception of the first Path published after a solve that includes it, and
   that route in stages (waiting for the solve thread, the solve, the
   outputs and transport).
   Run once per ``--solver-modes`` entry (incremental, batch), same process.

Each live node gets a DDS domain id of its own, leased as the tests lease
theirs (:mod:`posegraph_ros.ros.dds_domains`), unless ``--domain-id`` is given:
two runs on one machine do not cross-talk.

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
from std_srvs.srv import Trigger

import msg_adapters as ma
from posegraph_msgs.msg import LoopClosure
from posegraph_ros.backend import Backend
from posegraph_ros.backend import covariance as cv
from posegraph_ros.backend.config import Config
from posegraph_ros.core import se2
from posegraph_ros.core.graph import FactorKind
from posegraph_ros.offline.simulate import Simulation, simulate_manhattan
from posegraph_ros.ros.dds_domains import DomainIds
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


def settle(executor: MultiThreadedExecutor, timeout_sec: float) -> bool:
    """Wait until the executor has had no callback in flight for 50 ms (True) or timeout.

    After ``remove_node`` the spinning thread may still hand out callbacks of
    the wait set it was in; the quiet interval lets those start and finish.
    """
    deadline = time.monotonic() + timeout_sec
    quiet = 0
    while quiet < 5:
        if time.monotonic() > deadline:
            return False
        busy = not wait_for_callbacks(executor, max(0.0, deadline - time.monotonic()))
        busy = busy or any(not task.done() for task in list(getattr(executor, "_futures", [])))
        quiet = 0 if busy else quiet + 1
        time.sleep(0.01)
    return True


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
def preload_stream(backend: Backend, stream: Stream, num_poses: int) -> None:
    """The first ``num_poses`` of ``stream`` into ``backend``, solved as a running node has them.

    The optimum of all but the last second of poses (an exact solve), then one
    online tick with that second: the incremental solver's state then exists
    and starts from a converged estimate, as in a node that has been running,
    and the first live closure's solve does not pay for building it.
    """
    warm = min(int(KEYFRAME_RATE_HZ), num_poses - 1)
    stream.feed(backend, 0, num_poses - warm)
    backend.optimize()
    stream.feed(backend, num_poses - warm, num_poses)
    backend.optimize(online=True)


class LiveNode:
    """A PoseGraphNode and a driver node in their own context, spun in a background thread.

    ``before_spin`` gets the node's back end before the executor starts: a
    preload there is not raced by the node's optimize timer (whose solves of a
    half-fed graph would leave the incremental state at a random point).
    """

    def __init__(
        self,
        params: dict[str, Any],
        domain_id: int,
        before_spin: Callable[[Backend], None] | None = None,
    ) -> None:
        self.domain_id = domain_id
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        overrides = [Parameter(name, value=value) for name, value in params.items()]
        self.node = PoseGraphNode(context=self.context, parameter_overrides=overrides)
        if before_spin is not None:
            before_spin(self.node.backend)
        self.driver = Node("bench_driver", context=self.context)
        self.executor = MultiThreadedExecutor(num_threads=4, context=self.context)
        self.executor.add_node(self.node)
        self.executor.add_node(self.driver)
        self._thread = spin_in_background(self.executor, "bench-spin")

    def wait_for(self, predicate: Callable[[], bool], timeout_sec: float) -> bool:
        """Poll ``predicate`` until true or timeout (the spinner thread does the work)."""
        return poll_until(predicate, timeout_sec)

    def close(self) -> None:
        """Stop dispatching, let running callbacks finish, then shut down and destroy.

        Jazzy's ``Executor.shutdown`` destroys its guard condition without
        waiting for the callbacks already handed to its threads: one that
        starts after it raises ``InvalidHandle``, printed at exit as "exception
        was never retrieved: cannot use Destroyable because destruction was
        requested". With the nodes removed first nothing new is dispatched, and
        the executor is idle when it is shut down.
        """
        for node in (self.node, self.driver):
            self.executor.remove_node(node)
        settle(self.executor, 60.0)
        self.executor.shutdown()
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
    closure_reasons: list[str] = field(default_factory=list)  # Status.reason per closure
    solves: list[tuple[float, float, float]] = field(default_factory=list)
    triggers: list[str] = field(default_factory=list)  # per solve: timer, closure or optimize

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
            self.closure_reasons.append(str(status.reason))
            return status

        def recorded_optimize(*args: Any, **kwargs: Any) -> Any:
            start = time.monotonic()
            result = optimize(*args, **kwargs)
            if result is not None:
                self.solves.append((start, time.monotonic(), float(result.timers.total_s)))
                self.triggers.append(solve_trigger(kwargs))
            return result

        self.backend.add_odometry = recorded_odometry
        self.backend.add_loop_closure = recorded_loop
        self.backend.optimize = recorded_optimize


def solve_trigger(optimize_kwargs: dict[str, Any]) -> str:
    """What asked for a back-end solve, from the arguments ``Session.solve`` passes.

    The timer solves with ``skip_if_settled``; a closure's immediate solve is
    ``online`` without it; ``~/optimize`` (and any direct call) is neither.
    """
    if optimize_kwargs.get("skip_if_settled"):
        return "timer"
    return "closure" if optimize_kwargs.get("online") else "optimize"


def count_values(values: list[str]) -> dict[str, int]:
    """How often each value occurs, in order of first occurrence."""
    out: dict[str, int] = {}
    for value in values:
        out[value] = out.get(value, 0) + 1
    return out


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


def overlap_summary(
    solves: list[tuple[float, float, float]], triggers: list[str], start: float, end: float
) -> dict[str, Any]:
    """The solves whose run ``[begin, finish]`` (monotonic s) overlapped ``[start, end]``.

    Returns their count, count per trigger, solves per second of the window and
    their solve times.
    """
    picked = [(s, t) for s, t in zip(solves, triggers, strict=True) if s[1] > start and s[0] < end]
    by_trigger = count_values([trigger for _, trigger in picked])
    window = max(end - start, 1e-9)
    return {
        "solves_during_ingestion": len(picked),
        "solves_during_ingestion_by_trigger": by_trigger,
        "solves_per_s_during_ingestion": round(len(picked) / window, 2),
        "solve_time_during_ingestion": stats_ms([s[2] for s, _ in picked]),
    }


@dataclass(frozen=True)
class ForcedSolves:
    """What the driver sends during ingestion so that the node really solves.

    Attributes:
        closure_hz: loop closures per second of wall time, each between the
            odometry stamps ``closure_lag`` messages apart ending at the last
            message sent, its measurement their odometry relative pose plus a
            small offset (so the solve has a correction to make).
        closure_lag: messages between a closure's two stamps.
        optimize_hz: ``~/optimize`` calls per second (batch solves); 0: none.
    """

    closure_hz: float = 2.0
    closure_lag: int = 1000
    optimize_hz: float = 0.0


CLOSURE_OFFSET_XYT = np.array([0.02, -0.01, 0.002])  # m, m, rad: a correction within sigma
CLOSURE_COV_XYT = np.diag([0.01, 0.01, 0.0025])  # sigma 0.1 m, 0.1 m, 0.05 rad


def closure_schedule(
    num_messages: int, rate_hz: float, forced: ForcedSolves, chunk: int
) -> dict[int, tuple[int, int]]:
    """Closures to send, by the chunk start after which each goes: ``{first: (i, j)}``.

    ``i`` and ``j`` are message indices (``j`` the last of the chunk before
    ``first``, ``i = j - closure_lag``). At ``rate_hz == 0`` (a burst) the
    paced spacing is taken at 5,000 msg/s.
    """
    if forced.closure_hz <= 0:
        return {}
    every = max(chunk, round((rate_hz or 5_000.0) / forced.closure_hz / chunk) * chunk)
    out = {}
    for first in range(every, num_messages, every):
        j = first - 1
        if j - forced.closure_lag >= 0:
            out[first] = (j - forced.closure_lag, j)
    return out


# ------------------------------------------------------------------ part 1
def bench_ingestion(
    num_messages: int,
    rate_hz: float,
    preload_poses: int,
    seed: int,
    domain_id: int,
    forced: ForcedSolves | None = None,
    solver_mode: str = "incremental",
) -> dict[str, Any]:
    """Odometry over DDS into the node while it solves a loaded graph.

    Args:
        num_messages: messages to send.
        rate_hz: send rate; 0 sends as fast as the publisher goes (then keep
            ``num_messages`` within the DDS reader's sample limit, about 5,000
            for Fast DDS, or a burst loses what the buffer cannot hold).
        preload_poses: size of the graph being solved meanwhile.
        seed: simulation seed.
        domain_id: DDS domain of the node and the driver.
        forced: closures and ``~/optimize`` calls sent meanwhile (default
            :class:`ForcedSolves`: 2 closures/s).
        solver_mode: the node's ``solver_mode``.
    """
    forced = ForcedSolves() if forced is None else forced
    stream = simulated_stream(preload_poses, seed)
    live = LiveNode(
        {
            "optimize_period_sec": 1.0,  # the default
            "optimize_on_loop_closure": True,  # the default
            "odom_qos_depth": num_messages,
            "solver_mode": solver_mode,
        },
        domain_id,
        lambda backend: preload_stream(backend, stream, preload_poses),
    )
    try:
        backend = live.node.backend
        recorder = Recorder(backend)
        # Continue from the last pose in 1 cm steps at 1 kHz of stamps: a keyframe
        # every 0.2 m, so the graph keeps growing.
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
        loop_pub = live.driver.create_publisher(
            LoopClosure,
            "loop_closures",
            QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE),
        )
        optimizer = live.driver.create_client(Trigger, "posegraph_node/optimize")
        live.wait_for(
            lambda: (
                publisher.get_subscription_count() > 0 and loop_pub.get_subscription_count() > 0
            ),
            10.0,
        )
        if forced.optimize_hz > 0 and not optimizer.wait_for_service(timeout_sec=10.0):
            raise RuntimeError("posegraph_node/optimize is not available")
        chunk = 25
        closures = closure_schedule(num_messages, rate_hz, forced, chunk)
        optimize_calls = []
        next_optimize = 0.0
        started = time.monotonic()
        for first in range(0, num_messages, chunk):
            if rate_hz > 0:
                time.sleep(max(0.0, started + first / rate_hz - time.monotonic()))
            if first in closures:
                i, j = closures[first]
                z = se2.compose(se2.between(poses[i], poses[j]), CLOSURE_OFFSET_XYT)
                loop_pub.publish(
                    ma.typed_loop_closure_msg(
                        LoopClosure, int(stamps[i]), int(stamps[j]), z, CLOSURE_COV_XYT
                    )
                )
            if forced.optimize_hz > 0 and time.monotonic() >= next_optimize:
                optimize_calls.append(optimizer.call_async(Trigger.Request()))
                next_optimize = time.monotonic() + 1.0 / forced.optimize_hz
            for payload in payloads[first : first + chunk]:
                publisher.publish(payload)
        published = time.monotonic()
        live.wait_for(lambda: len(recorder.ingested) >= num_messages, 30.0)
        done = recorder.ingested[-1] if recorder.ingested else time.monotonic()
        received = len(recorder.ingested)
        live.wait_for(lambda: all(f.done() for f in optimize_calls), 30.0)
        live.wait_for(lambda: len(recorder.closures) >= len(closures), 10.0)
        return {
            "messages": num_messages,
            "target_rate_msgs_per_s": rate_hz or "max",
            "preloaded_poses": preload_poses,
            "solver_mode": solver_mode,
            "domain_id": live.domain_id,
            "received": received,
            "lost": num_messages - received,
            "publish_rate_msgs_per_s": round(num_messages / (published - started)),
            "ingest_rate_msgs_per_s": round(received / (done - started)),
            "ingest_seconds": round(done - started, 3),
            "closures_sent": len(closures),
            "closures_received": len(recorder.closures),
            "closures_accepted": sum(ok for _, ok in recorder.closures),
            "closure_outcomes": count_values(recorder.closure_reasons),
            "optimize_calls": len(optimize_calls),
            **overlap_summary(recorder.solves, recorder.triggers, started, done),
        }
    finally:
        live.close()


# ------------------------------------------------------------------ part 2
def bench_solve_ticks(
    num_poses: int, seed: int, solver_mode: str = "incremental"
) -> dict[str, Any]:
    """One optimize per second of stream (10 keyframes + closures), as the timer does."""
    stream = simulated_stream(num_poses, seed)
    config = Config.from_dict(
        {**EVERY_MESSAGE_A_KEYFRAME, "optimize_on_loop_closure": False, "solver_mode": solver_mode}
    )
    backend = Backend(config)
    per_tick = int(KEYFRAME_RATE_HZ)
    times: list[float] = []
    iterations: list[int] = []
    for lo in range(0, num_poses, per_tick):
        stream.feed(backend, lo, min(lo + per_tick, num_poses))
        result = backend.optimize(skip_if_settled=True, online=True)  # as the timer does
        if result is not None:
            times.append(float(result.timers.total_s))
            iterations.append(int(result.iterations))
    tail = max(1, len(times) // 10)
    return {
        "poses": num_poses,
        "solver_mode": solver_mode,
        "loop_closures": len(stream.loop_i),
        "ticks": len(times),
        "solve_time": stats_ms(times),
        "solve_time_last_10pct": stats_ms(times[-tail:]),
        "iterations_median": statistics.median(iterations) if iterations else 0,
    }


# ------------------------------------------------------------------ part 3
def bench_loop_latency(
    num_poses: int,
    live_seconds: float,
    seed: int,
    domain_id: int,
    solver_mode: str = "incremental",
) -> dict[str, Any]:
    """Closure arrival in the node -> first corrected Path received, live at 10 keyframes/s."""
    stream = simulated_stream(num_poses, seed)
    live_poses = int(live_seconds * KEYFRAME_RATE_HZ)
    preload = num_poses - live_poses
    live = LiveNode(
        {
            **EVERY_MESSAGE_A_KEYFRAME,
            "optimize_period_sec": 1.0,
            "optimize_on_loop_closure": True,
            "solver_mode": solver_mode,
        },
        domain_id,
        lambda backend: preload_stream(backend, stream, preload),
    )
    try:
        backend = live.node.backend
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
        routes = closure_routes(recorder.closures, recorder.solves, path_received)
        return {
            "solver_mode": solver_mode,
            "domain_id": live.domain_id,
            "preloaded_poses": preload,
            "live_poses": live_poses,
            "closures_accepted": sum(ok for _, ok in recorder.closures),
            "solves": len(recorder.solves),
            "solve_time": stats_ms([s[2] for s in recorder.solves]),
            "arrival_to_path": stats_ms(routes.total),
            # The same route in three stages (ClosureRoutes).
            "arrival_to_solve_start": stats_ms(routes.wait),
            "solve_call": stats_ms(routes.solve),
            "solve_end_to_path": stats_ms(routes.publish),
        }
    finally:
        live.close()


@dataclass
class ClosureRoutes:
    """Per accepted closure that reached a Path: its route in stages (s, monotonic).

    ``total[k] == wait[k] + solve[k] + publish[k]``: arrival in the node to the
    start of the first solve that began after it (the solve thread busy with
    an earlier solve, the request's dispatch), that solve's
    ``Backend.optimize`` call, and its end to the first Path received after it
    (the session's outputs, the transport).
    """

    total: list[float] = field(default_factory=list)
    wait: list[float] = field(default_factory=list)
    solve: list[float] = field(default_factory=list)
    publish: list[float] = field(default_factory=list)


def closure_routes(
    closures: list[tuple[float, bool]],
    solves: list[tuple[float, float, float]],
    path_received: list[float],
) -> ClosureRoutes:
    """Per accepted closure: first Path received after the first solve started after it.

    Args:
        closures: ``(arrival, accepted)`` per closure (:attr:`Recorder.closures`).
        solves: ``(start, end, solver time)`` per solve (:attr:`Recorder.solves`).
        path_received: reception times of the Paths.
    """
    ordered = sorted(solves)
    paths = np.asarray(sorted(path_received))
    out = ClosureRoutes()
    for arrived, accepted in closures:
        if not accepted:
            continue
        solve = next((s for s in ordered if s[0] >= arrived), None)
        if solve is None:
            continue
        after = paths[paths >= solve[1]]
        if after.size:
            out.total.append(float(after[0] - arrived))
            out.wait.append(solve[0] - arrived)
            out.solve.append(solve[1] - solve[0])
            out.publish.append(float(after[0] - solve[1]))
    return out


# --------------------------------------------------------------------- CLI
SOLVER_MODES = ("incremental", "batch")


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
    parser.add_argument(
        "--ingest-closure-hz",
        type=float,
        default=ForcedSolves.closure_hz,
        help="loop closures per second sent during ingestion (each forces a real solve); 0: none",
    )
    parser.add_argument(
        "--ingest-optimize-hz",
        type=float,
        default=ForcedSolves.optimize_hz,
        help="~/optimize calls per second during ingestion (batch solves); 0: none",
    )
    parser.add_argument("--live-seconds", type=float, default=20.0, help="live part of part 3 (s)")
    parser.add_argument(
        "--solver-modes",
        default="incremental,batch",
        help="comma-separated solver_mode values; ticks and latency run once per mode, "
        "ingestion in the first",
    )
    parser.add_argument(
        "--domain-id",
        type=int,
        help="DDS domain of every live node (default: a free one, leased as the tests do)",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--parts", default="ingest,ticks,latency", help="comma-separated subset")
    parser.add_argument("--json", help="also write the results to this file")
    return parser


def _modes(text: str) -> list[str]:
    modes = [m.strip() for m in text.split(",") if m.strip()]
    bad = [m for m in modes if m not in SOLVER_MODES]
    if bad or not modes:
        raise ValueError(f"--solver-modes: {bad or text!r}; choose from {', '.join(SOLVER_MODES)}")
    return modes


def _emit(results: dict[str, Any], key: str, value: dict[str, Any]) -> None:
    results[key] = value
    print(json.dumps({key: value, "load_average": _load()}, indent=2), flush=True)


def _load() -> str:
    one, five, fifteen = os.getloadavg()
    return f"{one:.2f} {five:.2f} {fifteen:.2f}"


def main(argv: list[str] | None = None) -> int:
    """Run the selected parts and print one JSON document of results per part."""
    parser = _parser()
    args = parser.parse_args(argv)
    try:
        modes = _modes(args.solver_modes)
        domains = DomainIds(args.domain_id)
    except ValueError as err:
        parser.error(str(err))
    parts = set(args.parts.split(","))
    results: dict[str, Any] = {"machine_cpus": os.cpu_count(), "load_average_start": _load()}
    forced = ForcedSolves(closure_hz=args.ingest_closure_hz, optimize_hz=args.ingest_optimize_hz)
    if "ingest" in parts:
        paced = bench_ingestion(
            args.ingest_messages,
            args.ingest_rate,
            args.ingest_preload,
            args.seed,
            domains.next(),
            forced,
            modes[0],
        )
        _emit(results, "ingestion", paced)
        burst = bench_ingestion(
            args.burst_messages,
            0.0,
            args.ingest_preload,
            args.seed,
            domains.next(),
            forced,
            modes[0],
        )
        _emit(results, "ingestion_burst", burst)
    for mode in modes:
        suffix = "" if mode == "incremental" else f"_{mode}"
        if "ticks" in parts:
            _emit(results, "solve_ticks" + suffix, bench_solve_ticks(args.poses, args.seed, mode))
        if "latency" in parts:
            latency = bench_loop_latency(
                args.poses, args.live_seconds, args.seed, domains.next(), mode
            )
            _emit(results, "loop_latency" + suffix, latency)
    results["load_average_end"] = _load()
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(results, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())

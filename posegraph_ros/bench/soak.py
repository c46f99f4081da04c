"""Soak run and load benchmark of the live node (issue 5, "Load").

Run as ``python -m posegraph_ros.bench_soak`` (``--help`` for options). Two parts:

1. Soak: the node in-process with ``use_sim_time``; a driver publishes
   ``/clock`` running ``--speedup`` times faster than wall time, 100 Hz
   odometry of a robot driving laps around a rectangle (small odometry noise)
   and 1 Hz loop closures (true relative pose between the newest state and the
   state about one lap earlier) for ``--sim-minutes`` of sim time. Prints a table
   every ``--table-every-sec`` sim seconds: sim and wall time, poses, factors,
   RSS, odometry buffer, loop queue, DDS backlog, last solve time.
2. Rate sweep: odometry alone at increasing publish rates, a fixed number of
   messages each; reports, per rate, lost messages and whether the backlog
   grew, and the highest rate with zero loss and no growing backlog.

``run_soak`` is also what ``test/test_soak.py`` drives. Numbers are printed,
never asserted here.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import rclpy
from builtin_interfaces.msg import Time
from nav_msgs.msg import Odometry
from nav_msgs.msg import Path as PathMsg
from numpy.typing import NDArray
from rclpy.context import Context
from rclpy.executors import MultiThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from rosgraph_msgs.msg import Clock

import msg_adapters as ma
from posegraph_msgs.msg import LoopClosure
from posegraph_ros.bench.node import odometry_cdr_batch, poll_until, spin_in_background
from posegraph_ros.ros.dds_domains import DomainIds
from posegraph_ros.ros.node import EXECUTOR_THREADS, PoseGraphNode, wait_for_callbacks

FloatArray = NDArray[np.float64]
NS_PER_SEC = 1_000_000_000
# Sim epoch of the first odometry stamp: stamp zero is rejected as invalid.
T0_NS = 1_000 * NS_PER_SEC
ODOM_RATE_HZ = 100
LOOP_RATE_HZ = 1
# Rectangle laps: 8 m x 4 m at 1 m/s, turning in place at pi/2 rad/s at each
# corner; one lap is 24 s of driving plus 4 s of turning.
SIDE_M = (8.0, 4.0, 8.0, 4.0)
SPEED_MPS = 1.0
TURN_RADPS = np.pi / 2
LAP_SEC = 28
# The closure partner of the state at t is the state at t - LOOP_BACK_SEC: about
# one lap earlier, 1 m behind the same place, so z is not the identity.
LOOP_BACK_SEC = LAP_SEC - 1
# Odometry noise per 10 ms step (1 sigma): forward, lateral, yaw.
ODOM_NOISE = (1e-4, 5e-5, 2e-5)
# Covariance the closures carry (x, y, yaw variances, frame i).
LOOP_COV_XYT = np.diag([0.05**2, 0.05**2, 0.01**2])
# The driver publishes this much sim time per wall tick.
TICK_SIM_SEC = 0.1
# GIL switch interval while a harness runs (s). The driver shares the
# interpreter with the executor threads, and every publish releases the GIL: at
# Python's default 5 ms each publish can wait that long to get it back, which
# caps the in-process driver near 500 msg/s (measured: 491 of 1,000 msg/s). A
# driver in its own process (a robot) does not have this handicap.
DRIVER_SWITCH_INTERVAL_SEC = 0.0005


# ------------------------------------------------------------------ stream
def rectangle_increments(num_steps: int, rate_hz: int = ODOM_RATE_HZ) -> FloatArray:
    """Noise-free body-frame increments ``(num_steps, 3)`` [m, m, rad] of rectangle laps."""
    dt = 1.0 / rate_hz
    pattern: list[FloatArray] = []
    for side in SIDE_M:
        drive = round(side / SPEED_MPS * rate_hz)
        turn = round((np.pi / 2) / TURN_RADPS * rate_hz)
        pattern.append(np.tile([SPEED_MPS * dt, 0.0, 0.0], (drive, 1)))
        pattern.append(np.tile([0.0, 0.0, TURN_RADPS * dt], (turn, 1)))
    lap = np.concatenate(pattern)
    reps = -(-num_steps // len(lap))
    return np.tile(lap, (reps, 1))[:num_steps]


def integrate(increments_xyt: FloatArray) -> FloatArray:
    """Poses ``(N, 3)`` from composing body increments, first pose at the origin.

    Composition ``x_k = x_{k-1} (+) d_k`` is a cumulative sum once the heading
    before each step is known: theta is the running sum of the yaw increments.
    """
    theta = np.concatenate([[0.0], np.cumsum(increments_xyt[1:, 2])])
    heading_before = theta[:-1]
    c, s = np.cos(heading_before), np.sin(heading_before)
    dx, dy = increments_xyt[1:, 0], increments_xyt[1:, 1]
    steps_xy = np.column_stack([c * dx - s * dy, s * dx + c * dy])
    xy = np.vstack([np.zeros(2), np.cumsum(steps_xy, axis=0)])
    wrapped = np.mod(theta + np.pi, 2 * np.pi) - np.pi
    wrapped[wrapped == -np.pi] = np.pi  # (-pi, pi]
    return np.column_stack([xy, wrapped])


def relative_pose(a_xyt: FloatArray, b_xyt: FloatArray) -> FloatArray:
    """Rows of ``a^-1 * b`` (pose of b in the frame of a), ``(N, 3)``."""
    d = b_xyt[:, :2] - a_xyt[:, :2]
    c, s = np.cos(a_xyt[:, 2]), np.sin(a_xyt[:, 2])
    dtheta = np.mod(b_xyt[:, 2] - a_xyt[:, 2] + np.pi, 2 * np.pi) - np.pi
    return np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], dtheta])


@dataclass
class SoakStream:
    """Odometry and loop closures of the soak run, by stamp."""

    stamps_ns: NDArray[np.int64]
    odom_xyt: FloatArray
    true_xyt: FloatArray
    loop_i: NDArray[np.int64]
    loop_j: NDArray[np.int64]
    loop_z_xyt: FloatArray

    @property
    def num_closures(self) -> int:
        """Number of loop closures."""
        return len(self.loop_j)


def soak_stream(sim_sec: float, seed: int = 0) -> SoakStream:
    """100 Hz odometry and 1 Hz closures for ``sim_sec`` seconds of sim time."""
    n = round(sim_sec * ODOM_RATE_HZ)
    ideal = rectangle_increments(n)
    rng = np.random.default_rng(seed)
    noisy = ideal + rng.normal(0.0, ODOM_NOISE, ideal.shape)
    stamps = T0_NS + (NS_PER_SEC // ODOM_RATE_HZ) * np.arange(n, dtype=np.int64)
    true_xyt = integrate(ideal)
    step = ODOM_RATE_HZ // LOOP_RATE_HZ
    back = LOOP_BACK_SEC * ODOM_RATE_HZ
    # Closures at every whole second once a state one lap back exists.
    loop_j = np.arange(back, n, step, dtype=np.int64)
    loop_i = loop_j - back
    z = relative_pose(true_xyt[loop_i], true_xyt[loop_j])
    return SoakStream(stamps, integrate(noisy), true_xyt, loop_i, loop_j, z)


# --------------------------------------------------------------- ROS setup
def rss_mb() -> float:
    """Resident set size of this process (VmRSS), MB."""
    with open("/proc/self/status", encoding="ascii") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


class SoakHarness:
    """A PoseGraphNode and a driver node in their own context, spun in the background."""

    def __init__(self, params: dict[str, Any], domain_id: int, namespace: str = "") -> None:
        self._switch_interval = sys.getswitchinterval()
        sys.setswitchinterval(DRIVER_SWITCH_INTERVAL_SEC)
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        overrides = [Parameter(name, value=value) for name, value in params.items()]
        ns = {"namespace": namespace} if namespace else {}
        self.node = PoseGraphNode(context=self.context, parameter_overrides=overrides, **ns)
        self.driver = Node("soak_driver", context=self.context, **ns)
        # The node's own thread count plus one for the driver's subscription.
        self.executor = MultiThreadedExecutor(
            num_threads=EXECUTOR_THREADS + 1, context=self.context
        )
        self.executor.add_node(self.node)
        self.executor.add_node(self.driver)
        self._latest_path: bytes | None = None
        self.paths_received = 0
        self._thread = spin_in_background(self.executor, "soak-spin")

    def subscribe_path(self) -> None:
        """Keep only the newest Path (raw): holding every one would grow this process's RSS."""

        def on_path(raw: bytes) -> None:
            self._latest_path = raw
            self.paths_received += 1

        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self.driver.create_subscription(PathMsg, "posegraph_node/path", on_path, qos, raw=True)

    def latest_path_stamps_ns(self) -> NDArray[np.int64]:
        """Stamps of the newest Path received (empty when none)."""
        raw = self._latest_path
        if raw is None:
            return np.zeros(0, dtype=np.int64)
        msg = deserialize_message(raw, PathMsg)
        return np.array([ma.stamp_to_ns(p.header.stamp) for p in msg.poses], dtype=np.int64)

    def wait_for(self, predicate: Callable[[], bool], timeout_sec: float) -> bool:
        """Poll ``predicate`` until true or timeout (the spinner thread does the work)."""
        return poll_until(predicate, timeout_sec)

    def close(self) -> None:
        """Stop spinning, wait for running callbacks, destroy everything."""
        self.executor.shutdown(timeout_sec=30.0)
        wait_for_callbacks(self.executor, 30.0)
        self.context.try_shutdown()
        self._thread.join(timeout=30.0)
        self.node.destroy_node()
        self.driver.destroy_node()
        sys.setswitchinterval(self._switch_interval)


# ------------------------------------------------------------------- soak
@dataclass
class Sample:
    """One look at the running node (counts, sizes, and what is still in flight)."""

    sim_sec: float
    wall_sec: float
    poses: int
    factors: int
    rss_mb: float
    odom_buffer: int
    loop_queue: int
    odom_backlog: int  # published - received by the back end
    loop_backlog: int  # published - accepted by the back end
    solves: int
    solve_ms: float


@dataclass
class SoakResult:
    """What a soak run published, what the node took, and the samples taken meanwhile."""

    sim_sec: float
    speedup: float
    odom_published: int
    loops_published: int
    last_odom_stamp_ns: int
    caps: dict[str, int]
    samples: list[Sample] = field(default_factory=list)
    wall_sec: float = 0.0
    catch_up_wall_sec: float = float("nan")
    final_diagnostics: dict[str, Any] = field(default_factory=dict)
    path_last_stamp_ns: int = 0
    path_poses: int = 0


def take_sample(
    node: PoseGraphNode, sim_sec: float, wall_sec: float, sent: tuple[int, int]
) -> Sample:
    """Sample the node's diagnostics and this process's RSS."""
    diag = node.backend.diagnostics()
    last = diag["last_solve"] or {}
    return Sample(
        sim_sec=sim_sec,
        wall_sec=wall_sec,
        poses=diag["poses"],
        factors=diag["factors"],
        rss_mb=rss_mb(),
        odom_buffer=diag["odom_buffer"],
        loop_queue=diag["loop_queue"],
        odom_backlog=sent[0] - diag["received"].get("odometry", 0),
        loop_backlog=sent[1] - diag["accepted"].get("loop_closure", 0),
        solves=diag["solves"],
        solve_ms=1e3 * float(last.get("time_s", float("nan"))),
    )


def clock_msg(stamp_ns: int) -> Clock:
    """A ``/clock`` message at ``stamp_ns``."""
    sec, nanosec = ma.ns_to_sec_nanosec(stamp_ns)
    return Clock(clock=Time(sec=sec, nanosec=nanosec))


def run_soak(
    sim_sec: float,
    speedup: float,
    domain_id: int,
    namespace: str = "",
    sample_every_sim_sec: float = 1.0,
    seed: int = 0,
    params: dict[str, Any] | None = None,
    on_sample: Callable[[Sample], None] | None = None,
) -> SoakResult:
    """Drive an in-process node with sim-time odometry and closures at ``speedup`` x.

    Args:
        sim_sec: length of the run in sim time (s).
        speedup: sim seconds per wall second.
        domain_id: DDS domain of the run (keep runs of other processes apart).
        namespace: namespace of the node and the driver.
        sample_every_sim_sec: sampling period (s of sim time).
        seed: odometry noise seed.
        params: node parameter overrides on top of ``use_sim_time``.
        on_sample: called with each sample as it is taken (tables).
    """
    stream = soak_stream(sim_sec, seed)
    harness = SoakHarness({"use_sim_time": True, **(params or {})}, domain_id, namespace)
    try:
        return _drive(harness, stream, sim_sec, speedup, sample_every_sim_sec, on_sample)
    finally:
        harness.close()


def _drive(
    harness: SoakHarness,
    stream: SoakStream,
    sim_sec: float,
    speedup: float,
    sample_every_sim_sec: float,
    on_sample: Callable[[Sample], None] | None,
) -> SoakResult:
    node, driver = harness.node, harness.driver
    caps = {
        name: int(node.get_parameter(name).value)
        for name in ("odom_buffer_size", "loop_queue_size", "odom_qos_depth")
    }
    reliable = QoSProfile(depth=caps["odom_qos_depth"], reliability=ReliabilityPolicy.RELIABLE)
    odom_pub = driver.create_publisher(Odometry, "odom", reliable)
    loop_pub = driver.create_publisher(LoopClosure, "loop_closures", reliable)
    clock_pub = driver.create_publisher(Clock, "/clock", QoSProfile(depth=10))
    harness.subscribe_path()
    up = harness.wait_for(
        lambda: all(p.get_subscription_count() > 0 for p in (odom_pub, loop_pub, clock_pub)), 15.0
    )
    if not up:
        raise RuntimeError("the node did not subscribe to odom, loop_closures and /clock")
    clock_pub.publish(clock_msg(T0_NS))
    if not harness.wait_for(lambda: node.get_clock().now().nanoseconds >= T0_NS, 10.0):
        raise RuntimeError("the node's clock did not follow /clock")

    n = len(stream.stamps_ns)
    result = SoakResult(sim_sec, speedup, n, stream.num_closures, int(stream.stamps_ns[-1]), caps)
    per_tick = round(TICK_SIM_SEC * ODOM_RATE_HZ)
    tick_wall = TICK_SIM_SEC / speedup
    sample_every = max(1, round(sample_every_sim_sec / TICK_SIM_SEC))
    chunk = ODOM_RATE_HZ  # CDR built one sim second at a time: no 60,000-message list
    payloads: list[bytes] = []
    next_loop = 0
    started = time.monotonic()
    for tick, first in enumerate(range(0, n, per_tick)):
        time.sleep(max(0.0, started + tick * tick_wall - time.monotonic()))
        if first % chunk == 0:
            hi = min(first + chunk, n)
            payloads = odometry_cdr_batch(stream.stamps_ns[first:hi], stream.odom_xyt[first:hi])
        last = min(first + per_tick, n)
        clock_pub.publish(clock_msg(int(stream.stamps_ns[last - 1])))
        for payload in payloads[first % chunk : first % chunk + (last - first)]:
            odom_pub.publish(payload)
        while next_loop < stream.num_closures and stream.loop_j[next_loop] < last:
            loop_pub.publish(_closure_msg(stream, next_loop))
            next_loop += 1
        if (tick + 1) % sample_every == 0:
            sim_now = (int(stream.stamps_ns[last - 1]) - T0_NS) / NS_PER_SEC
            sample = take_sample(node, sim_now, time.monotonic() - started, (last, next_loop))
            result.samples.append(sample)
            if on_sample is not None:
                on_sample(sample)
    published = time.monotonic()
    result.catch_up_wall_sec = _catch_up(harness, stream, clock_pub, speedup)
    result.wall_sec = published - started
    _wait_for_final_path(harness, stream, clock_pub, speedup, result)
    result.final_diagnostics = node.backend.diagnostics()
    return result


def _closure_msg(stream: SoakStream, c: int) -> LoopClosure:
    return ma.typed_loop_closure_msg(
        LoopClosure,
        int(stream.stamps_ns[stream.loop_i[c]]),
        int(stream.stamps_ns[stream.loop_j[c]]),
        stream.loop_z_xyt[c],
        LOOP_COV_XYT,
    )


def _run_clock_until(
    predicate: Callable[[], bool],
    clock_pub: Any,
    start_ns: int,
    speedup: float,
    timeout_sec: float,
) -> float:
    """Keep sim time going (timers run on it) until ``predicate``; wall seconds, inf on timeout."""
    started = time.monotonic()
    while time.monotonic() - started < timeout_sec:
        if predicate():
            return time.monotonic() - started
        elapsed_ns = round((time.monotonic() - started) * speedup * NS_PER_SEC)
        clock_pub.publish(clock_msg(start_ns + elapsed_ns))
        time.sleep(TICK_SIM_SEC / speedup)
    return time.monotonic() - started if predicate() else float("inf")


def _catch_up(harness: SoakHarness, stream: SoakStream, clock_pub: Any, speedup: float) -> float:
    """Wall seconds after the last publish until every message is in and the queue is empty."""
    backend = harness.node.backend
    n, closures = len(stream.stamps_ns), stream.num_closures

    def all_in() -> bool:
        diag = backend.diagnostics()
        return (
            diag["received"].get("odometry", 0) == n
            and diag["received"].get("loop_closure", 0) == closures
            and diag["loop_queue"] == 0
        )

    return _run_clock_until(all_in, clock_pub, int(stream.stamps_ns[-1]), speedup, 30.0)


def _wait_for_final_path(
    harness: SoakHarness,
    stream: SoakStream,
    clock_pub: Any,
    speedup: float,
    result: SoakResult,
) -> None:
    last_stamp = int(stream.stamps_ns[-1])

    def covered() -> bool:
        stamps = harness.latest_path_stamps_ns()
        return stamps.size > 0 and int(stamps[-1]) >= last_stamp

    _run_clock_until(covered, clock_pub, last_stamp, speedup, 15.0)
    stamps = harness.latest_path_stamps_ns()
    result.path_poses = int(stamps.size)
    result.path_last_stamp_ns = int(stamps[-1]) if stamps.size else 0


# -------------------------------------------------------------- rate sweep
@dataclass
class RateStep:
    """One step of the sweep: odometry at one target rate into a fresh node."""

    target_rate: float
    messages: int
    publish_rate: float = 0.0
    ingest_rate: float = 0.0
    received: int = 0
    max_backlog: int = 0
    drain_sec: float = float("nan")

    @property
    def lost(self) -> int:
        """Messages published and never counted by the back end."""
        return self.messages - self.received

    @property
    def sustained(self) -> bool:
        """Nothing lost, and the node took messages as fast as they were sent.

        A node that keeps up ingests at the publish rate, its backlog bounded by
        what arrives during its longest pause; one that does not ingests slower,
        so its backlog grows by the difference for as long as the stream lasts.
        5% covers the pauses at the start and end of a short step.
        """
        return self.lost == 0 and self.ingest_rate >= 0.95 * self.publish_rate


def run_rate_step(
    rate_hz: float, num_messages: int, domain_id: int, odom_qos_depth: int, seed: int = 0
) -> RateStep:
    """Publish ``num_messages`` odometry messages at ``rate_hz`` to a fresh node."""
    stream = soak_stream(num_messages / ODOM_RATE_HZ, seed)
    harness = SoakHarness({"odom_qos_depth": odom_qos_depth}, domain_id)
    step = RateStep(rate_hz, len(stream.stamps_ns))
    try:
        backend = harness.node.backend
        qos = QoSProfile(depth=odom_qos_depth, reliability=ReliabilityPolicy.RELIABLE)
        pub = harness.driver.create_publisher(Odometry, "odom", qos)
        if not harness.wait_for(lambda: pub.get_subscription_count() > 0, 15.0):
            raise RuntimeError("the node did not subscribe to odom")
        payloads = odometry_cdr_batch(stream.stamps_ns, stream.odom_xyt)

        def received() -> int:
            return backend.diagnostics()["received"].get("odometry", 0)

        per_chunk = max(1, round(rate_hz / 100))  # one chunk per 10 ms
        started = time.monotonic()
        for c, first in enumerate(range(0, len(payloads), per_chunk)):
            time.sleep(max(0.0, started + c * per_chunk / rate_hz - time.monotonic()))
            for payload in payloads[first : first + per_chunk]:
                pub.publish(payload)
            if c % 10 == 0:
                step.max_backlog = max(step.max_backlog, first + per_chunk - received())
        published = time.monotonic()
        step.received, done = _wait_until_settled(received, step.messages)
        step.publish_rate = step.messages / (published - started)
        step.ingest_rate = step.received / (done - started)
        step.drain_sec = done - published
        return step
    finally:
        harness.close()


def _wait_until_settled(
    count: Callable[[], int], expected: int, quiet_sec: float = 2.0, timeout_sec: float = 30.0
) -> tuple[int, float]:
    """Poll ``count`` until it reaches ``expected`` or stops changing for ``quiet_sec``.

    Returns:
        The final count and the monotonic time it last changed (what an ingest
        rate must be measured to when messages were lost).
    """
    last_value, last_change = count(), time.monotonic()
    deadline = last_change + timeout_sec
    while last_value < expected and time.monotonic() < deadline:
        time.sleep(0.005)
        value = count()
        if value != last_value:
            last_value, last_change = value, time.monotonic()
        elif time.monotonic() - last_change > quiet_sec:
            break
    return last_value, last_change


# --------------------------------------------------------------------- CLI
TABLE_COLUMNS = (
    ("sim_s", "sim_sec", "{:8.1f}"),
    ("wall_s", "wall_sec", "{:8.1f}"),
    ("poses", "poses", "{:7d}"),
    ("factors", "factors", "{:8d}"),
    ("rss_MB", "rss_mb", "{:8.1f}"),
    ("odom_buf", "odom_buffer", "{:9d}"),
    ("loop_q", "loop_queue", "{:7d}"),
    ("odom_lag", "odom_backlog", "{:9d}"),
    ("loop_lag", "loop_backlog", "{:9d}"),
    ("solves", "solves", "{:7d}"),
    ("solve_ms", "solve_ms", "{:9.1f}"),
)


def table_header() -> str:
    """Header line of the soak table."""
    widths = [len(fmt.format(0)) for _, _, fmt in TABLE_COLUMNS]
    return " ".join(name.rjust(w) for (name, _, _), w in zip(TABLE_COLUMNS, widths, strict=True))


def table_row(sample: Sample) -> str:
    """One line of the soak table."""
    return " ".join(fmt.format(getattr(sample, attr)) for _, attr, fmt in TABLE_COLUMNS)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m posegraph_ros.bench_soak", description=__doc__.split("\n")[0]
    )
    parser.add_argument("--sim-minutes", type=float, default=10.0, help="soak length (sim min)")
    parser.add_argument("--speedup", type=float, default=10.0, help="sim seconds per wall second")
    parser.add_argument(
        "--table-every-sec", type=float, default=30.0, help="table row period (sim s)"
    )
    parser.add_argument(
        "--rates",
        default="1000,2000,5000,10000,20000",
        help="comma-separated odometry rates of the sweep (msg/s); empty skips it",
    )
    parser.add_argument("--rate-messages", type=int, default=10_000, help="messages per rate")
    parser.add_argument(
        "--odom-qos-depth",
        type=int,
        default=10_000,
        help="odometry history depth, soak and sweep (the default 1,000 scaled by 10x)",
    )
    parser.add_argument("--skip-soak", action="store_true", help="only the rate sweep")
    parser.add_argument(
        "--domain-id",
        type=int,
        help="DDS domain of the run (default: a free one, leased as the tests do)",
    )
    parser.add_argument("--seed", type=int, default=0)
    return parser


def _print_soak(args: argparse.Namespace, domain_id: int) -> None:
    print(f"soak: {args.sim_minutes:g} sim min at {args.speedup:g}x", flush=True)
    print(table_header(), flush=True)
    every = max(1, round(args.table_every_sec))
    result = run_soak(
        60.0 * args.sim_minutes,
        args.speedup,
        domain_id,
        sample_every_sim_sec=1.0,
        seed=args.seed,
        params={"odom_qos_depth": args.odom_qos_depth},
        on_sample=lambda s: (
            print(table_row(s), flush=True) if round(s.sim_sec + 0.01) % every == 0 else None
        ),
    )
    diag = result.final_diagnostics
    half = [s for s in result.samples if s.sim_sec >= result.sim_sec / 2]
    print(
        f"published odometry {result.odom_published}, closures {result.loops_published}; "
        f"received {diag['received']}, accepted {diag['accepted']}, "
        f"rejected_total {diag['rejected_total']}\n"
        f"wall {result.wall_sec:.1f} s, catch-up after the last message "
        f"{result.catch_up_wall_sec:.2f} s wall; max odom_buffer "
        f"{max(s.odom_buffer for s in result.samples)} (cap {result.caps['odom_buffer_size']}), "
        f"max loop_queue {max(s.loop_queue for s in result.samples)} "
        f"(cap {result.caps['loop_queue_size']}); last Path {result.path_poses} poses, "
        f"covers the last odometry stamp: {result.path_last_stamp_ns >= result.last_odom_stamp_ns}"
    )
    if half:
        grew = half[-1].rss_mb - half[0].rss_mb
        added = half[-1].poses - half[0].poses
        print(
            f"RSS over the second half: {half[0].rss_mb:.1f} -> {half[-1].rss_mb:.1f} MB "
            f"(+{grew:.1f} MB for +{added} poses, {1024 * grew / max(added, 1):.1f} KB/pose)",
            flush=True,
        )


def _print_sweep(args: argparse.Namespace, domain_id: int) -> None:
    rates = [float(r) for r in args.rates.split(",") if r.strip()]
    if not rates:
        return
    print(
        f"\nrate sweep: {args.rate_messages} odometry messages per rate, "
        f"odom_qos_depth {args.odom_qos_depth}",
        flush=True,
    )
    print("target_msg/s publish_msg/s ingest_msg/s  lost max_backlog drain_s sustained")
    best = None
    for rate in rates:
        step = run_rate_step(rate, args.rate_messages, domain_id, args.odom_qos_depth, args.seed)
        print(
            f"{step.target_rate:12.0f} {step.publish_rate:13.0f} {step.ingest_rate:12.0f} "
            f"{step.lost:5d} {step.max_backlog:11d} {step.drain_sec:7.2f} {step.sustained!s:>9}",
            flush=True,
        )
        if step.sustained:
            best = step
    if best is None:
        print("highest sustained odometry rate: none of the rates tried")
    else:
        print(
            f"highest sustained odometry rate: {best.target_rate:.0f} msg/s target "
            f"({best.publish_rate:.0f} msg/s published, zero loss)"
        )


def main(argv: list[str] | None = None) -> int:
    """Run the soak (table) and the rate sweep; print both."""
    parser = _parser()
    args = parser.parse_args(argv)
    try:
        domain_id = DomainIds(args.domain_id).next()
    except ValueError as err:
        parser.error(str(err))
    print(
        f"machine cpus: {os.cpu_count()}, load average {os.getloadavg()[0]:.2f}, "
        f"DDS domain {domain_id}",
        flush=True,
    )
    if not args.skip_soak:
        _print_soak(args, domain_id)
    _print_sweep(args, domain_id)
    print(f"load average at the end {os.getloadavg()[0]:.2f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

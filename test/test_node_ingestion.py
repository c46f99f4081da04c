"""Ingestion keeps going while a long solve of a 10,000-pose graph runs; nothing is lost."""

from __future__ import annotations

import threading
import time

import numpy as np
from nav_msgs.msg import Odometry, Path
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy_helpers import LATCHED, WAIT_SEC, Inbox, RosEnv, odometry
from std_srvs.srv import Trigger

import msg_adapters as ma
from posegraph_ros.core import se2
from posegraph_ros.ros.node import PoseGraphNode

N_GRAPH = 10_000
N_DURING = 3_000
T0_NS = 1_000_000_000
STEP_NS = 10_000_000


def drifting_walk(n: int, seed: int = 1) -> np.ndarray:
    """Odometry poses of a long wiggly walk."""
    rng = np.random.default_rng(seed)
    steps = np.zeros((n, 3))
    steps[:, 0] = 0.2
    steps[:, 2] = 0.05 * np.sin(np.arange(n) / 40.0)
    steps += rng.normal(0.0, [0.005, 0.005, 0.001], steps.shape)
    poses = np.zeros((n, 3))
    for k in range(1, n):
        poses[k] = se2.compose(poses[k - 1], steps[k])
    return poses


class Timeline:
    """Wraps back-end methods to record when they ran (monotonic seconds).

    The solver's ``solve`` (called by ``optimize`` outside the back end's lock)
    signals ``solve_started``, runs, and then waits until an odometry message
    has been ingested since it began (``hold_sec`` at most): the overlap the
    test checks then does not depend on how fast this machine solves. A back
    end that blocked ingestion during its solve would make that wait run out.
    """

    def __init__(self, backend, hold_sec: float = 30.0) -> None:
        self.ingest_times: list[float] = []
        self.solves: list[tuple[float, float]] = []
        self.solve_started = threading.Event()
        self._ingested_in_solve = threading.Event()
        self._in_solve = False
        self._hold_sec = hold_sec
        self._add, self._optimize = backend.add_odometry, backend.optimize
        backend.add_odometry = self.add_odometry
        backend.optimize = self.optimize
        solver = backend._get_solver()
        self._solve = solver.solve
        solver.solve = self.solve
        self._lock = threading.Lock()

    def add_odometry(self, *args, **kwargs):
        self.ingest_times.append(time.monotonic())
        if self._in_solve:
            self._ingested_in_solve.set()
        return self._add(*args, **kwargs)

    def solve(self, *args, **kwargs):
        self._ingested_in_solve.clear()
        self._in_solve = True
        self.solve_started.set()
        try:
            result = self._solve(*args, **kwargs)
            self._ingested_in_solve.wait(self._hold_sec)
            return result
        finally:
            self._in_solve = False

    def optimize(self, *args, **kwargs):
        start = time.monotonic()
        result = self._optimize(*args, **kwargs)
        if result is not None:
            with self._lock:
                self.solves.append((start, time.monotonic()))
        return result

    def ingested_during(self, window: tuple[float, float]) -> int:
        return sum(window[0] < t < window[1] for t in self.ingest_times)


def test_no_odometry_lost_while_a_long_solve_runs() -> None:
    with RosEnv() as env:
        params = {
            "min_translation_m": 0.0,
            "min_rotation_rad": 0.0,
            "optimize_period_sec": 1000.0,
            "optimize_on_loop_closure": False,
            "odom_qos_depth": N_DURING,
        }
        node = env.add(
            PoseGraphNode(
                context=env.context,
                namespace=env.namespace,
                parameter_overrides=[Parameter(k, value=v) for k, v in params.items()],
            )
        )
        backend = node.backend
        # The 10,000-pose graph goes in directly (DDS adds nothing to this part).
        poses = drifting_walk(N_GRAPH + N_DURING)
        stamps = T0_NS + STEP_NS * np.arange(N_GRAPH + N_DURING, dtype=np.int64)
        for k in range(N_GRAPH):
            backend.add_odometry(int(stamps[k]), poses[k], None)
        # Loops that disagree strongly with the drift: the solve then runs to
        # the 50-iteration cap (~0.9 s alone on this machine), long whatever
        # the solver's speed (mild ones converge in 4 iterations, 0.08 s).
        for k in range(400, N_GRAPH, 400):
            z = se2.compose(se2.between(poses[k - 300], poses[k]), [2.0, -1.5, 0.4])
            backend.add_loop_closure(int(stamps[k - 300]), int(stamps[k]), z, None)
        timeline = Timeline(backend)

        driver = env.node("driver")
        depth = QoSProfile(depth=N_DURING, reliability=ReliabilityPolicy.RELIABLE)
        odom_pub = driver.create_publisher(Odometry, "odom", depth)
        path = Inbox(driver, Path, "posegraph_node/path", LATCHED, raw=True)
        client = driver.create_client(Trigger, "posegraph_node/optimize")
        msgs = [odometry(int(stamps[k]), poses[k]) for k in range(N_GRAPH, N_GRAPH + N_DURING)]
        env.spin_in_background()
        assert client.wait_for_service(timeout_sec=WAIT_SEC)
        assert env.spin_until(lambda: odom_pub.get_subscription_count() > 0), "odom not matched"

        future = client.call_async(Trigger.Request())
        # The stream starts once the solve runs (an event, not a guess of its length).
        assert timeline.solve_started.wait(30.0), "the solve did not start"
        for start in range(0, len(msgs), 50):  # a steady stream while the solve runs
            for msg in msgs[start : start + 50]:
                odom_pub.publish(msg)
            time.sleep(0.005)

        last_stamp = int(stamps[-1])
        assert env.spin_until(
            lambda: backend.diagnostics()["received"].get("odometry") == N_GRAPH + N_DURING,
            60.0,
        ), f"received {backend.diagnostics()['received']}"
        assert env.spin_until(future.done, 60.0)
        assert future.result().success, future.result().message
        diag = backend.diagnostics()
        assert diag["accepted"]["odometry"] == N_GRAPH + N_DURING
        assert diag["rejected"].get("odometry", {}) == {}
        assert backend.num_poses == N_GRAPH + N_DURING
        (window,) = timeline.solves
        assert timeline.ingested_during(window) > 0, "nothing was ingested during the solve"
        assert env.spin_until(
            lambda: (
                path.last is not None
                and ma.stamp_to_ns(path.last.poses[-1].header.stamp) == last_stamp
            ),
            60.0,
        )
        assert len(path.last.poses) == N_GRAPH + N_DURING

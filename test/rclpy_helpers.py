"""Launch-less rclpy test support: one Context and DDS domain per test, spin-until.

Every test gets its own ``rclpy.context.Context`` on a domain id of its own
(``next_domain_id``: from a block of ids this pytest process leases for its
lifetime, so concurrent test runs on one machine never share one), and a
namespace of its own for the relative topics.
``RosEnv.close`` always shuts the executor and the context down, so no
executor is left spinning at interpreter exit (which aborts with code 134).
"""

from __future__ import annotations

import itertools
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import rclpy
from nav_msgs.msg import Odometry
from rclpy.context import Context
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message

import msg_adapters as ma
from posegraph_ros.ros import dds_domains
from posegraph_ros.ros.dds_domains import DOMAIN_BLOCK_SIZE, DOMAIN_BLOCKS  # noqa: F401
from posegraph_ros.ros.node import NodeExecutor, PoseGraphNode, wait_for_callbacks

REPO_ROOT = Path(__file__).resolve().parent.parent
FASTDDS_PROFILE = REPO_ROOT / "tools" / "fastdds_profile.xml"
NODE_SCRIPT = Path(sys.executable).parent / "posegraph-node"


def node_command() -> list[str]:
    """The console script when installed, else the same ``main()`` run as a module."""
    if NODE_SCRIPT.exists():
        return [str(NODE_SCRIPT)]
    return [sys.executable, "-m", "posegraph_ros.ros.node"]


# Runs a command so that it dies with the test process: a test run that is itself killed
# (a CI timeout) would else leave its node processes running in its domain ids, answering
# the topics and services of the next run that leases them (two /posegraph_node servers).
# prctl(PR_SET_PDEATHSIG) is set here, in a fresh single-threaded interpreter, and kept
# across the exec (a preexec_fn in this multi-threaded process could deadlock). Linux only.
_DIE_WITH_PARENT = (
    "import ctypes, os, signal, sys\n"
    "parent = int(sys.argv[1])\n"
    "if sys.platform.startswith('linux'):\n"
    "    ctypes.CDLL(None).prctl(1, signal.SIGKILL)\n"
    "if os.getppid() != parent:\n"
    "    sys.exit(1)\n"
    "os.execv(sys.argv[2], sys.argv[2:])\n"
)


def dying_with_this_process(command: list[str]) -> list[str]:
    """``command`` run so that it gets SIGKILL when this process ends (see above)."""
    return [sys.executable, "-c", _DIE_WITH_PARENT, str(os.getpid()), *command]


def start_node_process(
    domain_id: int, ros_args: list[str], source_on_path: bool = False
) -> subprocess.Popen:
    """``posegraph-node --ros-args ...`` in its own domain, output captured.

    ``source_on_path`` puts the repository first on PYTHONPATH (needed when the
    module fallback of ``node_command`` runs outside an installed venv).
    """
    env = {
        **os.environ,
        "ROS_DOMAIN_ID": str(domain_id),
        "FASTRTPS_DEFAULT_PROFILES_FILE": str(FASTDDS_PROFILE),
        "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
    }
    if source_on_path:
        env["PYTHONPATH"] = os.pathsep.join([str(REPO_ROOT), os.environ.get("PYTHONPATH", "")])
    lease_fd = dds_domains.lease_fd()
    return subprocess.Popen(
        dying_with_this_process([*node_command(), "--ros-args", *ros_args]),
        cwd=REPO_ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        # The child shares the lease on this run's domain ids: the block stays taken
        # for as long as the node lives, even should it outlive this process.
        pass_fds=() if lease_fd is None else (lease_fd,),
    )


# Faster discovery for subprocess tests; Fast DDS 2.14 reads this name only.
os.environ.setdefault("FASTRTPS_DEFAULT_PROFILES_FILE", str(FASTDDS_PROFILE))
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

_sequence = itertools.count()
LATCHED = QoSProfile(
    depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
)
RELIABLE_100 = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
# Default bound of the waits below: it only ends a wait that will never succeed (every
# wait is for a condition), so it is sized for a 2-core machine shared by several test
# runs, where a node start-up or a solve can take ten times its unloaded time.
WAIT_SEC = 30.0


# DDS domain ids: this pytest process leases a block of ids for its lifetime (see
# posegraph_ros.ros.dds_domains; the DDS benchmarks lease from the same blocks), so two
# test runs on the machine never share an id, and every module of the run draws from
# that block in turn, so consecutive tests do not share one either (a SIGKILLed node's
# participant lingers until its lease runs out).
_lease_domain_block = dds_domains.lease_domain_block
next_domain_id = dds_domains.next_domain_id


class RosEnv:
    """A context, an executor and the nodes of one test."""

    def __init__(self, domain_id: int | None = None) -> None:
        self.domain_id = next_domain_id() if domain_id is None else domain_id
        self.namespace = f"/t{os.getpid()}_{next(_sequence)}"
        self.context = Context()
        rclpy.init(context=self.context, domain_id=self.domain_id)
        # NodeExecutor: lifecycle transitions destroy entities while it spins.
        self.executor = NodeExecutor(num_threads=3, context=self.context)
        self.nodes: list[Node] = []
        self._spinner: threading.Thread | None = None

    def add(self, node: Node) -> Node:
        """Let the executor serve ``node`` (destroyed in ``close``)."""
        self.nodes.append(node)
        self.executor.add_node(node)
        return node

    def node(self, name: str) -> Node:
        """A plain helper node in this test's context and namespace."""
        return self.add(Node(name, context=self.context, namespace=self.namespace))

    def spin_until(self, predicate: Callable[[], bool], timeout_sec: float = WAIT_SEC) -> bool:
        """Spin (in this thread) until ``predicate()`` holds; False on timeout."""
        deadline = time.monotonic() + timeout_sec
        while time.monotonic() < deadline:
            if predicate():
                return True
            if self._spinner is None:
                self.executor.spin_once(timeout_sec=0.02)
            else:
                time.sleep(0.01)
        return predicate()

    def spin_for(self, seconds: float) -> None:
        """Spin for a fixed time."""
        self.spin_until(lambda: False, seconds)

    def settle(self, timeout_sec: float = WAIT_SEC) -> None:
        """Return once the callbacks already handed to the executor's threads have finished.

        ``spin_until`` returns when its predicate holds, but the executor runs
        callbacks in a thread pool: the one that made the predicate true (or a
        solve that an earlier message asked for) may still be running. Reading the
        node's state after ``settle`` reads what those callbacks left. Only without
        ``spin_in_background`` (with it, new callbacks keep being dispatched).
        """
        assert self._spinner is None, "settle() needs the test thread to be the only spinner"
        assert wait_for_callbacks(self.executor, timeout_sec), "callbacks still running"

    def spin_in_background(self) -> None:
        """Spin in a (non-daemon) thread until ``close``; for publish-heavy tests."""
        self._spinner = threading.Thread(target=self._spin, name="ros-env-spin")
        self._spinner.start()

    def _spin(self) -> None:
        try:
            self.executor.spin()
        except Exception:
            pass

    def call(
        self,
        client: Any,
        request: Any,
        timeout_sec: float = WAIT_SEC,
        resend_sec: float | None = None,
    ) -> Any:
        """Call a service and spin until the response arrives.

        ``resend_sec``: send the request again each time that many seconds pass
        without a response (the first response wins). Only for requests that are
        safe to repeat. The reason: ``wait_for_service`` sees the server from the
        client's side, but Fast DDS's server waits only 100 ms for its response
        writer to match this client's response reader and otherwise drops the
        response (the server prints "failed to send response (timeout)"); across
        processes on a loaded machine that endpoint discovery can take longer.
        """
        assert client.wait_for_service(timeout_sec=timeout_sec), f"{client.srv_name} not up"
        deadline = time.monotonic() + timeout_sec
        futures = [client.call_async(request)]
        while True:
            left = deadline - time.monotonic()
            slice_sec = left if resend_sec is None else min(left, resend_sec)
            answered = self.spin_until(lambda: any(f.done() for f in futures), max(slice_sec, 0.0))
            if answered:
                return next(f for f in futures if f.done()).result()
            assert time.monotonic() < deadline, f"{client.srv_name} timed out"
            futures.append(client.call_async(request))

    def close(self) -> None:
        """Stop spinning, destroy the nodes, shut the context down."""
        if self._spinner is None:
            # Nothing dispatches while this thread is here: drain, then shut down
            # (shutting down first destroys the guard condition that callbacks
            # still running want to trigger).
            wait_for_callbacks(self.executor, 30.0)
            self.executor.shutdown(timeout_sec=30.0)
        else:
            self.executor.shutdown(timeout_sec=30.0)
            self.context.try_shutdown()
            self._spinner.join(timeout=30.0)
            wait_for_callbacks(self.executor, 30.0)
        for node in self.nodes:
            node.destroy_node()
        self.context.try_shutdown()

    def __enter__(self) -> RosEnv:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Inbox:
    """Messages received on one topic, in order.

    With ``raw=True`` the serialized bytes are kept and only ``last`` is
    deserialized: a 10,000-pose Path costs about 0.2 s to turn into objects.
    """

    def __init__(
        self,
        node: Node,
        msg_type: type,
        topic: str,
        qos: QoSProfile = RELIABLE_100,
        raw: bool = False,
    ) -> None:
        self.messages: list[Any] = []
        self._msg_type = msg_type
        self._raw = raw
        self._lock = threading.Lock()
        self.subscription = node.create_subscription(msg_type, topic, self._on_msg, qos, raw=raw)

    def _on_msg(self, msg: Any) -> None:
        with self._lock:
            self.messages.append(msg)

    @property
    def last(self) -> Any:
        """The newest message, or None."""
        with self._lock:
            msg = self.messages[-1] if self.messages else None
        if msg is not None and self._raw:
            return deserialize_message(msg, self._msg_type)
        return msg

    def __len__(self) -> int:
        with self._lock:
            return len(self.messages)


def odometry(stamp_ns: int, pose_xyt: Any, frame: str = "odom") -> Odometry:
    """An rclpy Odometry with a planar pose (no covariance)."""
    msg = ma.loop_closure_to_msg(Odometry, 0, stamp_ns, np.asarray(pose_xyt, dtype=float))
    msg.header.frame_id = frame
    msg.child_frame_id = "base_link"
    return msg


def path_arrays(path_msg: Any) -> tuple[np.ndarray, np.ndarray]:
    """``(stamps_ns (K,), poses_xyt (K, 3))`` of a received Path."""
    stamps = np.array([ma.stamp_to_ns(p.header.stamp) for p in path_msg.poses], dtype=np.int64)
    poses = np.array([ma.pose_msg_to_xyt(p.pose) for p in path_msg.poses]).reshape(-1, 3)
    return stamps, poses


def make_node(env: RosEnv, **params: Any) -> PoseGraphNode:
    """A PoseGraphNode in ``env``'s context and namespace with ``params`` as start-up overrides."""
    overrides = [Parameter(name, value=value) for name, value in params.items()]
    node = PoseGraphNode(
        context=env.context, namespace=env.namespace, parameter_overrides=overrides
    )
    return env.add(node)

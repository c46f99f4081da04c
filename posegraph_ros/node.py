"""The rclpy node: ROS wiring around one ROS-free :class:`~posegraph_ros.backend.Backend`.

Subscriptions feed the back end and tell the :class:`~posegraph_ros.session.Session`;
timers and services call the session, which decides when to solve and what to
publish (the same driver as offline replay) through ``node_outputs``.

Threading: subscriptions and the cheap services share one mutually exclusive
callback group (so odometry is applied in arrival order); the optimize timer,
the ``~/optimize`` service and the immediate-solve trigger share another. Under
a ``MultiThreadedExecutor`` the two run in parallel: the back end solves a
snapshot outside its lock, so messages keep being ingested during a solve and
are applied after it.
"""

from __future__ import annotations

import sys
import time
import traceback
from collections.abc import Callable
from typing import Any

import rclpy
from geometry_msgs.msg import PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.clock import Clock, ClockType, JumpThreshold, TimeJump
from rclpy.duration import Duration
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.logging import get_logger
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.qos_overriding_options import QoSOverridingOptions
from std_srvs.srv import SetBool, Trigger

from posegraph_ros import ingest
from posegraph_ros.backend import Backend
from posegraph_ros.config import NODE_NAME, Config, ConfigError
from posegraph_ros.node_map_services import SERVICES as MAP_SERVICES
from posegraph_ros.node_map_services import MapServices
from posegraph_ros.node_outputs import NodeOutputs
from posegraph_ros.node_params import (
    check_parameter_changes,
    config_from_node,
    declare_config_parameters,
    set_parameters_result,
)
from posegraph_ros.session import LIVE_PUBLISH_PERIOD_SEC, Session

# Odometry messages taken per callback after the dispatched one; bounded so the
# closures and services of the same callback group are not held up long.
ODOM_DRAIN_MAX = 1000
# Executor threads: ingestion, solving, and the default group (clock, parameters).
EXECUTOR_THREADS = 3
# At exit, a solve still running gets this long to finish before the node goes.
SHUTDOWN_WAIT_SEC = 30.0


def take_pending(subscription: Any) -> Any | None:
    """Take the next waiting message of a subscription without the executor, or None.

    The same call the executor makes (``handle.take_message``); a destroyed
    subscription just ends the draining.
    """
    try:
        with subscription.handle:
            taken = subscription.handle.take_message(subscription.msg_type, subscription.raw)
    except RuntimeError:  # InvalidHandle: the node is being destroyed
        return None
    return None if taken is None else taken[0]


class PoseGraphNode(Node):
    """Online pose-graph back end: odometry and loop closures in, Path and map->odom out."""

    def __init__(self, **kwargs: Any) -> None:
        """Create the node; keyword arguments go to ``rclpy.node.Node``.

        Raises:
            ParameterException: a start-up parameter value is invalid.
        """
        super().__init__(NODE_NAME, **kwargs)
        self._config = Config()
        # Registered before declaring, so start-up overrides pass the same checks.
        self.add_on_set_parameters_callback(self._on_set_parameters)
        declare_config_parameters(self)
        self._config = config_from_node(self)
        self.add_post_set_parameters_callback(self._on_parameters_set)
        self._apply_switch_interval()

        # The back end gets its part of the parameters; topics, QoS, /tf and the
        # switch interval are the node's.
        self._backend = Backend(self._config.backend_part(), logger=self.get_logger())
        self._callback_errors: dict[str, int] = {}  # per callback name (see _guarded)

        self._ingest_group = MutuallyExclusiveCallbackGroup()
        self._solve_group = MutuallyExclusiveCallbackGroup()
        self._outputs = NodeOutputs(self, self._config)
        # The throttle runs on the steady clock so it also holds in fast replays.
        self._session = Session(
            self._backend,
            self._outputs,
            steady_clock=time.monotonic_ns,
            request_solve=self._request_solve,
            diagnostics=self.diagnostics,
        )
        self._create_subscriptions()
        self._create_services()
        self._timer = self._create_optimize_timer()
        # Trailing edge of the live-publish throttle, on the steady clock so it
        # also runs while a simulated clock stands still.
        self._live_timer = self.create_timer(
            LIVE_PUBLISH_PERIOD_SEC,
            self._guarded("live_timer", self._on_live_timer),
            callback_group=self._ingest_group,
            clock=Clock(clock_type=ClockType.STEADY_TIME),
        )
        self._solve_request = self.create_guard_condition(
            self._guarded("solve_request", self._on_solve_request), callback_group=self._solve_group
        )
        # Any backwards jump is reported; the back end applies its threshold.
        self._jump_handle = self.get_clock().create_jump_callback(
            JumpThreshold(min_forward=None, min_backward=Duration(nanoseconds=-1)),
            post_callback=self._on_clock_jump,
        )
        if self._backend.resume_from_load_path():
            self._session.publish_all(self._now_ns())

    # ============================================================== set-up
    def _create_subscriptions(self) -> None:
        cfg = self._config
        reliability = (
            ReliabilityPolicy.BEST_EFFORT
            if cfg.odom_qos_reliability == "best_effort"
            else ReliabilityPolicy.RELIABLE
        )
        self._odom_subscription = self.create_subscription(
            Odometry,
            cfg.odom_topic,
            self._guarded("odometry", self._on_odometry),
            QoSProfile(depth=cfg.odom_qos_depth, reliability=reliability),
            callback_group=self._ingest_group,
            qos_overriding_options=QoSOverridingOptions.with_default_policies(),
            raw=True,  # decoded by msg_adapters.read_odometry_cdr, 5x cheaper
        )
        stamped_qos = QoSProfile(
            depth=cfg.loop_closure_qos_depth, reliability=ReliabilityPolicy.RELIABLE
        )
        self.create_subscription(
            Odometry,
            cfg.loop_closure_topic,
            self._guarded("loop_closure", self._on_loop_closure),
            stamped_qos,
            callback_group=self._ingest_group,
        )
        self.create_subscription(
            PoseWithCovarianceStamped,
            cfg.pose_prior_topic,
            self._guarded("pose_prior", self._on_pose_prior),
            stamped_qos,
            callback_group=self._ingest_group,
        )

    def _create_services(self) -> None:
        self.create_service(
            Trigger,
            "~/optimize",
            self._guarded_service("optimize", self._on_optimize_service),
            callback_group=self._solve_group,
        )
        self.create_service(
            Trigger,
            "~/reset",
            self._guarded_service("reset", self._on_reset_service),
            callback_group=self._ingest_group,
        )
        self.create_service(
            SetBool,
            "~/pause",
            self._guarded_service("pause", self._on_pause_service),
            callback_group=self._ingest_group,
        )
        self.create_service(
            Trigger,
            "~/save_graph",
            self._guarded_service("save_graph", self._on_save_service),
            callback_group=self._ingest_group,
        )
        # The typed posegraph_msgs services: save to a name, load, add a closure, set the mode.
        maps = MapServices(
            self._backend,
            self._session,
            lambda: self._config.save_path,
            self._now_ns,
            self.get_logger(),
        )
        for name, (srv_type, handler) in MAP_SERVICES.items():
            self.create_service(
                srv_type,
                f"~/{name}",
                self._guarded_service(name, getattr(maps, handler)),
                callback_group=self._ingest_group,
            )

    def _create_optimize_timer(self) -> Any:
        return self.create_timer(
            self._config.optimize_period_sec,
            self._guarded("optimize_timer", self._on_optimize_timer),
            callback_group=self._solve_group,
        )

    @property
    def backend(self) -> Backend:
        """The back end this node drives (tests and tools inspect it)."""
        return self._backend

    @property
    def config(self) -> Config:
        """Every parameter in use (the node's and the back end's)."""
        return self._config

    @property
    def session(self) -> Session:
        """The driver of the back end (schedule, clock policy, publishing)."""
        return self._session

    @property
    def paused(self) -> bool:
        """True while automatic optimization is paused (``~/pause``)."""
        return self._session.paused

    def _now_ns(self) -> int:
        return self.get_clock().now().nanoseconds

    def _request_solve(self) -> None:
        """Run the session's immediate solve in the solve group (not in the ingesting callback)."""
        self._solve_request.trigger()

    # ======================================================= callback guard
    def _guarded(self, name: str, callback: Callable[..., Any]) -> Callable[..., Any]:
        """``callback`` such that an exception in it is logged and counted, not raised.

        An exception escaping a callback ends the executor's spin, and with it
        the node. A bug met by one message or one solve must not stop the
        ingestion of the next: it is logged with its traceback (throttled per
        callback), counted in ``callback_errors`` on ``/diagnostics``, and the
        node goes on.
        """

        def run(*args: Any) -> Any:
            try:
                return callback(*args)
            except Exception:  # see the docstring: nothing may stop the node
                self._note_callback_error(name)
                return None

        return run

    def _guarded_service(self, name: str, callback: Callable[..., Any]) -> Callable[..., Any]:
        """As :meth:`_guarded` for a service: the caller gets ``success=False`` and the error."""

        def run(request: Any, response: Any) -> Any:
            try:
                return callback(request, response)
            except Exception as exc:  # as _guarded
                self._note_callback_error(name)
                response.success = False
                if hasattr(response, "message"):
                    response.message = f"{name} failed: {exc!r}"
                return response

        return run

    def _note_callback_error(self, name: str) -> None:
        self._callback_errors[name] = self._callback_errors.get(name, 0) + 1
        self.get_logger().error(
            f"{name} callback failed ({self._callback_errors[name]} so far), node continues:\n"
            f"{traceback.format_exc()}",
            throttle_duration_sec=max(self._config.log_throttle_sec, 1e-3),
        )

    # ========================================================== parameters
    def _on_set_parameters(self, params: list[Parameter]) -> Any:
        """Refuse values that do not make a valid Config (the reason names the parameter)."""
        reason = check_parameter_changes(self._config.to_dict(), params)
        return set_parameters_result(reason)

    def _on_parameters_set(self, params: list[Parameter]) -> None:
        """Apply accepted runtime changes to the back end and the timer."""
        if not hasattr(self, "_backend"):
            return  # still declaring in __init__
        old_period = self._config.optimize_period_sec
        try:
            self._config = config_from_node(self)
        except ConfigError as exc:  # cannot happen after validation; keep running
            self.get_logger().error(f"parameter update ignored: {exc}")
            return
        self._backend.update_config(self._config.backend_part())
        if self._config.optimize_period_sec != old_period:
            self.destroy_timer(self._timer)
            self._timer = self._create_optimize_timer()

    # =============================================================== inputs
    def _on_odometry(self, msg: bytes) -> None:
        """Ingest one message, then whatever else already waits on the subscription.

        Each executor dispatch costs a few hundred microseconds in rclpy, more
        than the ingestion itself; taking the queued messages here, in order, in
        the same callback, is what lets a burst go in at thousands per second.
        """
        # Every check (and the count and log of what it drops) is the back end's.
        backend = self._backend
        ingest.add_odometry_cdr(backend, msg)
        for _ in range(ODOM_DRAIN_MAX):
            pending = take_pending(self._odom_subscription)
            if pending is None:
                break
            ingest.add_odometry_cdr(backend, pending)
        self._session.after_input(self._now_ns(), odometry=True)

    def _on_loop_closure(self, msg: Odometry) -> None:
        status = ingest.add_loop_closure_msg(self._backend, msg)
        now_ns = self._now_ns()
        if not status.decoded:
            self._outputs.echo_rejected(msg, now_ns)  # no stamps to rebuild it from: as received
        self._session.after_input(now_ns, odometry=False)

    def _on_pose_prior(self, msg: PoseWithCovarianceStamped) -> None:
        ingest.add_pose_prior_msg(self._backend, msg)
        self._session.after_input(self._now_ns(), odometry=False)

    def _on_live_timer(self) -> None:
        """Publish what the throttle held back (the last messages of a burst)."""
        self._session.flush(self._now_ns())

    # ========================================================= optimization
    def _on_optimize_timer(self) -> None:
        self._session.on_timer(self._now_ns())

    def _on_solve_request(self) -> None:
        self._session.on_solve_request(self._now_ns())

    def _on_clock_jump(self, jump: TimeJump) -> None:
        """A backwards jump of the node clock (a looping bag): let the back end reset."""
        now_ns = self._now_ns()
        self._session.on_clock_jump(now_ns - jump.delta.nanoseconds, now_ns)

    def _apply_switch_interval(self) -> None:
        """Set Python's thread switch interval (``gil_switch_interval_sec``; 0: leave it).

        The solve runs in one executor thread and the DDS callbacks in others,
        all in one interpreter. With Python's default 5 ms a callback can wait
        that long for the interpreter each time the solve thread has it:
        measured in ``bench_node`` (paced 5,000 msg/s while a 5,000-pose graph
        is solved every second), 743-1,197 msg/s ingested and 2-3.5 s solves
        at 5 ms, against 4,961-4,987 msg/s and 56-71 ms solves at 0.5 ms.
        Interpreter-wide: it also applies to anything else in the process.
        """
        interval = self._config.gil_switch_interval_sec
        if interval > 0.0 and sys.getswitchinterval() != interval:
            self.get_logger().info(
                f"thread switch interval {sys.getswitchinterval() * 1e3:g} -> {interval * 1e3:g} ms"
            )
            sys.setswitchinterval(interval)

    def diagnostics(self) -> dict[str, Any]:
        """Back-end diagnostics (every input check and its counters are there) plus node state."""
        values = self._backend.diagnostics()
        values["paused"] = self.paused
        values["callback_errors"] = dict(self._callback_errors)
        return values

    # ============================================================= services
    def _on_optimize_service(self, request: Trigger.Request, response: Trigger.Response) -> Any:
        result = self._session.solve("service", self._now_ns())
        response.success = True
        if result is None:
            response.message = "nothing new to optimize"
        else:
            response.success = bool(result.success)
            response.message = (
                f"{result.reason}: {result.iterations} iterations, "
                f"chi2 {result.initial_chi2:.6g} -> {result.final_chi2:.6g}"
            )
        return response

    def _on_reset_service(self, request: Trigger.Request, response: Trigger.Response) -> Any:
        self._session.reset(self._now_ns())
        self.get_logger().info("graph reset on request")
        response.success, response.message = True, "graph reset"
        return response

    def _on_pause_service(self, request: SetBool.Request, response: SetBool.Response) -> Any:
        self._session.paused = bool(request.data)
        state = "paused" if self._session.paused else "resumed"
        self.get_logger().info(f"automatic optimization {state}")
        response.success, response.message = True, f"optimization {state}"
        return response

    def _on_save_service(self, request: Trigger.Request, response: Trigger.Response) -> Any:
        path = self._config.save_path
        if not path:
            response.success, response.message = False, "save_path is empty"
            return response
        try:
            self._backend.save(path)
        except (OSError, ValueError) as exc:
            response.success, response.message = False, f"saving to {path} failed: {exc}"
            self.get_logger().error(response.message)
            return response
        response.success, response.message = (
            True,
            f"saved {self._backend.num_poses} poses to {path}",
        )
        return response


def wait_for_callbacks(executor: MultiThreadedExecutor, timeout_sec: float) -> bool:
    """Wait until callbacks already handed to the executor's threads have finished.

    Jazzy's ``Executor.shutdown`` stops dispatching but does not wait for
    running callbacks (a solve may be in flight), and destroying the node under
    them makes their publishers raise. The executor keeps its in-flight tasks
    in ``_futures``; without it (another rclpy), there is nothing to wait for.

    Returns:
        True when everything finished within the timeout.
    """
    deadline = time.monotonic() + timeout_sec
    for task in list(getattr(executor, "_futures", [])):
        while not task.done():
            if time.monotonic() > deadline:
                return False
            time.sleep(0.01)
    return True


def main(args: list[str] | None = None) -> int:
    """Run the node until SIGINT or external shutdown; 0 on a clean exit, 1 on bad parameters."""
    rclpy.init(args=args)
    node: PoseGraphNode | None = None
    executor: MultiThreadedExecutor | None = None
    exit_code = 0
    try:
        node = PoseGraphNode()
        executor = MultiThreadedExecutor(num_threads=EXECUTOR_THREADS)
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ParameterException, ConfigError) as exc:
        get_logger(NODE_NAME).fatal(f"invalid parameters: {exc}")
        exit_code = 1
    finally:
        if executor is not None:
            # spin() has returned, so nothing new is dispatched: let running
            # callbacks finish first, then release the executor's resources.
            wait_for_callbacks(executor, SHUTDOWN_WAIT_SEC)
            executor.shutdown()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return exit_code


if __name__ == "__main__":
    sys.exit(main())

"""The rclpy node: ROS wiring around one ROS-free :class:`~posegraph_ros.backend.Backend`.

Subscriptions feed the back end and tell the :class:`~posegraph_ros.driver.session.Session`;
timers and services call the session, which decides when to solve and what to
publish (the same driver as offline replay) through ``node_outputs``.

Lifecycle (a managed node, ``rclpy.lifecycle``): parameters are declared at
construction; *configure* reads them and builds the back end and the session
(``load_path`` is loaded here); *activate* creates the publishers,
subscriptions, timers and the services that act; *deactivate* destroys those
again (after the callbacks still running have finished), *cleanup* drops the
back end and the session, *shutdown* does both. ``autostart`` (default true)
configures and activates at construction, so a plain start works as before.

Threading: subscriptions and the cheap services share one mutually exclusive
callback group (so odometry is applied in arrival order); the optimize timer,
the ``~/optimize`` service and the immediate-solve trigger share another. Under
a ``MultiThreadedExecutor`` the two run in parallel: the back end solves a
snapshot outside its lock, so messages keep being ingested during a solve and
are applied after it.
"""

from __future__ import annotations

import sys
import threading
import time
import traceback
from collections.abc import Callable
from typing import Any

import rclpy
from geometry_msgs.msg import PoseWithCovarianceStamped
from lifecycle_msgs.srv import ChangeState
from nav_msgs.msg import Odometry
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.clock import Clock, ClockType, JumpThreshold, TimeJump
from rclpy.duration import Duration
from rclpy.exceptions import InvalidHandle, ParameterException
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.guard_condition import GuardCondition
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.logging import get_logger
from rclpy.parameter import Parameter
from rclpy.publisher import Publisher
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.qos_overriding_options import QoSOverridingOptions
from rclpy.service import Service
from rclpy.subscription import Subscription
from rclpy.timer import Timer
from sensor_msgs.msg import NavSatFix
from std_srvs.srv import SetBool, Trigger

from posegraph_msgs.msg import LoopClosure
from posegraph_ros.backend.backend import Backend, Status
from posegraph_ros.backend.config import NODE_NAME, Config, ConfigError
from posegraph_ros.driver import ingest
from posegraph_ros.driver.gnss_input import GnssInput
from posegraph_ros.driver.session import LIVE_PUBLISH_PERIOD_SEC, NullOutputs, Session
from posegraph_ros.ros.node_map_services import SERVICES as MAP_SERVICES
from posegraph_ros.ros.node_map_services import MapServices
from posegraph_ros.ros.node_outputs import NodeOutputs
from posegraph_ros.ros.node_params import (
    check_parameter_changes,
    config_from_node,
    declare_config_parameters,
    set_parameters_result,
)

# Odometry messages taken per callback after the dispatched one; bounded so the
# closures and services of the same callback group are not held up long.
ODOM_DRAIN_MAX = 1000
# Executor threads: ingestion, solving, and the default group (clock, parameters).
EXECUTOR_THREADS = 3
# Wait-set builds in a row that may meet an entity destroyed meanwhile (see NodeExecutor);
# each retry follows a destruction, so more than a few in a row would be a different fault.
WAIT_SET_RETRIES = 100
# At exit or deactivation, a solve still running gets this long to finish before
# the publishers go.
SHUTDOWN_WAIT_SEC = 30.0
SUCCESS = TransitionCallbackReturn.SUCCESS
FAILURE = TransitionCallbackReturn.FAILURE


class LifecycleError(RuntimeError):
    """An ``autostart`` transition failed (the log has the reason)."""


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


class PoseGraphNode(LifecycleNode):
    """Online pose-graph back end: odometry and loop closures in, Path and map->odom out."""

    def __init__(self, **kwargs: Any) -> None:
        """Create the node; keyword arguments go to ``rclpy.node.Node``.

        Raises:
            ParameterException: a start-up parameter value is invalid.
            LifecycleError: ``autostart`` could not configure or activate the node.
        """
        super().__init__(NODE_NAME, **kwargs)
        self._config = Config()
        self._declaring = True
        # Registered before declaring, so start-up overrides pass the same checks.
        self.add_on_set_parameters_callback(self._on_set_parameters)
        declare_config_parameters(self)
        self._declaring = False
        self._config = config_from_node(self)
        self.add_post_set_parameters_callback(self._on_parameters_set)
        self._callback_errors: dict[str, int] = {}  # per callback name (see _guarded)
        # The fix intake (holds a first-fix datum), made at configure when gps_topic is set.
        self._gnss: GnssInput | None = None
        self._ingest_group = MutuallyExclusiveCallbackGroup()
        self._solve_group = MutuallyExclusiveCallbackGroup()
        # The /tf timer is not held up by an odometry burst or a solve.
        self._tf_group = MutuallyExclusiveCallbackGroup()

        # Configured state (configure .. cleanup).
        self._backend: Backend | None = None
        self._session: Session | None = None
        # Active state (activate .. deactivate): what activation created, destroyed again
        # on deactivation, whatever ``_create_*`` added.
        self._outputs: NodeOutputs | None = None
        self._active_entities: list[Any] = []
        self._timer: Timer | None = None
        self._tf_timer: Timer | None = None
        self._solve_request: GuardCondition | None = None
        self._jump_handle: Any = None
        # Callbacks run only while active; deactivation waits for the running ones.
        self._active = False
        self._running = 0
        self._running_changed = threading.Condition()
        self._check_change_state_requests()

        if self._config.autostart:
            for name, transition in (
                ("configure", self.trigger_configure),
                ("activate", self.trigger_activate),
            ):
                if transition() != SUCCESS:
                    raise LifecycleError(f"autostart: {name} failed (see the log)")

    # ============================================================ lifecycle
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Parameters and state: the back end (resumed from ``load_path``) and its session."""
        try:
            self._config = config_from_node(self)
            self._apply_switch_interval()
            gps_on = bool(self._config.gps_topic.strip())
            self._gnss = GnssInput(self._config, self.get_logger()) if gps_on else None
            # The back end gets its part of the parameters; topics, QoS, /tf and the
            # switch interval are the node's.
            backend = Backend(self._config.backend_part(), logger=self.get_logger())
            # The throttle runs on the steady clock so it also holds in fast replays.
            # Outputs go nowhere until activation gives the session the publishers.
            self._session = Session(
                backend,
                NullOutputs(),
                steady_clock=time.monotonic_ns,
                request_solve=self._request_solve,
                diagnostics=self.diagnostics,
            )
            self._backend = backend
            backend.resume_from_load_path()
        except Exception:  # a transition must answer, not raise (rclpy would hide it)
            self.get_logger().error(f"configure failed:\n{traceback.format_exc()}")
            self._release_state()
            return FAILURE
        return SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Publishers, subscriptions, timers, the services that act; a loaded graph goes out."""
        before = self._entities()
        try:
            self._outputs = NodeOutputs(self, self._config)
            self.session.outputs = self._outputs
            # Active before the subscriptions exist, so their first messages are taken.
            with self._running_changed:
                self._active = True
            self._create_subscriptions()
            self._create_services()
            self._create_timers()
            # Any backwards jump is reported; the back end applies its threshold.
            self._jump_handle = self.get_clock().create_jump_callback(
                JumpThreshold(min_forward=None, min_backward=Duration(nanoseconds=-1)),
                post_callback=self._guarded("clock_jump", self._on_clock_jump),
            )
            if self.backend.num_poses > 0:  # loaded at configure, or kept while inactive
                self.session.publish_all(self._now_ns())
        except Exception:  # as on_configure
            self.get_logger().error(f"activate failed:\n{traceback.format_exc()}")
            self._active_entities = [e for e in self._entities() if e not in before]
            self._release_active()
            return FAILURE
        # Whatever the _create_* functions made (and NodeOutputs), found rather than listed.
        self._active_entities = [e for e in self._entities() if e not in before]
        return SUCCESS

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Destroy what activation created; the graph stays (a reactivation goes on with it)."""
        self._release_active()
        return SUCCESS

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Drop the back end and the session (a new configure starts afresh)."""
        self._release_state()
        return SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Release everything, from whichever state."""
        self._release_active()
        self._release_state()
        return SUCCESS

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        """A transition raised: release everything and go back to unconfigured."""
        self._release_active()
        self._release_state()
        return SUCCESS

    def _check_change_state_requests(self) -> None:
        """Put :meth:`_checked_change_state` in front of rclpy's ``~/change_state`` callback.

        rclpy 7.1.6 (``LifecycleNodeMixin.__on_change_state``) passes a transition
        id that the current state does not have straight to the state machine,
        which raises ``RCLError`` in the executor and ends the node's spin. The
        service object is rclpy's; only the callback it calls is wrapped.
        """
        for service in self.services:
            if service.srv_type is ChangeState and service.srv_name.endswith("/change_state"):
                service.callback = self._checked_change_state(service.callback)

    def valid_transitions(self) -> list[tuple[int, str]]:
        """(id, label) of each transition the current lifecycle state has."""
        current_id = self._state_machine.current_state[0]
        # Each row: transition id, label, start id, start label, goal id, goal label.
        return [
            (row[0], row[1])
            for row in self._state_machine.available_transitions
            if row[2] == current_id
        ]

    def _checked_change_state(self, change_state: Callable[..., Any]) -> Callable[..., Any]:
        """``change_state`` that answers ``success=False`` to a transition the state lacks.

        Bad input from a manager must not stop the node: the request is refused
        with a throttled warning naming the state and what it allows.
        """

        def run(request: ChangeState.Request, response: ChangeState.Response) -> Any:
            transition = request.transition
            valid = self.valid_transitions()
            # rclpy looks a non-empty label up and then ignores the id.
            if transition.label:
                known = any(label == transition.label for _, label in valid)
                asked = f"label '{transition.label}'"
            else:
                known = any(tid == transition.id for tid, _ in valid)
                asked = f"id {transition.id}"
            if known:
                try:
                    return change_state(request, response)
                except _rclpy.RCLError as exc:  # the state changed meanwhile (a direct trigger_*)
                    reason = f"refused by the state machine ({exc})"
            else:
                reason = "not a transition of this state"
            allowed = ", ".join(f"{label} ({tid})" for tid, label in valid) or "none"
            self.get_logger().warning(
                f"change_state: transition {asked} {reason}; the node is "
                f"'{self.lifecycle_state}', valid transitions: {allowed}. Request ignored.",
                throttle_duration_sec=max(self._config.log_throttle_sec, 1e-3),
            )
            response.success = False
            return response

        return run

    @property
    def lifecycle_state(self) -> str:
        """Label of the current lifecycle state (``unconfigured``, ``inactive``, ``active``...)."""
        # The mixin's state machine: Jazzy's rclpy has no public getter besides ~/get_state.
        return self._state_machine.current_state[1]

    def _entities(self) -> list[Any]:
        """Every publisher, subscription, service, timer and guard condition of the node."""
        return [
            *self.publishers,
            *self.subscriptions,
            *self.services,
            *self.timers,
            *self.guards,
        ]

    def _release_active(self) -> None:
        """Undo activation: nothing new runs, running callbacks finish, then the entities go.

        Called by transitions and ``destroy_node``, never from a guarded callback
        (it would wait for itself).
        """
        with self._running_changed:
            self._active = False
            # Callbacks already running finish first: they may still publish. Under a
            # single-threaded executor none runs while this transition does.
            if not self._running_changed.wait_for(
                lambda: self._running == 0, timeout=SHUTDOWN_WAIT_SEC
            ):
                self.get_logger().error(
                    f"deactivating with {self._running} callback(s) still running after "
                    f"{SHUTDOWN_WAIT_SEC:g} s"
                )
        if self._jump_handle is not None:
            self._jump_handle.unregister()
            self._jump_handle = None
        for entity in self._active_entities:
            self._destroy_entity(entity)
        self._active_entities = []
        self._timer = self._tf_timer = self._solve_request = None
        if self._session is not None:
            self._session.outputs = NullOutputs()
        self._outputs = None

    def _release_state(self) -> None:
        """Undo configuration: the back end and the session go."""
        self._session = None
        self._backend = None

    def destroy_node(self) -> None:
        """Release the active entities and the state (as shutdown does), then the node."""
        self._release_active()
        self._release_state()
        super().destroy_node()

    def _destroy_entity(self, entity: Any) -> None:
        if isinstance(entity, Publisher):
            self.destroy_publisher(entity)
        elif isinstance(entity, Subscription):
            self.destroy_subscription(entity)
        elif isinstance(entity, Service):
            self.destroy_service(entity)
        elif isinstance(entity, Timer):
            self.destroy_timer(entity)
        elif isinstance(entity, GuardCondition):
            self.destroy_guard_condition(entity)

    # ============================================================== set-up
    def _create_subscriptions(self) -> None:
        """The input subscriptions, all in the ingestion group; odometry's is made last.

        rclpy 7.1.6's executor hands out the ready subscriptions of a node in
        creation order, and those of one mutually exclusive group then race for
        it (the loser goes back to the wait set): the first one handed out
        mostly wins. Odometry is a stream, nearly always waiting. Made first, it
        won a third of the closures' dispatches in the loaded soak (closures
        were up to 29 behind); made last, the few closures, priors and
        fixes are taken first and odometry right after them.
        """
        cfg = self._config
        self.create_subscription(
            LoopClosure,
            cfg.loop_closure_topic,
            self._guarded("loop_closure", self._on_loop_closure),
            self._stamped_qos(),
            callback_group=self._ingest_group,
            qos_overriding_options=QoSOverridingOptions.with_default_policies(),
        )
        # The nav_msgs/Odometry convention, for front ends without posegraph_msgs.
        self.create_subscription(
            Odometry,
            cfg.loop_closure_odom_topic,
            self._guarded("loop_closure_odom", self._on_loop_closure_odom),
            self._stamped_qos(),
            callback_group=self._ingest_group,
            qos_overriding_options=QoSOverridingOptions.with_default_policies(),
        )
        self.create_subscription(
            PoseWithCovarianceStamped,
            cfg.pose_prior_topic,
            self._guarded("pose_prior", self._on_pose_prior),
            self._stamped_qos(),
            callback_group=self._ingest_group,
            qos_overriding_options=QoSOverridingOptions.with_default_policies(),
        )
        if self._gnss is not None:
            # Best effort matches reliable and best-effort publishers (GNSS drivers use both).
            self.create_subscription(
                NavSatFix,
                cfg.gps_topic,
                self._guarded("gps_fix", self._on_gps_fix),
                QoSProfile(
                    depth=cfg.loop_closure_qos_depth, reliability=ReliabilityPolicy.BEST_EFFORT
                ),
                callback_group=self._ingest_group,
                qos_overriding_options=QoSOverridingOptions.with_default_policies(),
            )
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

    def _stamped_qos(self) -> QoSProfile:
        """QoS of the closure and prior subscriptions (a new profile each: overrides edit it)."""
        return QoSProfile(
            depth=self._config.loop_closure_qos_depth, reliability=ReliabilityPolicy.RELIABLE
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
            self.backend,
            self.session,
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

    def _create_timers(self) -> None:
        self._timer = self._create_optimize_timer()
        # Trailing edge of the live-publish throttle, on the steady clock so it
        # also runs while a simulated clock stands still.
        self.create_timer(
            LIVE_PUBLISH_PERIOD_SEC,
            self._guarded("live_timer", self._on_live_timer),
            callback_group=self._ingest_group,
            clock=Clock(clock_type=ClockType.STEADY_TIME),
        )
        # map->odom on /tf on the node clock (simulated time when use_sim_time).
        if self._config.transform_publish_period > 0.0 and self._outputs.tf is not None:
            self._tf_timer = self.create_timer(
                self._config.transform_publish_period,
                self._guarded("tf_timer", self._on_tf_timer),
                callback_group=self._tf_group,
            )
        self._solve_request = self.create_guard_condition(
            self._guarded("solve_request", self._on_solve_request), callback_group=self._solve_group
        )

    def _create_optimize_timer(self) -> Timer:
        return self.create_timer(
            self._config.optimize_period_sec,
            self._guarded("optimize_timer", self._on_optimize_timer),
            callback_group=self._solve_group,
        )

    @property
    def backend(self) -> Backend:
        """The back end this node drives (tests and tools inspect it).

        Raises:
            RuntimeError: the node is not configured.
        """
        if self._backend is None:
            raise RuntimeError(f"{NODE_NAME} is {self.lifecycle_state}: no back end")
        return self._backend

    @property
    def config(self) -> Config:
        """Every parameter in use (the node's and the back end's)."""
        return self._config

    @property
    def session(self) -> Session:
        """The driver of the back end (schedule, clock policy, publishing).

        Raises:
            RuntimeError: the node is not configured.
        """
        if self._session is None:
            raise RuntimeError(f"{NODE_NAME} is {self.lifecycle_state}: no session")
        return self._session

    @property
    def paused(self) -> bool:
        """True while automatic optimization is paused (``~/pause``)."""
        return self.session.paused

    def _now_ns(self) -> int:
        return self.get_clock().now().nanoseconds

    def _request_solve(self) -> None:
        """Run the session's immediate solve in the solve group (not in the ingesting callback)."""
        request = self._solve_request
        if request is not None:  # None: deactivated, automatic solves stop
            request.trigger()

    # ======================================================= callback guard
    def _guarded(self, name: str, callback: Callable[..., Any]) -> Callable[..., Any]:
        """``callback`` such that an exception in it is logged and counted, not raised.

        An exception escaping a callback ends the executor's spin, and with it
        the node. A bug met by one message or one solve must not stop the
        ingestion of the next: it is logged with its traceback (throttled per
        callback), counted in ``callback_errors`` on ``/diagnostics``, and the
        node goes on. Outside the active state the callback is skipped (one the
        executor had already picked up when deactivation began).
        """

        def run(*args: Any) -> Any:
            if not self._enter_callback():
                return None
            try:
                return callback(*args)
            except Exception:  # see the docstring: nothing may stop the node
                # A publish racing the context's shutdown (SIGINT/SIGTERM) is the
                # end of the run, not a callback error.
                if self.context.ok():
                    self._note_callback_error(name)
                return None
            finally:
                self._leave_callback()

        return run

    def _guarded_service(self, name: str, callback: Callable[..., Any]) -> Callable[..., Any]:
        """As :meth:`_guarded` for a service: the caller gets ``success=False`` and the error."""

        def run(request: Any, response: Any) -> Any:
            if not self._enter_callback():
                response.success = False
                if hasattr(response, "message"):
                    response.message = f"{name}: {NODE_NAME} is not active"
                return response
            try:
                return callback(request, response)
            except Exception as exc:  # as _guarded
                self._note_callback_error(name)
                response.success = False
                if hasattr(response, "message"):
                    response.message = f"{name} failed: {exc!r}"
                return response
            finally:
                self._leave_callback()

        return run

    def _enter_callback(self) -> bool:
        """Count a callback as running; False (not counted) when the node is not active."""
        with self._running_changed:
            if not self._active:
                return False
            self._running += 1
            return True

    def _leave_callback(self) -> None:
        with self._running_changed:
            self._running -= 1
            self._running_changed.notify_all()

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
        current = self._config.to_dict()
        if self._declaring:
            # rclpy declares one parameter at a time: checks between parameters (frames,
            # closure topics) must see the start-up overrides of the others, not defaults.
            overrides = self._parameter_overrides  # rclpy has no public getter
            current.update(
                {n: p.value for n, p in overrides.items() if n in current and p.value is not None}
            )
        reason = check_parameter_changes(current, params)
        return set_parameters_result(reason)

    def _on_parameters_set(self, params: list[Parameter]) -> None:
        """Apply accepted runtime changes to the back end and the timer (when there are)."""
        if not hasattr(self, "_backend"):
            return  # still declaring in __init__
        old_period = self._config.optimize_period_sec
        try:
            self._config = config_from_node(self)
        except ConfigError as exc:  # cannot happen after validation; keep running
            self.get_logger().error(f"parameter update ignored: {exc}")
            return
        if self._backend is not None:
            self._backend.update_config(self._config.backend_part())
        if self._timer is not None and self._config.optimize_period_sec != old_period:
            old_timer = self._timer
            self._timer = self._create_optimize_timer()
            self._active_entities = [
                self._timer if e is old_timer else e for e in self._active_entities
            ]
            self.destroy_timer(old_timer)

    # =============================================================== inputs
    def _on_odometry(self, msg: bytes) -> None:
        """Ingest one message, then whatever else already waits on the subscription.

        Each executor dispatch costs a few hundred microseconds in rclpy, more
        than the ingestion itself; taking the queued messages here, in order, in
        the same callback, is what lets a burst go in at thousands per second.
        """
        # Every check (and the count and log of what it drops) is the back end's.
        backend = self.backend
        ingest.add_odometry_cdr(backend, msg)
        for _ in range(ODOM_DRAIN_MAX):
            pending = take_pending(self._odom_subscription)
            if pending is None:
                break
            ingest.add_odometry_cdr(backend, pending)
        self.session.after_input(self._now_ns(), odometry=True)

    def _on_loop_closure(self, msg: LoopClosure) -> None:
        status = ingest.add_typed_loop_closure_msg(self.backend, msg)
        self._after_loop_closure(msg, status)

    def _on_loop_closure_odom(self, msg: Odometry) -> None:
        status = ingest.add_loop_closure_msg(self.backend, msg)
        self._after_loop_closure(msg, status)

    def _after_loop_closure(self, msg: LoopClosure | Odometry, status: Status) -> None:
        now_ns = self._now_ns()
        if not status.decoded:
            # No values to rebuild it from: echoed as received, with the reason.
            self._outputs.echo_rejected(msg, now_ns, status.reason)
        self.session.after_input(now_ns, odometry=False)

    def _on_pose_prior(self, msg: PoseWithCovarianceStamped) -> None:
        ingest.add_pose_prior_msg(self.backend, msg)
        self.session.after_input(self._now_ns(), odometry=False)

    def _on_gps_fix(self, msg: NavSatFix) -> None:
        assert self._gnss is not None
        self._gnss.add_msg(self.backend, msg)
        self.session.after_input(self._now_ns(), odometry=False)

    def _on_live_timer(self) -> None:
        """Publish what the throttle held back (the last messages of a burst)."""
        self.session.flush(self._now_ns())

    def _on_tf_timer(self) -> None:
        """map->odom on /tf stamped now + ``transform_timeout`` (node clock)."""
        now_ns = self._now_ns()
        if now_ns <= 0:  # simulated time before the first /clock
            return
        self._outputs.publish_tf_at(now_ns + round(self._config.transform_timeout * 1e9))

    # ========================================================= optimization
    def _on_optimize_timer(self) -> None:
        self.session.on_timer(self._now_ns())

    def _on_solve_request(self) -> None:
        self.session.on_solve_request(self._now_ns())

    def _on_clock_jump(self, jump: TimeJump) -> None:
        """A backwards jump of the node clock (a looping bag): let the back end reset."""
        now_ns = self._now_ns()
        self.session.on_clock_jump(now_ns - jump.delta.nanoseconds, now_ns)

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
        values = self.backend.diagnostics()
        values["paused"] = self.paused
        values["callback_errors"] = dict(self._callback_errors)
        return values

    # ============================================================= services
    def _on_optimize_service(self, request: Trigger.Request, response: Trigger.Response) -> Any:
        result = self.session.solve("service", self._now_ns())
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
        self.session.reset(self._now_ns())
        self.get_logger().info("graph reset on request")
        response.success, response.message = True, "graph reset"
        return response

    def _on_pause_service(self, request: SetBool.Request, response: SetBool.Response) -> Any:
        self.session.paused = bool(request.data)
        state = "paused" if self.session.paused else "resumed"
        self.get_logger().info(f"automatic optimization {state}")
        response.success, response.message = True, f"optimization {state}"
        return response

    def _on_save_service(self, request: Trigger.Request, response: Trigger.Response) -> Any:
        path = self._config.save_path
        if not path:
            response.success, response.message = False, "save_path is empty"
            return response
        try:
            self.backend.save(path)
        except (OSError, ValueError) as exc:
            response.success, response.message = False, f"saving to {path} failed: {exc}"
            self.get_logger().error(response.message)
            return response
        response.success, response.message = (
            True,
            f"saved {self.backend.num_poses} poses to {path}",
        )
        return response


class NodeExecutor(MultiThreadedExecutor):
    """A ``MultiThreadedExecutor`` that survives entities destroyed while it builds a wait set.

    Deactivation and cleanup destroy publishers and subscriptions in a
    transition callback, on one executor thread, while the spinning thread may
    be collecting the node's entities. Jazzy's rclpy then raises
    ``InvalidHandle`` for the event handler of an entity destroyed in between
    (ros2/rclpy#1284: an invalid waitable is skipped but still added) and
    ``spin()`` ends. The entity is already gone from the node's lists, so
    building the wait set again is all it takes.
    """

    def wait_for_ready_callbacks(self, *args: Any, **kwargs: Any) -> Any:
        """As the base class; a wait set that met a destroyed entity is built again."""
        for _ in range(WAIT_SET_RETRIES):
            try:
                return super().wait_for_ready_callbacks(*args, **kwargs)
            except InvalidHandle:
                # The failed generator is closed; the next call starts a new one.
                continue
        return super().wait_for_ready_callbacks(*args, **kwargs)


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
    executor: NodeExecutor | None = None
    exit_code = 0
    try:
        node = PoseGraphNode()
        executor = NodeExecutor(num_threads=EXECUTOR_THREADS)
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ParameterException, ConfigError) as exc:
        get_logger(NODE_NAME).fatal(f"invalid parameters: {exc}")
        exit_code = 1
    except LifecycleError as exc:
        get_logger(NODE_NAME).fatal(str(exc))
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

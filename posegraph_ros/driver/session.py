"""The one driver of a :class:`~posegraph_ros.backend.Backend`: when to solve, save, publish.

The live node and offline replay (and ``bag_convert check``) drive a Backend
through one :class:`Session`, so "live equals offline" holds by structure.
The session owns the clock policy (the backward-jump watch, the stamp-time
"now" of the waiting queue), the one solve schedule (every
``optimize_period_sec``; a timer solve is skipped while the estimate is
settled), the immediate solve after an accepted loop closure, when to autosave, and
the live-publish throttle. It writes through an :class:`Outputs`: the node's
publishers (``node_outputs``) or the replay's output bag (``replay_outputs``).

What goes out when:

- after a solve, or a timer solve skipped because the estimate is settled:
  everything (decision echoes, the estimate, markers, diagnostics);
- after an input: decision echoes (after odometry only with the estimate), and
  the estimate at most every ``live_publish_period_sec`` (not when the input
  asked the transport for an immediate solve: that solve publishes it);
- :meth:`Session.flush` (the node's trailing-edge timer, the end of a replay):
  the estimate if it changed since it was last published;
- every timer period: diagnostics.

Clocks: ``now_ns`` arguments are the transport's clock (node clock, or bag log
time), used for the schedule, the jump watch, autosave and output stamps. The
throttle runs on ``steady_clock`` when given (the node: steady, so it also holds
while a simulated clock stands still), else on ``now_ns``. No rclpy here.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any, Protocol

from posegraph_ros.backend import Backend
from posegraph_ros.backend.outputs import Estimate
from posegraph_ros.backend.status import LoopEvent

if TYPE_CHECKING:  # the solver (and CHOLMOD) loads only when a solve is first needed
    from posegraph_ros.core.solver import SolveResult

# Path, pose and map->odom go out at most this often as inputs arrive; every
# solve publishes at once (the node on its steady clock, the replay in bag time).
LIVE_PUBLISH_PERIOD_SEC = 0.1


class Outputs(Protocol):
    """Where a session's outputs go: the node's publishers or a replay's output bag.

    ``now_ns`` is the transport's clock at the call (a bag's log time, the
    header stamp of markers, diagnostics and the empty Path).
    """

    def publish_estimate(self, estimate: Estimate, now_ns: int) -> None:
        """Path, latest pose with covariance and map->odom of one snapshot."""

    def publish_empty_path(self, now_ns: int) -> None:
        """An empty Path (after a reset), so viewers drop the old trajectory."""

    def publish_markers(self, estimate: Estimate, now_ns: int) -> None:
        """Graph markers of a snapshot taken with its loop edges."""

    def publish_loop_events(self, events: list[LoopEvent], now_ns: int) -> None:
        """Echo decided loop closures (priors are only counted)."""

    def echo_rejected(self, msg: Any, now_ns: int, reason: str) -> None:
        """Echo a closure the adapters refused (``reason``), as received."""

    def publish_diagnostics(self, values: Mapping[str, Any], now_ns: int) -> None:
        """One diagnostic status of the given key/values (``paused`` among them)."""

    def wants_markers(self) -> bool:
        """True when markers would be used now (someone subscribes, the bag takes them)."""

    def path_pending(self, version: int) -> bool:
        """True when the Path of ``version`` was held back and is now wanted."""


class NullOutputs(Outputs):
    """Outputs that go nowhere (a replay without output bag, ``bag_convert check``, tests).

    The publishing methods are the protocol's own, which do nothing.
    """

    def wants_markers(self) -> bool:
        """Never."""
        return False

    def path_pending(self, version: int) -> bool:
        """Never."""
        return False


def advance_schedule(next_due_ns: int | None, now_ns: int, period_ns: int) -> tuple[bool, int]:
    """One timer step of a periodic schedule; returns ``(due, next_due_ns)``.

    The first step starts the period; a step past the due time is due and
    skips the missed periods (as a ROS timer does); a clock that went back by
    more than a period restarts the phase.
    """
    if next_due_ns is None or now_ns < next_due_ns - period_ns:
        return False, now_ns + period_ns
    if now_ns >= next_due_ns:
        missed = (now_ns - next_due_ns) // period_ns
        return True, next_due_ns + (missed + 1) * period_ns
    return False, next_due_ns


class Session:
    """Drives one Backend and writes what it publishes through one :class:`Outputs`.

    Attributes:
        backend: the back end driven.
        outputs: where the outputs go.
        paused: True while automatic solves (timer, after a closure) are off.
    """

    def __init__(
        self,
        backend: Backend,
        outputs: Outputs | None = None,
        *,
        live_publish_period_sec: float = LIVE_PUBLISH_PERIOD_SEC,
        steady_clock: Callable[[], int] | None = None,
        request_solve: Callable[[], None] | None = None,
        diagnostics: Callable[[], dict[str, Any]] | None = None,
        on_solve: Callable[[str, int], None] | None = None,
    ) -> None:
        """Create the driver of ``backend``.

        Args:
            backend: the back end.
            outputs: where outputs go; :class:`NullOutputs` when None.
            live_publish_period_sec: least time between estimate publishes as
                inputs arrive; 0 = only after solves and on :meth:`flush`.
            steady_clock: ns clock of the live throttle; None = the ``now_ns`` of the calls.
            request_solve: asks the transport to call :meth:`on_solve_request`
                soon (the node: another thread); None = solve at once, in the call.
            diagnostics: the values to publish; ``backend.diagnostics()`` plus
                ``paused`` when None.
            on_solve: called with ``(trigger, now_ns)`` after each solve that ran
                (``backend.last_solve`` holds its record).
        """
        self.backend = backend
        self.outputs: Outputs = outputs if outputs is not None else NullOutputs()
        # Without outputs no snapshot or diagnostics is built (replay without bag, checks).
        self._silent = outputs is None
        self.paused = False
        self._live_period_ns = round(live_publish_period_sec * 1e9)
        self._steady_clock = steady_clock
        self._request_solve = request_solve
        self._diagnostics = diagnostics
        self._on_solve = on_solve
        self._last_live_ns: int | None = None
        self._published_version = -1
        self._generation = backend.generation
        self._next_due_ns: int | None = None
        # (newest odometry stamp, transport clock when it arrived), both ns.
        self._stamp_clock: tuple[int, int] | None = None

    # =============================================================== inputs
    def after_input(self, now_ns: int, *, odometry: bool) -> None:
        """After the transport fed inputs to the back end: echo, publish when due, solve.

        Args:
            now_ns: transport clock.
            odometry: the inputs were odometry (their echoes wait for the
                throttle: queued closures are decided inside ``add_odometry``);
                else a closure, prior or other input, echoed at once.
        """
        if odometry:
            self._note_stamp_clock(now_ns)
        steady_ns = self._steady(now_ns)
        last = self._last_live_ns
        live_due = last is None or steady_ns - last >= self._live_period_ns
        solve_now = self.backend.wants_immediate_solve and not self.paused
        if solve_now and self._request_solve is not None:
            # The transport solves on another thread, and that solve publishes the
            # corrected estimate: ask for it first, so it starts while this thread
            # echoes, and send no estimate of the uncorrected graph meanwhile.
            self._request_solve()
            if live_due or not odometry:
                self._publish_events(now_ns)
            return
        if live_due or not odometry:
            self._publish_events(now_ns)
        if live_due and self._live_period_ns > 0 and not self._silent:
            self._publish_estimate(self.backend.estimate(), now_ns)
        if solve_now:
            self.solve("loop_closure", now_ns)

    def _note_stamp_clock(self, now_ns: int) -> None:
        """Remember the clock at which the newest odometry stamp arrived.

        The queue timeout runs in stamp time; :meth:`stamp_time_ns` converts the
        clock into it from this pair, so a waiting closure also expires while
        no odometry arrives, whatever clock the stamps come from. Only a new
        stamp moves it: dropped messages must not hold stamp time back.
        """
        latest = self.backend.latest_odometry_stamp_ns
        if latest is None or (self._stamp_clock and self._stamp_clock[0] == latest):
            return
        if now_ns > 0:  # 0: sim time before the first /clock
            self._stamp_clock = (latest, now_ns)

    def stamp_time_ns(self, now_ns: int) -> int | None:
        """Clock ``now_ns`` in the clock of the odometry stamps, None when unknown."""
        if self._stamp_clock is None or now_ns <= 0:
            return None
        stamp_ns, clock_ns = self._stamp_clock
        if self.backend.latest_odometry_stamp_ns != stamp_ns:
            return None  # reset since, or newer odometry not noted yet: next tick
        return stamp_ns + (now_ns - clock_ns)

    # ================================================================ clock
    def tick(self, now_ns: int) -> SolveResult | None:
        """The clock reached ``now_ns`` in stamp time (a replay's log time, tests).

        Watches for jumps, expires the queue, and runs the timer period
        (:meth:`on_period`) each time ``optimize_period_sec`` has passed; then
        the autosave. A time <= 0 (sim time before the first /clock) is ignored.

        Returns:
            The SolveResult when a timer solve ran, else None.
        """
        if now_ns <= 0:
            return None
        self.watch_clock(now_ns)
        due = self._advance_schedule(now_ns)
        self._expire(now_ns, now_ns)
        result = self.on_period(now_ns) if due else None
        self.backend.maybe_autosave(now_ns)
        return result

    def on_timer(self, now_ns: int) -> SolveResult | None:
        """A period of the transport's own optimize timer passed (the node's ROS timer).

        As :meth:`tick` without the schedule (the timer is it); the queue
        expires in stamp time derived from the clock (:meth:`stamp_time_ns`).
        """
        self.watch_clock(now_ns)
        stamp_now_ns = self.stamp_time_ns(now_ns)
        if stamp_now_ns is not None:
            self._expire(stamp_now_ns, now_ns)
        result = self.on_period(now_ns)
        self.backend.maybe_autosave(now_ns)
        return result

    def on_period(self, now_ns: int) -> SolveResult | None:
        """One timer period: the timer solve (skipped while settled or paused), diagnostics."""
        result = None
        if not self.paused:
            result = self.solve("timer", now_ns, skip_if_settled=True)
        self.publish_diagnostics(now_ns)
        return result

    def watch_clock(self, now_ns: int) -> bool:
        """Watch the clock for a backward jump; True (and an empty Path) when it reset the graph."""
        if not self.backend.handle_clock(now_ns):
            return False
        self.outputs.publish_empty_path(now_ns)
        return True

    def on_clock_jump(self, before_ns: int, now_ns: int) -> bool:
        """The transport's clock jumped from ``before_ns`` back to ``now_ns`` (a looping bag)."""
        self._stamp_clock = None  # re-learnt from the next odometry
        self.backend.handle_clock(before_ns)
        return self.watch_clock(now_ns)

    def _advance_schedule(self, now_ns: int) -> bool:
        """Advance the solve schedule to ``now_ns``; True when a period is due."""
        self._restart_after_reset()
        period_ns = max(1, round(self.backend.config.optimize_period_sec * 1e9))
        due, self._next_due_ns = advance_schedule(self._next_due_ns, now_ns, period_ns)
        return due

    def _restart_after_reset(self) -> None:
        """A reset or load of the graph restarts the schedule (as a new timer would)."""
        generation = self.backend.generation
        if generation != self._generation:
            self._generation = generation
            self._next_due_ns = None

    def _expire(self, stamp_now_ns: int, now_ns: int) -> None:
        """Expire queued inputs at ``stamp_now_ns`` and echo them at once."""
        if self.backend.expire_queue(stamp_now_ns):
            self._publish_events(now_ns)

    # =============================================================== solving
    def solve(
        self, trigger: str, now_ns: int, *, skip_if_settled: bool = False
    ) -> SolveResult | None:
        """One back-end solve (None when nothing changed), then every output.

        ``skip_if_settled`` (the timer): a graph that only grew along the chain
        since a converged solve is not re-solved, but its outputs (markers
        included) go out as after a solve.
        """
        backend = self.backend
        skipped = backend.skipped_solves
        # The timer's and a closure's solves are online ticks (solver_mode); others exact.
        online = skip_if_settled or trigger == "loop_closure"
        result = backend.optimize(skip_if_settled=skip_if_settled, online=online)
        if result is not None:
            if self._on_solve is not None:
                self._on_solve(trigger, now_ns)
            self.publish_all(now_ns)
        elif backend.skipped_solves != skipped:
            self.publish_all(now_ns)
        return result

    def on_solve_request(self, now_ns: int) -> SolveResult | None:
        """The solve :meth:`after_input` asked the transport for (if still wanted)."""
        if self.paused or not self.backend.wants_immediate_solve:
            return None
        return self.solve("loop_closure", now_ns)

    def reset(self, now_ns: int) -> None:
        """Drop the graph; an empty Path and the (empty) markers go out."""
        self.backend.reset()
        self.outputs.publish_empty_path(now_ns)
        self._publish_markers(now_ns)

    # ============================================================= publishing
    def publish_all(self, now_ns: int) -> None:
        """Echoes, the estimate, markers and diagnostics (after a solve, a load)."""
        self._publish_events(now_ns)
        if self._silent:
            return
        markers = self.outputs.wants_markers()
        estimate = self.backend.estimate(loop_edges=markers)
        self._publish_estimate(estimate, now_ns)
        if markers:
            self.outputs.publish_markers(estimate, now_ns)
        self.publish_diagnostics(now_ns)

    def flush(self, now_ns: int) -> None:
        """Publish what the throttle held back (the last inputs of a burst, the end of a bag)."""
        if self._silent:
            return
        version = self.backend.graph_version
        if version != self._published_version or self.outputs.path_pending(version):
            self._publish_events(now_ns)
            self._publish_estimate(self.backend.estimate(), now_ns)

    def publish_diagnostics(self, now_ns: int) -> None:
        """The diagnostics of the back end (and of the transport, when it gave a source)."""
        if self._silent:
            return
        if self._diagnostics is not None:
            values = self._diagnostics()
        else:
            values = self.backend.diagnostics()
            values["paused"] = self.paused
        self.outputs.publish_diagnostics(values, now_ns)

    def _publish_estimate(self, estimate: Estimate, now_ns: int) -> None:
        self._last_live_ns = self._steady(now_ns)
        self._published_version = estimate.version
        self.outputs.publish_estimate(estimate, now_ns)

    def _publish_markers(self, now_ns: int) -> None:
        if self.outputs.wants_markers():
            self.outputs.publish_markers(self.backend.estimate(loop_edges=True), now_ns)

    def _publish_events(self, now_ns: int) -> None:
        if self._silent:
            return  # left for the caller (``Backend.pop_loop_events``)
        events = self.backend.pop_loop_events()
        if events:
            self.outputs.publish_loop_events(events, now_ns)

    def _steady(self, now_ns: int) -> int:
        return self._steady_clock() if self._steady_clock is not None else now_ns

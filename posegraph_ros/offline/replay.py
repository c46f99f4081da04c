"""``posegraph-replay``: deterministic offline replay of a bag through the node's back end.

The bag is read in log-time order, the order in which the live node would
receive it, and drives the same :class:`~posegraph_ros.driver.session.Session` as the
node, with bag time for its clocks. Each message first advances the clock
(``Session.tick`` at its log time: the jump watch, the queue expiry, and the
optimize timer every ``optimize_period_sec`` of bag time, as the node's timer
on sim time); then the message goes in through ``ingest`` (decoded by
``msg_adapters``, checked by the Backend, as in the node); then
``Session.after_input`` echoes, publishes when due and, if configured, runs
the immediate solve after an accepted loop closure. After the last message
one final solve runs. Nothing depends on wall time,
so two replays give the same trajectory byte for byte.

Outputs (in ``--out``, default ``./replay_out/<bag name>``): ``trajectory.tum``,
``trajectory_full.tum`` (``full_rate``), ``odometry.tum``, ``ground_truth.tum`` (with
``--gt-topic``), ``graph.g2o``, ``report.json``, ``trajectory.png``
and ``output_bag/`` (see doc/replay.md).
"""

from __future__ import annotations

import argparse
import logging
import shutil
import sys
import time
from collections import Counter
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from numpy.typing import NDArray

import msg_adapters as ma
from posegraph_ros.backend import Backend, full_rate
from posegraph_ros.backend.config import Config, ConfigError
from posegraph_ros.core import g2o, solver  # noqa: F401  (solver: imported before timing)
from posegraph_ros.driver import ingest
from posegraph_ros.driver.gnss_input import GnssInput
from posegraph_ros.driver.session import LIVE_PUBLISH_PERIOD_SEC, Session
from posegraph_ros.offline import bags, trajectory_io
from posegraph_ros.offline.output_process import OutputBagProcess
from posegraph_ros.offline.plot_data import PlotData
from posegraph_ros.offline.plot_process import PlotProcess
from posegraph_ros.offline.progress import ProgressBar
from posegraph_ros.offline.replay_types import (  # noqa: F401 (replay.X kept)
    CLOSURE_TYPES,
    EXIT_NOTHING_ACCEPTED,
    EXIT_OK,
    EXIT_USAGE,
    GPS_FIX,
    GRAPH_FILE,
    GROUND_TRUTH,
    GROUND_TRUTH_FILE,
    INPUT_ROLES,
    LOOP_CLOSURE,
    LOOP_CLOSURE_ODOM,
    ODOMETRY,
    ODOMETRY_FILE,
    OUTPUT_BAG_DIR,
    PLOT_FILE,
    POSE_PRIOR,
    REPORT_FILE,
    ROLE_TYPES,
    ROLES,
    TOPIC_ROLES,
    TRAJECTORY_FILE,
    TRAJECTORY_FULL_FILE,
    InputStats,
    ReplayOptions,
    ReplayResult,
    SolveEntry,
)
from posegraph_ros.offline.topics import absolute_topic

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


_LOG = logging.getLogger("posegraph_ros.offline.replay")


class ReplayError(Exception):
    """A usage problem or an unreadable bag (exit code 2)."""


class _BagReadError(Exception):
    """The bag failed to read part-way (its outputs hold what came before)."""


# ============================================================== the loop
class _Replayer:
    """One replay run: the Backend, its Session, the output bag and the bookkeeping.

    What is published when is the session's (as in the node), with bag time
    for its clocks; the live-publish throttle is ``live_publish_period_sec``.
    """

    def __init__(self, options: ReplayOptions, summary: bags.BagSummary) -> None:
        self._opts = options
        self._cfg = options.config
        self._summary = summary
        self.backend = Backend(self._cfg.backend_part(), _LOG)
        self.backend.odometry_log = full_rate.OdometryLog()  # for trajectory_full.tum
        self.gnss = GnssInput(self._cfg, _LOG) if options.topics.get(GPS_FIX) else None
        self.stats = InputStats()
        self.solves: list[SolveEntry] = []
        self.warnings: list[str] = []
        self._gt_msgs: list[Any] = []
        self._out: OutputBagProcess | None = None
        self._logged_codes: set[tuple[str, str]] = set()
        self.read_error: str | None = None
        # One topic may serve several roles (e.g. odometry also used as ground truth).
        self._roles: dict[str, list[str]] = {}
        for key, role in TOPIC_ROLES.items():
            topic = options.topics.get(key)
            if topic and role not in self._roles.get(topic, []):
                self._roles.setdefault(topic, []).append(role)

    # ------------------------------------------------------------ driving
    def run(self) -> ReplayResult:
        opts = self._opts
        start_ns, end_ns = self._summary.start_ns, self._summary.end_ns
        stop_ns = None
        if opts.duration_sec is not None:
            stop_ns = start_ns + round(opts.duration_sec * 1e9)
        span_ns = max(1, (stop_ns if stop_ns is not None else end_ns) - start_ns)
        progress = ProgressBar("replay", enabled=opts.progress)
        count, first_log, last_log = 0, 0, 0
        started = time.perf_counter()
        if opts.output_bag:
            out_path = opts.out_dir / OUTPUT_BAG_DIR
            # Written by a child process: encoding and compressing it overlap the solves.
            self._out = OutputBagProcess(out_path, self._cfg, markers=opts.markers).__enter__()
        self.session = Session(
            self.backend,
            self._out,
            live_publish_period_sec=opts.live_publish_period_sec,
            diagnostics=self._diagnostics,
            on_solve=self._record_solve,
        )
        try:
            for item in self._messages():
                t = item.log_time_ns
                if stop_ns is not None and t > stop_ns:
                    break
                if not count:
                    first_log = t
                count += 1
                last_log = t
                self.session.tick(t)
                roles = self._roles[absolute_topic(item.topic)]
                for role in roles:
                    self._feed(role, item.msg, t)
                self.session.after_input(t, odometry=ODOMETRY in roles)
                progress.update((t - start_ns) / span_ns, count)
        except _BagReadError as exc:
            self.read_error = str(exc)
            self._warn(
                f"bag unreadable after {count} messages (bag time {last_log} ns): {exc}; "
                "the outputs hold what was read"
            )
        try:
            if count:
                self._finish(last_log)
        finally:
            progress.close(count)
            if self._out is not None:
                self._out.close()
        wall = time.perf_counter() - started
        return self._result(count, first_log, last_log, wall)

    def _messages(self) -> Iterator[bags.BagMessage]:
        """The bag's messages on the replayed topics; a read failure becomes _BagReadError."""
        messages = bags.read_messages(self._opts.bag, list(self._roles))
        while True:
            try:
                item = next(messages)
            except StopIteration:
                return
            except Exception as exc:  # corrupted chunk, bad compression, truncated record
                raise _BagReadError(f"{type(exc).__name__}: {exc}") from exc
            yield item

    def _finish(self, t: int) -> None:
        """The final solve; the estimate goes out even without one (the node's trailing edge)."""
        self.session.solve("final", t)
        self.session.flush(t)

    def _diagnostics(self) -> dict[str, Any]:
        """The node's diagnostics: the Backend's plus adapter-level rejections."""
        values = self.backend.diagnostics()
        rejected = values.setdefault("rejected", {})
        for role, counts in self.stats.decode_rejected.items():
            if counts:
                merged = Counter(rejected.get(role, {}))
                merged.update(counts)
                rejected[role] = dict(merged)
        values["rejected_total"] = sum(sum(v.values()) for v in rejected.values())
        values["paused"] = False
        return values

    def _record_solve(self, trigger: str, t: int) -> None:
        last = self.backend.last_solve
        if last is None:
            return
        self.solves.append(
            SolveEntry(
                log_time_ns=t,
                trigger=trigger,
                time_s=last.time_s,
                iterations=last.iterations,
                initial_chi2=last.initial_chi2,
                final_chi2=last.final_chi2,
                applied=last.applied,
                reason=last.reason,
                num_poses=last.num_poses,
                num_factors=last.num_factors,
            )
        )

    # ------------------------------------------------------------ inputs
    def _feed(self, role: str, msg: Any, t: int) -> None:
        self.stats.seen[role] += 1
        try:
            if role == ODOMETRY:
                self._feed_odometry(msg)
            # The same intake as the live node's (msg_adapters, then the back end's
            # checks of frames, quaternion, tilt, covariance): live and offline agree on bad data.
            elif role == LOOP_CLOSURE:
                # By message type, on either closure topic: typed or the Odometry convention.
                if getattr(msg, "__msgtype__", "") == bags.LOOP_CLOSURE:
                    status = ingest.add_typed_loop_closure_msg(self.backend, msg)
                else:
                    status = ingest.add_loop_closure_msg(self.backend, msg)
                # As the node does: a closure the back end could not decode is echoed as received.
                if not status.decoded and self._out is not None:
                    self._out.echo_rejected(msg, t, status.reason)
            elif role == POSE_PRIOR:
                ingest.add_pose_prior_msg(self.backend, msg)
            elif role == GPS_FIX:
                assert self.gnss is not None
                self.gnss.add_msg(self.backend, msg)
            else:
                self._gt_msgs.append(msg)
        except ma.AdapterError as exc:
            self._decode_rejected(role, exc, msg, t)
        except AttributeError as exc:  # a message of another type on the topic
            self._decode_rejected(role, ma.AdapterError(str(exc), "wrong_type"), msg, t)

    def _feed_odometry(self, msg: Any) -> None:
        self._check_velocity_only(msg)
        ingest.add_odometry_msg(self.backend, msg)

    def _check_velocity_only(self, msg: Any) -> None:
        """Count messages whose planar pose is zero (x = y = 0, no heading), and those moving.

        A zero heading is an identity or an all-zero quaternion (the AR.Drone
        bag's: velocity-only odometry leaves the pose unset).
        """
        pose = msg.pose.pose
        q = pose.orientation
        no_heading = float(q.z) == 0.0 and float(q.x) == 0.0 and float(q.y) == 0.0
        if float(pose.position.x) != 0.0 or float(pose.position.y) != 0.0 or not no_heading:
            return
        self.stats.zero_pose_odometry += 1
        twist = msg.twist.twist
        if any(float(v) != 0.0 for v in (twist.linear.x, twist.linear.y, twist.angular.z)):
            self.stats.moving_twist_odometry += 1

    def _decode_rejected(self, role: str, exc: ma.AdapterError, msg: Any, t: int) -> None:
        """Count a message the adapter refused; log the first of each kind (the rest counted)."""
        self.stats.decode_rejected[role][exc.code] += 1
        if (role, exc.code) not in self._logged_codes:
            self._logged_codes.add((role, exc.code))
            _LOG.warning(
                f"dropped {role} message at bag time {t} ({exc.code}): {exc.reason}; "
                "further ones of this kind are only counted"
            )
        if role == LOOP_CLOSURE and self._out is not None and exc.code != "wrong_type":
            self._out.echo_rejected(msg, t, exc.code)

    # ------------------------------------------------------------ result
    def _result(self, count: int, first_log: int, last_log: int, wall: float) -> ReplayResult:
        backend = self.backend
        graph = backend.graph_snapshot()
        order = np.argsort(graph.stamps_ns, kind="stable").astype(np.int64)
        gt_stamps, gt_xyt = self._ground_truth_arrays()
        self._odometry_warnings()
        self._unaccepted_warnings()
        return ReplayResult(
            backend=backend,
            graph=graph,
            order=order,
            odom_xyt=backend.odom_poses(),
            gt_stamps_ns=gt_stamps,
            gt_xyt=gt_xyt,
            solves=self.solves,
            stats=self.stats,
            messages=count,
            first_log_ns=first_log,
            last_log_ns=last_log,
            wall_time_s=wall,
            summary=self._summary,
            output_counts=dict(self._out.counts) if self._out is not None else {},
            warnings=self.warnings,
            read_error=self.read_error,
            gnss=self.gnss,
        )

    def _ground_truth_arrays(self) -> tuple[IntArray, FloatArray]:
        """Valid ground-truth poses in stamp order (Odometry or PoseWithCovarianceStamped)."""
        if not self._gt_msgs:
            return np.zeros(0, np.int64), np.zeros((0, 3))
        arrays = ma.pose_with_covariance_arrays(self._gt_msgs)
        invalid = int(np.count_nonzero(~arrays.valid))
        if invalid:
            self._warn(f"{invalid} ground-truth messages with a non-finite pose were ignored")
        stamps, poses = arrays.stamps_ns[arrays.valid], arrays.poses_xyt[arrays.valid]
        order = np.argsort(stamps, kind="stable")
        return stamps[order], poses[order]

    def _odometry_warnings(self) -> None:
        """Say clearly when the odometry could not build a trajectory (e.g. velocity-only)."""
        stats, seen = self.stats, self.stats.seen[ODOMETRY]
        if seen >= 2 and stats.zero_pose_odometry == seen:
            self._warn(
                f"odometry pose is zero in all {seen} messages "
                f"({stats.moving_twist_odometry} with a non-zero twist): velocity-only "
                "odometry; the back end takes poses, not twists, so it is not integrated"
            )
        if not seen:
            self._warn(f"no message on the odometry topic {self._opts.topics[ODOMETRY]}")

    def _unaccepted_warnings(self) -> None:
        """Per input topic with messages and none accepted: the counts, then the frame advice."""
        diag = self.backend.diagnostics()
        consequence = {
            ODOMETRY: "the graph and the trajectory are empty",
            LOOP_CLOSURE: "the graph has no loop closure",
            POSE_PRIOR: "the graph has no absolute pose prior",
        }
        for role in INPUT_ROLES:
            seen = self.stats.seen[role]
            if not seen or diag["accepted"].get(role, 0):
                continue
            reasons = Counter(self.stats.decode_rejected[role])
            reasons.update(diag["rejected"].get(role, {}))
            listed = ", ".join(f"{k} {v}" for k, v in sorted(reasons.items()))
            if role == LOOP_CLOSURE and diag["loop_queue"]:
                listed = ", ".join(filter(None, (listed, f"still queued {diag['loop_queue']}")))
            self._warn(
                f"none of the {seen} {role} messages on {self._opts.topics[role]} was accepted "
                f"({listed}): {consequence[role]}"
            )
            # Logged already (an ERROR, once): only repeated in the summary and report.
            self.warnings += [text for kind, text in self.backend.frame_advice if kind == role]

    def _warn(self, text: str) -> None:
        self.warnings.append(text)
        _LOG.warning(text)


# ========================================================== entry points
def check_bag(bag: Path) -> bags.BagSummary:
    """The bag's summary, or ReplayError when it cannot be read."""
    if not bag.exists():
        raise ReplayError(f"bag {bag} does not exist")
    try:
        return bags.bag_summary(bag)
    except Exception as exc:  # rosbags raises several unrelated types for broken bags
        raise ReplayError(f"cannot read bag {bag}: {type(exc).__name__}: {exc}") from None


def _check_topics(options: ReplayOptions, summary: bags.BagSummary) -> None:
    """Odometry and ground-truth topics must be in the bag; closures and priors may be absent.

    Every topic present must have its role's message type.
    """
    present = {absolute_topic(t) for t in summary.topics}
    listing = ", ".join(f"{t} ({i.msgtype})" for t, i in sorted(summary.topics.items()))
    odom = options.topics.get(ODOMETRY)
    if not odom or odom not in present:
        raise ReplayError(
            f"odometry topic {odom} is not in bag {options.bag}; its topics: {listing or 'none'} "
            "(choose one with --odom-topic)"
        )
    gt = options.topics.get(GROUND_TRUTH)
    if gt and gt not in present:
        raise ReplayError(
            f"ground-truth topic {gt} is not in bag {options.bag}; its topics: {listing}"
        )
    types = {absolute_topic(t): info.msgtype for t, info in summary.topics.items()}
    for role, allowed in ROLE_TYPES.items():
        topic = options.topics.get(role)
        if topic in types and types[topic] not in allowed:
            raise ReplayError(
                f"{role.replace('_', ' ')} topic {topic} has type {types[topic]}, "
                f"expected {' or '.join(allowed)}"
            )


def _prepare_out_dir(out_dir: Path, output_bag: bool) -> None:
    """Create the output directory; replace a previous ``output_bag/`` (a bag dir only)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    old = out_dir / OUTPUT_BAG_DIR
    if output_bag and old.exists():
        if not old.is_dir() or any(
            p.name != "metadata.yaml" and p.suffix != ".mcap" for p in old.iterdir()
        ):
            raise ReplayError(f"{old} exists and is not a bag written by posegraph-replay")
        shutil.rmtree(old)


def replay(options: ReplayOptions) -> ReplayResult:
    """Replay a bag through the Backend; writes ``output_bag/`` only (see :func:`write_outputs`).

    Raises:
        ReplayError: unreadable bag, missing odometry topic, bad output directory.
    """
    summary = check_bag(options.bag)
    _check_topics(options, summary)
    _prepare_out_dir(options.out_dir, options.output_bag)
    return _Replayer(options, summary).run()


def write_outputs(
    options: ReplayOptions, result: ReplayResult, plotter: PlotProcess | None = None
) -> dict[str, Any]:
    """Write the trajectories, graph, report and picture; returns the report dict.

    ``plotter``: a :class:`PlotProcess` started before the replay (matplotlib
    imported meanwhile) draws the picture while the other files are written;
    without one it is drawn here. It is used up either way.
    """
    from posegraph_ros.offline import report as report_mod

    out = options.out_dir
    report = report_mod.build_report(options, result)
    if options.plot and plotter is not None:
        plotter.draw(out / PLOT_FILE, PlotData.of(result), report)
    elif plotter is not None:
        plotter.close()
    trajectory_io.write_tum(out / TRAJECTORY_FILE, result.stamps_ns, result.optimized_xyt)
    trajectory_io.write_tum(out / TRAJECTORY_FULL_FILE, *full_rate.of_replay(result))
    trajectory_io.write_tum(out / ODOMETRY_FILE, result.stamps_ns, result.odometry_xyt)
    if options.topics.get(GROUND_TRUTH):
        trajectory_io.write_tum(out / GROUND_TRUTH_FILE, result.gt_stamps_ns, result.gt_xyt)
    g2o.write_g2o(out / GRAPH_FILE, result.graph)
    if options.plot:
        if plotter is not None:
            plotter.wait()
        else:
            from posegraph_ros.offline import plot

            plot.plot_trajectories(out / PLOT_FILE, result, report)
        report["outputs"]["plot"] = PLOT_FILE
    report_mod.write_report(out / REPORT_FILE, report)
    return report


# =================================================================== CLI
def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="posegraph-replay",
        description="Replay a rosbag2 bag through the pose-graph back end, deterministically "
        "and as fast as possible, and write trajectories, the graph, a report, a picture "
        "and a bag of what the live node would have published.",
    )
    p.add_argument("bag", help="rosbag2 directory (metadata.yaml + .mcap) or ROS 1 .bag")
    p.add_argument(
        "--params",
        action="append",
        default=[],
        metavar="FILE",
        help="ROS 2 parameter file (the /** section included); repeatable, applied in order "
        "(a later file overrides the names it sets), as --params-file for the node",
    )
    p.add_argument(
        "-p",
        "--param",
        action="append",
        default=[],
        metavar="NAME:=VALUE",
        help="set one parameter after --params (repeatable; VALUE read as YAML)",
    )
    p.add_argument("--out", help="output directory (default: ./replay_out/<bag name>)")
    p.add_argument("--odom-topic", help="odometry topic (default: the odom_topic parameter)")
    p.add_argument(
        "--loop-topic",
        help="loop-closure topic, posegraph_msgs/LoopClosure or the nav_msgs/Odometry "
        "convention (default: the loop_closure_topic parameter)",
    )
    p.add_argument(
        "--loop-odom-topic",
        help="second loop-closure topic, either type (default: the loop_closure_odom_topic "
        "parameter)",
    )
    p.add_argument(
        "--prior-topic", help="pose-prior topic (default: the pose_prior_topic parameter)"
    )
    p.add_argument(
        "--gt-topic",
        help="ground-truth topic (nav_msgs/Odometry or PoseWithCovarianceStamped); default none",
    )
    p.add_argument(
        "--duration", type=float, metavar="SEC", help="replay only the first SEC of bag time"
    )
    p.add_argument("--no-output-bag", action="store_true", help="do not write output_bag/")
    p.add_argument(
        "--no-markers", action="store_true", help="leave graph_markers out of output_bag/"
    )
    p.add_argument("--no-plot", action="store_true", help="do not write trajectory.png")
    p.add_argument(
        "--live-publish-period",
        type=float,
        default=LIVE_PUBLISH_PERIOD_SEC,
        metavar="SEC",
        help="output bag: bag time between estimate publishes as inputs arrive, as the node's "
        f"live-publish throttle (default {LIVE_PUBLISH_PERIOD_SEC}); 0 = only after solves",
    )
    p.add_argument(
        "--progress",
        choices=("auto", "on", "off"),
        default="auto",
        help="progress bar on stderr (auto: only on a terminal)",
    )
    return p


def _bag_name(bag: Path) -> str:
    resolved = bag.resolve()
    return resolved.stem if resolved.is_file() else resolved.name


def parse_param_overrides(entries: Sequence[str]) -> dict[str, Any]:
    """``["name:=value", ...]`` (``=`` also accepted) -> ``{name: value}``, values as YAML.

    Raises:
        ReplayError: an entry without a name or a separator, or a value YAML cannot read.
    """
    out: dict[str, Any] = {}
    for entry in entries:
        sep = ":=" if ":=" in entry else "="
        name, found, text = entry.partition(sep)
        if not found or not name.strip():
            raise ReplayError(f"-p {entry!r}: expected NAME:=VALUE")
        try:
            out[name.strip()] = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise ReplayError(f"-p {entry!r}: cannot read the value: {exc}") from None
    return out


def options_from_args(args: argparse.Namespace) -> ReplayOptions:
    """Options of parsed arguments.

    Raises:
        ReplayError: bad parameter file or option value.
    """
    try:
        config = Config.from_yaml_files(args.params)
        if args.param:
            config = config.replace(**parse_param_overrides(args.param))
    except ConfigError as exc:
        raise ReplayError(str(exc)) from None
    if args.duration is not None and not args.duration > 0:
        raise ReplayError(f"--duration must be > 0, got {args.duration}")
    if not args.live_publish_period >= 0:
        raise ReplayError(f"--live-publish-period must be >= 0, got {args.live_publish_period}")
    bag = Path(args.bag)
    topics: dict[str, str | None] = {
        ODOMETRY: absolute_topic(args.odom_topic or config.odom_topic),
        LOOP_CLOSURE: absolute_topic(args.loop_topic or config.loop_closure_topic),
        LOOP_CLOSURE_ODOM: absolute_topic(args.loop_odom_topic or config.loop_closure_odom_topic),
        POSE_PRIOR: absolute_topic(args.prior_topic or config.pose_prior_topic),
        GROUND_TRUTH: absolute_topic(args.gt_topic) if args.gt_topic else None,
        GPS_FIX: absolute_topic(config.gps_topic) if config.gps_topic.strip() else None,
    }
    out = Path(args.out) if args.out else Path("replay_out") / _bag_name(bag)
    return ReplayOptions(
        bag=bag,
        out_dir=out,
        config=config,
        params_file=", ".join(args.params) if args.params else None,
        topics=topics,
        duration_sec=args.duration,
        output_bag=not args.no_output_bag,
        markers=not args.no_markers,
        plot=not args.no_plot,
        progress={"auto": None, "on": True, "off": False}[args.progress],
        live_publish_period_sec=args.live_publish_period,
    )


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit code.

    0 ok; 2 usage error or unreadable bag; 3 (``EXIT_NOTHING_ACCEPTED``) an
    input topic had messages and none was accepted (the outputs are written).
    """
    from posegraph_ros.offline import report as report_mod

    args = _parser().parse_args(argv)
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    plotter = None
    try:
        options = options_from_args(args)
        # Forked first: it imports matplotlib while the replay runs.
        plotter = PlotProcess() if options.plot else None
        result = replay(options)
    except ReplayError as exc:
        if plotter is not None:
            plotter.close()
        print(f"posegraph-replay: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except BaseException:
        if plotter is not None:
            plotter.close()
        raise
    report = write_outputs(options, result, plotter)
    print(report_mod.summary_text(report, options.out_dir))
    if result.read_error is not None:
        print(f"posegraph-replay: error: the bag is damaged: {result.read_error}", file=sys.stderr)
        return EXIT_USAGE
    unaccepted = result.unaccepted_inputs()
    if unaccepted:
        topics = ", ".join(f"{options.topics[r]} ({r})" for r in unaccepted)
        print(
            f"posegraph-replay: error: no message accepted on {topics}; see the warnings "
            f"above (exit status {EXIT_NOTHING_ACCEPTED})",
            file=sys.stderr,
        )
        return EXIT_NOTHING_ACCEPTED
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())

"""Replay throughput benchmark: ``python -m posegraph_ros.bench_replay``.

Messages per second of bag data through ``posegraph-replay``'s loop (reading,
decoding, the Backend, the solves, the output bag), median of repeats, on

* the bundled bags in ``bags/`` (default parameters, everything written:
  the ``node`` mode, what ``posegraph-replay`` does minus the picture);
* the simulated bag at 1x, 10x and 100x its length (the bundled one's
  simulation, ``simulate_manhattan(500 k, seed=0, false_fraction=0.1,
  rate_hz=10)``, generated into a temp dir with ``bags.write_simulation_bag``),
  in ``core`` mode (no output bag, no solve until the final one: the cost
  of reading, decoding, keyframing and association alone, which should
  scale linearly) and, up to ``--node-scales``, in ``node`` mode (the
  node's schedule: a solve each ``optimize_period_sec`` and after every
  accepted loop closure, so its cost grows with the graph);
* a ``read`` baseline: iterating and decoding the same messages only.

Wall times are of the replay loop plus the final solve (``ReplayResult.wall_time_s``),
not of writing the TUM/g2o/report files. A line whose first run takes more than
``LONG_RUN_S`` is not repeated (the ``runs`` column says how many ran).
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from posegraph_ros.backend.config import Config
from posegraph_ros.bench.solver import load_average
from posegraph_ros.offline import bags, replay
from posegraph_ros.offline.simulate import simulate_manhattan
from posegraph_ros.offline.topics import absolute_topic

REPO_BAGS = Path(__file__).resolve().parents[2] / "bags"
# Odometry topic of each bundled bag (their READMEs); the others use /odom.
BAG_ODOM_TOPICS = {
    "jackal": "/jackal_velocity_controller/odom",
    "ardrone": "/ardrone/odometry/raw",
}
BAG_GT_TOPICS = {"turtlebot": "/ground_truth", "simulated": "/ground_truth"}
SOLVER_MODES = ("incremental", "batch")
SIM_POSES = 500  # the bundled simulated bag's length
LONG_RUN_S = 30.0


@dataclass(frozen=True)
class Row:
    """One benchmark line (medians over repeats).

    Attributes:
        bag: bag label.
        mode: ``read``, ``core`` or ``node``.
        messages: messages replayed.
        bag_sec: bag time replayed (s).
        wall_s: median wall time (s).
        solves: solves in the last repeat.
        solve_s: total solver time in the last repeat (s).
        poses: graph poses at the end.
        runs: repeats actually run.
    """

    bag: str
    mode: str
    messages: int
    bag_sec: float
    wall_s: float
    solves: int
    solve_s: float
    poses: int
    runs: int

    @property
    def messages_per_s(self) -> float:
        """Messages replayed per wall second."""
        return self.messages / self.wall_s if self.wall_s > 0 else float("nan")

    @property
    def messages_per_s_without_solver(self) -> float:
        """Messages per wall second once the solver's own time is taken out."""
        rest = self.wall_s - self.solve_s
        return self.messages / rest if rest > 0 else float("nan")


def _options(
    bag: Path, out: Path, mode: str, solver_mode: str = "incremental"
) -> replay.ReplayOptions:
    config = Config().replace(solver_mode=solver_mode)
    if mode == "core":
        # No timer solve within any bag (1e9 s) and none per closure: only the final one.
        config = config.replace(optimize_period_sec=1e9, optimize_on_loop_closure=False)
    name = bag.name
    odom = BAG_ODOM_TOPICS.get(name, config.odom_topic)
    gt = BAG_GT_TOPICS.get(name) or (
        "/ground_truth" if "/ground_truth" in bags.bag_summary(bag).topics else None
    )
    return replay.ReplayOptions(
        bag=bag,
        out_dir=out,
        config=config,
        params_file=None,
        topics={
            replay.ODOMETRY: absolute_topic(odom),
            replay.LOOP_CLOSURE: absolute_topic(config.loop_closure_topic),
            replay.POSE_PRIOR: absolute_topic(config.pose_prior_topic),
            replay.GROUND_TRUTH: gt,
        },
        output_bag=mode == "node",
        plot=False,
        progress=False,
    )


def _read_only(options: replay.ReplayOptions) -> tuple[float, int]:
    """Wall time and count of iterating and decoding the replay's topics only."""
    topics = [t for t in options.topics.values() if t]
    start = time.perf_counter()
    count = sum(1 for _ in bags.read_messages(options.bag, topics))
    return time.perf_counter() - start, count


def measure(
    label: str,
    bag: Path,
    mode: str,
    repeats: int,
    work_dir: Path,
    solver_mode: str = "incremental",
    repeat_long: bool = False,
) -> Row:
    """Median of ``repeats`` replays of ``bag`` in ``mode`` with the back end's ``solver_mode``.

    A first run longer than ``LONG_RUN_S`` is not repeated unless ``repeat_long``.
    """
    walls: list[float] = []
    result = None
    count = 0
    for k in range(repeats):
        if walls and walls[0] > LONG_RUN_S and not repeat_long:
            break  # a long replay is not repeated: its noise is small against its length
        out = work_dir / f"{label}-{mode}-{solver_mode}-{k}"
        options = _options(bag, out, mode, solver_mode)
        if mode == "read":
            wall, count = _read_only(options)
            walls.append(wall)
            continue
        result = replay.replay(options)
        walls.append(result.wall_time_s)
        count = result.messages
    summary = bags.bag_summary(bag)
    return Row(
        bag=label,
        mode=mode if solver_mode == "incremental" else f"{mode} ({solver_mode})",
        messages=count,
        bag_sec=(summary.end_ns - summary.start_ns) / 1e9,
        wall_s=statistics.median(walls),
        solves=len(result.solves) if result else 0,
        solve_s=sum(s.time_s for s in result.solves) if result else 0.0,
        poses=result.graph.num_poses if result else 0,
        runs=len(walls),
    )


def compare_solver_modes(
    label: str, bag: Path, solver_modes: list[str], repeats: int, work_dir: Path
) -> list[Row]:
    """``node``-mode replays of ``bag`` per solver mode, runs alternating between the modes.

    Run k of every mode goes before run k + 1 of any, so that load drifting over
    the session reaches all modes alike; each row's wall time is the median of
    its ``repeats`` runs (long ones included), solves and poses of its last run.
    """
    runs: dict[str, list[Row]] = {m: [] for m in solver_modes}
    for k in range(repeats):
        for solver_mode in solver_modes:
            one = measure(label, bag, "node", 1, work_dir / f"run{k}", solver_mode)
            runs[solver_mode].append(one)
            print(
                f"{label} {solver_mode} run {k + 1}: {one.wall_s:.2f} s, {one.solves} solves "
                f"({one.solve_s:.2f} s), {load_average()}",
                file=sys.stderr,
                flush=True,
            )
    return [
        dataclasses.replace(
            rows[-1], wall_s=statistics.median(r.wall_s for r in rows), runs=len(rows)
        )
        for rows in runs.values()
    ]


def simulated_bag(scale: int, work_dir: Path) -> Path:
    """The bundled simulated bag's simulation at ``scale`` times its length."""
    path = work_dir / f"simulated_x{scale}"
    sim = simulate_manhattan(SIM_POSES * scale, seed=0, false_fraction=0.1, rate_hz=10.0)
    return bags.write_simulation_bag(sim, path)


def format_table(rows: list[Row]) -> str:
    """Markdown table of the rows."""
    lines = [
        "| bag | mode | messages | bag time s | wall s (median) | runs | messages/s | "
        "x real time | solves | solver s | messages/s without solver | poses |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        realtime = r.bag_sec / r.wall_s if r.wall_s > 0 else float("nan")
        lines.append(
            f"| {r.bag} | {r.mode} | {r.messages} | {r.bag_sec:.1f} | {r.wall_s:.3f} | {r.runs} | "
            f"{r.messages_per_s:.0f} | {realtime:.1f} | {r.solves} | {r.solve_s:.2f} | "
            f"{r.messages_per_s_without_solver:.0f} | {r.poses} |"
        )
    return "\n".join(lines)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="bench_replay", description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=3, help="runs per line (median)")
    p.add_argument("--bags-dir", type=Path, default=REPO_BAGS, help="bundled bags directory")
    p.add_argument(
        "--scales", default="1,10,100", help="simulated bag lengths for core mode (comma list)"
    )
    p.add_argument(
        "--node-scales", default="1,10", help="simulated bag lengths also run in node mode"
    )
    p.add_argument("--skip-bundled", action="store_true", help="only the simulated scaling")
    p.add_argument(
        "--bags", help="comma-separated bundled bag names to run (default: every bundled bag)"
    )
    p.add_argument(
        "--solver-modes",
        default="incremental",
        help="comma-separated solver_mode values for the bundled bags' node mode; with more "
        "than one, their runs alternate and long runs are repeated too",
    )
    return p


def _scales(text: str) -> list[int]:
    return [int(v) for v in text.split(",") if v.strip()]


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print the table."""
    parser = _parser()
    args = parser.parse_args(argv)
    solver_modes = [m.strip() for m in args.solver_modes.split(",") if m.strip()]
    bad = [m for m in solver_modes if m not in SOLVER_MODES] or ([] if solver_modes else ["''"])
    if bad:
        parser.error(f"--solver-modes: {', '.join(bad)}; choose from {', '.join(SOLVER_MODES)}")
    bundled = sorted(p for p in args.bags_dir.glob("*") if (p / "metadata.yaml").is_file())
    if args.bags:
        wanted = [b.strip() for b in args.bags.split(",") if b.strip()]
        unknown = sorted(set(wanted) - {p.name for p in bundled})
        if unknown:
            parser.error(f"--bags: no bundled bag {', '.join(unknown)} in {args.bags_dir}")
        bundled = [p for p in bundled if p.name in wanted]
    print(load_average(), file=sys.stderr)
    rows: list[Row] = []
    with tempfile.TemporaryDirectory(prefix="bench_replay_") as tmp:
        work = Path(tmp)
        if not args.skip_bundled:
            for bag in bundled:
                rows.append(measure(bag.name, bag, "read", args.repeats, work))
                print(format_table(rows[-1:]).splitlines()[-1], file=sys.stderr)
                if len(solver_modes) == 1:
                    node_rows = [
                        measure(bag.name, bag, "node", args.repeats, work, solver_modes[0])
                    ]
                else:
                    node_rows = compare_solver_modes(
                        bag.name, bag, solver_modes, args.repeats, work
                    )
                rows.extend(node_rows)
                for row in node_rows:
                    print(format_table([row]).splitlines()[-1], file=sys.stderr)
        node_scales = set(_scales(args.node_scales))
        for scale in _scales(args.scales):
            bag = simulated_bag(scale, work)
            modes = ["read", "core"] + (["node"] if scale in node_scales else [])
            for mode in modes:
                rows.append(measure(f"simulated x{scale}", bag, mode, args.repeats, work))
                print(format_table(rows[-1:]).splitlines()[-1], file=sys.stderr)
    print(format_table(rows))
    print(load_average(), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())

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
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from posegraph_ros.backend.config import Config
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


def _options(bag: Path, out: Path, mode: str) -> replay.ReplayOptions:
    config = Config()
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


def measure(label: str, bag: Path, mode: str, repeats: int, work_dir: Path) -> Row:
    """Median of ``repeats`` replays of ``bag`` in ``mode``."""
    walls: list[float] = []
    result = None
    count = 0
    for k in range(repeats):
        if walls and walls[0] > LONG_RUN_S:
            break  # a long replay is not repeated: its noise is small against its length
        out = work_dir / f"{label}-{mode}-{k}"
        options = _options(bag, out, mode)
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
        mode=mode,
        messages=count,
        bag_sec=(summary.end_ns - summary.start_ns) / 1e9,
        wall_s=statistics.median(walls),
        solves=len(result.solves) if result else 0,
        solve_s=sum(s.time_s for s in result.solves) if result else 0.0,
        poses=result.graph.num_poses if result else 0,
        runs=len(walls),
    )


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
    return p


def _scales(text: str) -> list[int]:
    return [int(v) for v in text.split(",") if v.strip()]


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print the table."""
    args = _parser().parse_args(argv)
    rows: list[Row] = []
    with tempfile.TemporaryDirectory(prefix="bench_replay_") as tmp:
        work = Path(tmp)
        if not args.skip_bundled:
            for bag in sorted(
                p for p in args.bags_dir.glob("*") if (p / "metadata.yaml").is_file()
            ):
                for mode in ("read", "node"):
                    rows.append(measure(bag.name, bag, mode, args.repeats, work))
                    print(format_table(rows[-1:]).splitlines()[-1], file=sys.stderr)
        node_scales = set(_scales(args.node_scales))
        for scale in _scales(args.scales):
            bag = simulated_bag(scale, work)
            modes = ["read", "core"] + (["node"] if scale in node_scales else [])
            for mode in modes:
                rows.append(measure(f"simulated x{scale}", bag, mode, args.repeats, work))
                print(format_table(rows[-1:]).splitlines()[-1], file=sys.stderr)
    print(format_table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Online benchmark: a graph streamed tick by tick through the back end, against iSAM2.

Each graph is turned into the messages a robot would send (one odometry pose
per graph pose, every one a keyframe, covariances from the graph's
information; loop closures by stamp) and fed ``--poses-per-tick`` poses at a
time into a :class:`~posegraph_ros.backend.Backend`, whose timer solve
(``optimize(skip_if_settled=True)``) runs after each batch, as the node's
timer would. GTSAM 4.3.0 ``ISAM2`` (default parameters; QR factorization where
its default Cholesky reports an indeterminate system) gets the same new poses
(at the back end's starting values) and factors in one ``update()`` per tick,
in the same process, interleaved. Printed per graph: total solve time of both
and the ratio; iSAM2's ``update()`` plus the ``calculateEstimate()`` after it
and that ratio (``update()`` defers most back-substitution to the estimate,
which a node publishing the corrected path needs every tick); median and max
per tick (all ticks and the last 10 % of the
stream), chi2 at sampled ticks against the batch optimum of that tick's
graph, final chi2 and peak RSS (each graph in its own process).

Run: ``posegraph-bench-online`` or ``python -m posegraph_ros.bench_online``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from posegraph_ros.backend import Backend
from posegraph_ros.backend import covariance as cv
from posegraph_ros.backend.config import Config
from posegraph_ros.bench.solver import find_graphs_dir, load_average
from posegraph_ros.core import g2o, se2
from posegraph_ros.core.graph import FactorKind, PoseGraph
from posegraph_ros.core.solver import Solver, SolverOptions, chi2

try:  # optional: the opponent
    import gtsam
except ImportError:  # pragma: no cover - depends on the environment
    gtsam = None

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

DATASETS = ("m3500", "intel", "mit", "csail")
SIMULATED = {"sim10k": 10_000, "sim100k": 100_000}
GTSAM_PRIOR_INFORMATION = 1e6
WARM_TICK_POSES = 10_000  # the largest tick of --first-tick-poses' warm-up
RATE_HZ = 10.0  # keyframe stamps 0.1 s apart
START_NS = 1_700_000_000_000_000_000


@dataclass
class Stream:
    """A graph as messages: odometry per pose, closures by the newer pose."""

    name: str
    stamps_ns: IntArray
    odom_xyt: FloatArray  # (N, 3) integrated odometry
    step_cov: FloatArray  # (N, 3, 3) covariance of the step into pose k (k >= 1)
    loop_i: IntArray
    loop_j: IntArray
    loop_z: FloatArray
    loop_cov: FloatArray


def stream_from_graph(name: str, graph: PoseGraph) -> Stream:
    """Messages of a graph whose odometry factors link every pose to the next.

    Raises:
        ValueError: some pose has no odometry factor from its predecessor.
    """
    n = graph.num_poses
    odom = (graph.factor_kind == FactorKind.ODOMETRY) & (graph.factor_j == graph.factor_i + 1)
    steps = np.full(n, -1, dtype=np.int64)
    steps[graph.factor_j[odom]] = np.flatnonzero(odom)
    if (steps[1:] < 0).any():
        raise ValueError(
            f"{name}: pose {int(np.flatnonzero(steps[1:] < 0)[0]) + 1} has no odometry"
        )
    z = graph.factor_z_xyt
    info = graph.factor_info
    odom_xyt = np.zeros((n, 3))
    step_cov = np.zeros((n, 3, 3))
    for k in range(1, n):
        f = steps[k]
        odom_xyt[k] = se2.compose(odom_xyt[k - 1][None], z[f][None])[0]
        step_cov[k] = cv.covariance_from_information(info[f], z[f, 2])
    loops = np.flatnonzero(~odom & (graph.factor_kind != FactorKind.PRIOR))
    older = np.minimum(graph.factor_i[loops], graph.factor_j[loops])
    newer = np.maximum(graph.factor_i[loops], graph.factor_j[loops])
    flip = graph.factor_i[loops] > graph.factor_j[loops]
    lz = z[loops].copy()
    lz[flip] = se2.inverse(lz[flip])
    linfo = info[loops]
    lcov = np.stack(
        [cv.covariance_from_information(linfo[k], lz[k, 2]) for k in range(loops.shape[0])]
    ).reshape(-1, 3, 3)
    order = np.argsort(newer, kind="stable")
    return Stream(
        name=name,
        stamps_ns=START_NS + np.arange(n, dtype=np.int64) * round(1e9 / RATE_HZ),
        odom_xyt=odom_xyt,
        step_cov=step_cov,
        loop_i=older[order],
        loop_j=newer[order],
        loop_z=lz[order],
        loop_cov=lcov[order],
    )


def load_stream(name: str) -> Stream:
    """A shared dataset by name or a simulated Manhattan stream (``sim10k``, ``sim100k``)."""
    if name in SIMULATED:
        from posegraph_ros.offline.simulate import simulate_manhattan

        return stream_from_graph(name, simulate_manhattan(SIMULATED[name], seed=0).to_graph())
    return stream_from_graph(name, g2o.read_graph(find_graphs_dir() / f"{name}.g2o").graph)


def feed(backend: Backend, stream: Stream, lo: int, hi: int) -> None:
    """Poses ``[lo, hi)`` and the closures ending there into the back end."""
    for k in range(lo, hi):
        cov = stream.step_cov[k] if k else None
        backend.add_odometry(int(stream.stamps_ns[k]), stream.odom_xyt[k], cov)
    first, last = np.searchsorted(stream.loop_j, [lo, hi])
    for c in range(int(first), int(last)):
        backend.add_loop_closure(
            int(stream.stamps_ns[stream.loop_i[c]]),
            int(stream.stamps_ns[stream.loop_j[c]]),
            stream.loop_z[c],
            stream.loop_cov[c],
        )


class Isam2Feed:
    """GTSAM ISAM2 fed the back end's new poses and factors, one update per tick."""

    def __init__(self, factorization: str) -> None:
        params = gtsam.ISAM2Params()
        if factorization == "QR":
            params.setFactorization("QR")
        self.factorization = factorization
        self.isam = gtsam.ISAM2(params)
        self.n_poses = 0
        self.n_factors = 0

    def update(self, graph: PoseGraph) -> tuple[float, float]:
        """Add what is new in ``graph``, run one update, then compute the estimate.

        Returns the wall times (s) of ``update()`` and of ``calculateEstimate()``
        after it. ``update()`` alone defers most back-substitution: it runs the
        wildfire pass only when it checks relinearization (every
        ``relinearizeSkip`` = 10 updates) or when the estimate is asked for, so
        a tick that must publish the corrected trajectory (ours returns every
        pose) costs both.
        """
        factors = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        for k in range(self.n_poses, graph.num_poses):
            values.insert(k, gtsam.Pose2(*graph.poses_xyt[k]))
        if self.n_poses == 0 and graph.num_poses:
            noise = gtsam.noiseModel.Gaussian.Information(np.eye(3) * GTSAM_PRIOR_INFORMATION)
            factors.add(gtsam.PriorFactorPose2(0, gtsam.Pose2(*graph.poses_xyt[0]), noise))
        for f in range(self.n_factors, graph.num_factors):
            i, j = int(graph.factor_i[f]), int(graph.factor_j[f])
            noise = gtsam.noiseModel.Gaussian.Information(graph.factor_info[f])
            factors.add(gtsam.BetweenFactorPose2(i, j, gtsam.Pose2(*graph.factor_z_xyt[f]), noise))
        self.n_poses, self.n_factors = graph.num_poses, graph.num_factors
        start = time.perf_counter()
        self.isam.update(factors, values)
        updated = time.perf_counter()
        self.isam.calculateEstimate()
        return updated - start, time.perf_counter() - updated

    def estimate(self, n: int) -> FloatArray:
        """``(n, 3)`` current iSAM2 estimate."""
        est = self.isam.calculateEstimate()
        return np.array([[p.x(), p.y(), p.theta()] for p in (est.atPose2(k) for k in range(n))])


def _maxrss_mb() -> float:
    """This process's peak RSS (MiB; since the last reset on Linux)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _reset_peak_rss() -> None:
    """Reset the kernel's peak-RSS mark of this process (Linux ``clear_refs`` 5; else nothing)."""
    try:
        with open("/proc/self/clear_refs", "w", encoding="ascii") as f:
            f.write("5")
    except OSError:
        pass


def _peak_rss_mb() -> float | None:
    """Peak RSS since the last reset (``VmHWM``, MiB), or None where /proc has none."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


def _stats_ms(values: list[float]) -> dict[str, float]:
    if not values:
        return {"median_ms": float("nan"), "max_ms": float("nan")}
    return {"median_ms": 1e3 * statistics.median(values), "max_ms": 1e3 * max(values)}


def run_graph(
    name: str,
    per_tick: int,
    samples: int,
    factorization: str | None,
    mode: str = "incremental",
    time_limit_s: float | None = None,
    use_isam: bool = True,
    first_tick_poses: int = 0,
) -> dict[str, Any]:
    """Stream one graph through the back end (and iSAM2); the summary as a dict.

    ``time_limit_s`` (wall seconds from the start of streaming) ends the stream
    at the first tick past it (one tick at least): the record then covers the ticks streamed
    (``streamed_poses`` of ``poses``, ``stopped_by_time_limit``), the final
    solves run on the graph streamed so far. ``use_isam=False`` leaves GTSAM
    out (peak RSS of ours alone). ``first_tick_poses`` > 0: the first that
    many poses come in ticks of at most ``WARM_TICK_POSES`` (the state of a
    long run reached without streaming it all), the later ones ``per_tick``.
    """
    wall_start = time.perf_counter()
    stream = load_stream(name)
    n = stream.stamps_ns.shape[0]
    config = Config.from_dict(
        {
            "min_translation_m": 0.0,
            "min_rotation_rad": 0.0,
            "optimize_on_loop_closure": False,
            "covariance_mode": "message",
            "solver_mode": mode,
        }
    )
    backend = Backend(config)
    backend._get_solver()  # untimed start-up (imports, compiled kernels), as gtsam's import
    isam = Isam2Feed(factorization or "CHOLESKY") if gtsam is not None and use_isam else None
    reference = Solver(SolverOptions(rel_chi2_tol=1e-10, max_iterations=100))
    first = min(max(first_tick_poses, 0), n)
    # The first poses in ticks of at most WARM_TICK_POSES: one tick of 95,000 poses would
    # start from odometry far from the optimum (measured: a batch finish at chi2 3.2e6
    # where the streamed graph's optimum is 1.05e5), each smaller one starts near it.
    warm = list(range(0, first, WARM_TICK_POSES)) if first else []
    ticks = [*warm, *range(first, n, per_tick)]
    # samples <= 0: no reference solves (the peak RSS is then the back end's alone).
    sample_at = (
        set(np.linspace(0, len(ticks) - 1, max(samples, 2)).round().astype(int).tolist())
        if samples > 0
        else set()
    )
    warm_peak = 0.0  # the peak RSS before the reset after the warm-up (MiB)
    ours_t: list[float] = []
    theirs_t: list[float] = []
    estimate_t: list[float] = []  # iSAM2's calculateEstimate() after each update
    gaps_ours: list[float] = []
    gaps_isam: list[float] = []
    stream_start = time.perf_counter()
    streamed = 0
    for t_index, lo in enumerate(ticks):
        over = time_limit_s is not None and time.perf_counter() - stream_start > time_limit_s
        if t_index and over:
            break  # at least one tick, so the record has something to report
        hi = ticks[t_index + 1] if t_index + 1 < len(ticks) else n
        streamed = hi
        if warm and t_index == len(warm):
            # The per_tick ticks' own peak, apart from the warm-up's (the reset also lowers
            # ru_maxrss: the warm-up's peak is kept here for the whole run's).
            warm_peak = _maxrss_mb()
            _reset_peak_rss()
        feed(backend, stream, lo, hi)
        start = time.perf_counter()
        backend.optimize(skip_if_settled=True)
        ours_t.append(time.perf_counter() - start)
        if isam is not None or t_index in sample_at:
            graph = backend.graph_snapshot()  # untimed
        if isam is not None:
            update_s, estimate_s = isam.update(graph)
            theirs_t.append(update_s)
            estimate_t.append(estimate_s)
        if t_index in sample_at and graph.num_factors:
            optimum = reference.solve(graph, graph.poses_xyt.copy()).final_chi2
            ours_chi2 = chi2(graph)
            floor = max(optimum, 1e-3)  # the first ticks' chi2 is near 0
            gaps_ours.append((ours_chi2 - optimum) / floor)
            if isam is not None:
                isam_chi2 = chi2(graph, isam.estimate(graph.num_poses))
                gaps_isam.append((isam_chi2 - optimum) / floor)
    ticks_peak = _peak_rss_mb() if warm and len(ours_t) > len(warm) else None
    final = backend.graph_snapshot()
    backend.optimize()  # the exact final solve
    exact = backend.graph_snapshot()
    tail = max(1, len(ours_t) // 10)
    solver = backend._get_solver()
    out: dict[str, Any] = {
        "graph": name if mode == "incremental" else f"{name} ({mode})",
        "poses": n,
        "streamed_poses": streamed,
        "stopped_by_time_limit": streamed < n,
        "factors": final.num_factors,
        "ticks": len(ours_t),
        "first_tick_poses": first,
        "ours_total_s": sum(ours_t),
        "ours_ticks": _stats_ms(ours_t),
        "ours_last10": _stats_ms(ours_t[-tail:]),
        "ours_final_chi2": chi2(final),
        "exact_final_chi2": chi2(exact),
        "ours_worst_gap": max(gaps_ours) if gaps_ours else float("nan"),
        "ours_gaps": gaps_ours,
        # A batch solver keeps no incremental state: its counts print as "–".
        "rebuilds": solver.rebuilds if solver.supports_exact else None,
        "fallbacks": solver.fallbacks if solver.supports_exact else None,
        "peak_rss_mb": max(_maxrss_mb(), warm_peak, ticks_peak or 0.0),
        # With a warm-up: the peak of the per_tick ticks alone (the final solve apart), Linux.
        "ticks_peak_rss_mb": ticks_peak,
        "wall_s": time.perf_counter() - wall_start,
    }
    if isam is not None:
        out.update(
            {
                "isam_factorization": isam.factorization,
                "isam_total_s": sum(theirs_t),
                "isam_ticks": _stats_ms(theirs_t),
                "isam_last10": _stats_ms(theirs_t[-tail:]),
                "isam_final_chi2": chi2(final, isam.estimate(final.num_poses)),
                "isam_worst_gap": max(gaps_isam) if gaps_isam else float("nan"),
                "ratio": sum(ours_t) / max(sum(theirs_t), 1e-12),
                "isam_estimate_total_s": sum(estimate_t),
                "ratio_with_estimate": sum(ours_t) / max(sum(theirs_t) + sum(estimate_t), 1e-12),
            }
        )
    return out


@dataclass(frozen=True)
class RunOptions:
    """How each graph is streamed (the command-line options a child gets)."""

    per_tick: int = 10
    samples: int = 20
    mode: str = "incremental"
    time_limit_s: float | None = None  # wall seconds of streaming; None: the whole graph
    use_isam: bool = True
    first_tick_poses: int = 0  # > 0: the first tick carries this many poses

    def child_args(self) -> list[str]:
        """These options as ``bench_online`` arguments."""
        args = ["--poses-per-tick", str(self.per_tick), "--samples", str(self.samples)]
        args += ["--solver-mode", self.mode, "--first-tick-poses", str(self.first_tick_poses)]
        if self.time_limit_s is not None:
            args += ["--time-limit", repr(self.time_limit_s)]
        return args if self.use_isam else [*args, "--no-isam"]


def _child(name: str, opts: RunOptions) -> dict[str, Any]:
    """One graph; with GTSAM's Cholesky first, QR when that reports an indeterminate system."""
    run = (opts.per_tick, opts.samples)
    extra = {
        "mode": opts.mode,
        "time_limit_s": opts.time_limit_s,
        "use_isam": opts.use_isam,
        "first_tick_poses": opts.first_tick_poses,
    }
    try:
        return run_graph(name, *run, None, **extra)
    except RuntimeError as err:
        text = str(err)
        if gtsam is None or ("ndeterminant" not in text and "ndeterminate" not in text):
            raise
        record = run_graph(name, *run, "QR", **extra)
        record["isam_cholesky_error"] = str(err).splitlines()[0][:120]
        return record


def _run_in_child(name: str, opts: RunOptions) -> dict[str, Any]:
    """:func:`_child` in a fresh interpreter, so that its peak RSS is its own."""
    proc = subprocess.run(
        [sys.executable, "-m", "posegraph_ros.bench.online", "--child", name, *opts.child_args()],
        capture_output=True,
        text=True,
        check=False,
        env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)},
    )
    if proc.returncode != 0:
        return {"graph": name, "error": proc.stderr.strip()[-800:]}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _ticks_cell(all_ticks: dict[str, float], last: dict[str, float]) -> str:
    return (
        f"{all_ticks['median_ms']:.1f} / {all_ticks['max_ms']:.0f} ms "
        f"({last['median_ms']:.1f} / {last['max_ms']:.0f})"
    )


def format_row(r: dict[str, Any]) -> str:
    """One table row (``–`` in the iSAM2 cells when GTSAM did not run)."""
    if "error" in r:
        return f"| {r['graph']} | failed: {r['error'][-200:]} |" + " |" * 10
    isam = "isam_total_s" in r
    note = f" ({r['isam_factorization']})" if isam and r["isam_factorization"] != "CHOLESKY" else ""
    cells = [
        r["graph"],
        (
            f"{r['poses']} / {r['factors']}"
            if not r.get("stopped_by_time_limit")
            else f"{r['streamed_poses']} of {r['poses']} (time limit) / {r['factors']}"
        )
        + (
            f" (first {r['first_tick_poses']} in ticks of ≤ {WARM_TICK_POSES})"
            if r.get("first_tick_poses")
            else ""
        ),
        f"{r['ours_total_s']:.2f} s",
        f"{r['isam_total_s']:.2f} s{note}" if isam else "–",
        f"{r['ratio']:.2f}×" if isam else "–",
        (
            f"{r['isam_total_s'] + r['isam_estimate_total_s']:.2f} s "
            f"({r['ratio_with_estimate']:.2f}×)"
            if isam and "isam_estimate_total_s" in r
            else "–"
        ),
        _ticks_cell(r["ours_ticks"], r["ours_last10"]),
        _ticks_cell(r["isam_ticks"], r["isam_last10"]) if isam else "–",
        f"{100 * r['ours_worst_gap']:.3f} % / "
        + (f"{100 * r['isam_worst_gap']:.3f} %" if isam else "–"),
        f"{r['ours_final_chi2']:.3f} ({r['exact_final_chi2']:.3f}) / "
        + (f"{r['isam_final_chi2']:.3f}" if isam else "–"),
        "–" if r["rebuilds"] is None else f"{r['rebuilds']} / {r['fallbacks']}",
        # The *_mb fields are MiB (ru_maxrss / 1024, VmHWM in kB / 1024).
        f"{r['peak_rss_mb']:.0f} MiB"
        + (
            f" ({r['ticks_peak_rss_mb']:.0f} MiB after the warm-up)"
            if r.get("ticks_peak_rss_mb")
            else ""
        ),
    ]
    return "| " + " | ".join(cells) + " |"


def format_rows(records: list[dict[str, Any]]) -> str:
    """The table of doc/incremental.md: one row per graph."""
    head = (
        "| graph | poses / factors | ours total | iSAM2 total | ratio | iSAM2 update + "
        "estimate (ratio) | ours median / max "
        "tick (last 10 %) | iSAM2 median / max tick (last 10 %) | worst sampled chi2 gap "
        "ours / iSAM2 | final chi2 ours (exact) / iSAM2 | rebuilds / fallbacks | peak RSS |"
    )
    return "\n".join([head, "|" + "---|" * 12, *(format_row(r) for r in records)])


def build_parser() -> argparse.ArgumentParser:
    """Command-line options."""
    parser = argparse.ArgumentParser(
        prog="posegraph-bench-online",
        description="Stream graphs tick by tick through the back end and GTSAM's iSAM2.",
    )
    parser.add_argument(
        "--graphs",
        default=",".join([*DATASETS, *SIMULATED]),
        help="comma-separated: m3500, intel, mit, csail, sim10k, sim100k (default: all)",
    )
    parser.add_argument("--poses-per-tick", type=int, default=10, help="poses per timer tick")
    parser.add_argument(
        "--samples",
        type=int,
        default=20,
        help="ticks whose chi2 is compared with the optimum (at least 2; 0: none)",
    )
    parser.add_argument(
        "--solver-mode",
        choices=("incremental", "batch"),
        default="incremental",
        help="the back end's solver_mode (batch: today's whole-graph solve per tick)",
    )
    parser.add_argument(
        "--time-limit",
        type=float,
        help="wall seconds of streaming per graph; the record covers the ticks streamed by then",
    )
    parser.add_argument(
        "--no-isam", action="store_true", help="leave GTSAM out (ours alone: its peak RSS)"
    )
    parser.add_argument(
        "--first-tick-poses",
        type=int,
        default=0,
        help="the first this many poses come in ticks of at most 10,000 (the state of a "
        "long stream without streaming it all); 0: every tick --poses-per-tick",
    )
    parser.add_argument("--json", type=Path, help="also write the records here")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the graphs, each in its own process; print the records and the table."""
    args = build_parser().parse_args(argv)
    if args.poses_per_tick < 1:
        print("--poses-per-tick must be >= 1", file=sys.stderr)
        return 2
    opts = RunOptions(
        args.poses_per_tick,
        args.samples,
        args.solver_mode,
        args.time_limit,
        not args.no_isam,
        args.first_tick_poses,
    )
    if args.child:
        print(json.dumps(_child(args.child, opts)))
        return 0
    names = [g.strip() for g in args.graphs.split(",") if g.strip()]
    unknown = [g for g in names if g not in DATASETS and g not in SIMULATED]
    if unknown:
        print(f"unknown graphs {unknown}; choose from {[*DATASETS, *SIMULATED]}", file=sys.stderr)
        return 2
    print(f"load before: {load_average()}")
    if gtsam is None and opts.use_isam:
        print("gtsam is not installed: iSAM2 columns skipped (pip install gtsam==4.3.0)")
    records = []
    for name in names:
        record = _run_in_child(name, opts)
        records.append(record)
        print(json.dumps({k: v for k, v in record.items() if k != "ours_gaps"}), flush=True)
    print(format_rows(records))
    print(f"load after: {load_average()}")
    if args.json:
        args.json.write_text(json.dumps(records, indent=1))
    return 0 if all("error" not in r for r in records) else 1


if __name__ == "__main__":
    sys.exit(main())

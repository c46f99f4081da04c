"""``posegraph-bench``: our solver against GTSAM 4.3.0 on the bundled datasets.

For every dataset and two starting points (the file's values and our default
initialization) it runs our solver and GTSAM's Levenberg-Marquardt from the
same initial values, with pose 0 held (ours: fixed; GTSAM: a prior of
information 1e6 I), interleaved, and prints medians side by side: solve
times (ours include building the pattern and the symbolic factorization),
their ratio, iterations and final chi2 of both, and our cost per iteration
against the floor. Definitions:

* floor: one numeric factorization plus one linearization (residuals,
  Jacobians, block products). "isolated": medians timed alone at the
  solution; "in-run": the mean of each inside the same solve (same load):
  factorization time per factorization plus, for the linearization, the
  mean evaluation (residuals, cost), the mean gradient product and the mean
  block product (rejected candidates are evaluated but get no products, so
  dividing all linearization time by the evaluation count would understate
  a full linearization).
* per iteration: (solve time - setup) / iterations (GTSAM: its solve time /
  its iterations, setup included); "setup" is the pattern, scatter map and
  symbolic analysis only, so the per-solve one-offs (input checks, the
  measurement columns, the initial evaluation) stay in it; per factorization: the
  same divided by the number of numeric factorizations instead (the
  conservative figure: chord steps reuse a factorization).
* ratio: ratio of the two medians; "paired": the median over repeats of
  ours / GTSAM of the two runs made back to back (robust to load changes
  that last longer than one pair).

Allocator: both solvers run in one process, and whatever one frees is
handed back to the C heap lazily: glibc consolidates the freed chunks at the
next large allocation, so without care each solver pays for the other's
garbage (measured: the first array allocated after a GTSAM MIT solve took
0.30 ms instead of 3 us). Before every timed run of either solver the heap
is settled with ``malloc_trim(0)``, untimed (glibc only; a no-op elsewhere).

The load average is printed at the start and the end: on a shared machine
the numbers are only comparable between runs made under similar load.

A second table gives the cost and outcome of every initialization; a third
the simulated large-scale run (time and peak RSS, measured in a fresh
subprocess). GTSAM columns are left out when gtsam is not importable
(``pip install .[bench]``).
"""

from __future__ import annotations

import argparse
import ctypes
import importlib.metadata
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from posegraph_ros.core import g2o, linear
from posegraph_ros.core.factors import linearize, measurements_of
from posegraph_ros.core.graph import PoseGraph
from posegraph_ros.core.initialization import DEFAULT_INIT, INIT_METHODS, initialize
from posegraph_ros.core.solver import Solver, SolveResult, SolverOptions, anchor_mask, chi2
from posegraph_ros.core.sparsity import assemble

try:  # optional extra: pip install .[bench]
    import gtsam
except ImportError:  # pragma: no cover - depends on the environment
    gtsam = None

PACKAGE = "posegraph_ros"
DATASETS = ("intel", "mit", "m3500", "csail")
# Best-known minima, g2o residual, pose 0 fixed (shared datasets README).
REFERENCE_CHI2 = {"mit": 41.1633, "csail": 40.5551, "intel": 45.0047, "m3500": 137.913}
# GTSAM holds pose 0 with a prior this strong (the baseline setting of doc/benchmarks.md).
GTSAM_PRIOR_INFORMATION = 1e6


# ------------------------------------------------------------------ finding data
def find_graphs_dir() -> Path:
    """Directory of the installed ``.g2o`` datasets.

    Order: the ament index (when ``ament_index_python`` is importable and
    ``AMENT_PREFIX_PATH`` is set), ``<sys.prefix>/share/posegraph_ros/graphs``,
    then ``test/data/graphs`` next to the sources.
    """
    candidates: list[Path] = []
    if os.environ.get("AMENT_PREFIX_PATH"):
        try:
            from ament_index_python.packages import get_package_share_directory

            candidates.append(Path(get_package_share_directory(PACKAGE)) / "graphs")
        except Exception:  # any failure just means "not there"
            pass
    candidates.append(Path(sys.prefix) / "share" / PACKAGE / "graphs")
    candidates.append(Path(__file__).resolve().parents[2] / "test" / "data" / "graphs")
    for candidate in candidates:
        if candidate.is_dir() and any(candidate.glob("*.g2o")):
            return candidate
    raise FileNotFoundError(f"no graphs found in any of {[str(c) for c in candidates]}")


def load_dataset(path: Path) -> PoseGraph:
    """Read a graph and hold pose 0 when the file has no FIX or prior."""
    graph = g2o.read_graph(path).graph
    _, pose0_held = anchor_mask(graph)
    if pose0_held:
        graph.set_fixed([0])
    return graph


# ------------------------------------------------------------------ timing helpers
def _load_malloc_trim() -> Callable[[], object] | None:
    """Return ``malloc_trim(0)`` of glibc as a callable, or None without glibc."""
    try:
        libc = ctypes.CDLL("libc.so.6")
        trim = libc.malloc_trim
    except (OSError, AttributeError):
        return None
    trim.argtypes = [ctypes.c_size_t]
    return lambda: trim(0)


_MALLOC_TRIM = _load_malloc_trim()


def settle_heap() -> None:
    """Consolidate the C heap so the next timed run does not pay for earlier frees."""
    if _MALLOC_TRIM is not None:
        _MALLOC_TRIM()


def _median_time(func: Callable[[], object], repeat: int) -> tuple[float, object]:
    """Median wall time of ``func`` over ``repeat`` calls and the last return value."""
    times, value = [], None
    for _ in range(repeat):
        start = time.perf_counter()
        value = func()
        times.append(time.perf_counter() - start)
    return statistics.median(times), value


def gtsam_version() -> str:
    """Installed GTSAM version (the module has no ``__version__``), ``?`` if unknown."""
    try:
        return importlib.metadata.version("gtsam")
    except importlib.metadata.PackageNotFoundError:
        return str(getattr(gtsam, "__version__", "?"))


def load_average() -> str:
    """1, 5 and 15 minute load averages and the core count, for the report."""
    try:
        one, five, fifteen = os.getloadavg()
    except OSError:  # not available on this platform
        return "load average unavailable"
    return f"load average {one:.2f} {five:.2f} {fifteen:.2f} on {os.cpu_count()} cores"


def blas_threads_note() -> str:
    """How BLAS threads are set for this run (see :mod:`posegraph_ros.core.linear`)."""
    chosen = {
        k: os.environ[k] for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS") if k in os.environ
    }
    if chosen:
        return "BLAS threads from the environment: " + ", ".join(
            f"{k}={v}" for k, v in chosen.items()
        )
    return "BLAS threads: 1 (set by posegraph_ros.core.linear; override with OPENBLAS_NUM_THREADS)"


@dataclass
class OursRun:
    """Median solve of our solver from one start."""

    time_s: float
    iterations: int
    factorizations: int
    final_chi2: float
    per_iteration_s: float
    per_factorization_s: float
    floor_s: float
    factorize_s: float
    linearize_s: float
    floor_in_run_s: float
    split: dict = field(default_factory=dict)


def summarize_ours(graph: PoseGraph, results: list[SolveResult], repeat: int) -> OursRun:
    """Median of our runs, plus the floor timed in isolation at the solution."""
    median = sorted(results, key=lambda r: r.timers.total_s)[len(results) // 2]
    timers = median.timers
    loop_s = timers.total_s - timers.setup_s
    per_iteration = loop_s / max(median.iterations, 1)
    factorize_s, linearize_s = measure_floor(graph, median.poses_xyt, repeat)
    # The same two costs as measured inside the median run (same machine load).
    floor_in_run = (
        timers.factorize_s / max(median.factorizations, 1) + median.full_linearization_s()
    )
    split = {
        "time_setup_s": timers.setup_s,
        "time_linearize_s": timers.linearize_s,
        "time_assemble_s": timers.assemble_s,
        "time_factorize_s": timers.factorize_s,
        "time_solve_s": timers.solve_s,
    }
    return OursRun(
        time_s=timers.total_s,
        iterations=median.iterations,
        factorizations=median.factorizations,
        final_chi2=median.final_chi2,
        per_iteration_s=per_iteration,
        per_factorization_s=loop_s / max(median.factorizations, 1),
        floor_s=factorize_s + linearize_s,
        factorize_s=factorize_s,
        linearize_s=linearize_s,
        floor_in_run_s=floor_in_run,
        split=split,
    )


def measure_floor(graph: PoseGraph, poses: np.ndarray, repeat: int) -> tuple[float, float]:
    """Median time of one numeric factorization and one linearization, in isolation."""
    probe = Solver(SolverOptions(max_iterations=0))
    probe.solve(graph, poses)
    st = probe._structure
    assert st is not None and st.backend is not None
    poses_ext = np.vstack([poses, np.zeros((1, 3))])
    # The per-solve measurement columns are a one-off cost of a solve, not of
    # an iteration: the floor's linearization starts from them.
    meas = measurements_of(graph)
    lin = linearize(st, graph, poses_ext, probe.options, meas)
    data, _ = assemble(st, lin)
    st.backend.set_values(data)
    factorize_s, _ = _median_time(st.backend.factorize, max(repeat, 5))
    linearize_s, _ = _median_time(
        lambda: linearize(st, graph, poses_ext, probe.options, meas),
        max(repeat, 5),
    )
    return factorize_s, linearize_s


@dataclass
class GtsamRun:
    """Median GTSAM LM solve from one start."""

    time_s: float
    iterations: int
    chi2_gtsam: float  # 2 * error, GTSAM's own residual (prior term included)
    paired_ratio: float  # median over repeats of ours / GTSAM, run back to back
    chi2_g2o: float  # our objective at GTSAM's result


def _gtsam_problem(graph: PoseGraph, initial: np.ndarray):
    """GTSAM factor graph and values for the same problem (pose 0 by a prior)."""
    factors = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for k, pose in enumerate(initial.tolist()):
        values.insert(k, gtsam.Pose2(*pose))
    for i, j, z, info in zip(
        graph.factor_i.tolist(),
        graph.factor_j.tolist(),
        graph.factor_z_xyt.tolist(),
        graph.factor_info,
        strict=True,
    ):
        noise = gtsam.noiseModel.Gaussian.Information(info)
        factors.add(gtsam.BetweenFactorPose2(i, j, gtsam.Pose2(*z), noise))
    for k in np.flatnonzero(graph.fixed).tolist():
        noise = gtsam.noiseModel.Gaussian.Information(np.eye(3) * GTSAM_PRIOR_INFORMATION)
        factors.add(gtsam.PriorFactorPose2(k, gtsam.Pose2(*initial[k]), noise))
    return factors, values


class GtsamSolve:
    """A prepared GTSAM problem; calling it runs one LM solve."""

    def __init__(self, graph: PoseGraph, initial: np.ndarray) -> None:
        self.graph = graph
        self.factors, self.values = _gtsam_problem(graph, initial)
        self.optimizer = None
        self.result = None

    def __call__(self) -> None:
        """One LM solve from the initial values (optimizer construction included)."""
        self.optimizer = gtsam.LevenbergMarquardtOptimizer(
            self.factors, self.values, gtsam.LevenbergMarquardtParams()
        )
        self.result = self.optimizer.optimize()

    def summary(self, times: list[float], ours_times: list[float]) -> GtsamRun:
        """Median time, paired ratio and the outcome of the last run."""
        assert self.result is not None and self.optimizer is not None
        result = self.result
        poses = np.array(
            [
                [p.x(), p.y(), p.theta()]
                for p in (result.atPose2(k) for k in range(self.graph.num_poses))
            ]
        )
        return GtsamRun(
            time_s=statistics.median(times),
            iterations=int(self.optimizer.iterations()),
            chi2_gtsam=2.0 * self.factors.error(result),
            chi2_g2o=chi2(self.graph, poses),
            paired_ratio=statistics.median(o / t for o, t in zip(ours_times, times, strict=True)),
        )


def run_side_by_side(
    graph: PoseGraph, initial: np.ndarray, repeat: int
) -> tuple[OursRun, GtsamRun | None]:
    """Ours (fresh solver each run, setup included) and GTSAM LM, interleaved.

    One untimed warm-up each, then ``repeat`` alternating timed runs (each after
    :func:`settle_heap`), so both
    see the same machine load (the machine is shared and noisy).
    """
    theirs = GtsamSolve(graph, initial) if gtsam is not None else None
    Solver().solve(graph, initial)
    if theirs is not None:
        theirs()
    ours_results, gtsam_times = [], []
    for _ in range(repeat):
        settle_heap()
        ours_results.append(Solver().solve(graph, initial))
        if theirs is not None:
            settle_heap()
            start = time.perf_counter()
            theirs()
            gtsam_times.append(time.perf_counter() - start)
    ours = summarize_ours(graph, ours_results, repeat)
    if theirs is None:
        return ours, None
    return ours, theirs.summary(gtsam_times, [r.timers.total_s for r in ours_results])


# ------------------------------------------------------------------ tables
def _format_table(headers: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(h), *(len(r[k]) for r in rows)) for k, h in enumerate(headers)]
    lines = ["| " + " | ".join(h.ljust(w) for h, w in zip(headers, widths, strict=True)) + " |"]
    lines.append("|" + "|".join("-" * (w + 2) for w in widths) + "|")
    for row in rows:
        lines.append("| " + " | ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)) + " |")
    return "\n".join(lines)


def bench_datasets(graphs_dir: Path, names: list[str], repeat: int) -> tuple[str, list[dict]]:
    """Ours vs GTSAM from the file's values and from the default initialization."""
    rows, records = [], []
    for name in names:
        graph = load_dataset(graphs_dir / f"{name}.g2o")
        init_s, default_start = _median_time(lambda g=graph: initialize(g, DEFAULT_INIT), repeat)
        for start_name, start in (("file", graph.poses_xyt.copy()), (DEFAULT_INIT, default_start)):
            ours, theirs = run_side_by_side(graph, start, repeat)
            record = {
                "dataset": name,
                "start": start_name,
                "init_time_s": init_s if start_name == DEFAULT_INIT else 0.0,
                "ours": ours.__dict__,
                "gtsam": None if theirs is None else theirs.__dict__,
            }
            records.append(record)
            ratio = "-"
            if theirs is not None:
                ratio = f"{ours.time_s / theirs.time_s:.2f} ({theirs.paired_ratio:.2f})"
            rows.append(
                [
                    name,
                    start_name,
                    f"{ours.time_s * 1e3:.1f}",
                    "-" if theirs is None else f"{theirs.time_s * 1e3:.1f}",
                    ratio,
                    f"{ours.iterations} ({ours.factorizations}) / "
                    + ("-" if theirs is None else f"{theirs.iterations}"),
                    f"{ours.final_chi2:.4f}",
                    "-" if theirs is None else f"{theirs.chi2_gtsam:.4f} ({theirs.chi2_g2o:.4f})",
                    f"{ours.per_iteration_s * 1e3:.2f} / "
                    + (
                        "-"
                        if theirs is None
                        else f"{theirs.time_s / max(theirs.iterations, 1) * 1e3:.2f}"
                    ),
                    f"{ours.floor_s * 1e3:.2f} ({ours.factorize_s * 1e3:.2f}+"
                    f"{ours.linearize_s * 1e3:.2f})",
                    f"{ours.per_iteration_s / ours.floor_in_run_s:.2f} / "
                    f"{ours.per_factorization_s / ours.floor_in_run_s:.2f}",
                ]
            )
    headers = [
        "dataset",
        "start",
        "ours ms",
        "GTSAM ms",
        "ratio (paired)",
        "iters ours (factorizations) / GTSAM",
        "chi2 ours",
        "chi2 GTSAM (g2o residual)",
        "ms/iter ours / GTSAM",
        "floor ms (fact+lin, isolated)",
        "per iter / per fact. vs in-run floor",
    ]
    return _format_table(headers, rows), records


def bench_inits(
    graphs_dir: Path, names: list[str], methods: list[str], repeat: int
) -> tuple[str, list[dict]]:
    """Cost of each initialization and where the solver ends from it."""
    rows, records = [], []
    for name in names:
        graph = load_dataset(graphs_dir / f"{name}.g2o")
        for method in methods:
            # The incremental init re-solves at every loop closure: one run only.
            runs = 1 if method == "incremental" else repeat
            init_s, start = _median_time(lambda g=graph, m=method: initialize(g, m), runs)
            result = Solver().solve(graph, start)
            reached = abs(result.final_chi2 - REFERENCE_CHI2.get(name, np.nan)) <= (
                1e-6 * result.final_chi2 + 5e-5 * REFERENCE_CHI2.get(name, np.nan)
            )
            records.append(
                {
                    "dataset": name,
                    "init": method,
                    "init_time_s": init_s,
                    "init_chi2": chi2(graph, start),
                    "solve_time_s": result.timers.total_s,
                    "iterations": result.iterations,
                    "final_chi2": result.final_chi2,
                    "reaches_best_known": bool(reached),
                }
            )
            rows.append(
                [
                    name,
                    method,
                    f"{init_s * 1e3:.1f}",
                    f"{chi2(graph, start):.6g}",
                    f"{result.timers.total_s * 1e3:.1f}",
                    str(result.iterations),
                    f"{result.final_chi2:.4f}",
                    "yes" if reached else "no",
                ]
            )
    headers = [
        "dataset",
        "init",
        "init ms",
        "chi2 after init",
        "solve ms",
        "iters",
        "final chi2",
        f"best known ({', '.join(f'{k} {v}' for k, v in REFERENCE_CHI2.items())})",
    ]
    return _format_table(headers, rows), records


# ------------------------------------------------------------------ scale run
def scale_child(num_poses: int) -> dict:
    """Simulate, initialize and solve a large graph; report times and peak RSS."""
    from posegraph_ros.offline import simulate

    start = time.perf_counter()
    sim = simulate.simulate_manhattan(num_poses, seed=0)
    graph = sim.to_graph()
    graph.set_fixed([0])
    sim_s = time.perf_counter() - start
    start = time.perf_counter()
    initial = initialize(graph, DEFAULT_INIT)
    init_s = time.perf_counter() - start
    result = Solver().solve(graph, initial)
    peak_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux
    return {
        "num_poses": graph.num_poses,
        "num_factors": graph.num_factors,
        "simulate_s": sim_s,
        "init": DEFAULT_INIT,
        "init_s": init_s,
        "solve_s": result.timers.total_s,
        "iterations": result.iterations,
        "reason": result.reason,
        "initial_chi2": result.initial_chi2,
        "final_chi2": result.final_chi2,
        "peak_rss_mb": peak_kib / 1024.0,
        "time_setup_s": result.timers.setup_s,
        "time_factorize_s": result.timers.factorize_s,
    }


def bench_scale(num_poses: int) -> tuple[str, dict]:
    """Run :func:`scale_child` in a fresh interpreter so its peak RSS is its own."""
    proc = subprocess.run(
        [sys.executable, "-m", "posegraph_ros.bench.solver", "--scale-child", str(num_poses)],
        capture_output=True,
        text=True,
        check=False,
        env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)},
    )
    if proc.returncode != 0:
        return f"scale run failed: {proc.stderr.strip()[-500:]}", {"error": proc.stderr}
    record = json.loads(proc.stdout.strip().splitlines()[-1])
    converged = record["reason"] in ("rel_chi2", "step")
    text = (
        f"simulated Manhattan world: {record['num_poses']} poses, {record['num_factors']} "
        f"factors; {DEFAULT_INIT} init {record['init_s']:.2f} s, solve {record['solve_s']:.2f} s "
        f"({record['iterations']} iterations, {record['reason']}"
        f"{'' if converged else ', NOT converged'}), chi2 {record['initial_chi2']:.6g} -> "
        f"{record['final_chi2']:.6g}, peak RSS {record['peak_rss_mb']:.0f} MB "
        f"(target < 1536 MB)"
    )
    return text, record


# ------------------------------------------------------------------ entry point
def build_parser() -> argparse.ArgumentParser:
    """The command-line interface."""
    parser = argparse.ArgumentParser(
        prog="posegraph-bench", description="Benchmark the solver against GTSAM 4.3.0."
    )
    parser.add_argument("--graphs-dir", type=Path, help="directory with the .g2o datasets")
    parser.add_argument("--datasets", default=",".join(DATASETS), help="comma-separated names")
    parser.add_argument("--repeat", type=int, default=7, help="runs per measurement (median)")
    parser.add_argument(
        "--inits", default=",".join(INIT_METHODS), help="initializations for the init table"
    )
    parser.add_argument("--scale", type=int, default=100_000, help="poses of the scale run")
    parser.add_argument(
        "--quick", action="store_true", help="skip the scale run and the incremental init"
    )
    parser.add_argument("--json", type=Path, help="also write all records to this JSON file")
    parser.add_argument("--scale-child", type=int, help=argparse.SUPPRESS)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``posegraph-bench``."""
    args = build_parser().parse_args(argv)
    if args.scale_child:
        print(json.dumps(scale_child(args.scale_child)))
        return 0
    graphs_dir = args.graphs_dir or find_graphs_dir()
    # "none" (or an empty list) skips the dataset tables, e.g. for the scale run alone.
    names = [n for n in args.datasets.split(",") if n and n != "none"]
    methods = [m for m in args.inits.split(",") if m]
    if args.quick:
        methods = [m for m in methods if m != "incremental"]
    # Our back end sets the BLAS threads when it is first used; do it now so
    # that GTSAM's warm-up runs under the same conditions.
    linear.limit_blas_threads()
    gtsam_note = (
        f"GTSAM {gtsam_version()} LM (default parameters, prior "
        f"{GTSAM_PRIOR_INFORMATION:g} I on pose 0)"
        if gtsam is not None
        else "GTSAM not importable: its columns are empty (pip install .[bench])"
    )
    load_start = load_average()
    print(f"graphs: {graphs_dir}\n{gtsam_note}; medians of {args.repeat} runs")
    print(f"{blas_threads_note()}\nstart: {load_start}\n")
    solve_records: list[dict] = []
    init_records: list[dict] = []
    if names:
        table, solve_records = bench_datasets(graphs_dir, names, args.repeat)
        print("Solve from the same initial values (ours: setup + symbolic included)\n" + table)
        table, init_records = bench_inits(graphs_dir, names, methods, args.repeat)
        print("\nInitializations (then our solver)\n" + table)
    scale_record: dict = {}
    if not args.quick:
        text, scale_record = bench_scale(args.scale)
        print("\nScale\n" + text)
    load_end = load_average()
    print(f"\nend: {load_end}")
    if args.json:
        args.json.write_text(
            json.dumps(
                {
                    "solve": solve_records,
                    "inits": init_records,
                    "scale": scale_record,
                    "load_start": load_start,
                    "load_end": load_end,
                },
                indent=1,
            )
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())

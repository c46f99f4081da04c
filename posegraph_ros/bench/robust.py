"""Robustness benchmark: false loop closures against kernels and gating.

``python -m posegraph_ros.bench_robust`` injects extra false loop closures
(10%, 30%, 50% of the true ones) into M3500, INTEL and CSAIL and into a
simulated Manhattan graph, solves each corrupted graph with every method and
prints, per (dataset, fraction, method):

* the pose RMSE (translation, m) of the result against the clean optimum
  (the same graph solved without the false closures), without alignment:
  both keep pose 0 where the file puts it;
* that RMSE as a percentage of the odometry-only RMSE (the odometry chain
  against the clean optimum);
* the share of false closures rejected (gated out, or final robust weight
  below ``--weight-threshold``), the share of true closures kept, and the
  precision of the rejected set;
* iterations and wall time (median over ``--seeds``).

False closures for the datasets: random pose pairs whose clean-optimum
positions are far apart (at least 5 median odometry steps and 10% of the
map's extent), measuring either "same place" (identity) or the measurement
of a randomly chosen true closure, with that closure's information matrix.

Methods (``--methods``, comma separated):

* ``batch:<kernel>:<init>``: one solve of the whole graph with the kernel,
  started from ``odometry`` or ``chordal`` (built on the corrupted graph).
* ``init:<init>``: no solve, the initialization itself (to see how much the
  false closures corrupt e.g. ``chordal``).
* ``online:<kernel>[:gate]``: the way the node meets the data: poses arrive
  in windows of ``--window`` poses; each window's odometry is chained from
  the last estimate, its closures (by newer pose) are optionally chi2-gated
  against the current estimate with the pose uncertainty
  (:mod:`posegraph_ros.core.gating`), and the graph so far is re-solved warm.
"""

from __future__ import annotations

import argparse
import json
import logging
import statistics
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TextIO

import numpy as np
from numpy.typing import NDArray

from posegraph_ros.core import gating, initialization, se2
from posegraph_ros.core.g2o import read_graph
from posegraph_ros.core.graph import FactorKind, PoseGraph
from posegraph_ros.core.solver import Solver, SolverOptions
from posegraph_ros.offline.simulate import simulate_manhattan

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

DATA_DIR = Path(__file__).resolve().parents[2] / "test" / "data" / "graphs"
DATASETS = ("m3500", "intel", "csail", "manhattan")
FRACTIONS = (0.1, 0.3, 0.5)
# Kernel widths: Huber/Cauchy in sqrt(chi2) units (~ the 95% quantile of a
# 3-dof chi2, sqrt(7.8)); DCS Phi in chi2 units. Phi = 5: a calibrated true
# closure keeps weight 1 up to chi2 = 5 (the 3-dof median is 2.4) and drops
# below WEIGHT_THRESHOLD only beyond chi2 = 5.3 Phi = 27 (p = 7e-6), while a
# down-weighted outlier's leftover pull (~ Phi^2) stays small: Phi = 10
# leaves INTEL at ~10% of its odometry RMSE, Phi = 1 drops true closures.
DEFAULT_SCALES = {"none": 1.0, "huber": 2.8, "cauchy": 2.8, "dcs": 5.0}
DEFAULT_METHODS = (
    "batch:none:odometry",
    "batch:huber:odometry",
    "batch:cauchy:odometry",
    "batch:dcs:odometry",
    "batch:dcs:chordal",
    "online:cauchy",
    "online:dcs",
    "online:none:gate",
    "online:cauchy:gate",
    "online:dcs:gate",
)
WEIGHT_THRESHOLD = 0.1
GATE_PROBABILITY = 0.999
WINDOW_POSES = 100
# Target at 30% false closures (issue 5).
TARGET_FALSE_REJECTED = 0.95
TARGET_TRUE_KEPT = 0.95
TARGET_RMSE_RATIO = 0.05
# Far-apart rule for injected pairs (see the module docstring).
_FAR_STEPS = 5.0
_FAR_EXTENT = 0.1


# ----------------------------------------------------------------- problems
@dataclass
class Problem:
    """A corrupted graph with what is needed to score a result.

    Attributes:
        name: dataset name.
        fraction: false closures as a fraction of the true ones.
        graph: the corrupted graph (poses: the file's / simulator's values).
        is_false: ``(M,)`` True for the injected closures.
        clean_xyt: ``(N, 3)`` optimum of the graph without them.
        odometry_xyt: ``(N, 3)`` odometry chain.
    """

    name: str
    fraction: float
    graph: PoseGraph
    is_false: BoolArray
    clean_xyt: FloatArray
    odometry_xyt: FloatArray

    @property
    def loop_mask(self) -> BoolArray:
        """``(M,)`` True for loop closures, true and false."""
        return self.graph.factor_kind == FactorKind.LOOP


def solve_clean(graph: PoseGraph) -> FloatArray:
    """Optimum of a graph without outliers, from the chordal initialization."""
    start = initialization.init_chordal(graph)
    return Solver(SolverOptions(max_iterations=100)).solve(graph, start).poses_xyt


def false_pairs(
    positions_xy: FloatArray, count: int, rng: np.random.Generator
) -> tuple[IntArray, IntArray]:
    """``count`` random (older, newer) pose pairs that are far apart.

    Args:
        positions_xy: ``(N, 2)`` true (clean-optimum) positions.
        count: pairs wanted.
        rng: random generator.

    Returns:
        ``(i, j)``, each ``(count,)``, ``i < j - 1``.
    """
    n = positions_xy.shape[0]
    steps = np.linalg.norm(np.diff(positions_xy, axis=0), axis=1)
    extent = float(np.ptp(positions_xy, axis=0).max())
    min_distance = max(_FAR_STEPS * float(np.median(steps)), _FAR_EXTENT * extent)
    older, newer = np.zeros(0, np.int64), np.zeros(0, np.int64)
    for _ in range(100):  # rejection sampling in vectorized rounds
        if older.shape[0] >= count:
            break
        a, b = rng.integers(0, n, 4 * count + 16), rng.integers(0, n, 4 * count + 16)
        i, j = np.minimum(a, b), np.maximum(a, b)
        far = (j - i > 1) & (
            np.linalg.norm(positions_xy[i] - positions_xy[j], axis=1) >= min_distance
        )
        older, newer = np.concatenate([older, i[far]]), np.concatenate([newer, j[far]])
    if older.shape[0] < count:
        raise ValueError(f"cannot draw {count} far-apart pairs")
    return older[:count], newer[:count]


def inject_false_closures(
    graph: PoseGraph, clean_xyt: FloatArray, fraction: float, rng: np.random.Generator
) -> tuple[PoseGraph, BoolArray]:
    """A copy of ``graph`` with ``round(fraction * loops)`` false closures appended.

    Each false closure measures identity (half of them) or the measurement of
    a random true closure, with that closure's information.

    Returns:
        ``(corrupted, is_false)`` with ``is_false`` of shape ``(M_new,)``.
    """
    loop_idx = np.flatnonzero(graph.factor_kind == FactorKind.LOOP)
    count = round(fraction * loop_idx.shape[0])
    corrupted = graph.copy()
    if count:
        i, j = false_pairs(clean_xyt[:, :2], count, rng)
        donor = loop_idx[rng.integers(0, loop_idx.shape[0], count)]
        z = graph.factor_z_xyt[donor].copy()
        z[rng.random(count) < 0.5] = 0.0
        kinds = np.full(count, FactorKind.LOOP, dtype=np.int8)
        corrupted.add_factors(i, j, z, graph.factor_info[donor], kinds)
    is_false = np.zeros(corrupted.num_factors, dtype=bool)
    is_false[graph.num_factors :] = True
    return corrupted, is_false


def dataset_problem(
    name: str, fraction: float, seed: int, data_dir: Path = DATA_DIR, manhattan_poses: int = 2000
) -> Problem:
    """Build the corrupted problem for one dataset and fraction."""
    if name == "manhattan":
        sim = simulate_manhattan(manhattan_poses, seed, false_fraction=fraction)
        graph = sim.to_graph()
        clean_graph = graph.copy()
        clean_graph.remove_factors(~sim.is_false)
        return Problem(
            name, fraction, graph, sim.is_false.copy(), solve_clean(clean_graph), sim.poses_init_xyt
        )
    clean_graph = read_graph(data_dir / f"{name}.g2o").graph
    clean_xyt = solve_clean(clean_graph)
    graph, is_false = inject_false_closures(
        clean_graph, clean_xyt, fraction, np.random.default_rng(seed)
    )
    return Problem(
        name, fraction, graph, is_false, clean_xyt, initialization.init_odometry(clean_graph)
    )


# ------------------------------------------------------------------ methods
@dataclass
class MethodOutcome:
    """What a method produced.

    Attributes:
        poses_xyt: ``(N, 3)`` the result.
        rejected: ``(M,)`` True for closures gated out or down-weighted.
        iterations: solver iterations summed over all solves.
        time_s: wall time of the whole method.
    """

    poses_xyt: FloatArray
    rejected: BoolArray
    iterations: int
    time_s: float


def _down_weighted(weights: FloatArray | None, loop_mask: BoolArray, threshold: float) -> BoolArray:
    if weights is None:
        return np.zeros(loop_mask.shape[0], dtype=bool)
    return loop_mask & (weights < threshold)


def run_batch(
    problem: Problem, kernel: str, scale: float, init: str, weight_threshold: float
) -> MethodOutcome:
    """One solve of the whole corrupted graph."""
    start = time.perf_counter()
    graph = problem.graph
    initial = problem.odometry_xyt if init == "odometry" else initialization.initialize(graph, init)
    options = SolverOptions(max_iterations=200, robust_kernel=kernel, robust_scale=scale)
    result = Solver(options).solve(graph, initial)
    rejected = _down_weighted(result.loop_weights, problem.loop_mask, weight_threshold)
    return MethodOutcome(result.poses_xyt, rejected, result.iterations, time.perf_counter() - start)


def _subgraph(graph: PoseGraph, poses_xyt: FloatArray, factors: IntArray) -> PoseGraph:
    """Graph of poses ``poses_xyt`` and the given factors of ``graph``."""
    sub = PoseGraph()
    sub.add_poses(poses_xyt)
    sub.add_factors(
        graph.factor_i[factors],
        graph.factor_j[factors],
        graph.factor_z_xyt[factors],
        graph.factor_info[factors],
        graph.factor_kind[factors],
    )
    return sub


def _gate(
    graph: PoseGraph,
    poses_xyt: FloatArray,
    accepted: BoolArray,
    weights: FloatArray,
    candidates: IntArray,
    gate_chi2: float,
) -> BoolArray:
    """``(K,)`` gate verdicts of the candidate factors against the accepted graph so far."""
    current = np.flatnonzero(accepted)
    verdict = gating.gate_loop_closures(
        _subgraph(graph, poses_xyt, current),
        poses_xyt,
        graph.factor_i[candidates],
        graph.factor_j[candidates],
        graph.factor_z_xyt[candidates],
        graph.factor_info[candidates],
        gate_chi2,
        weights[current],
    )
    return verdict.accepted


def run_online(
    problem: Problem,
    kernel: str,
    scale: float,
    window: int,
    gate_chi2: float | None,
    weight_threshold: float,
) -> MethodOutcome:
    """Windowed replay: chain, gate (optional), re-solve warm, window by window."""
    start = time.perf_counter()
    graph = problem.graph
    n = graph.num_poses
    newer = np.maximum(graph.factor_i, graph.factor_j)
    is_loop = problem.loop_mask
    poses = problem.odometry_xyt.copy()
    weights = np.ones(graph.num_factors)
    accepted = np.zeros(graph.num_factors, dtype=bool)
    gated_out = np.zeros(graph.num_factors, dtype=bool)
    solver = Solver(SolverOptions(max_iterations=100, robust_kernel=kernel, robust_scale=scale))
    iterations, prev_end = 0, 0
    for end in [*range(window, n, window), n]:
        arriving = (newer >= prev_end) & (newer < end)
        accepted |= arriving & ~is_loop
        candidates = np.flatnonzero(arriving & is_loop)
        if gate_chi2 is not None and candidates.size:
            passed = _gate(graph, poses[:end], accepted, weights, candidates, gate_chi2)
            gated_out[candidates[~passed]] = True
            candidates = candidates[passed]
        accepted[candidates] = True
        current = np.flatnonzero(accepted)
        result = solver.solve(_subgraph(graph, poses[:end], current), poses[:end])
        iterations += result.iterations
        if result.loop_weights is not None:
            weights[current] = result.loop_weights
        # The unsolved tail moves rigidly with the last solved pose.
        correction = se2.compose(result.poses_xyt[end - 1], se2.inverse(poses[end - 1]))
        poses[end:] = se2.compose(correction, poses[end:])
        poses[:end] = result.poses_xyt
        prev_end = end
    rejected = gated_out | (accepted & is_loop & (weights < weight_threshold))
    return MethodOutcome(poses, rejected, iterations, time.perf_counter() - start)


def run_method(problem: Problem, method: str, settings: BenchSettings) -> MethodOutcome:
    """Run one method: ``batch:<kernel>:<init>``, ``init:<init>`` or ``online:<kernel>[:gate]``."""
    parts = method.split(":")
    if parts[0] == "init":
        start = time.perf_counter()
        poses = initialization.initialize(problem.graph, parts[1])
        no_rejections = np.zeros(problem.graph.num_factors, dtype=bool)
        return MethodOutcome(poses, no_rejections, 0, time.perf_counter() - start)
    kernel = parts[1]
    scale = settings.scales.get(kernel, DEFAULT_SCALES[kernel])
    if parts[0] == "batch":
        return run_batch(problem, kernel, scale, parts[2], settings.weight_threshold)
    gate = gating.chi2_threshold(settings.gate_probability) if "gate" in parts[2:] else None
    return run_online(problem, kernel, scale, settings.window, gate, settings.weight_threshold)


def validate_method(method: str) -> None:
    """Raise ValueError for a malformed method spec."""
    parts = method.split(":")
    if parts[0] == "init":
        if len(parts) != 2 or parts[1] not in initialization.INIT_METHODS:
            raise ValueError(
                f"bad method {method!r}: use init:<{'|'.join(initialization.INIT_METHODS)}>"
            )
        return
    ok = len(parts) >= 2 and parts[1] in DEFAULT_SCALES
    if ok and parts[0] == "batch":
        ok = len(parts) == 3 and parts[2] in initialization.INIT_METHODS
    elif ok and parts[0] == "online":
        ok = parts[2:] in ([], ["gate"])
    else:
        ok = False
    if not ok:
        raise ValueError(
            f"bad method {method!r}: use batch:<kernel>:<init> or online:<kernel>[:gate]"
        )


# ------------------------------------------------------------------ scoring
def pose_rmse(poses_xyt: FloatArray, reference_xyt: FloatArray) -> float:
    """Translation RMSE (m) between two ``(N, 3)`` trajectories, no alignment."""
    diff = poses_xyt[:, :2] - reference_xyt[:, :2]
    return float(np.sqrt(np.mean(np.sum(diff * diff, axis=1))))


@dataclass
class Score:
    """Metrics of one outcome (fractions in [0, 1]; precision nan if nothing rejected)."""

    rmse_m: float
    odometry_rmse_m: float
    rmse_ratio: float
    false_rejected: float
    true_kept: float
    precision: float
    iterations: int
    time_s: float

    def meets_target(self) -> bool:
        """The issue's 30% target on this outcome."""
        return (
            self.false_rejected >= TARGET_FALSE_REJECTED
            and self.true_kept >= TARGET_TRUE_KEPT
            and self.rmse_ratio < TARGET_RMSE_RATIO
        )


def score(problem: Problem, outcome: MethodOutcome) -> Score:
    """Compare an outcome with the clean optimum and the truth labels."""
    loops = problem.loop_mask
    false, true = problem.is_false & loops, ~problem.is_false & loops
    rejected = outcome.rejected & loops
    n_rejected = int(rejected.sum())
    odom = pose_rmse(problem.odometry_xyt, problem.clean_xyt)
    rmse = pose_rmse(outcome.poses_xyt, problem.clean_xyt)
    return Score(
        rmse_m=rmse,
        odometry_rmse_m=odom,
        rmse_ratio=rmse / odom if odom > 0 else float("inf"),
        false_rejected=float(rejected[false].mean()) if false.any() else 1.0,
        true_kept=float((~rejected[true]).mean()) if true.any() else 1.0,
        precision=float((rejected & false).sum() / n_rejected) if n_rejected else float("nan"),
        iterations=outcome.iterations,
        time_s=outcome.time_s,
    )


def median_score(scores: list[Score]) -> Score:
    """Field-wise median over seeds."""
    fields = asdict(scores[0]).keys()
    values = {f: statistics.median(getattr(s, f) for s in scores) for f in fields}
    values["iterations"] = int(values["iterations"])
    return Score(**values)


# -------------------------------------------------------------------- driver
@dataclass
class BenchSettings:
    """Command-line settings."""

    datasets: tuple[str, ...] = DATASETS
    fractions: tuple[float, ...] = FRACTIONS
    methods: tuple[str, ...] = DEFAULT_METHODS
    seeds: int = 1
    window: int = WINDOW_POSES
    gate_probability: float = GATE_PROBABILITY
    weight_threshold: float = WEIGHT_THRESHOLD
    manhattan_poses: int = 2000
    data_dir: Path = DATA_DIR
    scales: dict[str, float] = field(default_factory=dict)


@dataclass
class Row:
    """One table row."""

    dataset: str
    fraction: float
    method: str
    false_closures: int
    score: Score


def run(settings: BenchSettings, out: TextIO | None = None) -> list[Row]:
    """Run every (dataset, fraction, method); print rows to ``out`` (stdout) as they finish."""
    out = sys.stdout if out is None else out
    rows = []
    print(_header(), file=out, flush=True)
    for name in settings.datasets:
        for fraction in settings.fractions:
            problems = [
                dataset_problem(name, fraction, seed, settings.data_dir, settings.manhattan_poses)
                for seed in range(settings.seeds)
            ]
            for method in settings.methods:
                scores = [score(p, run_method(p, method, settings)) for p in problems]
                row = Row(
                    name, fraction, method, int(problems[0].is_false.sum()), median_score(scores)
                )
                rows.append(row)
                print(_format(row), file=out, flush=True)
    return rows


def _header() -> str:
    return (
        "| dataset | false | method | #false | RMSE m | odom RMSE m | % of odom | false rejected % "
        "| true kept % | precision % | iters | time s | target |\n"
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|"
    )


def _format(row: Row) -> str:
    s = row.score
    precision = "-" if np.isnan(s.precision) else f"{100 * s.precision:.1f}"
    return (
        f"| {row.dataset} | {100 * row.fraction:.0f}% | {row.method} | {row.false_closures} "
        f"| {s.rmse_m:.4g} | {s.odometry_rmse_m:.4g} | {100 * s.rmse_ratio:.2f} "
        f"| {100 * s.false_rejected:.1f} "
        f"| {100 * s.true_kept:.1f} | {precision} | {s.iterations} | {s.time_s:.2f} "
        f"| {'yes' if s.meets_target() else 'no'} |"
    )


def _parse_scales(text: str) -> dict[str, float]:
    scales = {}
    for item in filter(None, text.split(",")):
        kernel, _, value = item.partition("=")
        if kernel not in DEFAULT_SCALES or not value:
            raise ValueError(
                f"bad scale {item!r}: use kernel=value, kernels {list(DEFAULT_SCALES)}"
            )
        scales[kernel] = float(value)
    return scales


def _settings_from_args(argv: list[str] | None) -> tuple[BenchSettings, str | None]:
    parser = argparse.ArgumentParser(prog="bench_robust", description=__doc__.split("\n")[0])
    parser.add_argument("--datasets", default=",".join(DATASETS), help="comma separated")
    parser.add_argument("--fractions", default=",".join(map(str, FRACTIONS)))
    parser.add_argument("--methods", default=",".join(DEFAULT_METHODS))
    parser.add_argument("--seeds", type=int, default=1, help="seeds per cell (median reported)")
    parser.add_argument("--window", type=int, default=WINDOW_POSES, help="poses per online solve")
    parser.add_argument("--gate-probability", type=float, default=GATE_PROBABILITY)
    parser.add_argument("--weight-threshold", type=float, default=WEIGHT_THRESHOLD)
    parser.add_argument("--manhattan-poses", type=int, default=2000)
    parser.add_argument("--data-dir", type=Path, default=DATA_DIR)
    parser.add_argument("--scales", default="", help="e.g. dcs=10,cauchy=2.8")
    parser.add_argument("--json", default=None, help="also write the rows to this JSON file")
    args = parser.parse_args(argv)
    methods = tuple(filter(None, args.methods.split(",")))
    for method in methods:
        validate_method(method)
    settings = BenchSettings(
        datasets=tuple(filter(None, args.datasets.split(","))),
        fractions=tuple(float(f) for f in args.fractions.split(",") if f),
        methods=methods,
        seeds=args.seeds,
        window=args.window,
        gate_probability=args.gate_probability,
        weight_threshold=args.weight_threshold,
        manhattan_poses=args.manhattan_poses,
        data_dir=args.data_dir,
        scales=_parse_scales(args.scales),
    )
    unknown = set(settings.datasets) - set(DATASETS)
    if unknown or settings.seeds < 1 or settings.window < 1:
        raise ValueError(f"bad settings: unknown datasets {sorted(unknown)} or seeds/window < 1")
    return settings, args.json


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``python -m posegraph_ros.bench_robust``."""
    # Pose 0 holds the gauge on purpose here; the solver's notice about it is
    # noise. The level is restored on return: callers in the same process
    # (tests) rely on that notice.
    solver_log = logging.getLogger("posegraph_ros.core.solver")
    previous_level = solver_log.level
    solver_log.setLevel(logging.ERROR)
    try:
        return _main(argv)
    finally:
        solver_log.setLevel(previous_level)


def _main(argv: list[str] | None) -> int:
    try:
        settings, json_path = _settings_from_args(argv)
    except ValueError as err:
        print(f"bench_robust: {err}", file=sys.stderr)
        return 2
    rows = run(settings)
    if json_path:
        payload = [
            {
                **asdict(r.score),
                "dataset": r.dataset,
                "fraction": r.fraction,
                "method": r.method,
                "false_closures": r.false_closures,
            }
            for r in rows
        ]
        Path(json_path).write_text(json.dumps(payload, indent=1), encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())

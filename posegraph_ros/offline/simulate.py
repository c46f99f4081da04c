"""``posegraph-simulate``: Manhattan-world pose graphs with ground truth.

The robot moves on a square grid of ``world_size`` x ``world_size`` cells,
one cell (``step_m``) per pose along an axis; before each move it turns by
+-90 deg with probability ``turn_probability``. The walk is generated without
boundaries and folded into the box (a mirror at each wall), so every move
stays a unit step and the whole trajectory is vectorized; a fold shows up as
a 180 deg turn at the wall. Pose k's heading is the direction of the move
that reached it (pose 0 at the origin, heading 0).

* Odometry k -> k+1: true relative pose composed with Gaussian noise
  ``Z = Z_true * (nx, ny, nth)``, information ``diag(1 / odom_sigma_xyt**2)``.
* Loop closures: a pose that is in the same cell as one of its last
  ``max_loops_per_pose`` earlier visits (at least ``min_loop_gap`` poses
  back) gets a closure to it with probability ``loop_probability``; the
  measurement is the true relative pose composed with noise.
* False closures: ``round(false_fraction * true_loops)`` extra closures
  between random pairs that are at least two cells apart, each measuring a
  "same place" pose ``(0, 0, k * 90 deg)`` plus noise. ``is_false`` marks them.
* Initial values: the noisy odometry integrated from (0, 0, 0).

Factors are ordered by their newer pose (odometry first), as an online front
end would emit them.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from posegraph_ros.core import se2
from posegraph_ros.core.g2o import compose_chain, write_g2o
from posegraph_ros.core.graph import FactorKind, PoseGraph

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

# Headings of the four axis directions; +pi (not -pi) per the wrap convention.
_AXIS_HEADINGS = np.array([0.0, np.pi / 2, np.pi, -np.pi / 2])
_AXIS_STEPS = np.array([[1, 0], [0, 1], [-1, 0], [0, -1]], dtype=np.int64)
# Random false-closure pairs must be at least this many cells apart in truth.
_FALSE_MIN_CELLS = 2
_DEFAULT_START_NS = 1_700_000_000 * 1_000_000_000


@dataclass(frozen=True)
class SimulationParams:
    """Everything that determines a simulation (with ``seed``, reproducible).

    Attributes:
        num_poses: number of poses (>= 2).
        seed: random seed.
        world_size: grid side in cells; 0 picks ``max(4, ceil(sqrt(N) / 2))``.
        step_m: cell size and move length (m).
        turn_probability: chance of a +-90 deg turn before each move.
        odom_sigma_xyt: odometry noise sigmas (m, m, rad).
        loop_sigma_xyt: loop-closure noise sigmas (m, m, rad).
        loop_probability: chance that a revisit yields a closure.
        max_loops_per_pose: closures to at most this many earlier visits.
        min_loop_gap: a closure spans at least this many poses.
        false_fraction: false closures as a fraction of the true ones.
        rate_hz: pose rate; stamps are ``start_stamp_ns + k / rate_hz``.
        start_stamp_ns: stamp of pose 0 (ns since the epoch).
    """

    num_poses: int = 1000
    seed: int = 0
    world_size: int = 0
    step_m: float = 1.0
    turn_probability: float = 0.3
    odom_sigma_xyt: tuple[float, float, float] = (0.05, 0.05, 0.01)
    loop_sigma_xyt: tuple[float, float, float] = (0.05, 0.05, 0.01)
    loop_probability: float = 0.5
    max_loops_per_pose: int = 1
    min_loop_gap: int = 20
    false_fraction: float = 0.0
    rate_hz: float = 1.0
    start_stamp_ns: int = _DEFAULT_START_NS

    def resolved_world_size(self) -> int:
        """Grid side in cells actually used."""
        if self.world_size > 0:
            return self.world_size
        return max(4, int(np.ceil(np.sqrt(self.num_poses) / 2.0)))

    def validate(self) -> None:
        """Raise ValueError on a parameter outside its domain."""
        checks = {
            "num_poses >= 2": self.num_poses >= 2,
            "world_size == 0 or >= 2": self.world_size == 0 or self.world_size >= 2,
            "step_m > 0": self.step_m > 0,
            "0 <= turn_probability <= 1": 0.0 <= self.turn_probability <= 1.0,
            "0 <= loop_probability <= 1": 0.0 <= self.loop_probability <= 1.0,
            "max_loops_per_pose >= 0": self.max_loops_per_pose >= 0,
            "min_loop_gap >= 2": self.min_loop_gap >= 2,
            "false_fraction >= 0": self.false_fraction >= 0.0,
            "rate_hz > 0": self.rate_hz > 0,
            "sigmas > 0": min(*self.odom_sigma_xyt, *self.loop_sigma_xyt) > 0,
        }
        failed = [name for name, ok in checks.items() if not ok]
        if failed:
            raise ValueError(f"invalid simulation parameters: {', '.join(failed)}")


@dataclass
class Simulation:
    """A simulated pose graph with its ground truth.

    Attributes:
        params: the parameters it was generated from.
        poses_gt_xyt: ``(N, 3)`` true poses.
        poses_init_xyt: ``(N, 3)`` integrated noisy odometry (the initial values).
        odometry_xyt: ``(N-1, 3)`` noisy relative odometry, pose k+1 in frame k.
        stamps_ns: ``(N,)`` int64 pose stamps.
        factor_i, factor_j: ``(M,)`` older / newer pose index of each factor.
        factor_z_xyt: ``(M, 3)`` measurements (pose j in frame i).
        factor_info: ``(M, 3, 3)`` information matrices.
        factor_kind: ``(M,)`` FactorKind codes (ODOMETRY or LOOP).
        is_false: ``(M,)`` True for the injected false loop closures.
    """

    params: SimulationParams
    poses_gt_xyt: FloatArray
    poses_init_xyt: FloatArray
    odometry_xyt: FloatArray
    stamps_ns: IntArray
    factor_i: IntArray
    factor_j: IntArray
    factor_z_xyt: FloatArray
    factor_info: FloatArray
    factor_kind: NDArray[np.int8]
    is_false: NDArray[np.bool_] = field(repr=False)

    @property
    def num_poses(self) -> int:
        """Number of poses."""
        return self.poses_gt_xyt.shape[0]

    @property
    def loop_mask(self) -> NDArray[np.bool_]:
        """``(M,)`` True for loop closures, true and false."""
        return self.factor_kind == FactorKind.LOOP

    def to_graph(self, initial: str = "odometry") -> PoseGraph:
        """A PoseGraph of all factors, poses from ``"odometry"`` or ``"ground_truth"``."""
        poses = {"odometry": self.poses_init_xyt, "ground_truth": self.poses_gt_xyt}[initial]
        graph = PoseGraph()
        graph.add_poses(poses, self.stamps_ns)
        graph.add_factors(
            self.factor_i, self.factor_j, self.factor_z_xyt, self.factor_info, self.factor_kind
        )
        return graph


# ------------------------------------------------------------- trajectory
def _fold(u: IntArray, size: int) -> IntArray:
    """Mirror unbounded integer coordinates into ``[0, size - 1]`` (a triangle wave)."""
    period = 2 * (size - 1)
    r = np.mod(u, period)
    return np.where(r <= size - 1, r, period - r)


def _ground_truth(
    params: SimulationParams, rng: np.random.Generator
) -> tuple[IntArray, FloatArray]:
    """Grid cells ``(N, 2)`` and true poses ``(N, 3)`` of a folded random walk."""
    n, size = params.num_poses, params.resolved_world_size()
    turn = rng.random(n - 1) < params.turn_probability
    left = rng.random(n - 1) < 0.5
    turns = np.where(turn, np.where(left, 1, -1), 0)
    directions = np.mod(np.cumsum(turns), 4)
    start = np.array([size // 2, size // 2], dtype=np.int64)
    unfolded = start + np.vstack([[0, 0], np.cumsum(_AXIS_STEPS[directions], axis=0)])
    cells = _fold(unfolded, size)
    moves = np.diff(cells, axis=0)
    # Direction code of each folded move: (1,0)->0, (0,1)->1, (-1,0)->2, (0,-1)->3.
    codes = np.where(moves[:, 0] != 0, 1 - moves[:, 0], 2 - moves[:, 1])
    poses = np.zeros((n, 3))
    poses[:, :2] = (cells - cells[0]) * params.step_m
    poses[1:, 2] = _AXIS_HEADINGS[codes]
    return cells, poses


def _noisy(z_xyt: FloatArray, sigma_xyt: tuple[float, float, float], rng: np.random.Generator):
    """``Z * noise`` with Gaussian ``(x, y, theta)`` noise of the given sigmas."""
    noise = rng.normal(size=z_xyt.shape) * np.asarray(sigma_xyt)
    return se2.compose(z_xyt, noise)


def _info(sigma_xyt: tuple[float, float, float], count: int) -> FloatArray:
    return np.broadcast_to(np.diag(1.0 / np.square(sigma_xyt)), (count, 3, 3)).copy()


# ---------------------------------------------------------- loop closures
def _revisit_pairs(cells: IntArray, params: SimulationParams) -> tuple[IntArray, IntArray]:
    """Candidate (older, newer) pairs: the newer pose's last visits to its cell."""
    size = params.resolved_world_size()
    cell_ids = cells[:, 0] * size + cells[:, 1]
    # Sorted by cell, then by time: earlier visits of a cell precede each pose.
    order = np.lexsort((np.arange(cell_ids.shape[0]), cell_ids))
    sorted_cells = cell_ids[order]
    older, newer = [], []
    for lag in range(1, params.max_loops_per_pose + 1):
        same = sorted_cells[lag:] == sorted_cells[:-lag]
        i, j = order[:-lag][same], order[lag:][same]
        keep = j - i >= params.min_loop_gap
        older.append(i[keep])
        newer.append(j[keep])
    if not older:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(older), np.concatenate(newer)


def _false_pairs(
    cells: IntArray, count: int, params: SimulationParams, rng: np.random.Generator
) -> tuple[IntArray, IntArray]:
    """``count`` random (older, newer) pairs that are truly far apart."""
    n = cells.shape[0]
    if count == 0 or n <= params.min_loop_gap:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    older, newer = np.zeros(0, np.int64), np.zeros(0, np.int64)
    # Rejection sampling, vectorized in rounds; few rounds unless the world is tiny.
    for _ in range(20):
        j = rng.integers(params.min_loop_gap, n, size=2 * count + 16)
        i = (rng.random(j.shape[0]) * (j - params.min_loop_gap + 1)).astype(np.int64)
        far = np.abs(cells[i] - cells[j]).max(axis=1) >= _FALSE_MIN_CELLS
        older, newer = np.concatenate([older, i[far]]), np.concatenate([newer, j[far]])
        if older.shape[0] >= count:
            break
    return older[:count], newer[:count]


# ----------------------------------------------------------------- driver
def simulate_manhattan(num_poses: int = 1000, seed: int = 0, **kwargs: object) -> Simulation:
    """Simulate a Manhattan-world pose graph.

    Args:
        num_poses: number of poses.
        seed: random seed (same seed and parameters give the same output).
        **kwargs: other :class:`SimulationParams` fields.

    Returns:
        The simulation.

    Raises:
        ValueError: a parameter is out of its domain.
    """
    params = SimulationParams(num_poses=num_poses, seed=seed, **kwargs)  # type: ignore[arg-type]
    params.validate()
    rng = np.random.default_rng(seed)
    cells, poses_gt = _ground_truth(params, rng)
    n = params.num_poses

    odometry = _noisy(se2.between(poses_gt[:-1], poses_gt[1:]), params.odom_sigma_xyt, rng)
    loop_i, loop_j = _revisit_pairs(cells, params)
    taken = rng.random(loop_i.shape[0]) < params.loop_probability
    loop_i, loop_j = loop_i[taken], loop_j[taken]
    loop_z = _noisy(se2.between(poses_gt[loop_i], poses_gt[loop_j]), params.loop_sigma_xyt, rng)

    n_false = round(params.false_fraction * loop_i.shape[0])
    false_i, false_j = _false_pairs(cells, n_false, params, rng)
    same_place = np.zeros((false_i.shape[0], 3))
    same_place[:, 2] = _AXIS_HEADINGS[rng.integers(0, 4, false_i.shape[0])]
    false_z = _noisy(same_place, params.loop_sigma_xyt, rng)

    n_odom, n_loop, n_false = n - 1, loop_i.shape[0], false_i.shape[0]
    fi = np.concatenate([np.arange(n - 1), loop_i, false_i])
    fj = np.concatenate([np.arange(1, n), loop_j, false_j])
    kind = np.concatenate(
        [np.full(n_odom, FactorKind.ODOMETRY), np.full(n_loop + n_false, FactorKind.LOOP)]
    ).astype(np.int8)
    is_false = np.concatenate([np.zeros(n_odom + n_loop, bool), np.ones(n_false, bool)])
    z = np.concatenate([odometry, loop_z, false_z])
    info = np.concatenate(
        [_info(params.odom_sigma_xyt, n_odom), _info(params.loop_sigma_xyt, n_loop + n_false)]
    )
    # Online order: by newer pose, odometry before the closures that end there.
    order = np.lexsort((fi, kind, fj))
    period_ns = round(1e9 / params.rate_hz)
    return Simulation(
        params=params,
        poses_gt_xyt=poses_gt,
        poses_init_xyt=compose_chain(np.zeros(3), odometry),
        odometry_xyt=odometry,
        stamps_ns=params.start_stamp_ns + period_ns * np.arange(n, dtype=np.int64),
        factor_i=fi[order],
        factor_j=fj[order],
        factor_z_xyt=z[order],
        factor_info=info[order],
        factor_kind=kind[order],
        is_false=is_false[order],
    )


# ------------------------------------------------------------------ files
def _stamp_text(stamp_ns: int) -> str:
    """Exact decimal seconds of an int64 nanosecond stamp."""
    seconds, nanos = divmod(int(stamp_ns), 1_000_000_000)
    return f"{seconds}.{nanos:09d}"


def write_ground_truth(path: str | Path, sim: Simulation, graph_path: str | Path) -> Path:
    """Write the true trajectory (TUM text) and a JSON sidecar; return the sidecar path.

    The TUM file has one line ``stamp_s x y z qx qy qz qw`` per pose (z = 0,
    yaw-only quaternion), stamps as exact decimals of ``stamps_ns``. The
    sidecar (same name, ``.json``) lists the parameters and, as indices of
    the EDGE_SE2 lines of the graph file (0-based, file order), the loop
    closures and the false ones.
    """
    path = Path(path)
    half = sim.poses_gt_xyt[:, 2] / 2.0
    rows = zip(
        sim.stamps_ns.tolist(),
        sim.poses_gt_xyt[:, 0].tolist(),
        sim.poses_gt_xyt[:, 1].tolist(),
        np.sin(half).tolist(),
        np.cos(half).tolist(),
        strict=True,
    )
    lines = [f"{_stamp_text(t)} {x!r} {y!r} 0.0 0.0 0.0 {qz!r} {qw!r}" for t, x, y, qz, qw in rows]
    path.write_text("# stamp_s x y z qx qy qz qw\n" + "\n".join(lines) + "\n", encoding="utf-8")
    sidecar = path.with_suffix(".json")
    false_edges = np.flatnonzero(sim.is_false)
    truth = {
        "format": "posegraph_ros simulation ground truth 1",
        "graph_file": Path(graph_path).name,
        "trajectory_file": path.name,
        "num_poses": sim.num_poses,
        "num_edges": int(sim.factor_i.shape[0]),
        "params": asdict(sim.params),
        "world_size": sim.params.resolved_world_size(),
        "loop_closure_edges": np.flatnonzero(sim.loop_mask).tolist(),
        "false_loop_closure_edges": false_edges.tolist(),
        "false_loop_closure_pairs": np.column_stack(
            [sim.factor_i[false_edges], sim.factor_j[false_edges]]
        ).tolist(),
    }
    sidecar.write_text(json.dumps(truth, indent=1) + "\n", encoding="utf-8")
    return sidecar


def read_ground_truth(path: str | Path) -> tuple[IntArray, FloatArray, dict]:
    """Read what :func:`write_ground_truth` wrote.

    Returns:
        ``(stamps_ns, poses_gt_xyt, sidecar)``: ``(N,)`` int64 stamps,
        ``(N, 3)`` true poses and the parsed JSON sidecar.
    """
    path = Path(path)
    rows = [line.split() for line in path.read_text().splitlines() if line and line[0] != "#"]
    stamps = np.array([int(r[0].replace(".", "")) for r in rows], dtype=np.int64)
    values = np.array([r[1:] for r in rows], dtype=np.float64)
    yaw = 2.0 * np.arctan2(values[:, 5], values[:, 6])
    poses = np.column_stack([values[:, 0], values[:, 1], se2.wrap_angle(yaw)])
    return stamps, poses, json.loads(path.with_suffix(".json").read_text())


def write_simulation(sim: Simulation, graph_path: str | Path, gt_path: str | Path) -> Path:
    """Write the ``.g2o`` graph (odometry initial values) and the ground truth."""
    write_g2o(graph_path, sim.to_graph())
    return write_ground_truth(gt_path, sim, graph_path)


# -------------------------------------------------------------------- CLI
def _parser() -> argparse.ArgumentParser:
    defaults = SimulationParams()
    p = argparse.ArgumentParser(
        prog="posegraph-simulate", description="Simulate a Manhattan-world 2D pose graph."
    )
    p.add_argument("out", type=Path, help="output .g2o file")
    p.add_argument("--poses", type=int, default=defaults.num_poses, help="number of poses")
    p.add_argument("--seed", type=int, default=defaults.seed)
    p.add_argument("--gt", type=Path, help="ground-truth TUM file (default OUT_gt.txt + .json)")
    p.add_argument(
        "--false-fraction",
        type=float,
        default=defaults.false_fraction,
        help="false loop closures, as a fraction of the true ones",
    )
    p.add_argument(
        "--world-size",
        type=int,
        default=defaults.world_size,
        help="grid side in cells (0: ceil(sqrt(poses)/2), at least 4)",
    )
    p.add_argument("--step", type=float, default=defaults.step_m, help="cell size (m)")
    p.add_argument("--turn-probability", type=float, default=defaults.turn_probability)
    p.add_argument(
        "--odom-sigma",
        type=float,
        nargs=3,
        default=defaults.odom_sigma_xyt,
        metavar=("X", "Y", "THETA"),
        help="odometry noise (m, m, rad)",
    )
    p.add_argument(
        "--loop-sigma",
        type=float,
        nargs=3,
        default=defaults.loop_sigma_xyt,
        metavar=("X", "Y", "THETA"),
        help="loop-closure noise (m, m, rad)",
    )
    p.add_argument("--loop-probability", type=float, default=defaults.loop_probability)
    p.add_argument("--max-loops-per-pose", type=int, default=defaults.max_loops_per_pose)
    p.add_argument(
        "--min-loop-gap",
        type=int,
        default=defaults.min_loop_gap,
        help="minimum pose-index distance of a loop closure",
    )
    p.add_argument("--rate", type=float, default=defaults.rate_hz, help="pose rate (Hz)")
    p.add_argument(
        "--bag",
        type=Path,
        help="also write a rosbag2 MCAP bag here: odom, loop_closures (false ones included), "
        "ground_truth (nav_msgs/Odometry)",
    )
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``posegraph-simulate``."""
    args = _parser().parse_args(argv)
    gt_path = args.gt or args.out.with_name(args.out.stem + "_gt.txt")
    start = time.perf_counter()
    try:
        sim = simulate_manhattan(
            args.poses,
            args.seed,
            world_size=args.world_size,
            step_m=args.step,
            turn_probability=args.turn_probability,
            odom_sigma_xyt=tuple(args.odom_sigma),
            loop_sigma_xyt=tuple(args.loop_sigma),
            loop_probability=args.loop_probability,
            max_loops_per_pose=args.max_loops_per_pose,
            min_loop_gap=args.min_loop_gap,
            false_fraction=args.false_fraction,
            rate_hz=args.rate,
        )
    except ValueError as err:
        print(f"posegraph-simulate: {err}", file=sys.stderr)
        return 2
    generated = time.perf_counter() - start
    sidecar = write_simulation(sim, args.out, gt_path)
    if args.bag is not None:
        # Imported here: the bag writer pulls in rosbags, which plain .g2o output does not need.
        from posegraph_ros.offline.bags import write_simulation_bag

        write_simulation_bag(sim, args.bag)
        sidecar = f"{sidecar}, {args.bag}"
    n_loops = int(sim.loop_mask.sum())
    print(
        f"{sim.num_poses} poses, {sim.factor_i.shape[0]} edges ({n_loops} loop closures, "
        f"{int(sim.is_false.sum())} false), world {sim.params.resolved_world_size()} cells; "
        f"generated in {generated:.3f} s\n"
        f"wrote {args.out}, {gt_path}, {sidecar}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())

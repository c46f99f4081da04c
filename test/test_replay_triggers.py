"""posegraph-replay's solve schedule: the immediate solve after an accepted closure.

doc/replay.md: "if ``optimize_on_loop_closure`` is set and a closure
was accepted, a solve runs at once", and the outputs go out after every solve.
The bag is built here; the expected estimate right after the closure is the
batch optimum of a graph built in this test from the bag's own inputs (every
message a keyframe, fixed sigmas), solved by the batch Solver.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import se2_reference as ref
import yaml
from rosbags.highlevel import AnyReader

from posegraph_ros.backend.config import Config
from posegraph_ros.core import solver
from posegraph_ros.core.graph import FactorKind, PoseGraph
from posegraph_ros.core.solver import Solver, SolverOptions
from posegraph_ros.offline import bags, replay
from posegraph_ros.offline.replay_outputs import ACCEPTED_TOPIC, PATH_TOPIC

T0 = 1_700_000_000_000_000_000
DT = 100_000_000
N = 30
CLOSURE_FROM, CLOSURE_TO = 2, 25
LOOP_COV = np.diag([0.01, 0.01, 0.001])
PARAMS = {
    "min_translation_m": 0.0,
    "min_rotation_rad": 0.0,
    "max_interval_sec": 0.0,
    "covariance_mode": "fixed",
    "optimize_period_sec": 1000.0,  # no timer solve in a 3 s bag
}


def square_walk() -> tuple[np.ndarray, np.ndarray]:
    """True poses and drifting odometry of a walk around a 2.5 m square."""
    true = np.zeros((N, 3))
    odom = np.zeros((N, 3))
    for k in range(1, N):
        step = np.array([0.5, 0.0, math.pi / 2 if k % 5 == 0 else 0.0])
        true[k] = ref.compose(true[k - 1], step)
        odom[k] = ref.compose(odom[k - 1], step + np.array([0.01, 0.004, 0.012]))
    return true, odom


def write_bag(path: Path) -> tuple[np.ndarray, np.ndarray, int]:
    true, odom = square_walk()
    stamps = T0 + DT * np.arange(N, dtype=np.int64)
    z = ref.between(true[CLOSURE_FROM], true[CLOSURE_TO])
    closure_log = int(stamps[CLOSURE_TO]) + 1_000_000  # 1 ms after its newer state's odometry
    with bags.BagWriter(path) as writer:
        bags.write_streams(
            writer,
            [
                bags.odometry_stream("/odom", stamps, odom),
                bags.loop_closure_stream(
                    "/loop_closures",
                    [stamps[CLOSURE_FROM]],
                    [stamps[CLOSURE_TO]],
                    [z],
                    [LOOP_COV],
                    log_times_ns=[closure_log],
                ),
            ],
        )
    return odom, z, closure_log


def reference_graph(odom: np.ndarray, z_loop: np.ndarray, cfg: Config) -> PoseGraph:
    """The graph of the first ``len(odom)`` messages and the closure, built here."""
    graph = PoseGraph()
    graph.add_poses(odom, T0 + DT * np.arange(len(odom), dtype=np.int64))
    prior = np.diag(
        [cfg.first_pose_prior_sigma_xy_m**2] * 2 + [cfg.first_pose_prior_sigma_yaw_rad**2]
    )
    graph.add_prior(0, odom[0], ref.information(prior, odom[0, 2]))
    step = np.diag([cfg.fixed_sigma_x_m**2, cfg.fixed_sigma_y_m**2, cfg.fixed_sigma_yaw_rad**2])
    for k in range(1, len(odom)):
        z = ref.between(odom[k - 1], odom[k])
        graph.add_factor(k - 1, k, z, ref.information(step, z[2]), FactorKind.ODOMETRY)
    graph.add_factor(
        CLOSURE_FROM, CLOSURE_TO, z_loop, ref.information(LOOP_COV, z_loop[2]), FactorKind.LOOP
    )
    return graph


def batch_optimum(odom: np.ndarray, z_loop: np.ndarray, cfg: Config) -> np.ndarray:
    """:func:`reference_graph` solved to convergence by the batch Solver."""
    options = SolverOptions(max_iterations=200, rel_chi2_tol=1e-15, step_tol=1e-13)
    return Solver(options).solve(reference_graph(odom, z_loop, cfg)).poses_xyt


def run(
    tmp_path: Path, on_closure: bool, **extra
) -> tuple[dict, Path, np.ndarray, np.ndarray, int]:
    bag = tmp_path / "bag"
    odom, z, closure_log = write_bag(bag)
    params = tmp_path / "params.yaml"
    values = {**PARAMS, "optimize_on_loop_closure": on_closure, **extra}
    params.write_text(yaml.safe_dump({"/**": {"ros__parameters": values}}))
    out = tmp_path / "out"
    argv = [str(bag), "--out", str(out), "--params", str(params), "--no-plot", "--progress", "off"]
    assert replay.main(argv) == 0
    return json.loads((out / "report.json").read_text()), out, odom, z, closure_log


def messages_at(bag: Path, topic: str, log_ns: int) -> list:
    with AnyReader([bag]) as reader:
        conns = [c for c in reader.connections if c.topic == topic]
        return [
            reader.deserialize(d, c.msgtype)
            for c, t, d in reader.messages(connections=conns)
            if t == log_ns
        ]


def path_xyt(msg) -> tuple[np.ndarray, np.ndarray]:
    stamps = np.array(
        [p.header.stamp.sec * 10**9 + p.header.stamp.nanosec for p in msg.poses], np.int64
    )
    poses = np.array(
        [
            [
                p.pose.position.x,
                p.pose.position.y,
                ref.yaw_of_quaternion(
                    p.pose.orientation.x,
                    p.pose.orientation.y,
                    p.pose.orientation.z,
                    p.pose.orientation.w,
                ),
            ]
            for p in msg.poses
        ]
    )
    return stamps, poses


@pytest.mark.parametrize("solver_mode", ["batch", "incremental"])
def test_accepted_closure_is_solved_at_once_and_its_estimate_published(tmp_path, solver_mode):
    report, out, odom, z, closure_log = run(tmp_path, on_closure=True, solver_mode=solver_mode)
    solves = report["solves"]["per_solve"]
    assert [(s["trigger"], s["log_time_ns"]) for s in solves] == [
        ("loop_closure", closure_log),
        ("final", int(T0 + DT * (N - 1))),
    ]
    first = solves[0]
    assert first["applied"] and first["num_poses"] == CLOSURE_TO + 1
    # Right after the closure (same bag time): its echo, then the solved estimate.
    bag = out / "output_bag"
    assert len(messages_at(bag, ACCEPTED_TOPIC, closure_log)) == 1
    paths = messages_at(bag, PATH_TOPIC, closure_log)
    assert paths, "no Path published after the immediate solve"
    stamps, poses = path_xyt(paths[-1])
    assert stamps.tolist() == (T0 + DT * np.arange(CLOSURE_TO + 1)).tolist()
    cfg = Config.from_dict(PARAMS)
    want = batch_optimum(odom[: CLOSURE_TO + 1], z, cfg)
    if solver_mode == "batch":  # doc/backend.md: the batch optimum of the same graph to 1e-6
        np.testing.assert_allclose(poses[:, :2], want[:, :2], rtol=0, atol=1e-6)
        yaw_err = np.abs(np.angle(np.exp(1j * (poses[:, 2] - want[:, 2]))))
        assert yaw_err.max() < 1e-6
    else:  # doc/backend.md: an incremental tick is within 0.1 % chi2 of that graph's optimum
        graph = reference_graph(odom[: CLOSURE_TO + 1], z, cfg)
        best = solver.chi2(graph, want)
        assert best <= solver.chi2(graph, poses) <= 1.001 * best
    # The closure moved the estimate well away from the drifting odometry.
    assert np.abs(want[:, :2] - odom[: CLOSURE_TO + 1, :2]).max() > 0.1
    assert np.abs(poses[:, :2] - odom[: CLOSURE_TO + 1, :2]).max() > 0.1


def test_without_optimize_on_loop_closure_only_the_final_solve_runs(tmp_path):
    report, out, *_, closure_log = run(tmp_path, on_closure=False)
    solves = report["solves"]["per_solve"]
    assert [s["trigger"] for s in solves] == ["final"]
    assert len(messages_at(out / "output_bag", ACCEPTED_TOPIC, closure_log)) == 1


@pytest.mark.parametrize("on_closure", [True, False])
def test_final_estimate_is_the_batch_optimum_of_the_whole_bag(tmp_path, on_closure):
    _, out, odom, z, _ = run(tmp_path, on_closure=on_closure)
    stamps, poses = [], []
    for line in (out / "trajectory.tum").read_text().split("\n"):
        if line.strip() and not line.startswith("#"):
            t, x, y, _z, qx, qy, qz, qw = (float(v) for v in line.split()[:8])
            stamps.append(round(t * 1e9))
            poses.append([x, y, ref.yaw_of_quaternion(qx, qy, qz, qw)])
    poses = np.array(poses)
    assert stamps == (T0 + DT * np.arange(N)).tolist()
    want = batch_optimum(odom, z, Config.from_dict(PARAMS))
    np.testing.assert_allclose(poses[:, :2], want[:, :2], rtol=0, atol=1e-6)

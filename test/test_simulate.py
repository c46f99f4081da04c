"""Tests of the Manhattan-world simulator."""

import json

import numpy as np
import pytest

from posegraph_ros.core import se2
from posegraph_ros.core.g2o import read_graph
from posegraph_ros.core.graph import FactorKind
from posegraph_ros.offline.simulate import main, read_ground_truth, simulate_manhattan


def _arrays(sim):
    return [
        sim.poses_gt_xyt, sim.poses_init_xyt, sim.odometry_xyt, sim.stamps_ns, sim.factor_i,
        sim.factor_j, sim.factor_z_xyt, sim.factor_info, sim.factor_kind, sim.is_false,
    ]  # fmt: skip


def test_same_seed_same_output_other_seed_differs():
    a = simulate_manhattan(800, seed=5, false_fraction=0.2)
    b = simulate_manhattan(800, seed=5, false_fraction=0.2)
    c = simulate_manhattan(800, seed=6, false_fraction=0.2)
    for x, y in zip(_arrays(a), _arrays(b), strict=True):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a.poses_gt_xyt, c.poses_gt_xyt)


def test_ground_truth_is_a_manhattan_walk_inside_the_world():
    sim = simulate_manhattan(2000, seed=1, step_m=2.0, world_size=12)
    gt = sim.poses_gt_xyt
    moves = np.diff(gt[:, :2], axis=0)
    # One step along exactly one axis per pose.
    np.testing.assert_array_equal(np.sort(np.abs(moves), axis=1), np.tile([0.0, 2.0], (1999, 1)))
    quarter_turns = gt[:, 2] / (np.pi / 2)
    np.testing.assert_allclose(quarter_turns, np.round(quarter_turns), atol=1e-12)
    # Heading of pose k is the direction of the move that reached it.
    np.testing.assert_allclose(np.cos(gt[1:, 2]) * 2.0, moves[:, 0], atol=1e-12)
    np.testing.assert_allclose(np.sin(gt[1:, 2]) * 2.0, moves[:, 1], atol=1e-12)
    span = gt[:, :2].max(axis=0) - gt[:, :2].min(axis=0)
    assert np.all(span <= 2.0 * 11)
    np.testing.assert_array_equal(gt[0], [0.0, 0.0, 0.0])


def test_ground_truth_is_consistent_with_noiseless_odometry():
    sim = simulate_manhattan(1500, seed=2)
    gt = sim.poses_gt_xyt
    odo = sim.factor_kind == FactorKind.ODOMETRY
    np.testing.assert_array_equal(sim.factor_i[odo], np.arange(1499))
    np.testing.assert_array_equal(sim.factor_j[odo], np.arange(1, 1500))
    true_steps = se2.between(gt[:-1], gt[1:])
    # Chaining the true relative motions one by one reproduces the ground truth.
    pose = gt[0]
    for k in range(0, 1499, 1):
        pose = se2.compose(pose, true_steps[k])
    np.testing.assert_allclose(pose[:2], gt[-1, :2], atol=1e-9)
    # The measured odometry is that motion plus noise of the configured size.
    sigma = np.array(sim.params.odom_sigma_xyt)
    normalized = se2.between(true_steps, sim.factor_z_xyt[odo]) / sigma
    assert np.abs(normalized.mean(axis=0)).max() < 0.1
    np.testing.assert_allclose(normalized.std(axis=0), 1.0, rtol=0.1)
    np.testing.assert_array_equal(sim.factor_info[odo][0], np.diag(1.0 / sigma**2))


def test_initial_values_integrate_the_noisy_odometry():
    sim = simulate_manhattan(300, seed=3)
    np.testing.assert_array_equal(sim.poses_init_xyt[0], [0.0, 0.0, 0.0])
    pose = np.zeros(3)
    for k in range(299):
        pose = se2.t2v(se2.v2t(pose) @ se2.v2t(sim.odometry_xyt[k]))
        np.testing.assert_allclose(sim.poses_init_xyt[k + 1, :2], pose[:2], atol=1e-9)
        assert abs(se2.wrap_angle(sim.poses_init_xyt[k + 1, 2] - pose[2])) < 1e-9


def test_loop_closures_are_revisits_and_false_ones_are_not():
    sim = simulate_manhattan(3000, seed=4, false_fraction=0.3)
    gt = sim.poses_gt_xyt
    true_loop = sim.loop_mask & ~sim.is_false
    i, j = sim.factor_i[true_loop], sim.factor_j[true_loop]
    assert true_loop.sum() > 100
    np.testing.assert_allclose(gt[i, :2], gt[j, :2], atol=1e-9)
    assert np.all(j - i >= sim.params.min_loop_gap)
    # Measured = true relative pose plus noise: no component beyond 5 sigma.
    noise = se2.between(se2.between(gt[i], gt[j]), sim.factor_z_xyt[true_loop])
    assert np.all(np.abs(noise) < 5.0 * np.array(sim.params.loop_sigma_xyt))
    fi, fj = sim.factor_i[sim.is_false], sim.factor_j[sim.is_false]
    assert np.all(np.linalg.norm(gt[fi, :2] - gt[fj, :2], axis=1) >= 2.0 * sim.params.step_m)
    assert np.all(fj - fi >= sim.params.min_loop_gap)
    assert not np.any(sim.is_false & ~sim.loop_mask)


@pytest.mark.parametrize("fraction", [0.0, 0.1, 0.3, 0.5])
def test_false_fraction_is_respected(fraction):
    sim = simulate_manhattan(2000, seed=7, false_fraction=fraction)
    n_true = int((sim.loop_mask & ~sim.is_false).sum())
    assert int(sim.is_false.sum()) == round(fraction * n_true)


def test_every_revisit_becomes_a_closure_with_probability_one():
    sim = simulate_manhattan(400, seed=8, loop_probability=1.0, max_loops_per_pose=3)
    gt = sim.poses_gt_xyt
    # Brute force: for each pose, its last three earlier visits of the same cell.
    expected = set()
    same_cell = np.linalg.norm(gt[:, None, :2] - gt[None, :, :2], axis=2) < 1e-9
    for j in range(400):
        same = np.flatnonzero(same_cell[j, :j]).tolist()
        expected |= {(i, j) for i in same[-3:] if j - i >= sim.params.min_loop_gap}
    loops = sim.loop_mask
    got = set(zip(sim.factor_i[loops].tolist(), sim.factor_j[loops].tolist(), strict=True))
    assert got == expected


def test_factors_in_online_order_and_stamps_at_rate():
    sim = simulate_manhattan(500, seed=9, rate_hz=4.0, false_fraction=0.2)
    assert np.all(np.diff(sim.factor_j) >= 0)
    np.testing.assert_array_equal(np.diff(sim.stamps_ns), 250_000_000)
    assert sim.stamps_ns[0] == sim.params.start_stamp_ns


def test_hundred_thousand_poses():
    sim = simulate_manhattan(100_000, seed=0, false_fraction=0.1)
    assert sim.poses_gt_xyt.shape == (100_000, 3)
    assert sim.loop_mask.sum() > 10_000


def test_cli_writes_graph_ground_truth_and_sidecar(tmp_path, capsys):
    out = tmp_path / "sim.g2o"
    code = main([str(out), "--poses", "600", "--seed", "3", "--false-fraction", "0.2"])
    assert code == 0
    assert "600 poses" in capsys.readouterr().out
    sim = simulate_manhattan(600, seed=3, false_fraction=0.2)
    data = read_graph(out)
    np.testing.assert_array_equal(data.graph.poses_xyt[:, :2], sim.poses_init_xyt[:, :2])
    np.testing.assert_array_equal(data.graph.factor_i, sim.factor_i)
    np.testing.assert_array_equal(data.graph.factor_z_xyt, sim.factor_z_xyt)
    stamps, poses, sidecar = read_ground_truth(tmp_path / "sim_gt.txt")
    np.testing.assert_array_equal(stamps, sim.stamps_ns)
    np.testing.assert_allclose(poses, sim.poses_gt_xyt, atol=1e-12)
    assert sidecar["false_loop_closure_edges"] == np.flatnonzero(sim.is_false).tolist()
    assert sidecar["graph_file"] == "sim.g2o"
    assert json.loads((tmp_path / "sim_gt.json").read_text())["num_poses"] == 600


def test_cli_rejects_bad_parameters(tmp_path, capsys):
    assert main([str(tmp_path / "x.g2o"), "--poses", "1"]) == 2
    assert "num_poses" in capsys.readouterr().err
    assert not (tmp_path / "x.g2o").exists()


def test_cli_bag_output_matches_the_graph(tmp_path):
    from posegraph_ros.offline.bags import read_messages

    out = tmp_path / "sim.g2o"
    bag = tmp_path / "sim_bag"
    assert (
        main(
            [
                str(out),
                "--poses",
                "120",
                "--seed",
                "4",
                "--false-fraction",
                "0.2",
                "--bag",
                str(bag),
            ]
        )
        == 0
    )
    data = read_graph(out)
    counts = {}
    for topic, _type, _t, _msg in read_messages(bag):
        counts[topic] = counts.get(topic, 0) + 1
    n_loops = int((data.graph.factor_kind == FactorKind.LOOP).sum())
    assert counts["/odom"] == data.graph.num_poses
    assert counts["/ground_truth"] == data.graph.num_poses
    assert counts["/loop_closures"] == n_loops

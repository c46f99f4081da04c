"""The incremental online solver against the batch Solver (not timed)."""

from __future__ import annotations

import logging
import weakref

import numpy as np
import pytest

from posegraph_ros.bench.solver import load_dataset
from posegraph_ros.core import (
    bayes_tree,
    factors,
    front_kernels,
    incremental_kernels,
    linear,
    marginals,
)
from posegraph_ros.core.graph import FactorKind, PoseGraph
from posegraph_ros.core.incremental import IncrementalOptions, IncrementalSolver
from posegraph_ros.core.incremental_blocks import measurement_columns
from posegraph_ros.core.solver import Solver, SolverOptions
from posegraph_ros.offline.online_stream import stream_ticks
from posegraph_ros.offline.simulate import simulate_manhattan

EXACT = SolverOptions(rel_chi2_tol=1e-10, max_iterations=100)
TICK_BOUND = 1e-3  # every tick within 0.1 % chi2 of that tick's optimum


def _stream(graph: PoseGraph, solver: IncrementalSolver, check_every: int, per_tick: int = 10):
    """Run ``solver`` tick by tick; compare sampled ticks with a batch solve from there.

    Returns:
        ``(worst relative chi2 gap, ticks checked, last tick's graph)``.
    """
    reference = Solver(EXACT)
    worst, checked, last = 0.0, 0, None
    for n_tick, tick in enumerate(stream_ticks(graph, per_tick)):
        g = tick.graph
        last = g
        if g.num_factors == 0:
            continue
        result = solver.solve(g, g.poses_xyt.copy())
        assert result.success, result.reason
        assert result.final_chi2 <= result.initial_chi2 * (1 + 1e-9) + 1e-9
        g.set_poses(result.poses_xyt)
        if n_tick % check_every == 0 or tick.first_new_pose + per_tick >= graph.num_poses:
            optimum = reference.solve(g, result.poses_xyt.copy())
            assert optimum.reason in ("rel_chi2", "step"), optimum.reason
            gap = (result.final_chi2 - optimum.final_chi2) / max(optimum.final_chi2, 1e-12)
            worst = max(worst, gap)
            checked += 1
    return worst, checked, last


def _solved_ticks(graph: PoseGraph, solver: IncrementalSolver, per_tick: int = 10):
    """Each tick's graph and result, the graph's poses set to the result (as the back end does)."""
    for tick in stream_ticks(graph, per_tick):
        g = tick.graph
        if not g.num_factors:
            continue
        result = solver.solve(g, g.poses_xyt.copy())
        g.set_poses(result.poses_xyt)
        yield g, result


@pytest.mark.parametrize(
    ("name", "check_every", "updates_per_tick"),
    # Tree updates (rounds) per tick: before the signed model test and the
    # deferral of what is still stale to the next tick, 2.57 / 1.73 / 1.73 / 1.57.
    [("m3500.g2o", 10, 1.8), ("intel.g2o", 4, 1.35), ("mit.g2o", 2, 1.6), ("csail.g2o", 3, 1.5)],
)
def test_dataset_streams_stay_within_a_tenth_percent(
    graphs_dir, name, check_every, updates_per_tick
):
    graph = load_dataset(graphs_dir / name)
    solver = IncrementalSolver(EXACT)
    worst, checked, _ = _stream(graph, solver, check_every)
    assert checked >= 10
    assert worst <= TICK_BOUND, f"{name}: a tick was {worst:.3g} above its optimum"
    # Some ticks ran incrementally (on closure-dense M3500 most rebuild: cheaper there)
    # and none needed the batch fallback.
    assert solver.ticks > 0 and solver.rebuilds < 0.9 * solver.ticks
    assert solver.fallbacks == 0
    assert solver.updates <= updates_per_tick * solver.ticks, (solver.updates, solver.ticks)
    assert solver.refactors > 0  # later rounds refactored the tree in place


@pytest.mark.parametrize("kernel", ["none", "cauchy"])
def test_kept_costs_and_model_errors_equal_full_evaluations(graphs_dir, kernel):
    """The per-factor values kept between ticks are those of a whole-graph evaluation."""
    graph = load_dataset(graphs_dir / "intel.g2o")
    options = SolverOptions(rel_chi2_tol=1e-10, max_iterations=100, robust_kernel=kernel)
    solver = IncrementalSolver(options)
    checked = 0
    for n_tick, tick in enumerate(stream_ticks(graph, 10)):
        g = tick.graph
        if not g.num_factors:
            continue
        result = solver.solve(g, g.poses_xyt.copy())
        g.set_poses(result.poses_xyt)
        state = solver._state
        if n_tick % 20 or state is None:
            continue
        # Costs: the robust cost and weights of every factor at the returned poses.
        full = factors.evaluate(solver_structure(g), factors.measurements_of(g), _ext(g), options)
        assert result.final_chi2 == pytest.approx(full.cost, rel=1e-10)
        np.testing.assert_allclose(solver._costs.chi2, full.factor_chi2, rtol=1e-9, atol=1e-12)
        if kernel != "none":
            np.testing.assert_allclose(result.loop_weights, full.weights, rtol=1e-9, atol=1e-12)
            checked += 1
            continue
        # Model errors (recomputed where deltas moved since the last check): the
        # numba kernel over every tree factor at the state's deltas.
        tree = state.tree
        kept = np.abs(
            state.model.check(
                tree, state.graph_factor, state.delta, state.lin_chi2, full.factor_chi2
            )
        )
        expected = front_kernels.model_errors(
            tree.fa, tree.fb, state.graph_factor, state.pose_of_var, state.delta,
            state.lin_chi2, solver._costs.chi2, tree.ga, tree.gb, tree.haa, tree.hbb, tree.hab,
        )  # fmt: skip
        np.testing.assert_allclose(kept, expected, rtol=1e-7, atol=1e-10)
        checked += 1
    assert checked >= 5


@pytest.mark.parametrize(("name", "poses"), [("intel.g2o", None), ("m3500.g2o", 1500)])
def test_listed_sweeps_keep_the_values_of_a_full_evaluation_bit_for_bit(graphs_dir, name, poses):
    """After every tick, the kept chi2 and model errors are exactly a full recomputation's.

    The sweeps compare only the rows the solver noted as written; a write it did
    not note would leave a stale value here.
    """
    graph = load_dataset(graphs_dir / name)
    if poses is not None:
        graph = _first_poses(graph, poses)
    solver = IncrementalSolver(EXACT)
    for g, _ in _solved_ticks(graph, solver):
        state, costs = solver._state, solver._costs
        if state is None:
            continue
        fi = solver._fi_ext
        now = np.vstack([state.ref[:-1] + state.delta[:-1], np.zeros((1, 3))])
        z2, zr0, zr1, _, *omega = measurement_columns(solver._meas)
        full = np.zeros(fi.shape[0])
        incremental_kernels.chi2_into(
            np.arange(fi.shape[0]), fi, g.factor_j, now, z2, zr0, zr1, *omega, full
        )
        np.testing.assert_array_equal(costs.chi2, full)
        tree, model = state.tree, state.model
        kept = model.check(
            tree, state.graph_factor, state.delta, state.lin_chi2, costs.chi2, state.var_of
        ).copy()
        recomputed = np.zeros(model.t)
        incremental_kernels.model_errors_into(
            np.arange(model.t), model.pose_a, model.pose_b, state.graph_factor, state.delta,
            state.lin_chi2, costs.chi2, tree.ga, tree.gb, tree.haa, tree.hbb, tree.hab,
            recomputed,
        )  # fmt: skip
        np.testing.assert_array_equal(kept, recomputed)
    # The listed sweeps ran (closure-free stretches move only the new end of the map).
    assert solver._costs.listed > 0 and solver._state.model.listed > 0


def _first_poses(graph: PoseGraph, n: int) -> PoseGraph:
    """The subgraph of poses ``0..n-1`` and the factors among them."""
    keep = np.zeros(graph.num_poses, dtype=bool)
    keep[:n] = True
    out = graph.copy()
    out.remove_poses(keep)
    return out


@pytest.mark.parametrize("far", [False, True])  # all angles in range; some far out of it
def test_the_returned_estimate_wraps_free_angles_as_wrap_angle_does(far):
    from posegraph_ros.core import se2

    rng = np.random.default_rng(5)
    ref, delta = rng.uniform(-3.0, 3.0, (41, 3)), rng.uniform(-0.1, 0.1, (41, 3))
    ref[5, 2], delta[5, 2] = -np.pi, 0.0  # -pi is wrapped to +pi
    if far:
        ref[9, 2], ref[12, 2], ref[20, 2] = 25.0, -40.0, 3.0 * np.pi
    fixed = np.zeros(40, dtype=bool)
    fixed[[0, 7]] = True
    poses, returned = np.empty((40, 3)), np.empty((40, 3))
    incremental_kernels.estimate_into(ref, delta, fixed, poses, returned)
    expected = ref[:40] + delta[:40]
    wrapped = se2.wrap_angle(expected[:, 2])
    expected[~fixed, 2] = wrapped[~fixed]  # held poses keep their angle
    np.testing.assert_array_equal(poses, expected)
    np.testing.assert_array_equal(returned, expected)


def solver_structure(graph: PoseGraph):
    """The factor ends the kernels read (priors on the world row ``N``)."""

    class Ends:
        fi = np.where(graph.factor_kind == FactorKind.PRIOR, graph.num_poses, graph.factor_i)
        fj = graph.factor_j
        loop_mask = graph.factor_kind == FactorKind.LOOP

    return Ends()


def _ext(graph: PoseGraph) -> np.ndarray:
    return np.vstack([graph.poses_xyt, np.zeros((1, 3))])


def test_exact_solve_is_the_batch_optimum(graphs_dir):
    graph = load_dataset(graphs_dir / "intel.g2o")
    solver = IncrementalSolver(EXACT)
    for tick in stream_ticks(graph, 50):
        result = solver.solve(tick.graph, tick.graph.poses_xyt.copy())
        tick.graph.set_poses(result.poses_xyt)
    final = tick.graph
    exact = solver.solve(final, final.poses_xyt.copy(), exact=True)
    batch = Solver(EXACT).solve(final, final.poses_xyt.copy())
    assert exact.reason in ("rel_chi2", "step")
    assert abs(exact.final_chi2 - batch.final_chi2) <= 1e-6 * batch.final_chi2
    np.testing.assert_allclose(exact.poses_xyt, batch.poses_xyt, atol=1e-6)


def test_manhattan_stream_with_rebuilds_by_limit():
    """Small limits force every kind of rebuild; the bound still holds."""
    sim = simulate_manhattan(1500, seed=3)
    graph = sim.to_graph()
    graph.set_fixed([0])
    solver = IncrementalSolver(EXACT, IncrementalOptions(max_new_poses=60, max_touched_poses=20))
    worst, _, _ = _stream(graph, solver, check_every=5)
    assert worst <= TICK_BOUND
    assert solver.rebuild_reasons.get("new poses limit", 0) > 0
    assert solver.rebuild_reasons.get("touched poses limit", 0) > 0
    assert solver.fallbacks == 0


def _grown(n: int = 300, seed: int = 1) -> tuple[PoseGraph, IncrementalSolver]:
    """A solver that has run the ticks of a small simulation (state kept)."""
    sim = simulate_manhattan(n, seed=seed)
    graph = sim.to_graph()
    graph.set_fixed([0])
    solver = IncrementalSolver(EXACT)
    for tick in stream_ticks(graph, 10):
        if tick.graph.num_factors:
            result = solver.solve(tick.graph, tick.graph.poses_xyt.copy())
            tick.graph.set_poses(result.poses_xyt)
    return tick.graph, solver


def test_bad_update_falls_back_to_batch_with_a_warning(monkeypatch, caplog):
    graph, solver = _grown()
    graph.add_pose(graph.poses_xyt[-1])
    graph.add_factor(graph.num_poses - 2, graph.num_poses - 1, [0.0, 0.0, 0.0], np.eye(3))

    def not_positive_definite(*_args, **_kwargs):
        raise linear.NotPositiveDefiniteError("injected")

    monkeypatch.setattr(solver, "_reduced_step", not_positive_definite)
    with caplog.at_level(logging.WARNING, logger="posegraph_ros.core.incremental"):
        result = solver.solve(graph, graph.poses_xyt.copy())
    assert solver.fallbacks == 1
    assert any("batch solve of the whole graph" in r.getMessage() for r in caplog.records)
    batch = Solver(EXACT).solve(graph, graph.poses_xyt.copy())
    assert result.success
    assert abs(result.final_chi2 - batch.final_chi2) <= 1e-6 * batch.final_chi2
    # The next tick rebuilds and runs incrementally again.
    monkeypatch.undo()
    graph.set_poses(result.poses_xyt)
    graph.add_pose(graph.poses_xyt[-1])
    graph.add_factor(graph.num_poses - 2, graph.num_poses - 1, [0.1, 0.0, 0.0], np.eye(3))
    again = solver.solve(graph, graph.poses_xyt.copy())
    assert again.linear_solver == "incremental" and solver.fallbacks == 1


def test_step_raising_chi2_falls_back(monkeypatch):
    graph, solver = _grown()
    graph.add_pose(graph.poses_xyt[-1])
    graph.add_factor(graph.num_poses - 2, graph.num_poses - 1, [0.0, 0.0, 0.0], np.eye(3))
    real_step = solver._reduced_step

    def overshooting(*args, **kwargs):
        real_step(*args, **kwargs)
        solver._state.delta[:-1] += 5.0  # a corrupted update

    monkeypatch.setattr(solver, "_reduced_step", overshooting)
    result = solver.solve(graph, graph.poses_xyt.copy())
    assert solver.fallbacks == 1 and result.success
    batch = Solver(EXACT).solve(graph, graph.poses_xyt.copy())
    assert abs(result.final_chi2 - batch.final_chi2) <= 1e-6 * batch.final_chi2


def test_structure_changes_rebuild_the_state():
    graph, solver = _grown()
    before = solver.rebuilds
    # A removed loop closure (as a load of an edited graph would give).
    keep = np.ones(graph.num_factors, dtype=bool)
    keep[np.flatnonzero(graph.factor_kind == FactorKind.LOOP)[-1]] = False
    graph.remove_factors(keep)
    result = solver.solve(graph, graph.poses_xyt.copy())
    assert solver.rebuilds == before + 1
    assert solver.rebuild_reasons["structure or estimate changed"] >= 1
    graph.set_poses(result.poses_xyt)
    # An estimate other than the one returned (a reset or load hands in new values).
    moved = graph.poses_xyt.copy()
    moved[5] += 0.3
    result = solver.solve(graph, moved)
    assert solver.rebuilds == before + 2
    batch = Solver(EXACT).solve(graph, moved)
    assert result.final_chi2 <= batch.final_chi2 * (1 + TICK_BOUND)
    # invalidate() (parameter change, clock jump) forces it too.
    graph.set_poses(result.poses_xyt)
    solver.invalidate()
    solver.solve(graph, graph.poses_xyt.copy())
    assert solver.rebuilds == before + 3


def test_a_dropped_tree_is_freed_before_the_next_one_is_built(monkeypatch):
    """No reference keeps an old tree (its fronts: 800 MB at 100,000 poses) alive."""
    graph, solver = _grown()
    old = weakref.ref(solver._state.tree)
    solver.invalidate()
    assert old() is None, "invalidate() left the tree referenced"
    solver.solve(graph, graph.poses_xyt.copy())  # a rebuild
    # A rebuild on a structure change: the old tree is gone when the new one starts.
    old = weakref.ref(solver._state.tree)
    alive_at_build = []
    real_init = bayes_tree.BayesTree.__init__

    def init(tree, *args, **kwargs):
        alive_at_build.append(old() is not None)
        real_init(tree, *args, **kwargs)

    monkeypatch.setattr(bayes_tree.BayesTree, "__init__", init)
    keep = np.ones(graph.num_factors, dtype=bool)
    keep[np.flatnonzero(graph.factor_kind == FactorKind.LOOP)[-1]] = False
    graph.remove_factors(keep)
    solver.solve(graph, graph.poses_xyt.copy())
    assert alive_at_build == [False]
    # The final exact solve of a replay: the batch factor is not made next to the tree.
    old = weakref.ref(solver._state.tree)
    solver.solve(graph, graph.poses_xyt.copy(), exact=True)
    assert old() is None


@pytest.mark.parametrize("kernel", ["dcs", "cauchy", "huber"])
def test_robust_kernels_stream_within_bound(kernel):
    sim = simulate_manhattan(800, seed=5, false_fraction=0.1)
    graph = sim.to_graph()
    graph.set_fixed([0])
    options = SolverOptions(rel_chi2_tol=1e-10, max_iterations=100, robust_kernel=kernel)
    solver = IncrementalSolver(options)
    reference = Solver(options)
    worst = 0.0
    for n_tick, tick in enumerate(stream_ticks(graph, 10)):
        g = tick.graph
        if not g.num_factors:
            continue
        result = solver.solve(g, g.poses_xyt.copy())
        assert result.loop_weights is not None and result.loop_weights.shape == (g.num_factors,)
        g.set_poses(result.poses_xyt)
        if n_tick % 4 == 0:
            optimum = reference.solve(g, result.poses_xyt.copy())
            worst = max(worst, (result.final_chi2 - optimum.final_chi2) / optimum.final_chi2)
    assert worst <= TICK_BOUND
    # The false closures end down-weighted, as with the batch solver.
    loops = sim.loop_mask
    assert np.median(result.loop_weights[loops & sim.is_false]) < 0.5


def test_tail_marginal_matches_the_exact_marginal():
    graph, solver = _grown(400)
    graph.add_poses(graph.poses_xyt[-1:])
    n = graph.num_poses
    graph.add_factor(n - 2, n - 1, [1.0, 0.0, 0.1], np.diag([400.0, 400.0, 1e4]))
    graph.add_factor(n - 50, n - 1, [0.0, 0.0, 0.0], np.diag([100.0, 100.0, 1e3]))
    result = solver.solve(graph, graph.poses_xyt.copy())
    assert result.linear_solver == "incremental"
    ours = solver.pose_marginal(n - 1)
    exact = marginals.pose_marginal(graph, result.poses_xyt, n - 1)
    assert ours is not None
    # H at the tick's linearization point (the iterate before the step, frozen
    # factors at theta0), not at the result: close, not equal, after a large
    # correction like this closure's (the batch solver's marginal is the same kind).
    rel = np.linalg.norm(ours - exact) / np.linalg.norm(exact)
    assert rel <= 2e-3, rel
    assert np.all(np.linalg.eigvalsh(ours) > 0)


def test_a_fresh_ordering_comes_once_the_updates_cost_reorder_factor_rebuilds():
    graph = simulate_manhattan(1200, seed=3).to_graph()
    counts = {}
    for factor in (3.0, 1e9):
        solver = IncrementalSolver(EXACT, IncrementalOptions(reorder_factor=factor))
        rebuild_work, spent = [], []
        original = solver._reordering_pays

        def pays(state, original=original, rebuild_work=rebuild_work, spent=spent):
            answer = original(state)
            if answer:  # the account that made it rebuild
                rebuild_work.append(state.rebuild_work)
                spent.append(state.work_since)
            return answer

        solver._reordering_pays = pays
        worst, _, _ = _stream(graph, solver, 25)
        assert worst <= TICK_BOUND
        counts[factor] = solver.rebuild_reasons.get("reordering pays", 0)
        for done, cost in zip(spent, rebuild_work, strict=True):
            assert done > factor * cost > 0.0
    assert counts[3.0] >= 3
    assert counts[1e9] == 0


def test_a_reordering_that_did_not_pay_doubles_the_factor_and_one_that_paid_resets_it():
    graph = simulate_manhattan(300, seed=4).to_graph()
    solver = IncrementalSolver(EXACT, IncrementalOptions(reorder_factor=3.0, reorder_min_ticks=5))
    _stream(graph, solver, 1000)
    state = solver._state
    assert state is not None
    solver._reorder_factor = 3.0  # whatever the stream's rebuilds made of it
    for before, after, expect in ((10.0, 12.0, 6.0), (10.0, 11.0, 12.0), (10.0, 4.0, 3.0)):
        state.reordered, state.tick_work = True, []
        solver._work_before = before
        for _ in range(5):
            solver._account_tick(state, after)
        assert solver._reorder_factor == expect, (before, after)
    # Ticks on a tree the rule did not make (a rebuild for another reason) judge nothing.
    state.reordered, state.tick_work = False, []
    for _ in range(5):
        solver._account_tick(state, 50.0)
    assert solver._reorder_factor == 3.0
    # Only the first and the latest ticks are kept.
    for _ in range(40):
        solver._account_tick(state, 1.0)
    assert len(state.tick_work) <= 15 and state.tick_work[:5] == [50.0] * 5


def test_the_marginal_check_agrees_with_the_eigenvalues():
    from posegraph_ros.core.incremental import _positive_definite

    rng = np.random.default_rng(11)
    for _ in range(2000):
        a = rng.normal(size=(3, 3))
        block = a @ a.T + rng.choice([-1.0, 0.0, 0.5]) * np.eye(3)
        lowest = np.linalg.eigvalsh(block).min()
        if abs(lowest) < 1e-9:
            continue  # at the boundary either answer is a rounding
        assert _positive_definite(block) == (lowest > 0.0)
    nan = np.eye(3)
    nan[2, 1] = np.nan
    assert not _positive_definite(nan)
    assert not _positive_definite(np.diag([1.0, -1e-12, 1.0]))


def _appended(case: str) -> bool:
    """incremental_kernels.appended_to on a seen state and a graph edited as ``case`` says."""
    rng = np.random.default_rng(3)
    n, m = 8, 10
    key_fi, key_fj = rng.integers(0, n, m), rng.integers(0, n, m)
    key_kind = np.zeros(m, dtype=np.int8)
    key_fixed = np.zeros(n, dtype=bool)
    returned = rng.normal(size=(n, 3))
    fi, fj = np.append(key_fi, [7, 8]), np.append(key_fj, [8, 9])  # two factors appended
    kind, fixed = np.append(key_kind, [0, 1]).astype(np.int8), np.zeros(n + 2, dtype=bool)
    initial = np.vstack([returned, rng.normal(size=(2, 3))])  # two poses appended
    anchored = case.startswith("anchored")
    if case == "fi":
        fi[3] += 1
    elif case == "fj":
        fj[9] += 1
    elif case == "kind":
        kind[0] = 1
    elif case == "initial":
        initial[4, 2] = np.nextafter(initial[4, 2], 9.0)  # one bit
    elif case in ("fixed old", "anchored fixed"):
        fixed[2] = True
    elif case == "fixed new":
        fixed[n] = True
    elif case == "anchored prior":
        kind[-1] = int(FactorKind.PRIOR)
    elif case == "fewer factors":
        fi, fj, kind = fi[: m - 1], fj[: m - 1], kind[: m - 1]
    elif case == "fewer poses":
        fixed, initial = fixed[: n - 1], initial[: n - 1]
    return bool(
        incremental_kernels.appended_to(
            fi, fj, kind, fixed, initial, key_fi, key_fj, key_kind, key_fixed, returned,
            anchored, int(FactorKind.PRIOR),
        )
    )  # fmt: skip


def test_appended_to_accepts_appends_and_rejects_every_edit():
    assert _appended("appended") and _appended("anchored appended")
    for case in (
        "fi", "fj", "kind", "initial", "fixed old", "fixed new", "anchored fixed",
        "anchored prior", "fewer factors", "fewer poses",
    ):  # fmt: skip
        assert not _appended(case), case


def _moved_and_relinearized(skip: int) -> tuple[int, int]:
    """(moved poses relinearized by the next tick, moved poses left) over a stream.

    A pose moved when its delta exceeds ``relinearize_threshold`` after a tick;
    it was relinearized when the next tick (no rebuild) moved its ``ref``.
    """
    graph = simulate_manhattan(800, seed=2).to_graph()
    solver = IncrementalSolver(EXACT, IncrementalOptions(relinearize_skip=skip))
    taken = left = 0
    for tick in stream_ticks(graph, 10):
        if not tick.graph.num_factors:
            continue
        state, rebuilds = solver._state, solver.rebuilds
        if state is not None:
            n = state.ref.shape[0] - 1
            moved = np.flatnonzero(np.abs(state.delta[:n]).max(axis=1) > 0.1)
            ref = state.ref[moved].copy()
        result = solver.solve(tick.graph, tick.graph.poses_xyt.copy())
        tick.graph.set_poses(result.poses_xyt)
        if state is not None and solver.rebuilds == rebuilds and solver._state is state:
            redone = (state.ref[moved] != ref).any(axis=1)
            taken, left = taken + int(redone.sum()), left + int((~redone).sum())
    return taken, left


def test_relinearize_skip_sets_when_moved_poses_are_relinearized_at_a_ticks_start():
    taken, left = _moved_and_relinearized(1)  # every tick, as iSAM2 with relinearizeSkip 1
    assert taken > 0 and left == 0
    taken, left = _moved_and_relinearized(0)  # the default: the model test alone
    assert left > 0


def test_tree_ends_into_gives_each_factor_its_free_ends_in_the_tree_orientation():
    rng = np.random.default_rng(12)
    n, m, lo = 40, 300, 25
    # Poses 3, 7 and 19 held (no variable); the world row n has none either.
    var_of = np.full(n + 1, -1, dtype=np.int64)
    free = np.setdiff1d(np.arange(n), [3, 7, 19])
    var_of[free] = np.arange(free.size)
    pose_of_var = free.astype(np.int64)
    fi_ext = rng.integers(0, n + 1, m)  # n: a prior's world row
    fj = rng.integers(0, n, m)
    fj[::17] = fi_ext[::17]  # self-loops
    out = [np.full(m - lo, -9, dtype=np.int64) for _ in range(6)]
    a, b, pose_a, pose_b, tree_factor, graph_factor = out
    k = incremental_kernels.tree_ends_into(
        fi_ext, fj, lo, var_of, pose_of_var, 1000, a, b, pose_a, pose_b, tree_factor, graph_factor
    )
    f = np.arange(lo, m)
    vi, vj = var_of[fi_ext[f]], var_of[fj[f]]
    vi, vj = np.where(fi_ext[f] == fj[f], -1, vi), np.where(fi_ext[f] == fj[f], -1, vj)
    has = (vi >= 0) | (vj >= 0)
    want_a = np.where(vi >= 0, vi, vj)[has]
    want_b = np.where((vi >= 0) & (vj >= 0), vj, -1)[has]
    assert k == has.sum() and 0 < k < m - lo
    assert np.array_equal(a[:k], want_a) and np.array_equal(b[:k], want_b)
    assert np.array_equal(pose_a[:k], pose_of_var[want_a])
    assert np.array_equal(
        pose_b[:k], np.where(want_b >= 0, pose_of_var[want_b], pose_of_var[want_a])
    )
    assert np.array_equal(graph_factor[:k], f[has])
    assert np.array_equal(tree_factor, np.where(has, 1000 + np.cumsum(has) - 1, -1))


def test_a_fresh_ordering_is_made_on_the_kept_state():
    """The rule's and the new-poses limit's reorderings keep the state, its tree and costs."""
    graph = simulate_manhattan(600, seed=8).to_graph()
    solver = IncrementalSolver(EXACT, IncrementalOptions(max_new_poses=80))
    states, trees = set(), set()
    reference = Solver(EXACT)
    worst = 0.0
    for g, result in _solved_ticks(graph, solver):
        states.add(id(solver._state))
        trees.add(id(solver._state.tree))
        if solver.rebuild_reasons.get("new poses limit", 0) and len(states) == 1:
            optimum = reference.solve(g, result.poses_xyt.copy()).final_chi2
            worst = max(worst, (result.final_chi2 - optimum) / optimum)
    assert solver.rebuild_reasons.get("new poses limit", 0) >= 5
    assert solver.rebuild_reasons.get("no state", 0) == 1
    assert len(states) == 1 and len(trees) == 1  # one state for the whole stream
    assert 0.0 <= worst <= TICK_BOUND  # ticks after the reorderings were checked
    assert solver.fallbacks == 0

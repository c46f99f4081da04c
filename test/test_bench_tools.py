"""The benchmark tools' own behaviour (what they run and report), not their timings."""

from __future__ import annotations

import pytest

from posegraph_ros.bench import online as bench_online
from posegraph_ros.bench import replay as bench_replay
from posegraph_ros.bench.replay import REPO_BAGS as REPO_BAGS_DIR
from posegraph_ros.offline import bags
from posegraph_ros.offline.simulate import simulate_manhattan


def test_bench_online_time_limit_stops_the_stream_and_says_so() -> None:
    # A 0 s limit: the first tick runs, the check before the second stops the stream.
    record = bench_online.run_graph(
        "mit", per_tick=10, samples=2, factorization=None, time_limit_s=0.0, use_isam=False
    )
    assert record["ticks"] == 1
    assert record["streamed_poses"] == 10
    assert record["poses"] == 808  # mit.g2o's poses: the whole stream was not run
    assert record["stopped_by_time_limit"] is True
    assert "isam_total_s" not in record  # --no-isam
    assert record["wall_s"] > 0.0
    assert "10 of 808 (time limit)" in bench_online.format_row(record)


def test_bench_online_row_shows_isam_update_plus_estimate() -> None:
    # A record as run_graph writes it with GTSAM (values chosen here, not computed by the tool).
    record = bench_online.run_graph(
        "mit", per_tick=400, samples=0, factorization=None, use_isam=False
    )
    record.update(
        isam_factorization="QR",
        isam_total_s=1.0,
        isam_estimate_total_s=0.5,
        isam_ticks={"median_ms": 1.0, "max_ms": 2.0},
        isam_last10={"median_ms": 1.0, "max_ms": 2.0},
        isam_final_chi2=40.0,
        isam_worst_gap=0.01,
        ratio=3.0,
        ratio_with_estimate=2.0,
    )
    row = bench_online.format_row(record)
    cells = [c.strip() for c in row.strip("|").split("|")]
    header = [
        c.strip() for c in bench_online.format_rows([record]).splitlines()[0].strip("|").split("|")
    ]
    assert len(cells) == len(header) == 12
    assert cells[header.index("iSAM2 total")] == "1.00 s (QR)"
    assert cells[header.index("iSAM2 update + estimate (ratio)")] == "1.50 s (2.00×)"


def test_bench_online_first_tick_carries_the_requested_poses() -> None:
    record = bench_online.run_graph(
        "mit", per_tick=50, samples=0, factorization=None, use_isam=False, first_tick_poses=700
    )
    # 808 poses: one tick of 700, then 50 + 50 + 8.
    assert record["ticks"] == 4
    assert record["streamed_poses"] == 808
    assert record["first_tick_poses"] == 700
    assert "(first 700 in ticks of ≤ 10000)" in bench_online.format_row(record)


def test_bench_online_warm_up_comes_in_bounded_ticks(monkeypatch) -> None:
    monkeypatch.setattr(bench_online, "WARM_TICK_POSES", 300)
    record = bench_online.run_graph(
        "mit", per_tick=50, samples=0, factorization=None, use_isam=False, first_tick_poses=700
    )
    # 300 + 300 + 100 (the warm-up), then 50 + 50 + 8.
    assert record["ticks"] == 6
    assert record["streamed_poses"] == 808


def test_bench_online_without_limit_streams_everything() -> None:
    record = bench_online.run_graph(
        "mit", per_tick=100, samples=2, factorization=None, use_isam=False
    )
    assert record["streamed_poses"] == record["poses"] == 808
    assert record["ticks"] == 9
    assert record["stopped_by_time_limit"] is False
    assert len(record["ours_gaps"]) == 2  # the first and the last tick


def test_bench_online_zero_samples_runs_no_reference_solve() -> None:
    record = bench_online.run_graph(
        "mit", per_tick=400, samples=0, factorization=None, use_isam=False
    )
    assert record["ticks"] == 3
    assert record["ours_gaps"] == []


def test_bench_online_child_arguments_round_trip() -> None:
    opts = bench_online.RunOptions(
        per_tick=5,
        samples=3,
        mode="batch",
        time_limit_s=12.5,
        use_isam=False,
        first_tick_poses=90,
    )
    args = bench_online.build_parser().parse_args(["--child", "mit", *opts.child_args()])
    assert (args.poses_per_tick, args.samples, args.solver_mode) == (5, 3, "batch")
    assert args.time_limit == 12.5 and args.no_isam is True
    assert args.first_tick_poses == 90


def test_bench_replay_compares_solver_modes_alternately(tmp_path, monkeypatch) -> None:
    calls: list[tuple[str, str, int]] = []
    real_measure = bench_replay.measure

    def spy(label, bag, mode, repeats, work_dir, solver_mode="incremental", repeat_long=False):
        calls.append((mode, solver_mode, repeats))
        return real_measure(label, bag, mode, repeats, work_dir, solver_mode, repeat_long)

    monkeypatch.setattr(bench_replay, "measure", spy)
    sim = simulate_manhattan(60, seed=0, rate_hz=10.0)
    bag = bags.write_simulation_bag(sim, tmp_path / "sim60")
    rows = bench_replay.compare_solver_modes(
        "sim60", bag, ["incremental", "batch"], 2, tmp_path / "work"
    )
    assert [c[1] for c in calls] == ["incremental", "batch", "incremental", "batch"]
    assert all(c[0] == "node" and c[2] == 1 for c in calls)
    assert [r.mode for r in rows] == ["node", "node (batch)"]
    assert [r.runs for r in rows] == [2, 2]
    assert all(r.solves > 0 and r.poses > 0 for r in rows)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--bags", "nosuchbag"], "no bundled bag nosuchbag"),
        (["--solver-modes", "incremental,fast"], "--solver-modes: fast"),
    ],
)
def test_bench_replay_refuses_unknown_bags_and_modes(argv, message, capsys) -> None:
    with pytest.raises(SystemExit) as exit_info:
        bench_replay.main(argv)
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err


def test_bench_replay_options_carry_the_solver_mode(tmp_path) -> None:
    bag = REPO_BAGS_DIR / "m3500"
    assert bench_replay._options(bag, tmp_path, "node", "batch").config.solver_mode == "batch"
    default = bench_replay._options(bag, tmp_path, "node").config
    assert default.solver_mode == "incremental"
    assert default.optimize_period_sec == 1.0  # the default schedule, as posegraph-replay's


def test_bench_online_reports_the_ticks_peak_apart_from_the_warm_up() -> None:
    record = bench_online.run_graph(
        "mit", per_tick=50, samples=0, factorization=None, use_isam=False, first_tick_poses=700
    )
    # The whole run's peak includes the warm-up's; the 10-pose ticks' own is at most that.
    assert record["ticks_peak_rss_mb"] is not None
    assert 0 < record["ticks_peak_rss_mb"] <= record["peak_rss_mb"]
    assert "after the warm-up)" in bench_online.format_row(record)
    plain = bench_online.run_graph(
        "mit", per_tick=400, samples=0, factorization=None, use_isam=False
    )
    assert plain["ticks_peak_rss_mb"] is None


def test_compile_kernels_streams_through_the_back_end_and_says_so(capsys) -> None:
    from posegraph_ros.bench import compile_kernels

    assert compile_kernels.main([]) == 0
    assert "numba kernels compiled and cached" in capsys.readouterr().out

"""``posegraph-optimize``: JSON record, table, --out round trip, --init, errors."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from posegraph_ros.core import g2o, solver
from posegraph_ros.core.initialization import INIT_METHODS
from posegraph_ros.offline.optimize_cli import main

DATA_DIR = Path(__file__).parent / "data"
REPO_ROOT = Path(__file__).resolve().parent.parent
INTEL = DATA_DIR / "graphs" / "intel.g2o"


def _run_json(capsys, *args: str) -> tuple[int, dict]:
    code = main([*map(str, args), "--json"])
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1  # exactly one JSON object on stdout
    return code, json.loads(out[0])


def test_json_record_has_the_documented_fields(capsys):
    code, record = _run_json(capsys, INTEL)
    assert code == 0
    for key in (
        "time_s",
        "iterations",
        "initial_chi2",
        "final_chi2",
        "reason",
        "time_linearize_s",
        "time_assemble_s",
        "time_factorize_s",
        "time_solve_s",
        "init",
        "init_time_s",
        "success",
    ):
        assert key in record, key
    assert record["success"] and record["final_chi2"] < record["initial_chi2"]
    assert record["num_poses"] == 1728 and record["num_factors"] == 2512
    data = g2o.read_graph(INTEL)
    assert record["file_chi2"] == pytest.approx(solver.chi2(data.graph), rel=1e-12)


def test_out_round_trips(tmp_path, capsys):
    out = tmp_path / "opt.g2o"
    code, record = _run_json(capsys, INTEL, "--out", out)
    assert code == 0 and out.exists()
    original = g2o.read_graph(INTEL)
    written = g2o.read_graph(out)
    np.testing.assert_array_equal(written.ids, original.ids)
    for name in ("factor_i", "factor_j", "factor_z_xyt", "factor_info", "factor_kind"):
        np.testing.assert_array_equal(getattr(written.graph, name), getattr(original.graph, name))
    assert not written.graph.fixed.any()  # the gauge is written as the input had it
    assert solver.chi2(written.graph) == pytest.approx(record["final_chi2"], rel=1e-12)
    # Re-optimizing the written result from its own values changes nothing.
    code, again = _run_json(capsys, out, "--init", "file")
    assert code == 0
    assert again["final_chi2"] == pytest.approx(record["final_chi2"], rel=1e-9)


@pytest.mark.parametrize("init", sorted(INIT_METHODS))
def test_every_init_runs(init, capsys):
    code, record = _run_json(capsys, DATA_DIR / "pose2example.txt", "--init", init)
    assert code == 0 and record["init"] == init
    assert record["init_time_s"] >= 0.0


def test_table_output(capsys):
    assert main([str(DATA_DIR / "noisyToyGraph.txt"), "--robust-kernel", "huber"]) == 0
    text = capsys.readouterr().out
    for label in ("chi2 before", "chi2 after", "iterations", "solve time", "time split"):
        assert label in text


def test_malformed_file_exits_2_with_line_number(tmp_path, capsys):
    bad = tmp_path / "bad.g2o"
    bad.write_text("VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0\n")
    assert main([str(bad)]) == 2
    assert "bad.g2o:2" in capsys.readouterr().err


def test_missing_file_and_disconnected_graph_exit_2(tmp_path, capsys):
    assert main([str(tmp_path / "missing.g2o")]) == 2
    assert "error" in capsys.readouterr().err
    split = tmp_path / "split.g2o"
    split.write_text(
        "VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\nVERTEX_SE2 2 5 0 0\nVERTEX_SE2 3 6 0 0\n"
        "EDGE_SE2 0 1 1 0 0 1 0 0 1 0 1\nEDGE_SE2 2 3 1 0 0 1 0 0 1 0 1\n"
    )
    assert main([str(split), "--init", "file"]) == 2
    assert "not connected" in capsys.readouterr().err


def test_module_entry_point_runs():
    env = {**os.environ, "PYTHONPATH": str(REPO_ROOT)}
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "posegraph_ros.offline.optimize_cli",
            str(DATA_DIR / "w100.graph"),
            "--json",
        ],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["success"]


def test_bench_quick_smoke(tmp_path, capsys):
    from posegraph_ros.bench import solver as bench

    out = tmp_path / "bench.json"
    argv = [
        "--quick",
        "--datasets",
        "csail",
        "--repeat",
        "1",
        "--inits",
        "chordal",
        "--json",
        str(out),
    ]
    assert bench.main(argv) == 0
    text = capsys.readouterr().out
    assert "| csail" in text and "ours ms" in text
    records = json.loads(out.read_text())
    solve = records["solve"][0]
    assert solve["ours"]["final_chi2"] == pytest.approx(40.5551, abs=5e-5)
    assert records["inits"][0]["reaches_best_known"]


def test_bench_finds_graphs():
    from posegraph_ros.bench import solver as bench

    assert (bench.find_graphs_dir() / "intel.g2o").exists()

"""``posegraph-optimize``: optimize a .g2o or TORO pose graph from the command line.

Usage::

    posegraph-optimize GRAPH [--init file|odometry|chordal|incremental]
                       [--out OUT.g2o] [--json] [--linear-solver auto|cholmod|scipy]
                       [--robust-kernel none|huber|cauchy|dcs] [--robust-scale S]
                       [--max-iterations N]

Prints a table (iterations, chi2 before and after, times) or, with
``--json``, one JSON object. Exit status: 0 solved, 1 the solver failed,
2 bad input (unreadable/malformed file, disconnected graph, bad option).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

from posegraph_ros.core import g2o
from posegraph_ros.core.graph import FactorKind
from posegraph_ros.core.initialization import DEFAULT_INIT, INIT_METHODS, initialize
from posegraph_ros.core.solver import (
    LINEAR_SOLVERS,
    ROBUST_KERNELS,
    Solver,
    SolverError,
    SolveResult,
    SolverOptions,
    anchor_mask,
    chi2,
)


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface."""
    parser = argparse.ArgumentParser(
        prog="posegraph-optimize",
        description="Optimize a 2D pose graph (.g2o or TORO) with sparse Gauss-Newton/LM.",
    )
    parser.add_argument("graph", type=Path, help="input .g2o or TORO (.graph) file")
    parser.add_argument(
        "--init",
        choices=list(INIT_METHODS),
        default=DEFAULT_INIT,
        help=f"starting point (default: {DEFAULT_INIT})",
    )
    parser.add_argument("--out", type=Path, help="write optimized vertices and the edges as .g2o")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--linear-solver", choices=LINEAR_SOLVERS, default="auto")
    parser.add_argument("--robust-kernel", choices=ROBUST_KERNELS, default="none")
    parser.add_argument("--robust-scale", type=float, default=1.0)
    parser.add_argument("--max-iterations", type=int, default=SolverOptions.max_iterations)
    return parser


def optimize_file(args: argparse.Namespace) -> tuple[dict, SolveResult, g2o.G2OData]:
    """Read, initialize, solve; return the JSON record, the result and the data."""
    data = g2o.read_graph(args.graph)
    graph = data.graph
    options = SolverOptions(
        max_iterations=args.max_iterations,
        linear_solver=args.linear_solver,
        robust_kernel=args.robust_kernel,
        robust_scale=args.robust_scale,
    )
    _, pose0_held = anchor_mask(graph)
    if pose0_held:
        # The g2o convention for files without FIX or priors; explicit here
        # so the solver does not warn about it.
        graph.set_fixed([0])
    file_chi2 = chi2(graph)
    start = time.perf_counter()
    initial = initialize(graph, args.init)
    init_time_s = time.perf_counter() - start
    result = Solver(options).solve(graph, initial)
    kinds = graph.factor_kind
    record = {
        "graph": str(args.graph),
        "num_poses": graph.num_poses,
        "num_factors": graph.num_factors,
        "num_loop_closures": int((kinds == FactorKind.LOOP).sum()),
        "init": args.init,
        "init_time_s": init_time_s,
        "file_chi2": file_chi2,
        "gauge": "pose 0 fixed" if pose0_held else "file's FIX/priors",
        **result.to_dict(),
    }
    return record, result, data


def _table(record: dict) -> str:
    """Human-readable summary of a record."""
    per_iteration = record["time_s"] / max(record["iterations"], 1)
    rows = [
        ("graph", f"{record['graph']}"),
        (
            "size",
            f"{record['num_poses']} poses, {record['num_factors']} factors "
            f"({record['num_loop_closures']} loop closures)",
        ),
        ("gauge", record["gauge"]),
        ("init", f"{record['init']} ({record['init_time_s'] * 1e3:.1f} ms)"),
        ("chi2 file", f"{record['file_chi2']:.6g}"),
        ("chi2 before", f"{record['initial_chi2']:.6g}"),
        ("chi2 after", f"{record['final_chi2']:.6g}"),
        ("iterations", f"{record['iterations']} ({record['rejected_steps']} rejected steps)"),
        ("stop reason", f"{record['reason']}" + ("" if record["success"] else "  (FAILED)")),
        ("solve time", f"{record['time_s'] * 1e3:.1f} ms ({per_iteration * 1e3:.2f} ms/iter)"),
        (
            "time split",
            "setup {:.1f} / linearize {:.1f} / assemble {:.1f} / factorize {:.1f} / "
            "solve {:.1f} ms".format(
                *(
                    record[key] * 1e3
                    for key in (
                        "time_setup_s",
                        "time_linearize_s",
                        "time_assemble_s",
                        "time_factorize_s",
                        "time_solve_s",
                    )
                )
            ),
        ),
        ("linear solver", record["linear_solver"]),
    ]
    width = max(len(name) for name, _ in rows)
    return "\n".join(f"{name:<{width}}  {value}" for name, value in rows)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``posegraph-optimize``; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        record, result, data = optimize_file(args)
    except (OSError, ValueError, SolverError) as err:
        # ValueError covers G2OFormatError, bad options and broken odometry.
        print(f"posegraph-optimize: error: {err}", file=sys.stderr)
        return 2
    if args.out is not None:
        out_graph = data.graph.copy()
        out_graph.set_poses(result.poses_xyt)
        if record["gauge"] == "pose 0 fixed":
            out_graph.set_fixed([0], False)  # write the gauge as the input had it
        g2o.write_g2o(args.out, out_graph, data.ids)
        record["out"] = str(args.out)
    if args.json:
        print(json.dumps(record))
    else:
        print(_table(record))
        if args.out is not None:
            print(f"{'written':<13}  {args.out}")
    return 0 if result.success else 1


if __name__ == "__main__":
    sys.exit(main())

"""The replay report: ``report.json`` and the printed summary.

Metrics compare the keyframes (optimized, and the raw odometry at the same
stamps) with the ground truth interpolated at those stamps (``se2.interpolate``
between the two ground-truth poses around each stamp; keyframes outside the
ground truth's time span are left out). ATE aligns with planar SE(2) Umeyama;
RPE is unaligned, between consecutive keyframes and between keyframes
``RPE_DELTA_M`` of path apart. When the ground truth is denser than the
keyframes, ``metrics.full_rate`` holds the same metrics at the ground-truth
stamps from ``trajectory_full.tum`` (RPE "1 keyframe" then means between
consecutive matched stamps). No rclpy here.
"""

from __future__ import annotations

import dataclasses
import json
import math
import statistics
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from posegraph_ros.backend.status import LOOP_CLOSURE, ODOMETRY, POSE_PRIOR
from posegraph_ros.core import solver
from posegraph_ros.offline import metrics

if TYPE_CHECKING:
    from posegraph_ros.offline.replay_types import ReplayOptions, ReplayResult, SolveEntry

FloatArray = NDArray[np.float64]

REPORT_VERSION = 1
RPE_DELTA_M = 1.0
# Stats kept in the report per metric (evo's names); sse adds nothing to a reader.
_KEPT_STATS = ("rmse", "mean", "median", "std", "min", "max")


# ----------------------------------------------------------------- metrics
def _compact(stats: dict[str, float]) -> dict[str, float]:
    """Translation (m) and rotation (deg) statistics without sse, plus the count."""
    out: dict[str, float] = {k: stats[k] for k in _KEPT_STATS}
    out.update({f"rot_deg_{k}": stats[f"rot_deg_{k}"] for k in _KEPT_STATS})
    out["n"] = int(stats["n"])
    return out


def _trajectory_metrics(
    stamps_ns: NDArray[np.int64], est_xyt: FloatArray, gt_xyt: FloatArray
) -> dict[str, Any]:
    """ATE and RPE of one estimate against stamp-matched ground truth (same rows)."""
    return {
        "ate": _compact(metrics.ate_se2(stamps_ns, est_xyt, stamps_ns, gt_xyt, align="se2")),
        "rpe_1_keyframe": _compact(
            metrics.rpe_se2(stamps_ns, est_xyt, stamps_ns, gt_xyt, delta=1, unit="frames")
        ),
        f"rpe_{RPE_DELTA_M:g}_m": _compact(
            metrics.rpe_se2(stamps_ns, est_xyt, stamps_ns, gt_xyt, delta=RPE_DELTA_M, unit="m")
        ),
    }


def _full_rate_metrics(result: ReplayResult) -> dict[str, Any] | None:
    """Metrics at the ground-truth stamps from the full-rate trajectory, when GT is denser.

    The rule: ground truth is denser than the keyframes when it has more poses
    within the keyframes' time span than there are keyframes. Then the
    full-rate estimate (``full_rate``) and the raw odometry are interpolated at
    every ground-truth stamp inside their span, so every fix or reference pose
    counts, not only those near a keyframe. None otherwise.
    """
    from posegraph_ros.backend import full_rate

    keys = result.stamps_ns
    gt_stamps = result.gt_stamps_ns
    if keys.size < 2:
        return None
    in_span = int(np.count_nonzero((gt_stamps >= keys[0]) & (gt_stamps <= keys[-1])))
    if in_span <= keys.size:
        return None
    full_stamps, full_xyt = full_rate.of_replay(result)
    if full_stamps.size < 2:
        return None
    odom_stamps, odom_xyt = result.backend.odometry_log.arrays()
    est, valid = metrics.poses_at_stamps(full_stamps, full_xyt, gt_stamps, lookup="interpolate")
    raw, valid_raw = metrics.poses_at_stamps(odom_stamps, odom_xyt, gt_stamps, lookup="interpolate")
    valid &= valid_raw
    if valid.sum() < 2:
        return None
    stamps, gt = gt_stamps[valid], result.gt_xyt[valid]
    optimized = _trajectory_metrics(stamps, est[valid], gt)
    odometry = _trajectory_metrics(stamps, raw[valid], gt)
    opt_rmse, odom_rmse = optimized["ate"]["rmse"], odometry["ate"]["rmse"]
    return {
        "association": "full-rate trajectory interpolated at the ground-truth stamps",
        "ground_truth_matched": int(valid.sum()),
        "ground_truth_total": int(gt_stamps.size),
        "optimized": optimized,
        "odometry": odometry,
        "ate_rmse_ratio": odom_rmse / opt_rmse if opt_rmse > 0 else math.nan,
    }


def evaluate(result: ReplayResult) -> dict[str, Any] | None:
    """Metrics of the optimized keyframes and of the odometry against ground truth.

    Returns:
        None without ground truth; else the matched count, both metric sets,
        ``ate_rmse_ratio`` = odometry ATE RMSE / optimized ATE RMSE, and
        ``full_rate`` (:func:`_full_rate_metrics`, None unless GT is denser).
    """
    if result.gt_stamps_ns.size == 0:
        return None
    stamps = result.stamps_ns
    gt_at, valid = metrics.poses_at_stamps(
        result.gt_stamps_ns, result.gt_xyt, stamps, lookup="interpolate"
    )
    stamps, gt_at = stamps[valid], gt_at[valid]
    optimized = _trajectory_metrics(stamps, result.optimized_xyt[valid], gt_at)
    odometry = _trajectory_metrics(stamps, result.odometry_xyt[valid], gt_at)
    opt_rmse, odom_rmse = optimized["ate"]["rmse"], odometry["ate"]["rmse"]
    ratio = odom_rmse / opt_rmse if opt_rmse > 0 else math.nan
    return {
        "association": "ground truth interpolated at the keyframe stamps",
        "keyframes_matched": int(valid.sum()),
        "keyframes_total": int(valid.size),
        "optimized": optimized,
        "odometry": odometry,
        "ate_rmse_ratio": ratio,
        "full_rate": _full_rate_metrics(result),
    }


# ------------------------------------------------------------------ report
def _input_report(result: ReplayResult, kind: str, role: str) -> dict[str, Any]:
    """Seen, accepted and rejected-by-reason of one input kind (adapter and Backend)."""
    diag = result.backend.diagnostics()
    rejected = dict(result.stats.decode_rejected.get(role, {}))
    for reason, n in diag["rejected"].get(kind, {}).items():
        rejected[reason] = rejected.get(reason, 0) + n
    return {
        "seen": result.stats.seen.get(role, 0),
        "passed_to_backend": diag["received"].get(kind, 0),
        "accepted": diag["accepted"].get(kind, 0),
        "rejected": dict(sorted(rejected.items())),
        "rejected_total": sum(rejected.values()),
    }


def _gps_report(result: ReplayResult) -> dict[str, Any]:
    """``{"gps_fix": ...}`` when fixes were replayed (``gps_topic`` set), else empty.

    ``to_prior``: fixes passed to the back end as x/y priors (their fate is in
    ``pose_prior``); ``rejected``: fixes dropped before, by reason.
    """
    from posegraph_ros.offline import replay_types as rp

    if result.gnss is None:
        return {}
    rejected = dict(result.stats.decode_rejected.get(rp.GPS_FIX, {}))
    for reason, n in result.backend.diagnostics()["rejected"].get(rp.GPS_FIX, {}).items():
        rejected[reason] = rejected.get(reason, 0) + n
    datum = result.gnss.converter.datum
    return {
        "gps_fix": {
            "seen": result.stats.seen.get(rp.GPS_FIX, 0),
            "to_prior": result.gnss.counts["to_backend"],
            "rejected": dict(sorted(rejected.items())),
            "rejected_total": sum(rejected.values()),
            "covariance_default": result.gnss.counts["covariance_default"],
            "datum": None if datum is None else [datum.lat_deg, datum.lon_deg, datum.alt_m],
        }
    }


def _solve_report(result: ReplayResult) -> dict[str, Any]:
    entries = result.solves
    times = [s.time_s for s in entries]
    iters = [s.iterations for s in entries]
    by_trigger: dict[str, int] = {}
    for s in entries:
        by_trigger[s.trigger] = by_trigger.get(s.trigger, 0) + 1
    return {
        "count": len(entries),
        # Timer solves not run because the estimate was settled (Backend.settled).
        "skipped_settled": result.backend.skipped_solves,
        "last": _solve_dict(entries[-1]) if entries else None,
        "by_trigger": by_trigger,
        "not_applied": sum(1 for s in entries if not s.applied),
        "time_s": {
            "median": statistics.median(times) if times else math.nan,
            "max": max(times) if times else math.nan,
            "total": float(sum(times)),
        },
        "iterations": {
            "median": statistics.median(iters) if iters else math.nan,
            "max": max(iters) if iters else 0,
        },
        "per_solve": [_solve_dict(s) for s in entries],
    }


def _noise_report(result: ReplayResult) -> dict[str, Any]:
    """Suggested odometry sigma scale from the accepted closures (``noise_scale``)."""
    from posegraph_ros.backend import noise_scale

    found = noise_scale.suggest_scale(result.graph, result.order, result.odom_xyt)
    return {
        "suggested_scale": found.suggested_scale,
        "translation_scale": found.translation_scale,
        "yaw_scale": found.yaw_scale,
        "closures_used": found.closures_used,
        "median_closure_chi2_at_scale_1": found.median_chi2_at_scale_1,
        "method": "scale s on every odometry sigma at which the median chi2 of the closures "
        "against the raw odometry, with s^2 times the odometry covariance plus the closure's, "
        "is the chi2(3) median; yaw_scale from the closures' yaw alone (1 dof), "
        "translation_scale then with it",
    }


def _solve_dict(entry: SolveEntry) -> dict[str, Any]:
    """One solve as JSON (chi2 values are the solver's: robust-weighted with a kernel)."""
    return dataclasses.asdict(entry)


def _bag_report(options: ReplayOptions, result: ReplayResult) -> dict[str, Any]:
    s = result.summary
    return {
        "path": str(options.bag),
        "name": options.bag.resolve().name,
        "start_ns": s.start_ns,
        "end_ns": s.end_ns,
        "duration_sec": (s.end_ns - s.start_ns) / 1e9,
        "message_count": s.message_count,
        "topics": {
            t: {"type": info.msgtype, "count": info.count} for t, info in sorted(s.topics.items())
        },
        "replayed_messages": result.messages,
        "replayed_from_ns": result.first_log_ns,
        "replayed_until_ns": result.last_log_ns,
        "duration_limit_sec": options.duration_sec,
        "read_error": result.read_error,
    }


def build_report(options: ReplayOptions, result: ReplayResult) -> dict[str, Any]:
    """The JSON-ready report of a replay (see doc/replay.md for the fields)."""
    from posegraph_ros.offline import replay_types as rp

    diag = result.backend.diagnostics()
    graph = result.graph
    final_chi2 = solver.chi2(graph) if graph.num_factors else 0.0
    wall = result.wall_time_s
    replayed_sec = (result.last_log_ns - result.first_log_ns) / 1e9
    outputs = {
        "trajectory": rp.TRAJECTORY_FILE,
        "trajectory_full": rp.TRAJECTORY_FULL_FILE,
        "odometry": rp.ODOMETRY_FILE,
        "graph": rp.GRAPH_FILE,
        "report": rp.REPORT_FILE,
    }
    if options.topics.get(rp.GROUND_TRUTH):
        outputs["ground_truth"] = rp.GROUND_TRUTH_FILE
    if options.output_bag:
        outputs["output_bag"] = rp.OUTPUT_BAG_DIR
    stats = result.stats
    return {
        "tool": "posegraph-replay",
        "report_version": REPORT_VERSION,
        "bag": _bag_report(options, result),
        "topics": dict(options.topics),
        "params_file": options.params_file,
        "parameters": options.config.to_dict(),
        "inputs": {
            "odometry": {
                **_input_report(result, ODOMETRY, rp.ODOMETRY),
                "keyframes": diag["keyframes"],
                "zero_pose_messages": stats.zero_pose_odometry,
                "zero_pose_with_twist_messages": stats.moving_twist_odometry,
            },
            "loop_closure": {
                **_input_report(result, LOOP_CLOSURE, rp.LOOP_CLOSURE),
                "queued_at_end": diag["loop_queue"],
            },
            "pose_prior": _input_report(result, POSE_PRIOR, rp.POSE_PRIOR),
            **_gps_report(result),
            "ground_truth": {
                "seen": stats.seen.get(rp.GROUND_TRUTH, 0),
                "valid": int(result.gt_stamps_ns.size),
            },
        },
        "graph": {
            "poses": graph.num_poses,
            "factors": graph.num_factors,
            "odometry_factors": diag["odometry_factors"],
            "loop_factors": diag["loop_factors"],
            "prior_factors": diag["prior_factors"],
            "resets": diag["resets"],
        },
        "final_chi2": final_chi2,
        "odometry_noise": _noise_report(result),
        "solves": _solve_report(result),
        "metrics": evaluate(result),
        "timing": {
            "wall_time_s": wall,
            "messages_per_s": result.messages / wall if wall > 0 else math.nan,
            "bag_seconds_per_wall_second": replayed_sec / wall if wall > 0 else math.nan,
        },
        "output_bag_messages": dict(result.output_counts),
        "warnings": list(result.warnings),
        "outputs": outputs,
    }


def _json_ready(value: Any) -> Any:
    """NaN and infinities become null (strict JSON); numpy scalars become Python ones."""
    if isinstance(value, dict):
        return {str(k): _json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_ready(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_report(path: str | Path, report: dict[str, Any]) -> None:
    """Write the report as strict JSON (indented)."""
    text = json.dumps(_json_ready(report), indent=2, allow_nan=False)
    Path(path).write_text(text + "\n", encoding="utf-8")


# ----------------------------------------------------------------- summary
def _fmt(value: float | None, spec: str = ".4g") -> str:
    if value is None or not math.isfinite(value):
        return "n/a"
    return format(value, spec)


_INPUT_LABELS = (
    (ODOMETRY, "odometry"),
    (LOOP_CLOSURE, "loop closures"),
    (POSE_PRIOR, "pose priors"),
)


def _input_line(label: str, counts: dict[str, Any]) -> str:
    """``label: N seen, A accepted, R rejected (reason n, ...)`` of one input kind."""
    rejected = ", ".join(f"{k} {v}" for k, v in counts["rejected"].items()) or "none"
    queued = counts.get("queued_at_end", 0)
    tail = f", {queued} still queued" if queued else ""
    return (
        f"{label}: {counts['seen']} seen, {counts['accepted']} accepted, "
        f"{counts['rejected_total']} rejected ({rejected}){tail}"
    )


def summary_text(report: dict[str, Any], out_dir: Path) -> str:
    """A few lines for the terminal: poses, a line per input kind, chi2, ATE, the files."""
    inputs, graph, solves = report["inputs"], report["graph"], report["solves"]
    lines = [
        f"replayed {report['bag']['replayed_messages']} messages of {report['bag']['name']} "
        f"in {report['timing']['wall_time_s']:.2f} s "
        f"({_fmt(report['timing']['messages_per_s'], '.0f')} msg/s)",
        f"poses {graph['poses']} (keyframes {inputs['odometry']['keyframes']}), "
        f"factors {graph['factors']}",
        *(_input_line(label, inputs[kind]) for kind, label in _INPUT_LABELS),
        f"final chi2 {_fmt(report['final_chi2'], '.6g')} after {solves['count']} solves "
        f"(median {_fmt(solves['time_s']['median'] * 1e3 if solves['count'] else None, '.1f')} ms)",
    ]
    gps = inputs.get("gps_fix")
    if gps is not None:
        dropped = ", ".join(f"{k} {v}" for k, v in gps["rejected"].items()) or "none"
        lines.append(
            f"gps fixes: {gps['seen']} seen, {gps['to_prior']} passed as x/y priors "
            f"(pose_prior accepted {inputs['pose_prior']['accepted']}), "
            f"{gps['rejected_total']} dropped ({dropped})"
        )
    m = report["metrics"]
    if m is not None:
        lines.append(
            f"ATE RMSE vs ground truth: optimized {_fmt(m['optimized']['ate']['rmse'])} m, "
            f"odometry {_fmt(m['odometry']['ate']['rmse'])} m "
            f"(ratio {_fmt(m['ate_rmse_ratio'], '.3g')}, {m['keyframes_matched']} keyframes)"
        )
        full = m.get("full_rate")
        if full is not None:
            lines.append(
                f"ATE RMSE at the ground-truth stamps (full rate): optimized "
                f"{_fmt(full['optimized']['ate']['rmse'])} m, odometry "
                f"{_fmt(full['odometry']['ate']['rmse'])} m "
                f"({full['ground_truth_matched']} of {full['ground_truth_total']} matched)"
            )
    for warning in report["warnings"]:
        lines.append(f"warning: {warning}")
    lines.append(f"report: {out_dir / report['outputs']['report']}")
    if "plot" in report["outputs"]:
        lines.append(f"picture: {out_dir / report['outputs']['plot']}")
    return "\n".join(lines)

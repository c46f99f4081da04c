"""``trajectory.png`` of a replay: odometry, optimized, ground truth, loop edges.

matplotlib with the Agg backend (no display needed). The ground truth is
drawn after the planar SE(2) alignment onto the optimized keyframes that
the ATE uses, so the curves overlay where they agree. The raw odometry is
drawn as it is (odom frame), which coincides with the map frame at the
first keyframe. No rclpy here.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.collections import LineCollection
from numpy.typing import NDArray

from posegraph_ros.offline import metrics
from posegraph_ros.offline.plot_data import PlotData

if TYPE_CHECKING:
    from posegraph_ros.offline.replay_types import ReplayResult

FloatArray = NDArray[np.float64]


def ground_truth_aligned(result: ReplayResult | PlotData) -> FloatArray:
    """``(G, 2)`` ground-truth positions moved onto the optimized keyframes (SE(2) Umeyama).

    Unaligned when fewer than 2 keyframes fall inside the ground truth's time span.
    """
    gt_xy = result.gt_xyt[:, :2]
    if gt_xy.shape[0] == 0:
        return gt_xy
    gt_at, valid = metrics.poses_at_stamps(
        result.gt_stamps_ns, result.gt_xyt, result.stamps_ns, lookup="interpolate"
    )
    if valid.sum() < 2:
        return gt_xy
    rot, trans, _ = metrics.umeyama_alignment(gt_at[valid, :2], result.optimized_xyt[valid, :2])
    return gt_xy @ rot.T + trans


def plot_trajectories(path: str | Path, result: ReplayResult, report: dict[str, Any]) -> None:
    """Draw the replay's trajectories and loop edges into a PNG.

    Args:
        path: output ``.png``.
        result: the replay result.
        report: its report (title numbers).
    """
    draw_png(path, PlotData.of(result), report)


def draw_png(path: str | Path, data: PlotData, report: dict[str, Any]) -> None:
    """Draw the picture of ``data`` into a PNG (``report``: the title numbers)."""
    fig, ax = plt.subplots(figsize=(8, 8), dpi=100)
    try:
        _draw(ax, data)
        ax.set_title(_title(report), fontsize=10)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, linewidth=0.3)
        ax.legend(loc="best", fontsize=8)
        fig.tight_layout()
        fig.savefig(path)
    finally:
        plt.close(fig)


def _draw(ax: Any, data: PlotData) -> None:
    odom, opt = data.odometry_xyt, data.optimized_xyt
    accepted, rejected = data.accepted_xy, data.rejected_xy
    if len(accepted):
        ax.add_collection(
            LineCollection(
                accepted,
                colors="tab:green",
                linewidths=0.6,
                alpha=0.6,
                zorder=3,
                label=f"loop closures accepted ({len(accepted)})",
            )
        )
    if len(rejected):
        ax.add_collection(
            LineCollection(
                rejected,
                colors="tab:red",
                linewidths=0.6,
                linestyles="dashed",
                alpha=0.8,
                zorder=4,
                label=f"loop closures rejected ({len(rejected)})",
            )
        )
    gt = ground_truth_aligned(data)
    if len(gt):
        ax.plot(
            gt[:, 0],
            gt[:, 1],
            color="black",
            linewidth=1.0,
            alpha=0.6,
            label="ground truth (SE(2)-aligned)",
        )
    ax.plot(odom[:, 0], odom[:, 1], color="tab:orange", linewidth=0.9, label="odometry")
    ax.plot(opt[:, 0], opt[:, 1], color="tab:blue", linewidth=1.1, label="optimized")
    if len(opt):
        ax.plot(opt[:1, 0], opt[:1, 1], "o", color="tab:blue", markersize=4)
    ax.autoscale_view()


def _title(report: dict[str, Any]) -> str:
    bag, graph, loops = report["bag"], report["graph"], report["inputs"]["loop_closure"]
    title = (
        f"{bag['name']}: {graph['poses']} poses, {loops['accepted']} loop closures accepted, "
        f"{loops['rejected_total']} rejected"
    )
    m = report["metrics"]
    if m is not None:
        opt, odo = m["optimized"]["ate"]["rmse"], m["odometry"]["ate"]["rmse"]
        title += f"\nATE RMSE optimized {opt:.3g} m, odometry {odo:.3g} m"
    return title

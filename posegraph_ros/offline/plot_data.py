"""The arrays ``trajectory.png`` shows, taken from a replay result (picklable)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

import msg_adapters as ma

if TYPE_CHECKING:
    from posegraph_ros.offline.replay_types import ReplayResult

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class PlotData:
    """What the picture shows (a replay result's arrays; names as ``ReplayResult``'s).

    Attributes:
        stamps_ns: ``(N,)`` keyframe stamps in stamp order.
        optimized_xyt: ``(N, 3)`` optimized keyframe poses.
        odometry_xyt: ``(N, 3)`` raw odometry at the keyframes.
        gt_stamps_ns: ``(G,)`` ground-truth stamps.
        gt_xyt: ``(G, 3)`` ground-truth poses.
        accepted_xy: ``(A, 2, 2)`` accepted loop-closure segments.
        rejected_xy: ``(R, 2, 2)`` rejected loop-closure segments.
    """

    stamps_ns: NDArray[np.int64]
    optimized_xyt: FloatArray
    odometry_xyt: FloatArray
    gt_stamps_ns: NDArray[np.int64]
    gt_xyt: FloatArray
    accepted_xy: FloatArray
    rejected_xy: FloatArray

    @classmethod
    def of(cls, result: ReplayResult) -> PlotData:
        """The arrays of a replay result (loop edges from its back end)."""
        edges = result.backend.loop_edges()
        return cls(
            stamps_ns=result.stamps_ns,
            optimized_xyt=result.optimized_xyt,
            odometry_xyt=result.odometry_xyt,
            gt_stamps_ns=result.gt_stamps_ns,
            gt_xyt=result.gt_xyt,
            accepted_xy=ma.segments_xy(edges.accepted_xyt_i, edges.accepted_xyt_j),
            rejected_xy=ma.segments_xy(edges.rejected_xyt_i, edges.rejected_xyt_j),
        )

"""A whole graph replayed tick by tick, as an online back end would have seen it.

Poses arrive in index order, ``per_tick`` at a time, each with the factors
whose newer pose is among them; a new pose starts at its predecessor's
estimate composed with the factor that links it to an older pose (odometry
when there is one), the way the back end places new keyframes.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from posegraph_ros.core import se2
from posegraph_ros.core.graph import FactorKind, PoseGraph

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass
class Tick:
    """One tick of a stream: the graph so far and where its new part starts."""

    graph: PoseGraph
    first_new_pose: int
    first_new_factor: int


def _newest_end(graph: PoseGraph) -> IntArray:
    """``(M,)`` newer pose of each factor (priors: their pose)."""
    return np.maximum(graph.factor_i, graph.factor_j)


def placement_links(graph: PoseGraph) -> tuple[IntArray, FloatArray]:
    """For each pose, an older pose and the relative pose that places it.

    Returns:
        ``(anchor (N,), rel (N, 3))``: pose k starts at ``anchor[k] (+) rel[k]``;
        ``anchor[k] = -1`` for a pose with no factor to an older one (it
        starts at its predecessor's estimate, or the graph's own value for pose 0).
    """
    n = graph.num_poses
    anchor = np.full(n, -1, dtype=np.int64)
    rel = np.zeros((n, 3))
    fi, fj, z = graph.factor_i, graph.factor_j, graph.factor_z_xyt
    relative = graph.factor_kind != FactorKind.PRIOR
    # Prefer odometry: later rows overwrite earlier ones, so write loops first.
    for kinds in ((FactorKind.LOOP,), (FactorKind.ODOMETRY,)):
        sel = relative & np.isin(graph.factor_kind, kinds)
        fwd = sel & (fi < fj)
        anchor[fj[fwd]] = fi[fwd]
        rel[fj[fwd]] = z[fwd]
        back = sel & (fj < fi)
        anchor[fi[back]] = fj[back]
        rel[fi[back]] = se2.inverse(z[back])
    return anchor, rel


def stream_ticks(graph: PoseGraph, per_tick: int) -> Iterator[Tick]:
    """Yield growing copies of ``graph``, ``per_tick`` poses at a time.

    The caller may overwrite ``tick.graph.poses_xyt`` (its estimate) before
    asking for the next tick: new poses are placed from those values.

    Args:
        graph: the full graph (its fixed flags are kept).
        per_tick: poses per tick (>= 1).
    """
    if per_tick < 1:
        raise ValueError("per_tick must be >= 1")
    order = np.argsort(_newest_end(graph), kind="stable")
    newest = _newest_end(graph)[order]
    anchor, rel = placement_links(graph)
    current = PoseGraph()
    n = graph.num_poses
    factors_done = 0
    for lo in range(0, n, per_tick):
        hi = min(n, lo + per_tick)
        estimate = current.poses_xyt
        new = np.empty((hi - lo, 3))
        for k in range(lo, hi):
            a = int(anchor[k])
            if a >= 0:
                base = estimate[a] if a < lo else new[a - lo]
                new[k - lo] = se2.compose(base[None], rel[k][None])[0]
            elif k > 0:
                new[k - lo] = estimate[k - 1] if k - 1 < lo else new[k - 1 - lo]
            else:
                new[k - lo] = graph.poses_xyt[0]
        first_factor = current.num_factors
        current.add_poses(new, graph.stamps_ns[lo:hi])
        held = np.flatnonzero(graph.fixed[lo:hi]) + lo
        if held.size:
            current.set_fixed(held)
        end = int(np.searchsorted(newest, hi, side="left"))
        take = order[factors_done:end]
        factors_done = end
        current.add_factors(
            graph.factor_i[take],
            graph.factor_j[take],
            graph.factor_z_xyt[take],
            graph.factor_info[take],
            graph.factor_kind[take],
        )
        yield Tick(current, lo, first_factor)

"""A suggested scale of the odometry sigmas, from how loop closures disagree with the odometry.

Each accepted closure i -> j predicts the odometry's relative motion between
its states. With the odometry factors' covariances multiplied by ``s**2``,
the disagreement ``e = t2v(Z^-1 (O_i^-1 O_j))`` (``O`` the raw odom poses)
has covariance ``s**2 Sigma_odo,ij + Sigma_closure`` to first order, where
``Sigma_odo,ij`` compounds the factors between i and j. The suggested scale
is the ``s`` at which the *median* closure chi2 equals the median of chi2 with
3 dof (2.366): a median, so a minority of false closures does not move it.
``s`` > 1: the configured odometry sigmas are too tight for this robot (the
graph trusts odometry more than the closures allow); ``s`` < 1: too loose.

The compounding is done for all closures at once with prefix sums: in the
odom frame, a perturbation ``d_k`` of factor k moves pose j by
``(M_k + N_j) B_k d_k`` with ``B_k = blockdiag(R(theta_k), 1)``,
``N_p = [[0, 0, -p_y], [0, 0, p_x], [0, 0, 0]]`` and ``M_k = I - N_{p_{k+1}}``,
so ``Sigma_j|i = S1 + N_j S2^T + S2 N_j^T + N_j S3 N_j^T`` with prefix sums
``S1 = sum M W M^T``, ``S2 = sum M W``, ``S3 = sum W`` over k in [i, j),
``W_k = B_k Sigma_k B_k^T``. Arrays in, a number out; no rclpy.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from posegraph_ros.backend import covariance as cv
from posegraph_ros.core import se2
from posegraph_ros.core.graph import FactorKind, PoseGraph

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

CHI2_3_MEDIAN = 2.365973884375338  # median of the chi-square distribution with 3 dof
_SCALE_RANGE = (1e-3, 1e3)
_BISECTIONS = 60


@dataclass(frozen=True)
class NoiseScale:
    """The suggestion and what it rests on.

    Attributes:
        suggested_scale: factor on every odometry sigma (None without usable closures
            or when none in ``_SCALE_RANGE`` fits).
        translation_scale: factor on the translation sigmas, with ``yaw_scale`` applied.
        yaw_scale: factor on the yaw sigmas, from the closures' yaw alone.
        closures_used: closures between chain poses, older state first.
        median_chi2_at_scale_1: median closure chi2 with the configured sigmas.
    """

    suggested_scale: float | None
    translation_scale: float | None
    yaw_scale: float | None
    closures_used: int
    median_chi2_at_scale_1: float | None


def _lever(p_xy: FloatArray) -> FloatArray:
    """``(K, 3, 3)`` ``N_p`` of each row of ``(K, 2)`` positions."""
    out = np.zeros((p_xy.shape[0], 3, 3))
    out[:, 0, 2] = -p_xy[:, 1]
    out[:, 1, 2] = p_xy[:, 0]
    return out


def closure_disagreements(
    graph: PoseGraph, order: IntArray, odom_xyt: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Per closure: residual, odometry covariance and closure covariance (residual frame).

    Args:
        graph: the graph (its odometry factors link consecutive chain poses).
        order: ``(N,)`` graph indices in stamp order (the chain).
        odom_xyt: ``(N, 3)`` raw odom pose of each graph pose (graph index order).

    Returns:
        ``(e (L, 3), cov_odo (L, 2, 3, 3), cov_loop (L, 3, 3))`` for the L closures
        whose older state comes first; ``cov_odo[:, 0]`` from the factors' translation
        sigmas, ``cov_odo[:, 1]`` from their yaw sigmas; all in the residual's frame.
    """
    empty = (np.zeros((0, 3)), np.zeros((0, 2, 3, 3)), np.zeros((0, 3, 3)))
    n = order.size
    if n < 2:
        return empty
    pos = np.empty(graph.num_poses, dtype=np.int64)
    pos[order] = np.arange(n)
    kind = graph.factor_kind
    fi, fj = graph.factor_i, graph.factor_j
    odo = np.flatnonzero((kind == FactorKind.ODOMETRY) & (pos[fj] == pos[fi] + 1))
    seg_factor = np.full(n - 1, -1, dtype=np.int64)
    seg_factor[pos[fi[odo]]] = odo
    loops = np.flatnonzero(kind == FactorKind.LOOP)
    loops = loops[pos[fi[loops]] < pos[fj[loops]]]
    if np.any(seg_factor < 0) or loops.size == 0:
        return empty
    # Odometry factors in the odom frame: W_k = B_k Sigma_k B_k^T (Sigma_k in frame k).
    chain_odom = odom_xyt[order]
    z_odo = graph.factor_z_xyt[seg_factor]
    tz_odo = cv.rotation_blocks(z_odo[:, 2])  # Sigma = T Omega^-1 T^T (covariance module)
    sigma = tz_odo @ np.linalg.inv(graph.factor_info[seg_factor]) @ tz_odo.transpose(0, 2, 1)
    # The translation and the yaw part of each factor's covariance (cross terms dropped:
    # zero in the fixed and motion_scaled modes) compound separately.
    sigma_xy = sigma.copy()
    sigma_xy[:, 2, :] = 0.0
    sigma_xy[:, :, 2] = 0.0
    sigma_yaw = np.zeros_like(sigma)
    sigma_yaw[:, 2, 2] = sigma[:, 2, 2]
    a, c = pos[fi[loops]], pos[fj[loops]]
    z = graph.factor_z_xyt[loops]
    cov_parts = [_compound(chain_odom, part, a, c, z) for part in (sigma_xy, sigma_yaw)]
    info = graph.factor_info[loops]
    cov_loop = np.linalg.inv(info)  # the residual-frame covariance of the closure itself
    rel = se2.between(chain_odom[a], chain_odom[c])
    e = se2.between(z, rel).reshape(-1, 3)
    return e, np.stack(cov_parts, axis=1), 0.5 * (cov_loop + cov_loop.transpose(0, 2, 1))


def _compound(
    chain_odom: FloatArray, sigma: FloatArray, a: IntArray, c: IntArray, z: FloatArray
) -> FloatArray:
    """``(L, 3, 3)`` covariance of the odometry from chain pose a to c, residual frame.

    ``sigma`` ``(K-1, 3, 3)``: covariance of each chain factor in its frame.
    """
    b = cv.rotation_blocks(chain_odom[:-1, 2])
    w = b @ sigma @ b.transpose(0, 2, 1)
    m = np.eye(3) - _lever(chain_odom[1:, :2])
    zero = np.zeros((1, 3, 3))
    s1 = np.concatenate([zero, np.cumsum(m @ w @ m.transpose(0, 2, 1), axis=0)])
    s2 = np.concatenate([zero, np.cumsum(m @ w, axis=0)])
    s3 = np.concatenate([zero, np.cumsum(w, axis=0)])
    d1, d2, d3 = s1[c] - s1[a], s2[c] - s2[a], s3[c] - s3[a]
    nj = _lever(chain_odom[c, :2])
    cov_j = d1 + nj @ d2.transpose(0, 2, 1) + d2 @ nj.transpose(0, 2, 1)
    cov_j = cov_j + nj @ d3 @ nj.transpose(0, 2, 1)
    # Relative pose in frame a, then in the residual's frame (rotation by theta_z).
    ba = cv.rotation_blocks(chain_odom[a, 2])
    tz = cv.rotation_blocks(z[:, 2])
    rot = ba @ tz
    return rot.transpose(0, 2, 1) @ cov_j @ rot


CHI2_1_MEDIAN = 0.454936423119572  # median of the chi-square distribution with 1 dof


def _median_chi2(e: FloatArray, total: FloatArray) -> float:
    """Median of ``e_k^T total_k^-1 e_k`` over closures."""
    chi2 = np.einsum("ka,ka->k", e, np.linalg.solve(total, e[:, :, None])[:, :, 0])
    return float(np.median(chi2))


def _fit(median_at: Callable[[float], float], target: float) -> float | None:
    """Scale in ``_SCALE_RANGE`` where the (falling) ``median_at(scale)`` meets ``target``."""
    lo, hi = (math.log(v) for v in _SCALE_RANGE)
    if median_at(math.exp(hi)) > target or median_at(math.exp(lo)) < target:
        return None  # no scale fits: closures disagree among themselves, or odometry is exact
    for _ in range(_BISECTIONS):
        mid = 0.5 * (lo + hi)
        if median_at(math.exp(mid)) > target:
            lo = mid
        else:
            hi = mid
    return math.exp(0.5 * (lo + hi))


def suggest_scale(graph: PoseGraph, order: IntArray, odom_xyt: FloatArray) -> NoiseScale:
    """Odometry sigma scales that make the median closure chi2 the chi2 median.

    The yaw scale first, from the closures' yaw alone (1 dof: the relative yaw
    depends on the yaw sigmas only); then, with it, the translation scale from
    the full 3-dof chi2; and one scale on every sigma from the 3-dof chi2.
    """
    e, cov_odo, cov_loop = closure_disagreements(graph, order, odom_xyt)
    if e.shape[0] == 0:
        return NoiseScale(None, None, None, 0, None)
    xy, yaw = cov_odo[:, 0], cov_odo[:, 1]

    def both(scale: float) -> float:
        return _median_chi2(e, scale * scale * (xy + yaw) + cov_loop)

    def yaw_only(scale: float) -> float:
        var = scale * scale * yaw[:, 2, 2] + cov_loop[:, 2, 2]
        return float(np.median(e[:, 2] ** 2 / var))

    s_yaw = _fit(yaw_only, CHI2_1_MEDIAN)
    s_xy = None
    if s_yaw is not None:
        yaw_part = s_yaw * s_yaw * yaw + cov_loop

        def xy_given_yaw(scale: float) -> float:
            return _median_chi2(e, scale * scale * xy + yaw_part)

        s_xy = _fit(xy_given_yaw, CHI2_3_MEDIAN)
    return NoiseScale(_fit(both, CHI2_3_MEDIAN), s_xy, s_yaw, e.shape[0], both(1.0))

"""Marginal covariance of one pose of a solved graph (Laplace approximation).

The covariance of pose k is the ``(3, 3)`` block of ``H^-1`` at k, with ``H =
J^T Omega J`` the Gauss-Newton information matrix at the solution (robust
weights applied when given). Fixed poses are held, so the marginal is
conditioned on them. Only three columns of ``H^-1`` are solved for, with one
sparse factorization.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from posegraph_ros.core import factors, linear
from posegraph_ros.core.graph import FactorKind, PoseGraph

FloatArray = NDArray[np.float64]


def _block_triplets(
    rows: NDArray[np.int64], cols: NDArray[np.int64], blocks: FloatArray
) -> tuple[NDArray[np.int64], NDArray[np.int64], FloatArray]:
    """COO triplets of ``(K, 3, 3)`` blocks placed at block rows/cols."""
    r = (3 * rows)[:, None, None] + np.arange(3)[None, :, None]
    c = (3 * cols)[:, None, None] + np.arange(3)[None, None, :]
    shape = blocks.shape
    return (
        np.broadcast_to(r, shape).ravel(),
        np.broadcast_to(c, shape).ravel(),
        blocks.ravel(),
    )


def information_matrix(
    graph: PoseGraph, poses_xyt: FloatArray, weights: FloatArray | None = None
) -> sp.csc_matrix:
    """``(3N, 3N)`` Gauss-Newton information ``J^T Omega J`` at ``poses_xyt``.

    Args:
        graph: factors.
        poses_xyt: ``(N, 3)`` linearization point.
        weights: ``(M,)`` robust weight per factor, or None for 1.

    Returns:
        Symmetric sparse matrix, both triangles.
    """
    n = graph.num_poses
    info = graph.factor_info
    if weights is not None:
        info = info * np.asarray(weights, dtype=np.float64)[:, None, None]
    fi, fj = graph.factor_i, graph.factor_j
    rel = graph.factor_kind != FactorKind.PRIOR
    _, ji, jj = factors.edge_error_jacobians(
        poses_xyt[fi[rel]], poses_xyt[fj[rel]], graph.factor_z_xyt[rel]
    )
    omega = info[rel]
    # Blocks J_a^T Omega J_b of each relative factor.
    ji_t_omega = np.transpose(ji, (0, 2, 1)) @ omega
    h_ii = ji_t_omega @ ji
    h_ij = ji_t_omega @ jj
    h_jj = np.transpose(jj, (0, 2, 1)) @ omega @ jj
    prior = ~rel
    _, jp = factors.prior_error_jacobian(poses_xyt[fi[prior]], graph.factor_z_xyt[prior])
    h_pp = np.transpose(jp, (0, 2, 1)) @ info[prior] @ jp
    parts = [
        _block_triplets(fi[rel], fi[rel], h_ii),
        _block_triplets(fi[rel], fj[rel], h_ij),
        _block_triplets(fj[rel], fi[rel], np.transpose(h_ij, (0, 2, 1))),
        _block_triplets(fj[rel], fj[rel], h_jj),
        _block_triplets(fi[prior], fi[prior], h_pp),
    ]
    rows = np.concatenate([p[0] for p in parts])
    cols = np.concatenate([p[1] for p in parts])
    vals = np.concatenate([p[2] for p in parts])
    return sp.csc_matrix((vals, (rows, cols)), shape=(3 * n, 3 * n))


def pose_marginal(
    graph: PoseGraph,
    poses_xyt: FloatArray,
    index: int,
    weights: FloatArray | None = None,
) -> FloatArray | None:
    """``(3, 3)`` marginal covariance of pose ``index``, or None when it is undefined.

    None is returned when the pose is fixed or the information matrix is
    singular (no prior and no fixed pose, or an unconstrained direction).
    """
    free = ~graph.fixed
    if not free[index]:
        return None
    h = information_matrix(graph, poses_xyt, weights)
    keep = np.repeat(free, 3)
    h_free = h[keep][:, keep].tocsc()
    position = int(np.count_nonzero(free[:index]))
    rhs = np.zeros((h_free.shape[0], 3))
    rhs[3 * position : 3 * position + 3] = np.eye(3)
    try:
        cols = linear.solve_spd(h_free, rhs)
    except (linear.NotPositiveDefiniteError, ArithmeticError, ValueError, RuntimeError):
        return None
    block = cols[3 * position : 3 * position + 3]
    block = 0.5 * (block + block.T)
    if not np.all(np.isfinite(block)) or np.linalg.eigvalsh(block).min() <= 0.0:
        return None
    return block

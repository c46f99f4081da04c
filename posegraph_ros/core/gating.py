"""Chi-square gating of new loop closures against the current estimate.

A candidate closure ``Z`` between poses i and j has the residual ``e =
t2v(Z^-1 Xi^-1 Xj)`` at the current estimate. Under the hypothesis that the
closure is true, ``e`` is zero-mean with covariance

    S = Omega_z^-1 + J Sigma_ij J^T,        J = [Ji  Jj]   (3 x 6),

where ``Omega_z`` is the closure's information (already in the residual's
frame, as every factor's information is) and ``Sigma_ij`` is the ``(6, 6)``
joint marginal covariance of the two poses in the graph without the
candidate (Laplace approximation at the estimate, see ``marginals.py``).
The cross-covariance ``Sigma_ij`` matters: two poses joined by a short,
certain chain are strongly correlated, so their *relative* pose is much more
certain than either marginal says. The gate accepts the closure when the
squared Mahalanobis distance ``d2 = e^T S^-1 e`` is at most a chi-square
quantile with 3 degrees of freedom.

The module is ROS-free; the back end calls :func:`gate_loop_closures` (or
:func:`gate_loop_closure` for one) with its graph and current estimate.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.stats import chi2 as chi2_distribution

from posegraph_ros.core import factors, linear
from posegraph_ros.core.graph import PoseGraph
from posegraph_ros.core.marginals import information_matrix
from posegraph_ros.core.sparsity import anchor_mask

_LOG = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

RESIDUAL_DOF = 3
# Marginal columns are solved in chunks so a big batch of candidates never
# needs a dense (3N, 3K) block larger than this many columns at once.
_MAX_COLUMNS_PER_SOLVE = 600


def chi2_threshold(probability: float, dof: int = RESIDUAL_DOF) -> float:
    """Chi-square quantile: the gate value accepting ``probability`` of true closures.

    Args:
        probability: in (0, 1), e.g. 0.999.
        dof: degrees of freedom (3 for an SE(2) residual).

    Returns:
        The threshold on ``d2`` (e.g. 16.27 for 0.999 and 3 dof).
    """
    if not 0.0 < probability < 1.0:
        raise ValueError(f"probability must be in (0, 1), got {probability}")
    return float(chi2_distribution.ppf(probability, dof))


@dataclass(frozen=True)
class GateResult:
    """Outcome of gating K candidate closures.

    Attributes:
        chi2: ``(K,)`` squared Mahalanobis distance ``e^T S^-1 e`` (inf for
            non-finite input).
        accepted: ``(K,)`` True where ``chi2 <= threshold_chi2``.
        threshold_chi2: the gate value used.
        used_marginals: False when the pose covariance was unavailable
            (singular information) and only ``Omega_z^-1`` was used, a
            stricter gate.
    """

    chi2: FloatArray
    accepted: BoolArray
    threshold_chi2: float
    used_marginals: bool


def _free_positions(graph: PoseGraph) -> IntArray:
    """``(N,)`` position of each pose among the free ones, -1 for held poses."""
    held, _ = anchor_mask(graph)
    positions = np.full(graph.num_poses, -1, dtype=np.int64)
    positions[~held] = np.arange(int(np.count_nonzero(~held)))
    return positions


def joint_marginals(
    graph: PoseGraph,
    poses_xyt: FloatArray,
    i: ArrayLike,
    j: ArrayLike,
    weights: FloatArray | None = None,
) -> FloatArray:
    """``(K, 6, 6)`` joint marginal covariances of the pose pairs ``(i_k, j_k)``.

    Rows/columns 0-2 are pose i, 3-5 pose j, in ``(x, y, theta)`` with the
    solver's additive coordinates. Held poses (fixed, or pose 0 holding the
    gauge) have zero covariance: the marginal is conditioned on them.

    Args:
        graph: the graph without the candidates.
        poses_xyt: ``(N, 3)`` linearization point (the current estimate).
        i: ``(K,)`` older pose indices.
        j: ``(K,)`` newer pose indices.
        weights: ``(M,)`` robust weight per factor from the last solve, so
            down-weighted outliers do not make the estimate look certain.

    Returns:
        The covariances.

    Raises:
        linear.NotPositiveDefiniteError: the information matrix is singular.
    """
    i = np.asarray(i, dtype=np.int64).reshape(-1)
    j = np.asarray(j, dtype=np.int64).reshape(-1)
    positions = _free_positions(graph)
    h = information_matrix(graph, poses_xyt, weights)
    keep = np.repeat(positions >= 0, 3)
    h_free = h[keep][:, keep].tocsc()

    poses_needed = np.unique(np.concatenate([i, j]))
    poses_needed = poses_needed[positions[poses_needed] >= 0]
    # columns[:, 3u:3u+3] = H^-1 columns of needed pose u (rows: all free unknowns).
    columns = np.zeros((h_free.shape[0], 3 * poses_needed.shape[0]))
    rows = (3 * positions[poses_needed])[:, None] + np.arange(3)
    for start in range(0, poses_needed.shape[0], _MAX_COLUMNS_PER_SOLVE // 3):
        chunk = slice(start, min(start + _MAX_COLUMNS_PER_SOLVE // 3, poses_needed.shape[0]))
        rhs = np.zeros((h_free.shape[0], 3 * (chunk.stop - chunk.start)))
        rhs[rows[chunk].ravel(), np.arange(rhs.shape[1])] = 1.0
        columns[:, 3 * chunk.start : 3 * chunk.stop] = linear.solve_spd(h_free, rhs)

    slot = np.full(graph.num_poses, -1, dtype=np.int64)
    slot[poses_needed] = np.arange(poses_needed.shape[0])
    joint = np.zeros((i.shape[0], 6, 6))
    ends = (i, j)
    for a in range(2):
        for b in range(2):
            both_free = (slot[ends[a]] >= 0) & (slot[ends[b]] >= 0)
            k = np.flatnonzero(both_free)
            row_idx = (3 * positions[ends[a][k]])[:, None, None] + np.arange(3)[None, :, None]
            col_idx = (3 * slot[ends[b][k]])[:, None, None] + np.arange(3)[None, None, :]
            joint[k, 3 * a : 3 * a + 3, 3 * b : 3 * b + 3] = columns[row_idx, col_idx]
    # Symmetrize away the round-off of the separate column solves.
    return 0.5 * (joint + np.transpose(joint, (0, 2, 1)))


def relative_residual_covariance(
    poses_xyt: FloatArray,
    i: IntArray,
    j: IntArray,
    z_xyt: FloatArray,
    joint_cov: FloatArray,
) -> tuple[FloatArray, FloatArray]:
    """Residuals and their covariance due to the pose uncertainty.

    Args:
        poses_xyt: ``(N, 3)`` current estimate.
        i: ``(K,)`` older pose indices.
        j: ``(K,)`` newer pose indices.
        z_xyt: ``(K, 3)`` measurements (pose j in frame i).
        joint_cov: ``(K, 6, 6)`` joint marginals from :func:`joint_marginals`.

    Returns:
        ``(e, cov)``: ``(K, 3)`` residuals and ``(K, 3, 3)`` ``J Sigma_ij J^T``.
    """
    e, jac_i, jac_j = factors.edge_error_jacobians(poses_xyt[i], poses_xyt[j], z_xyt)
    jac = np.concatenate([jac_i, jac_j], axis=2)  # (K, 3, 6)
    cov = jac @ joint_cov @ np.transpose(jac, (0, 2, 1))
    return e, cov


def mahalanobis_chi2(e: FloatArray, info_xyt: FloatArray, cov_poses: FloatArray) -> FloatArray:
    """``e^T (Omega^-1 + cov_poses)^-1 e`` per candidate.

    Args:
        e: ``(K, 3)`` residuals.
        info_xyt: ``(K, 3, 3)`` measurement information (residual frame).
        cov_poses: ``(K, 3, 3)`` residual covariance from the pose uncertainty.

    Returns:
        ``(K,)`` squared distances; inf where the input is not finite or the
        total covariance is singular.
    """
    out = np.full(e.shape[0], np.inf)
    finite = (
        np.isfinite(e).all(axis=1)
        & np.isfinite(info_xyt).all(axis=(1, 2))
        & np.isfinite(cov_poses).all(axis=(1, 2))
    )
    # A singular information matrix (or total covariance) leaves its candidate at inf.
    finite &= np.linalg.det(info_xyt) > 0.0
    k = np.flatnonzero(finite)
    if k.size == 0:
        return out
    total = np.linalg.inv(info_xyt[k]) + cov_poses[k]
    try:
        out[k] = np.einsum("ki,ki->k", e[k], np.linalg.solve(total, e[k][:, :, None])[:, :, 0])
    except np.linalg.LinAlgError:
        for row, kk in enumerate(k):  # rare: find the singular one(s) individually
            try:
                out[kk] = float(e[kk] @ np.linalg.solve(total[row], e[kk]))
            except np.linalg.LinAlgError:
                continue
    return out


def gate_loop_closures(
    graph: PoseGraph,
    poses_xyt: FloatArray,
    i: ArrayLike,
    j: ArrayLike,
    z_xyt: ArrayLike,
    info_xyt: ArrayLike,
    threshold_chi2: float,
    weights: FloatArray | None = None,
) -> GateResult:
    """Gate K candidate loop closures against the current estimate.

    Every candidate is judged against the same graph (the candidates are not
    added to it), with one factorization of the information matrix.

    Args:
        graph: the graph without the candidates.
        poses_xyt: ``(N, 3)`` current estimate.
        i: ``(K,)`` older pose indices (into ``graph``).
        j: ``(K,)`` newer pose indices.
        z_xyt: ``(K, 3)`` measurements, pose j in frame i.
        info_xyt: ``(K, 3, 3)`` their information matrices (residual frame).
        threshold_chi2: accept ``d2 <= threshold_chi2`` (see :func:`chi2_threshold`).
        weights: ``(M,)`` robust weights of ``graph``'s factors from the last solve.

    Returns:
        The gate result.

    Raises:
        ValueError: pose indices out of range, a self-loop, or mismatched shapes.
    """
    i = np.asarray(i, dtype=np.int64).reshape(-1)
    j = np.asarray(j, dtype=np.int64).reshape(-1)
    z = np.asarray(z_xyt, dtype=np.float64).reshape(-1, 3)
    info = np.asarray(info_xyt, dtype=np.float64).reshape(-1, 3, 3)
    poses = np.asarray(poses_xyt, dtype=np.float64)
    n = graph.num_poses
    if not (i.shape[0] == j.shape[0] == z.shape[0] == info.shape[0]):
        raise ValueError("i, j, z_xyt and info_xyt must describe the same number of closures")
    if poses.shape != (n, 3):
        raise ValueError(f"poses_xyt must have shape ({n}, 3), got {poses.shape}")
    if i.size and (min(i.min(), j.min()) < 0 or max(i.max(), j.max()) >= n):
        raise ValueError(f"pose index out of range 0..{n - 1}")
    if np.any(i == j):
        raise ValueError("a loop closure must join two different poses")
    if i.size == 0:
        empty = np.zeros(0)
        return GateResult(empty, empty.astype(bool), float(threshold_chi2), True)

    used_marginals = True
    try:
        joint = joint_marginals(graph, poses, i, j, weights)
    except (linear.NotPositiveDefiniteError, ArithmeticError, ValueError, RuntimeError) as err:
        # Without a pose covariance the gate is stricter, never looser.
        _LOG.debug("loop-closure gate without pose covariance: %s", err)
        joint = np.zeros((i.shape[0], 6, 6))
        used_marginals = False
    e, cov = relative_residual_covariance(poses, i, j, z, joint)
    d2 = mahalanobis_chi2(e, info, cov)
    return GateResult(d2, d2 <= threshold_chi2, float(threshold_chi2), used_marginals)


def gate_loop_closure(
    graph: PoseGraph,
    poses_xyt: FloatArray,
    i: int,
    j: int,
    z_xyt: ArrayLike,
    info_xyt: ArrayLike,
    threshold_chi2: float,
    weights: FloatArray | None = None,
) -> tuple[bool, float]:
    """Gate one candidate; see :func:`gate_loop_closures`.

    Returns:
        ``(accepted, chi2)``.
    """
    result = gate_loop_closures(
        graph, poses_xyt, [i], [j], [z_xyt], [info_xyt], threshold_chi2, weights
    )
    return bool(result.accepted[0]), float(result.chi2[0])

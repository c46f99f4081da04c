"""Initial estimates for batch optimization (``--init``).

* ``file``: the graph's current values (the file's vertices).
* ``odometry``: the sequential edges k-1 -> k composed from pose 0.
* ``chordal``: rotation first, then translation, both by linear least squares
  (no initial guess needed). Headings are found as unit complex numbers
  ``u_k ~ exp(i theta_k)``: every relative factor asks ``u_j = u_i exp(i z_theta)``,
  which is linear in ``u`` and has no 2 pi ambiguity (the chordal relaxation
  of SO(2) synchronization; LAGO-like). Given headings, the g2o residual is
  linear in the translations. Gauss-Newton from there lands in the best known
  basin on all shared datasets, MIT included.
* ``incremental``: poses added in order, chaining odometry, and the graph so
  far re-solved (warm started) whenever a loop closure joins it.

All methods keep fixed poses (and pose 0 when it anchors the gauge) at their
current values, and treat priors as factors from a fixed world origin.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from posegraph_ros.core import g2o, linear, se2
from posegraph_ros.core.graph import FactorKind, PoseGraph
from posegraph_ros.core.solver import (
    Solver,
    SolverError,
    SolverOptions,
    anchor_mask,
    check_connected,
)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

DEFAULT_INIT = "chordal"


def init_file(graph: PoseGraph) -> FloatArray:
    """The graph's current pose values, ``(N, 3)`` copy."""
    return graph.poses_xyt.copy()


def init_odometry(graph: PoseGraph) -> FloatArray:
    """Compose the sequential edges from pose 0 (at its current value).

    Returns:
        ``(N, 3)`` chained poses.

    Raises:
        ValueError: some pose has no edge to its predecessor.
    """
    return g2o.odometry_chain(graph)


# ------------------------------------------------------------------ chordal
def _linear_least_squares(
    a_blocks: FloatArray,
    b_blocks: FloatArray,
    weights: FloatArray,
    target: FloatArray,
    fi: IntArray,
    fj: IntArray,
    known_values: FloatArray,
    known: NDArray[np.bool_],
) -> FloatArray:
    """Minimize ``sum_k r_k^T W_k r_k`` with ``r_k = A_k x_j + B_k x_i - t_k``.

    Args:
        a_blocks: ``(K, 2, 2)`` coefficients of the second node ``x_j``.
        b_blocks: ``(K, 2, 2)`` coefficients of the first node ``x_i``.
        weights: ``(K, 2, 2)`` SPD weights.
        target: ``(K, 2)`` targets.
        fi: ``(K,)`` first node of each term.
        fj: ``(K,)`` second node of each term.
        known_values: ``(V, 2)`` values of the known nodes (others ignored).
        known: ``(V,)`` nodes held at ``known_values``.

    Returns:
        ``(V, 2)`` solution, known rows unchanged.
    """
    out = np.where(known[:, None], known_values, 0.0)
    col = np.full(known.shape[0], -1, dtype=np.int64)
    free = np.flatnonzero(~known)
    col[free] = np.arange(free.shape[0])
    n = 2 * free.shape[0]
    if n == 0:
        return out
    # Known nodes move to the target: t' = t - A x_j_known - B x_i_known.
    moved = target - _apply(a_blocks, out[fj] * known[fj, None])
    moved -= _apply(b_blocks, out[fi] * known[fi, None])
    wt = _apply(weights, moved)
    terms = ((fj, a_blocks), (fi, b_blocks))
    rhs = np.zeros(n + 2)  # the last two slots collect known nodes' rows
    rows, cols, vals = [], [], []
    for end, coeff in terms:
        slot = np.where(col[end] >= 0, 2 * col[end], n)
        proj = _apply(coeff.transpose(0, 2, 1), wt)
        for r in range(2):
            rhs += np.bincount(slot + r, weights=proj[:, r], minlength=n + 2)
    for end1, coeff1 in terms:
        left = coeff1.transpose(0, 2, 1) @ weights
        for end2, coeff2 in terms:
            block = left @ coeff2
            ok = (col[end1] >= 0) & (col[end2] >= 0)
            for r in range(2):
                for c in range(2):
                    rows.append(2 * col[end1[ok]] + r)
                    cols.append(2 * col[end2[ok]] + c)
                    vals.append(block[ok, r, c])
    matrix = sp.csc_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)
    )
    out[free] = linear.solve_spd(matrix, rhs[:n]).reshape(-1, 2)
    return out


def _apply(blocks: FloatArray, vectors: FloatArray) -> FloatArray:
    """``(K, 2)`` products of ``(K, 2, 2)`` blocks with ``(K, 2)`` vectors."""
    return np.einsum("kab,kb->ka", blocks, vectors)


def _rotation_precision(info: FloatArray) -> FloatArray:
    """``(K,)`` heading precision ``1 / Sigma_theta_theta`` (marginal of ``Omega^-1``).

    Computed as the Schur complement ``o22 - o_t^T Omega_tt^-1 o_t``, which
    needs no inverse of a possibly singular ``Omega``; where ``Omega_tt`` is
    singular the conditional precision ``o22`` is used.
    """
    o00, o01, o02 = info[:, 0, 0], info[:, 0, 1], info[:, 0, 2]
    o11, o12, o22 = info[:, 1, 1], info[:, 1, 2], info[:, 2, 2]
    det = o00 * o11 - o01 * o01
    regular = det > 1e-12 * np.maximum(o00 * o11, 1e-300)
    quad = o11 * o02 * o02 - 2.0 * o01 * o02 * o12 + o00 * o12 * o12
    kappa = np.where(regular, o22 - quad / np.where(regular, det, 1.0), o22)
    return np.maximum(kappa, 0.0)


def init_chordal(graph: PoseGraph) -> FloatArray:
    """Rotation-first linear initialization (see module docstring).

    Returns:
        ``(N, 3)`` poses.

    Raises:
        DisconnectedGraphError: some poses cannot reach an anchor.
        SolverError: a linear system is singular (some pose has no heading or
            no translation information).
    """
    try:
        return _chordal(graph)
    except linear.NotPositiveDefiniteError:
        raise SolverError(
            "chordal initialization: singular system (some pose lacks heading or translation "
            "information); try --init odometry or file"
        ) from None


def _chordal(graph: PoseGraph) -> FloatArray:
    """Body of :func:`init_chordal`."""
    n_poses = graph.num_poses
    if graph.num_factors == 0 or n_poses == 0:
        return graph.poses_xyt.copy()
    fixed, _ = anchor_mask(graph)
    check_connected(graph, fixed)
    prior = graph.factor_kind == FactorKind.PRIOR
    # Priors are factors from a known world node N at the origin; relative
    # factors from a pose to itself carry no information about the poses.
    keep = prior | (graph.factor_i != graph.factor_j)
    fi = np.where(prior, n_poses, graph.factor_i)[keep].astype(np.int64)
    fj = graph.factor_j[keep].astype(np.int64)
    z = graph.factor_z_xyt[keep]
    info = graph.factor_info[keep]
    known = np.append(fixed, True)
    current = np.vstack([graph.poses_xyt, np.zeros((1, 3))])
    eye = np.broadcast_to(np.eye(2), (fi.shape[0], 2, 2))

    # Headings as u = (cos, sin): u_j - R(z_theta) u_i = 0, weight kappa I.
    u_known = np.column_stack([np.cos(current[:, 2]), np.sin(current[:, 2])])
    kappa = _rotation_precision(info)[:, None, None] * eye
    u = _linear_least_squares(
        eye, -se2.rot2(z[:, 2]), kappa, np.zeros((fi.shape[0], 2)), fi, fj, u_known, known
    )
    headings = np.arctan2(u[:, 1], u[:, 0])
    headings[-1] = 0.0

    # Translations: t_j - t_i = R(theta_i) z_t, weighted by the translation
    # information rotated into the world frame, R(theta_i + z_theta) Omega_tt R^T.
    target = _apply(se2.rot2(headings[fi]), z[:, :2])
    r_world = se2.rot2(headings[fi] + z[:, 2])
    weights = r_world @ info[:, :2, :2] @ r_world.transpose(0, 2, 1)
    translations = _linear_least_squares(eye, -eye, weights, target, fi, fj, current[:, :2], known)
    poses = np.column_stack([translations[:n_poses], headings[:n_poses]])
    poses[fixed] = graph.poses_xyt[fixed]
    return poses


# -------------------------------------------------------------- incremental
def init_incremental(graph: PoseGraph, options: SolverOptions | None = None) -> FloatArray:
    """Grow the graph in pose order; re-solve whenever a loop closure joins it.

    Poses are chained by odometry; at every pose that closes a loop (the newer
    end of a non-sequential factor) the graph of poses ``0..k`` is solved,
    warm started, and the not-yet-solved tail is moved rigidly with pose k
    (the same as re-chaining its odometry from the corrected pose).

    Args:
        graph: the full graph (not modified).
        options: solver options for the intermediate solves.

    Returns:
        ``(N, 3)`` poses.
    """
    solver = Solver(options or SolverOptions(max_iterations=30))
    poses = init_odometry(graph)
    prior = graph.factor_kind == FactorKind.PRIOR
    loop = (np.abs(graph.factor_i - graph.factor_j) > 1) & ~prior
    closing = np.unique(np.maximum(graph.factor_i, graph.factor_j)[loop])
    for k in closing.tolist():
        result = solver.solve(_subgraph(graph, k + 1), poses[: k + 1])
        correction = se2.compose(result.poses_xyt[k], se2.inverse(poses[k]))
        poses[k + 1 :] = se2.compose(correction, poses[k + 1 :])
        poses[: k + 1] = result.poses_xyt
    return poses


def _subgraph(graph: PoseGraph, n_first: int) -> PoseGraph:
    """Poses ``0..n_first-1`` and the factors among them."""
    sub = PoseGraph()
    sub.add_poses(graph.poses_xyt[:n_first])
    sub.set_fixed(np.flatnonzero(graph.fixed[:n_first]))
    inside = (graph.factor_i < n_first) & (graph.factor_j < n_first)
    sub.add_factors(
        graph.factor_i[inside],
        graph.factor_j[inside],
        graph.factor_z_xyt[inside],
        graph.factor_info[inside],
        graph.factor_kind[inside],
    )
    return sub


# ---------------------------------------------------------------- registry
INIT_METHODS: dict[str, Callable[[PoseGraph], FloatArray]] = {
    "file": init_file,
    "odometry": init_odometry,
    "chordal": init_chordal,
    "incremental": init_incremental,
}


def initialize(graph: PoseGraph, method: str = DEFAULT_INIT) -> FloatArray:
    """Initial poses by name (one of :data:`INIT_METHODS`).

    Raises:
        ValueError: unknown method.
    """
    try:
        func = INIT_METHODS[method]
    except KeyError:
        raise ValueError(
            f"unknown init {method!r}; choose from {', '.join(INIT_METHODS)}"
        ) from None
    return func(graph)

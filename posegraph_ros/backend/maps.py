"""Loaded maps and localization: map poses, appending a save, freezing, the sliding window.

A *map pose* is a graph pose that is not on the live keyframe chain: it came
from a save loaded with ``append`` (or ``replace`` with an initial pose), or
it was frozen when localization began. Map poses keep their stamps; a loop
closure or prior names one by its stamp (within ``stamp_tolerance_sec``) when
the stamp lies outside the live chain's span.

In localization the map poses are held fixed by the solver, and the live
chain is a window of at most ``localization_window_keyframes`` keyframes: after
each solve the oldest ones are dropped with every factor touching them, and
what those factors said about the new window start is kept as one prior on it:
the dropped poses are eliminated from the factors' quadratic model at the
solved estimate (Schur complement, information and gradient, so the prior
pulls as they did), the other end of a factor to a pose outside the window held
fixed. Map poses are fixed there, so factors to them lose nothing but their
relinearization; a closure from a dropped keyframe to a later one in the window
is the one approximation.

Plain functions and a small container; the back end holds its lock around every call.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from posegraph_ros.backend import covariance as cv
from posegraph_ros.core import se2
from posegraph_ros.core.factors import edge_error_jacobians, prior_error_jacobian
from posegraph_ros.core.graph import FactorKind, PoseGraph

if TYPE_CHECKING:  # the trajectory imports this module
    from posegraph_ros.backend.trajectory import Trajectory

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

MAPPING = "mapping"
LOCALIZATION = "localization"
MODES = (MAPPING, LOCALIZATION)
LOAD_REPLACE = "replace"
LOAD_APPEND = "append"
LOAD_MODES = (LOAD_REPLACE, LOAD_APPEND)

# Relative size of the smallest eigenvalue for a window prior to count as positive definite.
_SPD_RATIO = 1e-12


class MapPoses:
    """Graph indices of the map poses with their stamps, sorted by stamp.

    Attributes:
        frozen: True in localization (the solver holds these poses fixed).
    """

    def __init__(self) -> None:
        self._indices = np.zeros(0, dtype=np.int64)
        self._stamps = np.zeros(0, dtype=np.int64)
        self.frozen = False

    def __len__(self) -> int:
        return len(self._indices)

    @property
    def indices(self) -> IntArray:
        """``(K,)`` graph indices in stamp order (copy)."""
        return self._indices.copy()

    def add(self, indices: IntArray, stamps_ns: IntArray) -> None:
        """Add poses ``indices`` with their ``stamps_ns`` (both ``(K,)``)."""
        idx = np.concatenate([self._indices, np.asarray(indices, dtype=np.int64)])
        st = np.concatenate([self._stamps, np.asarray(stamps_ns, dtype=np.int64)])
        order = np.argsort(st, kind="stable")
        self._indices, self._stamps = idx[order], st[order]

    def contains(self, index: int) -> bool:
        """True when graph pose ``index`` is a map pose."""
        return bool(np.any(self._indices == index))

    def mask(self, num_poses: int) -> NDArray[np.bool_]:
        """``(num_poses,)`` True for map poses."""
        out = np.zeros(num_poses, dtype=bool)
        out[self._indices] = True
        return out

    def lookup(self, stamp_ns: int, tol_ns: float) -> int | None:
        """Graph index of the map pose nearest ``stamp_ns`` within ``tol_ns``, else None."""
        if not len(self._stamps):
            return None
        k = int(np.searchsorted(self._stamps, stamp_ns))
        candidates = [p for p in (k - 1, k) if 0 <= p < len(self._stamps)]
        gaps = [abs(int(self._stamps[p]) - stamp_ns) for p in candidates]
        best = int(np.argmin(gaps))
        return int(self._indices[candidates[best]]) if gaps[best] <= tol_ns else None

    def remap(self, new_index: IntArray) -> None:
        """Follow a renumbering (``new_index[old]``, -1 = removed)."""
        mapped = new_index[self._indices]
        kept = mapped >= 0
        self._indices, self._stamps = mapped[kept], self._stamps[kept]


def append_graph(graph: PoseGraph, loaded: PoseGraph) -> IntArray:
    """Append every pose and factor of ``loaded`` to ``graph``; the new ``(K,)`` pose indices."""
    new = graph.add_poses(loaded.poses_xyt, loaded.stamps_ns)
    offset = int(new[0]) if len(new) else graph.num_poses
    if loaded.num_factors:
        graph.add_factors(
            loaded.factor_i + offset,
            loaded.factor_j + offset,
            loaded.factor_z_xyt,
            loaded.factor_info,
            loaded.factor_kind,
        )
    return new


def gauge_priors(graph: PoseGraph, head: int, head_odom_xyt: FloatArray) -> NDArray[np.bool_]:
    """``(M,)`` True for the first-keyframe prior of the live chain.

    That prior is the one at the chain head whose measurement is the head's
    odom pose (it says "map = odom at the start"); a user prior at that stamp
    has a measurement of its own and is not matched.
    """
    return (
        (graph.factor_kind == FactorKind.PRIOR)
        & (graph.factor_i == head)
        & np.all(graph.factor_z_xyt == np.asarray(head_odom_xyt)[None, :], axis=1)
    )


def rigid_move(poses_xyt: FloatArray, at: int, target_xyt: FloatArray) -> FloatArray:
    """``(3,)`` transform T with ``T * poses_xyt[at] == target_xyt`` (apply as ``T * pose``)."""
    return se2.compose(np.asarray(target_xyt, dtype=np.float64), se2.inverse(poses_xyt[at]))


def _local_system(
    graph: PoseGraph, poses_xyt: FloatArray, local: IntArray, factors: NDArray[np.bool_]
) -> tuple[FloatArray, FloatArray]:
    """Dense Gauss-Newton system of ``factors`` over the poses ``local``.

    Endpoints outside ``local`` are held (their blocks are left out).

    Returns:
        ``(H (3L, 3L), g (3L,))``: information ``J^T Omega J`` and gradient ``J^T Omega e``.
    """
    n_local = len(local)
    position = np.full(graph.num_poses, -1, dtype=np.int64)
    position[local] = np.arange(n_local)
    h = np.zeros((3 * n_local, 3 * n_local))
    grad = np.zeros(3 * n_local)
    fi, fj = graph.factor_i[factors], graph.factor_j[factors]
    z, info = graph.factor_z_xyt[factors], graph.factor_info[factors]
    prior = graph.factor_kind[factors] == FactorKind.PRIOR
    rel = ~prior
    e_rel, ji, jj = edge_error_jacobians(poses_xyt[fi[rel]], poses_xyt[fj[rel]], z[rel])
    e_prior, jp = prior_error_jacobian(poses_xyt[fi[prior]], z[prior])
    for a, ja, e, omega in (
        (fi[rel], ji, e_rel, info[rel]),
        (fj[rel], jj, e_rel, info[rel]),
        (fi[prior], jp, e_prior, info[prior]),
    ):
        pa = position[a]
        inside = pa >= 0
        g = np.einsum("kji,kjl,kl->ki", ja[inside], omega[inside], e[inside])
        rows = 3 * pa[inside][:, None] + np.arange(3)[None, :]
        np.add.at(grad, rows, g)
    # One (pose a, pose b, J_a, J_b, Omega) term per factor endpoint pair.
    terms = [
        (fi[rel], fi[rel], ji, ji, info[rel]),
        (fi[rel], fj[rel], ji, jj, info[rel]),
        (fj[rel], fi[rel], jj, ji, info[rel]),
        (fj[rel], fj[rel], jj, jj, info[rel]),
        (fi[prior], fi[prior], jp, jp, info[prior]),
    ]
    for a, b, ja, jb, omega in terms:
        pa, pb = position[a], position[b]
        inside = (pa >= 0) & (pb >= 0)
        blocks = np.transpose(ja[inside], (0, 2, 1)) @ omega[inside] @ jb[inside]
        rows = 3 * pa[inside][:, None, None] + np.arange(3)[None, :, None]
        cols = 3 * pb[inside][:, None, None] + np.arange(3)[None, None, :]
        shape = blocks.shape
        np.add.at(h, (np.broadcast_to(rows, shape), np.broadcast_to(cols, shape)), blocks)
    return h, grad


def window_prior(
    graph: PoseGraph, dropped: IntArray, head: int
) -> tuple[FloatArray, FloatArray] | None:
    """A prior on ``head`` that stands for the ``dropped`` poses and their factors.

    The factors touching ``dropped`` are linearized at the current estimate
    and the dropped poses eliminated (Schur complement onto ``head``): the
    quadratic ``1/2 dx^T L dx + g^T dx`` they leave on ``head``. As a prior that
    is information ``L`` centred at ``x_head - L^-1 g`` (their residuals pull the
    head as they did), expressed in the prior residual ``t2v(Z^-1 X)``.

    Returns:
        ``(z_xyt (3,), info (3, 3))``, or None when the dropped factors say
        nothing definite about ``head`` (not positive definite: it is anchored elsewhere).
    """
    poses = graph.poses_xyt
    touching = np.isin(graph.factor_i, dropped) | np.isin(graph.factor_j, dropped)
    local = np.concatenate([np.asarray(dropped, dtype=np.int64), [head]])
    h, grad = _local_system(graph, poses, local, touching)
    d = 3 * len(dropped)
    h_dd_inv = np.linalg.pinv(h[:d, :d], hermitian=True)
    h_dh = h[:d, d:]
    lam = h[d:, d:] - h_dh.T @ h_dd_inv @ h_dh
    lam = 0.5 * (lam + lam.T)
    g = grad[d:] - h_dh.T @ h_dd_inv @ grad[:d]
    eig = np.linalg.eigvalsh(lam)
    if not np.all(np.isfinite(eig)) or eig[-1] <= 0.0 or eig[0] <= _SPD_RATIO * eig[-1]:
        return None
    z = poses[head] - np.linalg.solve(lam, g)  # the solver's additive retraction
    z[2] = se2.wrap_angle(z[2])
    _, jp = prior_error_jacobian(poses[head][None, :], z[None, :])
    jinv = np.linalg.inv(jp[0])
    omega = jinv.T @ lam @ jinv
    return z, 0.5 * (omega + omega.T)


def prior_information(pose_xyt: FloatArray, cov_xyt: FloatArray) -> FloatArray:
    """``(3, 3)`` information of a prior at ``pose_xyt`` with map-frame covariance ``cov_xyt``."""
    return cv.information_from_covariance(cov_xyt, float(pose_xyt[2]))


# ====================================================== on a trajectory
def hold_map(trajectory: Trajectory, frozen: bool) -> None:
    """Hold the map poses fixed (localization) or release them (mapping)."""
    graph = trajectory.graph
    trajectory.map.frozen = frozen
    graph.set_fixed(np.arange(graph.num_poses), False)
    if frozen and len(trajectory.map):
        graph.set_fixed(trajectory.map.indices, True)


def place_live_chain(trajectory: Trajectory, pose_xyt: FloatArray, cov_xyt: FloatArray) -> int:
    """Put the robot's newest odometry at ``pose_xyt`` of the map, with a prior there.

    The live chain is moved rigidly so that a keyframe at the newest odometry
    stamp (made if needed) lands on ``pose_xyt``; the chain's own
    first-keyframe prior, which tied it to the old ``map`` = ``odom`` guess, is
    removed. Other factors of the chain (closures, user priors) stay.
    With no live keyframe yet, the next first keyframe is placed there instead.

    Returns:
        The graph index of the keyframe given the prior (-1 when deferred).
    """
    if not len(trajectory.chain):
        trajectory.first_prior = (pose_xyt, cov_xyt)
        return -1
    graph = trajectory.graph
    at = trajectory.materialize(trajectory.locate(int(trajectory.latest_stamp_ns)))
    live = trajectory.chain.indices
    move = rigid_move(graph.poses_xyt, at, pose_xyt)
    moves = np.broadcast_to(move, (len(live), 3))
    graph.poses_xyt[live] = se2.compose(moves, graph.poses_xyt[live])
    head = int(live[0])
    gauge = gauge_priors(graph, head, trajectory.odom_poses()[head])
    if gauge.any():
        graph.remove_factors(~gauge)
    graph.add_prior(at, pose_xyt, prior_information(pose_xyt, cov_xyt))
    trajectory.adopt_tail_marginal(trajectory.chain.tail_index, cov_xyt)
    return at


def prune_window(trajectory: Trajectory, window: int) -> tuple[int, int]:
    """Drop the oldest live keyframes beyond ``window`` into a prior on the new window start.

    Returns:
        ``(dropped, new_head_stamp_ns)``; ``(0, 0)`` when the chain fits.
    """
    chain = trajectory.chain
    excess = len(chain) - window
    if excess <= 0:
        return 0, 0
    dropped = chain.indices[:excess]
    head = int(chain.indices[excess])
    head_stamp = int(chain.stamps_ns[excess])
    graph = trajectory.graph
    prior = window_prior(graph, dropped, head)
    if prior is not None:
        graph.add_prior(head, *prior)
    keep = np.ones(graph.num_poses, dtype=bool)
    keep[dropped] = False
    trajectory.drop_poses(keep)
    return excess, head_stamp

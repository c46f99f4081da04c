"""Factor residuals, edge Jacobians and per-factor blocks, vectorized over factors.

Residual of a relative factor (the g2o one): ``e = t2v(Z^-1 Xi^-1 Xj)``; a prior
is the same residual from a fixed "world" pose at the origin, ``t2v(Z^-1 X)``.
Poses are updated additively (``x + dx``), as g2o's VertexSE2, and every
Jacobian here is exact for that retraction. This module is the one home of the
edge Jacobians: as ``(M, 3, 3)`` matrices (:func:`edge_error_jacobians`, for
marginals and gating) and fused into the solver's per-factor products
``J^T Omega e`` and ``J^T Omega J`` (:class:`Linearization`), which never form
them. The products are rows of flat ``(K, M)`` arrays in the layout
:mod:`posegraph_ros.core.sparsity` scatters into the sparse system.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from posegraph_ros.core import se2
from posegraph_ros.core.graph import FactorKind, PoseGraph

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

ROBUST_KERNELS = ("none", "huber", "cauchy", "dcs")

# Lower-triangle entries (row, col) of a 3x3 diagonal block, in value-row order.
LOWER_3X3 = ((0, 0), (1, 0), (1, 1), (2, 0), (2, 1), (2, 2))
# All entries (row, col) of an off-diagonal block, row-major.
FULL_3X3 = tuple((r, c) for r in range(3) for c in range(3))
# Value rows per factor: Hii lower (6), Hjj lower (6), Hij full (9).
N_BLOCK_VALUES = 21

# Value rows of the per-factor blocks, in the order :func:`_hessian_values`
# fills them (grouped so that copies and negations are one call each), as
# indices into the (Hii lower, Hjj lower, Hij row-major) rows of the pattern.
VALUE_ROW_ORDER = (6, 7, 8, 9, 10, 11, 12, 13, 16, 14, 17, 15, 18, 19, 20, 0, 1, 2, 3, 4, 5)


class FactorEnds(Protocol):
    """The factor end points an evaluation reads (the solver's structure has them)."""

    @property
    def fi(self) -> IntArray:
        """``(M,)`` first pose of each factor; priors point at the world row ``N``."""
        ...

    @property
    def fj(self) -> IntArray:
        """``(M,)`` second pose of each factor."""
        ...

    @property
    def loop_mask(self) -> BoolArray:
        """``(M,)`` True for loop factors (the robust kernel applies to them)."""
        ...


class KernelOptions(Protocol):
    """The robust-kernel settings an evaluation reads (``SolverOptions`` has them)."""

    @property
    def robust_kernel(self) -> str:
        """``"none"``, ``"huber"``, ``"cauchy"`` or ``"dcs"``."""
        ...

    @property
    def robust_scale(self) -> float:
        """Kernel width in sqrt(chi2) units (DCS: Phi, chi2 units)."""
        ...


# --------------------------------------------------------------- evaluation
def prior_mask(graph: PoseGraph) -> BoolArray:
    """``(M,)`` True for the prior factors of ``graph``."""
    return graph.factor_kind == FactorKind.PRIOR


def factor_chi2(graph: PoseGraph, poses_xyt: FloatArray | None = None) -> FloatArray:
    """Per-factor ``e^T Omega e`` (no robust kernel).

    Args:
        graph: the graph.
        poses_xyt: ``(N, 3)`` poses; the graph's own when omitted.

    Returns:
        ``(M,)`` chi2 of every factor.
    """
    poses = graph.poses_xyt if poses_xyt is None else np.asarray(poses_xyt, dtype=np.float64)
    if graph.num_factors == 0:
        return np.zeros(0)
    # A prior is the residual of a relative factor from the origin.
    xi = np.where(prior_mask(graph)[:, None], 0.0, poses[graph.factor_i])
    e = se2.edge_error(xi, poses[graph.factor_j], graph.factor_z_xyt)
    return np.einsum("mi,mij,mj->m", e, graph.factor_info, e)


def chi2(graph: PoseGraph, poses_xyt: FloatArray | None = None) -> float:
    """Plain ``sum e^T Omega e`` over all factors (see :func:`factor_chi2`)."""
    return float(factor_chi2(graph, poses_xyt).sum())


def robust_weights(
    chi2_per_factor: FloatArray, kernel: str, scale: float
) -> tuple[FloatArray, FloatArray]:
    """IRLS weights and robust costs of factors with the given chi2.

    Args:
        chi2_per_factor: ``(K,)`` plain chi2 values.
        kernel: ``"none"``, ``"huber"``, ``"cauchy"`` or ``"dcs"``.
        scale: width in sqrt(chi2) units (DCS: Phi in chi2 units).

    Returns:
        ``(weights, costs)``, both ``(K,)``; ``costs`` are the robust rho(chi2).
    """
    s = np.asarray(chi2_per_factor, dtype=np.float64)
    if kernel == "none":
        return np.ones_like(s), s.copy()
    if kernel == "huber":
        r = np.sqrt(s)
        inside = r <= scale
        weights = np.where(inside, 1.0, scale / np.maximum(r, 1e-300))
        return weights, np.where(inside, s, 2.0 * scale * r - scale * scale)
    if kernel == "cauchy":
        c2 = scale * scale
        return 1.0 / (1.0 + s / c2), c2 * np.log1p(s / c2)
    if kernel == "dcs":
        # Dynamic covariance scaling: the information is scaled by s^2 with
        # s = min(1, 2 Phi / (Phi + chi2)).
        weights = np.minimum(1.0, 2.0 * scale / (scale + s)) ** 2
        # The cost must be the integral of the weight, or LM's acceptance test
        # (which compares costs) rejects the steps IRLS proposes: w * chi2 falls
        # back to 0 for large chi2. rho = chi2 up to Phi, 3 Phi - 4 Phi^2/(Phi + chi2) beyond.
        costs = np.where(s <= scale, s, 3.0 * scale - 4.0 * scale**2 / (scale + s))
        return weights, costs
    raise ValueError(f"unknown robust kernel {kernel!r}")


# ---------------------------------------------------- Jacobians as matrices
def edge_error_jacobians(
    xi: FloatArray, xj: FloatArray, z: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Residual and its Jacobians for the additive retraction.

    The solver updates poses as ``x + dx`` (translation and angle added, angle
    wrapped), as g2o's ``VertexSE2`` does; these Jacobians are exact for it.
    The solver's products (:func:`_gradient_values`) use the same Jacobians
    without forming them.

    Args:
        xi: ``(M, 3)`` poses of the older state.
        xj: ``(M, 3)`` poses of the newer state.
        z: ``(M, 3)`` measurements (pose of j in frame i).

    Returns:
        ``(e, Ji, Jj)``: residuals ``(M, 3)``, ``de/dxi`` and ``de/dxj`` ``(M, 3, 3)``.
    """
    ci, si = np.cos(xi[:, 2]), np.sin(xi[:, 2])
    cz, sz = np.cos(z[:, 2]), np.sin(z[:, 2])
    dx = xj[:, 0] - xi[:, 0]
    dy = xj[:, 1] - xi[:, 1]
    # Translation of Xi^-1 Xj, then of Z^-1 (Xi^-1 Xj).
    tx = ci * dx + si * dy
    ty = -si * dx + ci * dy
    ux, uy = tx - z[:, 0], ty - z[:, 1]
    e = np.empty_like(z)
    e[:, 0] = cz * ux + sz * uy
    e[:, 1] = -sz * ux + cz * uy
    e[:, 2] = se2.wrap_angle(xj[:, 2] - xi[:, 2] - z[:, 2])
    # M = Rz^T Ri^T is the rotation by -(theta_i + theta_z).
    c, s = np.cos(xi[:, 2] + z[:, 2]), np.sin(xi[:, 2] + z[:, 2])
    m = len(z)
    jj = np.zeros((m, 3, 3))
    jj[:, 0, 0], jj[:, 0, 1] = c, s
    jj[:, 1, 0], jj[:, 1, 1] = -s, c
    jj[:, 2, 2] = 1.0
    ji = -jj
    # d(Ri^T d)/d theta_i = (ty, -tx), rotated by Rz^T.
    ji[:, 0, 2] = cz * ty - sz * tx
    ji[:, 1, 2] = -sz * ty - cz * tx
    ji[:, 2, 2] = -1.0
    return e, ji, jj


def prior_error_jacobian(x: FloatArray, z: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Residual ``e = t2v(Z^-1 X)`` of a unary pose prior and ``de/dx``.

    Args:
        x: ``(M, 3)`` poses.
        z: ``(M, 3)`` measured absolute poses.

    Returns:
        ``(e, J)``: residuals ``(M, 3)`` and Jacobians ``(M, 3, 3)`` for the
        additive retraction.
    """
    e = se2.between(z, x)
    cz, sz = np.cos(z[:, 2]), np.sin(z[:, 2])
    jac = np.zeros((len(z), 3, 3))
    jac[:, 0, 0], jac[:, 0, 1] = cz, sz
    jac[:, 1, 0], jac[:, 1, 1] = -sz, cz
    jac[:, 2, 2] = 1.0
    return e, jac


def all_finite(values: FloatArray) -> bool:
    """True when every entry of ``values`` is finite.

    A sum is finite only if every term is (NaN and inf propagate), and it
    costs one pass without a boolean temporary; only when it is not finite
    (a non-finite entry, or an overflowing sum of huge ones) is the exact
    elementwise test run.
    """
    if math.isfinite(float(values.sum())):
        return True
    return bool(np.isfinite(values).all())


# ------------------------------------------------------------ linearization
_TWO_PI = 2.0 * np.pi


def _wrap(theta: FloatArray) -> FloatArray:
    """Angles wrapped to (-pi, pi] like ``se2.wrap_angle``, for residuals.

    ``rint`` instead of ``mod``: 3-4x faster on ``(M,)`` arrays (16.7 vs
    3.8 us for 1172 angles), the same values on the shared datasets.

    Args:
        theta: ``(K,)`` angles, radians; a new array is returned.
    """
    wrapped = theta - _TWO_PI * np.rint(theta * (1.0 / _TWO_PI))
    # Rounding can leave a value a hair outside (-pi, pi]; two reductions
    # check that without the boolean temporaries of the masked fixes.
    if wrapped.size and not (wrapped.min() > -np.pi and wrapped.max() <= np.pi):
        wrapped[wrapped <= -np.pi] += _TWO_PI
        wrapped[wrapped > np.pi] -= _TWO_PI
    return wrapped


@dataclass(frozen=True)
class Measurements:
    """Per-solve constants of the factors as contiguous ``(M,)`` rows.

    Computed once per solve so that every evaluation skips the strided
    ``(M, 3)`` / ``(M, 3, 3)`` reads and the trigonometry of the measurements.
    """

    z2: FloatArray  # measured angle, rad
    zr0: FloatArray  # Rz^T z_xy: the measured translation in the measurement frame
    zr1: FloatArray
    neg_zr0: FloatArray  # -zr0 (Ji's column-2 term b = -zr0 - e0 in one call)
    omega6: FloatArray  # (6, M) distinct information entries 00, 01, 02, 11, 12, 22

    def all_finite(self) -> bool:
        """True when every measurement and used information entry is finite.

        A non-finite ``z`` always shows here: ``cos``/``sin`` of a non-finite
        angle are NaN, and a non-finite translation makes ``zr0`` or ``zr1``
        non-finite (``cos`` is never exactly 0, ``0 * inf`` is NaN). The
        information's lower triangle is not used by the solver, so not checked.
        """
        return (
            all_finite(self.z2)
            and all_finite(self.zr0)
            and all_finite(self.zr1)
            and all_finite(self.omega6)
        )


def measurements_of(graph: PoseGraph) -> Measurements:
    """Contiguous copies of the measurements and information of ``graph``."""
    return measurements_from(graph.factor_z_xyt, graph.factor_info)


def measurements_from(z_xyt: FloatArray, info: FloatArray) -> Measurements:
    """:class:`Measurements` of ``(K, 3)`` measurements ``z_xyt``, ``(K, 3, 3)`` information."""
    z = np.ascontiguousarray(z_xyt.T)
    cz, sz = np.cos(z[2]), np.sin(z[2])
    zr0, zr1 = cz * z[0] + sz * z[1], cz * z[1] - sz * z[0]
    omega6 = np.empty((6, info.shape[0]))
    for k, (r, c) in enumerate(((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))):
        omega6[k] = info[:, r, c]
    return Measurements(z[2].copy(), zr0, zr1, -zr0, omega6)


@dataclass
class Linearization:
    """Cost, per-factor chi2 and robust weights; gradient and blocks on demand.

    Evaluating a candidate needs only the cost, and a chord step only the
    gradient, so the per-factor products (``J^T Omega e``, then
    ``J^T Omega J``) are computed from the kept partial results only when
    the solver needs them (a rejected or final step never pays for them).
    """

    cost: float
    factor_chi2: FloatArray
    weights: FloatArray | None
    partials: dict | None = None
    # (27, M): rows 0-20 the block values (h_values), rows 21-26 the gradient
    # values (g_values), one buffer so that both are summed in one bincount.
    values: FloatArray | None = None
    h_values: FloatArray | None = None  # (21, M) view, rows in VALUE_ROW_ORDER
    g_values: FloatArray | None = None  # (6, M) view

    def ensure_gradient(self) -> None:
        """Compute ``g_values`` if not done yet."""
        if self.g_values is None:
            assert self.partials is not None
            m = self.factor_chi2.shape[0]
            self.values = np.empty((N_BLOCK_VALUES + 6, m))
            self.g_values = self.values[N_BLOCK_VALUES:]
            _gradient_values(self.partials, out=self.g_values)

    def ensure_blocks(self) -> None:
        """Compute ``g_values`` and ``h_values`` if not done yet."""
        self.ensure_gradient()
        if self.h_values is None:
            assert self.partials is not None and self.values is not None
            self.h_values = self.values[:N_BLOCK_VALUES]
            _hessian_values(self.partials, out=self.h_values)
            self.partials = None


def evaluate(
    st: FactorEnds,
    meas: Measurements,
    poses_ext: FloatArray,
    options: KernelOptions,
) -> Linearization:
    """Residuals, chi2 and robust weights; keeps what the products need.

    With ``phi = theta_i + theta_z`` the translation residual is
    ``R(phi)^T (t_j - t_i) - Rz^T z_xy``: one rotation per factor instead of
    two. Results go into ``(3, M)`` rows with ``out=``/in-place ufuncs (no
    temporaries to copy). 1-D gathers of the pose columns are kept: a
    transposed copy plus ``np.take`` was faster in a tight loop but not
    inside loaded, fresh solves.

    Args:
        st: the factor end points (the solver's structure).
        meas: the factors' measurements (:func:`measurements_of`).
        poses_ext: ``(N + 1, 3)`` poses with the world origin as the last row.
        options: kernel settings.

    Returns:
        The linearization with its blocks still to compute.
    """
    x, y, theta = poses_ext[:, 0], poses_ext[:, 1], poses_ext[:, 2]
    theta_i = theta[st.fi]
    phi = theta_i + meas.z2
    c, s = np.cos(phi), np.sin(phi)
    dx, dy = x[st.fj] - x[st.fi], y[st.fj] - y[st.fi]
    e = np.empty((3, phi.shape[0]))
    np.multiply(c, dx, out=e[0])
    e[0] += s * dy
    e[0] -= meas.zr0
    np.multiply(c, dy, out=e[1])
    e[1] -= s * dx
    e[1] -= meas.zr1
    e[2] = _wrap(theta[st.fj] - phi)
    o00, o01, o02, o11, o12, o22 = meas.omega6
    e0, e1, e2 = e
    v = np.empty_like(e)  # Omega e
    np.multiply(o00, e0, out=v[0])
    v[0] += o01 * e1
    v[0] += o02 * e2
    np.multiply(o01, e0, out=v[1])
    v[1] += o11 * e1
    v[1] += o12 * e2
    np.multiply(o02, e0, out=v[2])
    v[2] += o12 * e1
    v[2] += o22 * e2
    chi2_k = e[0] * v[0]
    chi2_k += e[1] * v[1]
    chi2_k += e[2] * v[2]

    weights = None
    cost_k = chi2_k
    if options.robust_kernel != "none":
        loop_w, loop_cost = robust_weights(
            chi2_k[st.loop_mask], options.robust_kernel, options.robust_scale
        )
        weights = np.ones_like(chi2_k)
        weights[st.loop_mask] = loop_w
        cost_k = chi2_k.copy()
        cost_k[st.loop_mask] = loop_cost
    partials = {"c": c, "s": s, "e": e, "v": v, "meas": meas, "weights": weights}
    return Linearization(float(cost_k.sum()), chi2_k, weights, partials)


def _column2_terms(partials: dict) -> tuple[FloatArray, FloatArray]:
    """``a, b``: the entries (0, 2), (1, 2) of ``Ji``'s added term ``E``.

    ``a = (Rz^T t)_1 = e1 + zr1`` and ``b = -(Rz^T t)_0 = -zr0 - e0``, where
    ``t = Ri^T (t_j - t_i)``.
    """
    if "ab" not in partials:
        e, meas = partials["e"], partials["meas"]
        partials["ab"] = (e[1] + meas.zr1, meas.neg_zr0 - e[0])
    return partials["ab"]


def _gradient_values(partials: dict, out: FloatArray | None = None) -> FloatArray:
    """``(6, M)`` per-factor ``J^T Omega e``: pose i rows 0-2, pose j rows 3-5.

    With ``phi = theta_i + theta_z``, ``R = R(phi)``: ``Jj = blockdiag(R^T, 1)``
    and ``Ji = -Jj + E`` where ``E`` has only ``(0,2) = a`` and ``(1,2) = b``;
    ``v = Omega e`` (times the robust weight).
    """
    c, s = partials["c"], partials["s"]
    a, b = _column2_terms(partials)
    v, weights = partials["v"], partials["weights"]
    if weights is not None:
        v = v * weights
    v0, v1, v2 = v
    g = np.empty((6, c.shape[0])) if out is None else out
    np.multiply(c, v0, out=g[3])
    g[3] -= s * v1
    np.multiply(s, v0, out=g[4])
    g[4] += c * v1
    g[5] = v2
    np.negative(g[3:5], out=g[0:2])
    np.multiply(a, v0, out=g[2])
    g[2] += b * v1
    g[2] -= v2
    return g


def _hessian_values(partials: dict, out: FloatArray | None = None) -> FloatArray:
    """``(21, M)`` per-factor ``J^T Omega J`` values, rows in ``VALUE_ROW_ORDER``.

    With the Jacobians of :func:`_gradient_values`: ``Hjj = W = Jj^T Omega Jj``,
    ``Hij = -W + e3 r^T`` and ``Hii = W - r e3^T - e3 r^T + (a q0 + b q1) e3 e3^T``
    with ``q = a Omega[0] + b Omega[1]`` and ``r = Jj^T q`` (``Omega`` times
    the robust weight).

    Rows: 0-5 Hjj lower (00, 10, 11, 20, 21, 22); 6-10 Hij 00, 01, 11, 02, 12
    (= -Hjj rows 0-4); 11 Hij 10; 12-14 Hij 20, 21, 22; 15-20 Hii lower.
    """
    c, s = partials["c"], partials["s"]
    a, b = _column2_terms(partials)
    omega, weights = partials["meas"].omega6, partials["weights"]
    if weights is not None:
        omega = omega * weights
    o00, o01, o02, o11, o12, o22 = omega
    cc, ss, cs = c * c, s * s, c * s
    h = np.empty((N_BLOCK_VALUES, c.shape[0])) if out is None else out
    cs2_o01 = 2.0 * cs
    cs2_o01 *= o01
    # Hjj = W, lower: 00, 10, 11, 20, 21, 22.
    np.multiply(cc, o00, out=h[0])
    h[0] -= cs2_o01
    h[0] += ss * o11
    diff = o00 - o11
    diff *= cs
    np.subtract(cc, ss, out=h[1])
    h[1] *= o01
    h[1] += diff
    np.multiply(ss, o00, out=h[2])
    h[2] += cs2_o01
    h[2] += cc * o11
    np.multiply(c, o02, out=h[3])
    h[3] -= s * o12
    np.multiply(s, o02, out=h[4])
    h[4] += c * o12
    h[5] = o22
    # r0, r1 and q2 (q0, q1 kept for Hii 22).
    q0 = a * o00
    q0 += b * o01
    q1 = a * o01
    q1 += b * o11
    rq = np.empty((3, c.shape[0]))
    np.multiply(a, o02, out=rq[2])
    rq[2] += b * o12
    np.multiply(c, q0, out=rq[0])
    rq[0] -= s * q1
    np.multiply(s, q0, out=rq[1])
    rq[1] += c * q1
    # Hij = -W + e3 r^T; Hii = W with r subtracted from row/column 2.
    np.negative(h[0:5], out=h[6:11])
    h[11] = h[7]
    np.subtract(rq, h[3:6], out=h[12:15])
    h[15:18] = h[0:3]
    np.subtract(h[3:5], rq[0:2], out=h[18:20])
    np.multiply(-2.0, rq[2], out=h[20])
    h[20] += o22
    h[20] += a * q0
    h[20] += b * q1
    return h


def linearize(
    st: FactorEnds,
    graph: PoseGraph,
    poses_ext: FloatArray,
    options: KernelOptions,
    meas: Measurements | None = None,
) -> Linearization:
    """Full linearization: :func:`evaluate`, then gradient and block values.

    Args:
        st: the factor end points (the solver's structure).
        graph: the graph (measurements and information).
        poses_ext: ``(N + 1, 3)`` poses with the world origin as the last row.
        options: kernel settings.
        meas: precomputed :func:`measurements_of` of ``graph``, if at hand.

    Returns:
        The linearization with its blocks.
    """
    lin = evaluate(st, measurements_of(graph) if meas is None else meas, poses_ext, options)
    lin.ensure_blocks()
    return lin

"""Keyframe policy and the covariance models of odometry factors.

Conventions (README, "Odometry covariance"): a covariance of a relative measurement Z is given in
the frame of its older state i, as the additive covariance of Z's
``[x, y, theta]``. The g2o residual's translation is ``R(theta_z)^T`` times the
translation error, so the factor's information is
``Omega = (T^T Sigma T)^-1`` with ``T = blockdiag(R(theta_z), 1)``.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from posegraph_ros.backend.config import BackendConfig

FloatArray = NDArray[np.float64]

# A split of a factor never gives one part less than this fraction of the
# motion, so neither part's information becomes numerically unbounded.
_MIN_SPLIT_FRACTION = 1e-3
# Motion within this of a threshold counts as reaching it (round-off of summed steps).
_THRESHOLD_SLACK = 1e-9
# Rotation and translation are mixed into one "motion" scalar at 1 m per rad.
_METRES_PER_RADIAN = 1.0


def wrap_scalar(theta: float) -> float:
    """One angle wrapped to (-pi, pi]; in-range angles are returned bit-exact."""
    if -math.pi < theta <= math.pi:
        return theta
    wrapped = math.fmod(theta + math.pi, 2.0 * math.pi)
    if wrapped < 0.0:
        wrapped += 2.0 * math.pi
    wrapped -= math.pi
    return math.pi if wrapped <= -math.pi else wrapped


def between_scalar(a: FloatArray, b: FloatArray) -> FloatArray:
    """``a^-1 * b`` of two ``(3,)`` poses with scalar math (per-message hot path)."""
    c, s = math.cos(a[2]), math.sin(a[2])
    dx, dy = b[0] - a[0], b[1] - a[1]
    return np.array([c * dx + s * dy, -s * dx + c * dy, wrap_scalar(b[2] - a[2])])


def compose_scalar(a: FloatArray, b: FloatArray) -> FloatArray:
    """``a * b`` of two ``(3,)`` poses with scalar math (per-keyframe hot path)."""
    c, s = math.cos(a[2]), math.sin(a[2])
    return np.array(
        [a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], wrap_scalar(a[2] + b[2])]
    )


def is_keyframe_due(config: BackendConfig, rel_xyt: FloatArray, elapsed_ns: int) -> bool:
    """Whether the motion since the last keyframe makes the current message one.

    A threshold of 0 is off; both motion thresholds 0 make every message a keyframe.

    Args:
        config: thresholds ``min_translation_m``, ``min_rotation_rad``, ``max_interval_sec``.
        rel_xyt: ``(3,)`` odom motion since the last keyframe, in its frame.
        elapsed_ns: stamp difference to the last keyframe (ns).
    """
    min_t, min_r = config.min_translation_m, config.min_rotation_rad
    if min_t <= 0.0 and min_r <= 0.0:
        return True
    if min_t > 0.0 and math.hypot(rel_xyt[0], rel_xyt[1]) >= min_t - _THRESHOLD_SLACK:
        return True
    if min_r > 0.0 and abs(rel_xyt[2]) >= min_r - _THRESHOLD_SLACK:
        return True
    max_interval_ns = config.max_interval_sec * 1e9
    return max_interval_ns > 0.0 and elapsed_ns >= max_interval_ns


def rotation_block(theta: float) -> FloatArray:
    """``(3, 3)`` ``blockdiag(R(theta), 1)``."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def information_from_covariance(cov_xyt: FloatArray, z_theta: float) -> FloatArray:
    """Factor information from a measurement covariance given in frame i.

    Args:
        cov_xyt: ``(3, 3)`` covariance of Z (m^2, rad^2), translation in frame i.
        z_theta: heading of the measurement Z (rad).

    Returns:
        ``(3, 3)`` symmetric information ``(T^T Sigma T)^-1``.
    """
    t = rotation_block(z_theta)
    info = np.linalg.inv(t.T @ cov_xyt @ t)
    return 0.5 * (info + info.T)


def covariance_from_information(info_xyt: FloatArray, z_theta: float) -> FloatArray:
    """Inverse of :func:`information_from_covariance`: the covariance of Z in frame i."""
    t = rotation_block(z_theta)
    cov = t @ np.linalg.inv(info_xyt) @ t.T
    return 0.5 * (cov + cov.T)


def reframe_covariance(cov_xyt: FloatArray, dtheta: float) -> FloatArray:
    """Express a frame-i covariance in a frame rotated by ``dtheta`` from frame i."""
    t = rotation_block(dtheta)
    return t.T @ cov_xyt @ t


def compound_covariance(
    a_xyt: FloatArray, cov_a: FloatArray, b_xyt: FloatArray, cov_b: FloatArray
) -> FloatArray:
    """First-order covariance of ``A * B`` (additive perturbations, as ``se2.retract``).

    ``cov_a`` is in A's reference frame, ``cov_b`` in A's own frame (the frame
    B is expressed in); the result is in A's reference frame. With ``J_A`` the
    derivative of ``A*B`` by A (identity plus the lever arm of B's translation
    on A's angle) and ``J_B = blockdiag(R(theta_A), 1)``:
    ``Sigma = J_A Sigma_A J_A^T + J_B Sigma_B J_B^T``.

    Args:
        a_xyt: ``(3,)`` first pose.
        cov_a: ``(3, 3)`` its covariance.
        b_xyt: ``(3,)`` relative pose composed onto A.
        cov_b: ``(3, 3)`` its covariance.

    Returns:
        ``(3, 3)`` covariance of the composition.
    """
    c, s = math.cos(a_xyt[2]), math.sin(a_xyt[2])
    lever_x = c * b_xyt[0] - s * b_xyt[1]
    lever_y = s * b_xyt[0] + c * b_xyt[1]
    jac = np.array(
        [
            [1.0, 0.0, -lever_y, c, -s, 0.0],
            [0.0, 1.0, lever_x, s, c, 0.0],
            [0.0, 0.0, 1.0, 0.0, 0.0, 1.0],
        ]
    )
    # [J_A J_B] blockdiag(Sigma_A, Sigma_B) [J_A J_B]^T in one product.
    stacked = np.zeros((6, 6))
    stacked[:3, :3] = cov_a
    stacked[3:, 3:] = cov_b
    out = jac @ stacked @ jac.T
    return 0.5 * (out + out.T)


def fixed_covariance(config: BackendConfig) -> FloatArray:
    """``(3, 3)`` covariance of one keyframe step in ``fixed`` mode (frame i)."""
    return np.diag(
        [config.fixed_sigma_x_m**2, config.fixed_sigma_y_m**2, config.fixed_sigma_yaw_rad**2]
    )


def motion_scaled_covariance(
    config: BackendConfig, distance_m: float, rotation_rad: float
) -> FloatArray:
    """``(3, 3)`` covariance of a step in ``motion_scaled`` mode.

    Sigmas grow linearly with the distance travelled and the rotation turned
    (odometry-motion-model style), added in quadrature to a floor:
    ``sigma_xy^2 = floor^2 + (a d)^2 + (b r)^2``, ``sigma_yaw^2 = floor^2 + (c d)^2 + (e r)^2``.
    The x-y part is isotropic, so the frame of the step does not matter.

    Args:
        config: the ``motion_sigma_*`` coefficients.
        distance_m: path length travelled in the step (m).
        rotation_rad: absolute rotation turned in the step (rad).
    """
    var_xy = (
        config.motion_sigma_xy_floor_m**2
        + (config.motion_sigma_xy_per_m * distance_m) ** 2
        + (config.motion_sigma_xy_per_rad * rotation_rad) ** 2
    )
    var_yaw = (
        config.motion_sigma_yaw_floor_rad**2
        + (config.motion_sigma_yaw_per_m * distance_m) ** 2
        + (config.motion_sigma_yaw_per_rad * rotation_rad) ** 2
    )
    return np.diag([var_xy, var_xy, var_yaw])


def sigmas_covariance(sigma_x: float, sigma_y: float, sigma_yaw: float) -> FloatArray:
    """``(3, 3)`` diagonal covariance of sigmas."""
    return np.diag([sigma_x**2, sigma_y**2, sigma_yaw**2])


# Asymmetry below this fraction of the largest entry is round-off (float32 sources), not an error.
_ASYMMETRY_RTOL = 1e-6


def sanitize_covariance(cov_xyt: object, floor: float) -> tuple[FloatArray | None, str]:
    """Check an input covariance (see :func:`check_covariance`).

    Returns:
        ``(cov, "")`` with a usable covariance, ``(None, "")`` for unknown, or
        ``(None, reason)`` when the input must be rejected.
    """
    cov, reason, _ = check_covariance(cov_xyt, floor)
    return cov, reason


def check_covariance(cov_xyt: object, floor: float) -> tuple[FloatArray | None, str, str]:
    """Check an input covariance and say what was repaired.

    All-zero or a non-positive diagonal means "unknown" (the configured default
    applies); an asymmetric matrix is replaced by its symmetric part;
    eigenvalues below ``floor`` are raised to it, so any accepted covariance is
    positive definite. Only a non-finite or wrongly shaped one is rejected.

    Args:
        cov_xyt: ``(3, 3)`` covariance or None.
        floor: smallest allowed eigenvalue.

    Returns:
        ``(cov, reject_reason, adjustment)``: ``cov`` None for unknown or
        rejected; ``reject_reason`` "" unless rejected; ``adjustment`` "" or
        ``covariance_default`` / ``covariance_asymmetric`` / ``covariance_floored``
        (None input is a plain "no covariance": no adjustment reported).
    """
    if cov_xyt is None:
        return None, "", ""
    try:
        cov = np.asarray(cov_xyt, dtype=np.float64)
    except (TypeError, ValueError):
        return None, "malformed_covariance", ""
    if cov.shape != (3, 3):
        return None, "malformed_covariance", ""
    entries = cov.ravel().tolist()  # scalar checks: this runs for every odometry message
    if not all(math.isfinite(v) for v in entries):
        return None, "nonfinite_covariance", ""
    if entries[0] <= 0.0 or entries[4] <= 0.0 or entries[8] <= 0.0:
        return None, "", "covariance_default"  # all-zero is covered: its diagonal is zero
    adjustment = ""
    scale = max(abs(v) for v in entries)
    asymmetry = max(
        abs(entries[1] - entries[3]), abs(entries[2] - entries[6]), abs(entries[5] - entries[7])
    )
    if asymmetry > _ASYMMETRY_RTOL * scale:
        adjustment = "covariance_asymmetric"
    cov = 0.5 * (cov + cov.T)
    if _eigenvalues_above(cov, floor):
        return cov, "", adjustment
    values, vectors = np.linalg.eigh(cov)
    if values.min() < floor:
        cov = (vectors * np.maximum(values, floor)) @ vectors.T
        cov = 0.5 * (cov + cov.T)
        adjustment = adjustment or "covariance_floored"
    return cov, "", adjustment


def _eigenvalues_above(cov: FloatArray, floor: float) -> bool:
    """Cheap sufficient test that a symmetric 3x3 matrix has all eigenvalues >= floor.

    Positive leading minors (Sylvester) make it positive definite; then
    ``lambda_min >= det / lambda_max^2 >= det / trace^2``.
    """
    # Python floats: faster than numpy scalars here, and overflow gives inf without a warning.
    a, b, c, _, d, e, _, _, f = cov.ravel().tolist()
    minor2 = a * d - b * b
    det = a * (d * f - e * e) - b * (b * f - e * c) + c * (b * e - d * c)
    if a <= 0.0 or minor2 <= 0.0 or det <= 0.0:
        return False
    trace = a + d + f
    return det / (trace * trace) >= floor


def split_fraction(
    travel_a: FloatArray, travel_p: FloatArray, travel_b: FloatArray, t_a: int, t_p: int, t_b: int
) -> float:
    """Fraction of the motion a->b that lies in a->p, clamped to ``(0, 1)``.

    The motion is distance plus rotation (1 m per rad) from the running travel
    totals; without motion the time fraction is used.

    Args:
        travel_a: ``(2,)`` running ``(distance_m, rotation_rad)`` at a.
        travel_p: the same at p.
        travel_b: the same at b.
        t_a: stamp of a (ns).
        t_p: stamp of p (ns), ``t_a < t_p < t_b``.
        t_b: stamp of b (ns).
    """
    motion_ab = (travel_b[0] - travel_a[0]) + _METRES_PER_RADIAN * (travel_b[1] - travel_a[1])
    if motion_ab > 1e-9:
        motion_ap = (travel_p[0] - travel_a[0]) + _METRES_PER_RADIAN * (travel_p[1] - travel_a[1])
        fraction = motion_ap / motion_ab
    else:
        fraction = (t_p - t_a) / max(t_b - t_a, 1)
    return min(max(fraction, _MIN_SPLIT_FRACTION), 1.0 - _MIN_SPLIT_FRACTION)


def split_covariance(
    cov_ab: FloatArray, z_ap: FloatArray, fraction: float
) -> tuple[FloatArray, FloatArray]:
    """Split the covariance of a->b at p between a->p and p->b.

    Each part gets its fraction of the covariance (so the chain a->p->b keeps
    the uncertainty of a->b); the p->b part is re-expressed in frame p.

    Args:
        cov_ab: ``(3, 3)`` covariance of a->b in frame a.
        z_ap: ``(3,)`` relative pose a->p.
        fraction: share of the motion in a->p.

    Returns:
        ``(cov_ap in frame a, cov_pb in frame p)``.
    """
    cov_ap = fraction * cov_ab
    cov_pb = (1.0 - fraction) * reframe_covariance(cov_ab, float(z_ap[2]))
    return cov_ap, cov_pb


class KeyframeChain:
    """Graph poses in stamp order, with the odometry factor linking each to the next.

    Graph indices only grow, but an interpolated pose can be inserted between
    two keyframes; the chain keeps the time order: ``stamps_ns`` (sorted),
    ``indices`` (graph pose index) and ``next_factor`` (index of the odometry
    factor to the next chain entry, -1 for the last). Appends are amortized
    O(1); an insert shifts the tail (rare: only for interpolated poses).
    """

    def __init__(self) -> None:
        self._n = 0
        self._stamps = np.zeros(64, dtype=np.int64)
        self._indices = np.zeros(64, dtype=np.int64)
        self._next = np.zeros(64, dtype=np.int64)

    def __len__(self) -> int:
        return self._n

    @property
    def stamps_ns(self) -> NDArray[np.int64]:
        """``(K,)`` sorted stamps (view)."""
        return self._stamps[: self._n]

    @property
    def indices(self) -> NDArray[np.int64]:
        """``(K,)`` graph pose indices in stamp order (view)."""
        return self._indices[: self._n]

    @property
    def next_factor(self) -> NDArray[np.int64]:
        """``(K,)`` odometry factor to the next entry, -1 for the last (view)."""
        return self._next[: self._n]

    @property
    def tail_index(self) -> int:
        """Graph index of the newest keyframe (the chain must not be empty)."""
        return int(self._indices[self._n - 1])

    @property
    def tail_stamp_ns(self) -> int:
        """Stamp of the newest keyframe."""
        return int(self._stamps[self._n - 1])

    def _reserve(self, needed: int) -> None:
        if needed <= self._stamps.shape[0]:
            return
        capacity = max(needed, 2 * self._stamps.shape[0])
        for name in ("_stamps", "_indices", "_next"):
            old = getattr(self, name)
            new = np.zeros(capacity, dtype=old.dtype)
            new[: self._n] = old[: self._n]
            setattr(self, name, new)

    def append(self, stamp_ns: int, index: int, factor_from_prev: int) -> None:
        """Add the newest entry; ``factor_from_prev`` links the previous tail to it."""
        self._reserve(self._n + 1)
        if self._n:
            self._next[self._n - 1] = factor_from_prev
        self._stamps[self._n] = stamp_ns
        self._indices[self._n] = index
        self._next[self._n] = -1
        self._n += 1

    def insert(self, position: int, stamp_ns: int, index: int, factor_to_next: int) -> None:
        """Insert at ``position`` (0 < position < len); the factor into it keeps its index."""
        self._reserve(self._n + 1)
        for arr in (self._stamps, self._indices, self._next):
            arr[position + 1 : self._n + 1] = arr[position : self._n].copy()
        self._stamps[position] = stamp_ns
        self._indices[position] = index
        self._next[position] = factor_to_next
        self._n += 1

    @classmethod
    def from_arrays(
        cls,
        stamps_ns: NDArray[np.int64],
        indices: NDArray[np.int64],
        next_factor: NDArray[np.int64],
    ) -> KeyframeChain:
        """Chain of given (already sorted) arrays."""
        chain = cls()
        n = len(stamps_ns)
        chain._reserve(n)
        chain._stamps[:n] = stamps_ns
        chain._indices[:n] = indices
        chain._next[:n] = next_factor
        chain._n = n
        return chain

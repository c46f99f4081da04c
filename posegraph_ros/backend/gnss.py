"""GNSS fixes (``sensor_msgs/NavSatFix`` values) -> position priors in a local ENU map.

The map frame is east-north-up about a datum: x = east, y = north (metres),
the up component is dropped (the graph is planar). The conversion is exact
WGS-84, vectorized over fixes: geodetic -> ECEF -> rotation into the datum's
local tangent axes (no flat-earth approximation, so no error grows with the
distance from the datum; only float64 rounding, below 1e-6 m at 100 km).

The datum is ``gps_datum`` ``[lat_deg, lon_deg, alt_m]`` when set, else the
first accepted fix ("first fix": the map origin is where GPS first was, and the
map is GPS-aligned, not odometry-aligned).

Covariance: ``position_covariance`` is ENU at the reported position. It is
rotated into the datum's axes (the meridians converge by about
``dlon * sin(lat)``) and its east/north block is the prior's x/y covariance.
``position_covariance_type`` UNKNOWN (0, or any value outside 0..3) uses
``gps_default_sigma_m``; DIAGONAL_KNOWN (2) keeps the diagonal only;
APPROXIMATED (1) and KNOWN (3) the full matrix. A usable type whose x/y block
is not positive definite falls back to the default sigma (counted as an
adjustment).

Lever arm: the antenna sits at ``lever_xy`` in the base frame, so the base is
at ``fix - R(theta) lever``, which depends on the heading. It is applied with
the caller's heading estimate at the fix (the back end's newest pose) -- a
documented approximation, not a heading-coupled factor: the position error is
``|lever| * 2 sin(|dtheta| / 2) <= |lever| |dtheta|`` for a heading error
``dtheta``, and the x/y covariance is inflated by ``|lever|^2 min(var_theta, 2)``
on both axes (2 m^2 per m^2 of lever is the variance of a uniformly unknown
heading), so an unsure heading (before GPS has aligned the map) weakens the
fix instead of biasing it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

# sensor_msgs/NavSatFix.position_covariance_type values (the wire protocol's numbers; the back
# end reads plain values and imports no message adapters, a test holds these to msg_adapters').
COVARIANCE_TYPE_APPROXIMATED = 1
COVARIANCE_TYPE_DIAGONAL_KNOWN = 2
COVARIANCE_TYPE_KNOWN = 3


class GnssFix(Protocol):
    """The plain values of one fix the back end reads (``msg_adapters.GnssFix`` has them).

    ``stamp_ns`` (ns), ``latitude_deg``/``longitude_deg`` (WGS-84 degrees), ``altitude_m`` (m above
    the ellipsoid), ``position_covariance`` ``(3, 3)`` ENU (m^2), ``covariance_type`` (0..3),
    ``status`` (NavSatStatus.status).
    """

    stamp_ns: int
    latitude_deg: float
    longitude_deg: float
    altitude_m: float
    position_covariance: FloatArray
    covariance_type: int
    status: int


# WGS-84 defining constants (NIMA TR8350.2).
WGS84_A = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)

# Rejection reasons (counted by the back end under kind ``gps_fix``).
NO_FIX = "no_fix"  # status.status == -1 (STATUS_NO_FIX)
STATUS_UNKNOWN = "status_unknown"  # status.status < -1 (Jazzy's STATUS_UNKNOWN = -2, the default)
NONFINITE_FIX = "nonfinite_fix"
FIX_OUT_OF_RANGE = "fix_out_of_range"
NONFINITE_COVARIANCE = "nonfinite_covariance"
FIX_TOO_UNCERTAIN = "fix_too_uncertain"
# Adjustment: the fix's covariance could not be used, the default sigma was.
COVARIANCE_DEFAULT = "covariance_default"

# Cap of the heading variance used for the lever-arm inflation (rad^2): beyond
# it the heading is as good as unknown (a uniform heading gives 2 |l|^2 per axis pair).
_MAX_HEADING_VAR = 2.0


# ------------------------------------------------------------------ geodesy
def geodetic_to_ecef(lat_deg: ArrayLike, lon_deg: ArrayLike, alt_m: ArrayLike) -> FloatArray:
    """``(N, 3)`` WGS-84 Earth-centred Earth-fixed metres of geodetic coordinates ``(N,)``."""
    lat = np.radians(np.asarray(lat_deg, dtype=np.float64).reshape(-1))
    lon = np.radians(np.asarray(lon_deg, dtype=np.float64).reshape(-1))
    alt = np.asarray(alt_m, dtype=np.float64).reshape(-1)
    sin_lat = np.sin(lat)
    cos_lat = np.cos(lat)
    n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * sin_lat**2)  # prime-vertical radius
    out = np.empty((lat.shape[0], 3))
    out[:, 0] = (n + alt) * cos_lat * np.cos(lon)
    out[:, 1] = (n + alt) * cos_lat * np.sin(lon)
    out[:, 2] = (n * (1.0 - WGS84_E2) + alt) * sin_lat
    return out


def enu_rotation(lat_deg: ArrayLike, lon_deg: ArrayLike) -> FloatArray:
    """``(N, 3, 3)`` rotations ECEF -> local ENU: rows are east, north, up in ECEF."""
    lat = np.radians(np.asarray(lat_deg, dtype=np.float64).reshape(-1))
    lon = np.radians(np.asarray(lon_deg, dtype=np.float64).reshape(-1))
    sl, cl = np.sin(lat), np.cos(lat)
    so, co = np.sin(lon), np.cos(lon)
    zero = np.zeros_like(lat)
    rows = [
        [-so, co, zero],
        [-sl * co, -sl * so, cl],
        [cl * co, cl * so, sl],
    ]
    return np.moveaxis(np.array(rows), (0, 1), (1, 2))


class Datum(NamedTuple):
    """The map origin: geodetic coordinates, their ECEF point and ENU rotation."""

    lat_deg: float
    lon_deg: float
    alt_m: float
    ecef: FloatArray  # (3,)
    rotation: FloatArray  # (3, 3) ECEF -> ENU at the datum


def make_datum(lat_deg: float, lon_deg: float, alt_m: float) -> Datum:
    """Datum at geodetic ``(lat_deg, lon_deg, alt_m)``.

    Raises:
        ValueError: non-finite or out-of-range coordinates.
    """
    if not all(math.isfinite(v) for v in (lat_deg, lon_deg, alt_m)):
        raise ValueError(f"datum {lat_deg, lon_deg, alt_m} is not finite")
    if abs(lat_deg) > 90.0 or abs(lon_deg) > 180.0:
        raise ValueError(f"datum {lat_deg, lon_deg} is outside [-90, 90] x [-180, 180] degrees")
    return Datum(
        float(lat_deg),
        float(lon_deg),
        float(alt_m),
        geodetic_to_ecef(lat_deg, lon_deg, alt_m)[0],
        enu_rotation(lat_deg, lon_deg)[0],
    )


def geodetic_to_enu(
    lat_deg: ArrayLike, lon_deg: ArrayLike, alt_m: ArrayLike, datum: Datum
) -> FloatArray:
    """``(N, 3)`` east, north, up metres of geodetic coordinates about ``datum``."""
    ecef = geodetic_to_ecef(lat_deg, lon_deg, alt_m)
    return (ecef - datum.ecef) @ datum.rotation.T


def covariance_to_datum(
    cov_enu: FloatArray, lat_deg: ArrayLike, lon_deg: ArrayLike, datum: Datum
) -> FloatArray:
    """``(N, 3, 3)`` covariances given in the ENU axes at each fix, in the datum's ENU axes."""
    q = datum.rotation @ enu_rotation(lat_deg, lon_deg).transpose(0, 2, 1)  # fix ENU -> datum ENU
    return q @ cov_enu @ q.transpose(0, 2, 1)


# ------------------------------------------------------------------ fixes
class FixBatch(NamedTuple):
    """``(N,)`` arrays of fixes (``stack_fixes``); covariance ``(N, 3, 3)``."""

    stamp_ns: IntArray
    lat_deg: FloatArray
    lon_deg: FloatArray
    alt_m: FloatArray
    covariance: FloatArray
    covariance_type: IntArray
    status: IntArray


def stack_fixes(fixes: Sequence[GnssFix]) -> FixBatch:
    """Fixes (values with :class:`GnssFix`'s fields) as one :class:`FixBatch`."""
    n = len(fixes)
    cov = np.empty((n, 3, 3))
    for k, f in enumerate(fixes):
        cov[k] = f.position_covariance
    return FixBatch(
        np.array([f.stamp_ns for f in fixes], dtype=np.int64),
        np.array([f.latitude_deg for f in fixes], dtype=np.float64),
        np.array([f.longitude_deg for f in fixes], dtype=np.float64),
        np.array([f.altitude_m for f in fixes], dtype=np.float64),
        cov,
        np.array([f.covariance_type for f in fixes], dtype=np.int64),
        np.array([f.status for f in fixes], dtype=np.int64),
    )


class GnssParams(NamedTuple):
    """The ``gps_*`` parameters the conversion reads.

    Attributes:
        datum: ``(lat_deg, lon_deg, alt_m)`` or ``()`` for the first accepted fix.
        lever_arm_xy: ``(2,)`` antenna position in the base frame (m).
        default_sigma_m: x/y sigma when the fix states no usable covariance (m).
        max_sigma_m: drop a fix whose largest horizontal sigma exceeds this (m); 0 = off.
    """

    datum: tuple[float, ...] = ()
    lever_arm_xy: tuple[float, float] = (0.0, 0.0)
    default_sigma_m: float = 5.0
    max_sigma_m: float = 0.0


def horizontal_covariance(
    batch: FixBatch, datum: Datum, default_sigma_m: float
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """``(N, 2, 2)`` east/north covariance in the datum's axes, and ``(N,)`` "default used".

    Non-finite covariances of a usable type come back NaN (the caller rejects them).
    """
    n = batch.lat_deg.shape[0]
    ctype = batch.covariance_type
    full = (ctype == COVARIANCE_TYPE_APPROXIMATED) | (ctype == COVARIANCE_TYPE_KNOWN)
    diagonal = ctype == COVARIANCE_TYPE_DIAGONAL_KNOWN
    cov = np.array(batch.covariance, dtype=np.float64, copy=True)
    cov = 0.5 * (cov + cov.transpose(0, 2, 1))
    cov[diagonal] = cov[diagonal] * np.eye(3)
    usable = full | diagonal
    finite = np.isfinite(cov).all(axis=(1, 2))
    safe = np.where((usable & finite)[:, None, None], cov, np.eye(3))
    rotated = covariance_to_datum(safe, batch.lat_deg, batch.lon_deg, datum)[:, :2, :2]
    rotated = 0.5 * (rotated + rotated.transpose(0, 2, 1))
    # Positive definite 2x2: positive trace and determinant.
    det = rotated[:, 0, 0] * rotated[:, 1, 1] - rotated[:, 0, 1] ** 2
    positive = (rotated[:, 0, 0] > 0.0) & (det > 0.0)
    default = ~(usable & finite & positive) & ~(usable & ~finite)
    out = np.where(default[:, None, None], default_sigma_m**2 * np.eye(2), rotated)
    out[usable & ~finite] = np.nan
    defaulted = default & usable  # type says known, values were not usable
    return out.reshape(n, 2, 2), defaulted


def apply_lever_arm(
    xy: FloatArray,
    cov_xy: FloatArray,
    lever_xy: ArrayLike,
    heading_rad: ArrayLike,
    heading_var: ArrayLike,
) -> tuple[FloatArray, FloatArray]:
    """Base positions ``xy - R(theta) lever`` ``(N, 2)`` and inflated covariances ``(N, 2, 2)``.

    Args:
        xy: ``(N, 2)`` antenna positions (map).
        cov_xy: ``(N, 2, 2)`` their covariances.
        lever_xy: ``(2,)`` antenna in the base frame (m).
        heading_rad: ``(N,)`` heading estimates of the base in the map at the fixes.
        heading_var: ``(N,)`` their variances (rad^2); the inflation caps them at 2.
    """
    lever = np.asarray(lever_xy, dtype=np.float64).reshape(2)
    theta = np.asarray(heading_rad, dtype=np.float64).reshape(-1)
    var = np.minimum(np.asarray(heading_var, dtype=np.float64).reshape(-1), _MAX_HEADING_VAR)
    var = np.where(np.isfinite(var), np.maximum(var, 0.0), _MAX_HEADING_VAR)
    c, s = np.cos(theta), np.sin(theta)
    base = np.empty_like(xy)
    base[:, 0] = xy[:, 0] - (c * lever[0] - s * lever[1])
    base[:, 1] = xy[:, 1] - (s * lever[0] + c * lever[1])
    inflated = cov_xy + (float(lever @ lever) * var)[:, None, None] * np.eye(2)
    return base, inflated


class Conversion(NamedTuple):
    """Result of converting a :class:`FixBatch`.

    Attributes:
        accepted: ``(K,)`` indices into the batch of the fixes that became priors.
        stamps_ns: ``(K,)`` their stamps.
        xy: ``(K, 2)`` base positions in the map (east, north; m).
        cov_xy: ``(K, 2, 2)`` their covariances (m^2).
        defaulted: ``(K,)`` True where the default sigma replaced the fix's covariance.
        rejected: ``(R,)`` indices of dropped fixes.
        reasons: their reasons (module constants), one per rejected index.
        details: one log line per rejected index, naming the value and the parameter.
    """

    accepted: IntArray
    stamps_ns: IntArray
    xy: FloatArray
    cov_xy: FloatArray
    defaulted: NDArray[np.bool_]
    rejected: IntArray
    reasons: list[str]
    details: list[str]

    def prior_poses(self) -> FloatArray:
        """``(K, 3)`` prior poses ``(x, y, 0)``: yaw 0 so the covariance stays in map axes."""
        out = np.zeros((self.xy.shape[0], 3))
        out[:, :2] = self.xy
        return out

    def prior_covariances(self) -> FloatArray:
        """``(K, 3, 3)`` prior covariances, yaw row/column 0 = heading unconstrained."""
        out = np.zeros((self.xy.shape[0], 3, 3))
        out[:, :2, :2] = self.cov_xy
        return out


def fix_problems(batch: FixBatch) -> list[tuple[int, str, str]]:
    """``(index, reason, detail)`` of every fix that cannot become a prior on its own.

    Checks status, non-finite and out-of-range coordinates; covariance checks
    need the datum (:meth:`GnssConverter.convert`).
    """
    out: list[tuple[int, str, str]] = []
    coords = np.stack([batch.lat_deg, batch.lon_deg, batch.alt_m], axis=1)
    finite = np.isfinite(coords).all(axis=1)
    in_range = (np.abs(batch.lat_deg) <= 90.0) & (np.abs(batch.lon_deg) <= 180.0)
    for k in np.flatnonzero((batch.status < 0) | ~finite | ~in_range):
        lat, lon, alt = coords[k]
        if batch.status[k] == -1:
            out.append((int(k), NO_FIX, f"status -1 (STATUS_NO_FIX) at {lat}, {lon}"))
        elif batch.status[k] < 0:
            out.append(
                (
                    int(k),
                    STATUS_UNKNOWN,
                    f"status {int(batch.status[k])} (STATUS_UNKNOWN, the message default: "
                    f"the GNSS driver did not set it) at {lat}, {lon}",
                )
            )
        elif not finite[k]:
            out.append((int(k), NONFINITE_FIX, f"latitude/longitude/altitude {lat}, {lon}, {alt}"))
        else:
            out.append((int(k), FIX_OUT_OF_RANGE, f"latitude/longitude {lat}, {lon} deg"))
    return out


class GnssConverter:
    """Turns fixes into map-frame base positions; holds the datum (set or first fix)."""

    def __init__(self, params: GnssParams) -> None:
        self.params = params
        self.datum: Datum | None = None
        if params.datum:
            if len(params.datum) != 3:
                raise ValueError(f"gps_datum {params.datum!r}: expected [lat_deg, lon_deg, alt_m]")
            self.datum = make_datum(*params.datum)

    @property
    def needs_heading(self) -> bool:
        """True when a lever arm is set (``convert`` then needs heading estimates)."""
        return bool(np.any(np.asarray(self.params.lever_arm_xy) != 0.0))

    def reset(self) -> None:
        """Forget a first-fix datum (a new graph starts a new map)."""
        if not self.params.datum:
            self.datum = None

    def convert(
        self,
        batch: FixBatch,
        heading_rad: ArrayLike | None = None,
        heading_var: ArrayLike | None = None,
    ) -> Conversion:
        """Check and convert fixes; the first accepted one fixes a first-fix datum.

        Args:
            batch: the fixes.
            heading_rad: ``(N,)`` base heading estimates in the map at the fixes,
                used only with a lever arm (None: heading unknown, variance capped).
            heading_var: ``(N,)`` their variances (rad^2); None = unknown.
        """
        n = batch.lat_deg.shape[0]
        problems = {k: (r, d) for k, r, d in fix_problems(batch)}
        ok = np.ones(n, dtype=bool)
        ok[list(problems)] = False
        if self.datum is None and ok.any():
            first = int(np.flatnonzero(ok)[0])
            self.datum = make_datum(batch.lat_deg[first], batch.lon_deg[first], batch.alt_m[first])
        accepted = np.flatnonzero(ok)
        xy = np.zeros((0, 2))
        cov = np.zeros((0, 2, 2))
        defaulted = np.zeros(0, dtype=bool)
        if accepted.size:
            assert self.datum is not None
            sub = FixBatch(*(np.asarray(a)[accepted] for a in batch))
            xy = geodetic_to_enu(sub.lat_deg, sub.lon_deg, sub.alt_m, self.datum)[:, :2]
            cov, defaulted = horizontal_covariance(sub, self.datum, self.params.default_sigma_m)
            keep = self._check_covariance(accepted, cov, sub, problems)
            accepted, xy, cov, defaulted = accepted[keep], xy[keep], cov[keep], defaulted[keep]
            if self.needs_heading:
                full_theta = np.zeros(n) if heading_rad is None else np.asarray(heading_rad)
                full_var = np.full(n, np.inf) if heading_var is None else np.asarray(heading_var)
                xy, cov = apply_lever_arm(
                    xy,
                    cov,
                    self.params.lever_arm_xy,
                    np.broadcast_to(full_theta, (n,))[accepted],
                    np.broadcast_to(full_var, (n,))[accepted],
                )
        rejected = np.array(sorted(problems), dtype=np.int64)
        return Conversion(
            accepted.astype(np.int64),
            batch.stamp_ns[accepted],
            xy,
            cov,
            defaulted,
            rejected,
            [problems[int(k)][0] for k in rejected],
            [problems[int(k)][1] for k in rejected],
        )

    def _check_covariance(
        self,
        indices: IntArray,
        cov: FloatArray,
        sub: FixBatch,
        problems: dict[int, tuple[str, str]],
    ) -> NDArray[np.bool_]:
        """``(K,)`` keep mask; adds non-finite and too-uncertain fixes to ``problems``."""
        finite = np.isfinite(cov).all(axis=(1, 2))
        keep = finite.copy()
        for k in np.flatnonzero(~finite):
            problems[int(indices[k])] = (
                NONFINITE_COVARIANCE,
                f"position_covariance {sub.covariance[k].ravel().tolist()} "
                f"(type {int(sub.covariance_type[k])})",
            )
        limit = self.params.max_sigma_m
        if limit > 0.0 and finite.any():
            sigma = np.full(cov.shape[0], np.inf)
            sigma[finite] = np.sqrt(np.linalg.eigvalsh(cov[finite])[:, -1])
            too_wide = finite & (sigma > limit)
            keep &= ~too_wide
            for k in np.flatnonzero(too_wide):
                problems[int(indices[k])] = (
                    FIX_TOO_UNCERTAIN,
                    f"horizontal sigma {sigma[k]:.3g} m > gps_max_sigma_m {limit:g}",
                )
        return keep

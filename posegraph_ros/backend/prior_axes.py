"""Absolute pose priors with unknown axes, and the gauge prior they replace.

Users send absolute poses (GNSS, AMCL, a fixed map) with some axes not
measured: a GPS converter writes variance 0 or 99999 on yaw, a compass a huge
x/y variance. Each axis whose variance is non-positive or at least
:data:`UNKNOWN_VARIANCE` is unconstrained; the others are kept. Such a
covariance is stored with zero rows/columns on the unknown axes (the same
"<= 0 means unknown" convention as the input), and its information is the
inverse of the known block with zero rows/columns elsewhere: a rank-deficient,
positive semi-definite prior factor.

The first keyframe's prior only fixes the gauge (map = odom at the start).
Once an accepted prior constrains x and y, the priors fix the position, so
that prior is weakened to :func:`released_gauge_information` (yaw only, sigma
pi): it keeps the rotation defined while a single position fix leaves it
free, and it pulls by at most chi2 1 (the yaw residual is wrapped to pi).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from posegraph_ros.backend import covariance as cv

FloatArray = NDArray[np.float64]

# Variance at or above this (sigma >= 100 m or rad) is "not measured": converters write
# 99999, 1e6 or 1e9 for an axis they do not know; a 100 m sigma adds nothing to odometry.
UNKNOWN_VARIANCE = 1e4
# Yaw sigma of the first-pose prior once absolute priors hold the position (rad).
RELEASED_GAUGE_YAW_SIGMA_RAD = math.pi
AXES_UNKNOWN = "covariance_axes_unknown"  # adjustment name (counters, log)
_AXIS_NAMES = ("x", "y", "yaw")


def known_axes(cov_xyt: FloatArray) -> NDArray[np.bool_]:
    """``(3,)`` True where a stored prior covariance constrains the axis (positive variance)."""
    return np.diag(cov_xyt) > 0.0


def check_prior_covariance(cov_xyt: object, floor: float) -> tuple[FloatArray | None, str, str]:
    """Per-axis check of a prior's ``(3, 3)`` map-frame covariance.

    Returns ``(cov, reject_reason, adjustment)`` as ``covariance.check_covariance``:
    every axis known, the same result; no axis known, None (the configured
    default) with ``covariance_default``; some known, the known block (checked
    and floored alike) with zero rows/columns on the others and
    :data:`AXES_UNKNOWN`.
    """
    if cov_xyt is None:
        return None, "", ""
    cov, malformed = cv.parse_covariance(cov_xyt)
    if cov is None:
        return None, malformed, ""
    if not np.all(np.isfinite(cov)):
        return None, "nonfinite_covariance", ""
    diag = np.diag(cov)
    known = (diag > 0.0) & (diag < UNKNOWN_VARIANCE)
    if known.all():
        return cv.check_covariance(cov, floor)
    if not known.any():
        return None, "", "covariance_default"
    block = 0.5 * (cov + cov.T)[np.ix_(known, known)]
    values, vectors = np.linalg.eigh(block)
    if values.min() < floor:
        block = (vectors * np.maximum(values, floor)) @ vectors.T
    out = np.zeros((3, 3))
    out[np.ix_(known, known)] = 0.5 * (block + block.T)
    return out, "", AXES_UNKNOWN


def unknown_axes_text(cov_xyt: FloatArray) -> str:
    """Names of the unconstrained axes of a stored prior covariance, e.g. ``"yaw"``."""
    return ", ".join(n for n, k in zip(_AXIS_NAMES, known_axes(cov_xyt), strict=True) if not k)


def axes_unknown_warning(kind: str, stamp_ns: int, cov_xyt: FloatArray) -> str:
    """The one warning for priors leaving the axes of ``cov_xyt`` free: what and what to change.

    Position-only priors are what every GPS fix is (a NavSatFix has no heading),
    so the text says when nothing needs changing as well as what to send if the
    source does measure the free axes.
    """
    known = known_axes(cov_xyt)
    free = unknown_axes_text(cov_xyt)
    kept = ", ".join(n for n, k in zip(_AXIS_NAMES, known, strict=True) if k)
    them = "variance" if int(np.count_nonzero(~known)) == 1 else "variances"
    advice = f"publish the {free} {them} (0 < variance < 1e4) if the source measures {free}"
    if not known[2]:
        advice = f"expected for GPS fixes (a NavSatFix has no heading), else {advice}"
    return (
        f"{kind} at {stamp_ns}: covariance leaves {free} unconstrained (variance <= 0 or "
        f">= 1e4), {kept} kept; {advice}; logged once, each such {kind} is "
        f"counted as adjusted.{kind}.{AXES_UNKNOWN}"
    )


def prior_information(cov_xyt: FloatArray, z_theta: float) -> FloatArray:
    """``(3, 3)`` information of a prior; zero rows/columns on its unknown axes.

    The residual's translation is in the prior's frame (``R(theta_z)^T`` times
    the map-frame error), so ``Omega = T^T Sigma^+ T`` with ``Sigma^+`` the
    inverse of the known block (zero elsewhere) and ``T = blockdiag(R(theta_z), 1)``;
    with every axis known this is ``covariance.information_from_covariance``.
    """
    known = known_axes(cov_xyt)
    if known.all():
        return cv.information_from_covariance(cov_xyt, z_theta)
    pinv = np.zeros((3, 3))
    pinv[np.ix_(known, known)] = np.linalg.inv(cov_xyt[np.ix_(known, known)])
    t = cv.rotation_block(z_theta)
    info = t.T @ pinv @ t
    return 0.5 * (info + info.T)


def constrains_position(cov_xyt: FloatArray) -> bool:
    """True when a stored prior covariance constrains both x and y."""
    known = known_axes(cov_xyt)
    return bool(known[0] and known[1])


def released_gauge_information() -> FloatArray:
    """``(3, 3)`` information of the first-pose prior after absolute priors took the position."""
    return np.diag([0.0, 0.0, RELEASED_GAUGE_YAW_SIGMA_RAD**-2])

"""``sensor_msgs/NavSatFix`` -> plain values (no rclpy).

Duck-typed on field names, so rclpy and rosbags messages both work. Only the
shape of the message is checked here (fields present, nine covariance
entries); whether a fix is usable (status, NaN, covariance type) is decided by
``posegraph_ros.backend.gnss``, which counts each reason.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from msg_adapters.conversions import AdapterError, stamp_to_ns

FloatArray = NDArray[np.float64]

# sensor_msgs/NavSatStatus.status and NavSatFix.position_covariance_type constants.
STATUS_NO_FIX = -1
STATUS_FIX = 0
COVARIANCE_TYPE_UNKNOWN = 0
COVARIANCE_TYPE_APPROXIMATED = 1
COVARIANCE_TYPE_DIAGONAL_KNOWN = 2
COVARIANCE_TYPE_KNOWN = 3


class GnssFix(NamedTuple):
    """One fix as received.

    Attributes:
        stamp_ns: header stamp (ns).
        frame_id: header frame (the antenna's frame; informative only).
        latitude_deg, longitude_deg: WGS-84 geodetic degrees (may be NaN: checked later).
        altitude_m: height above the WGS-84 ellipsoid (m).
        position_covariance: ``(3, 3)`` ENU covariance at the fix (m^2), as received.
        covariance_type: ``position_covariance_type`` (0 unknown ... 3 known).
        status: ``status.status`` (-1 no fix, 0 fix, 1 SBAS, 2 GBAS).
    """

    stamp_ns: int
    frame_id: str
    latitude_deg: float
    longitude_deg: float
    altitude_m: float
    position_covariance: FloatArray
    covariance_type: int
    status: int


def navsatfix_from_msg(msg: Any) -> GnssFix:
    """Values of a ``sensor_msgs/NavSatFix`` (rclpy or rosbags).

    Raises:
        AdapterError: ``malformed_cdr`` when a field is missing or the
            covariance does not have nine entries (code of other unreadable messages).
    """
    try:
        cov = np.asarray(msg.position_covariance, dtype=np.float64)
        if cov.size != 9:
            raise AdapterError(
                f"position_covariance has {cov.size} entries, expected 9", "malformed_cdr"
            )
        return GnssFix(
            stamp_ns=stamp_to_ns(msg.header.stamp),
            frame_id=str(msg.header.frame_id),
            latitude_deg=float(msg.latitude),
            longitude_deg=float(msg.longitude),
            altitude_m=float(msg.altitude),
            position_covariance=cov.reshape(3, 3),
            covariance_type=int(msg.position_covariance_type),
            status=int(msg.status.status),
        )
    except (AttributeError, TypeError, ValueError, OverflowError) as exc:
        if isinstance(exc, AdapterError):
            raise
        raise AdapterError(
            f"unreadable NavSatFix ({type(exc).__name__}: {exc})", "malformed_cdr"
        ) from exc

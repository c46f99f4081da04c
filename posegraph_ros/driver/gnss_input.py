"""``sensor_msgs/NavSatFix`` messages into a Backend as position-only priors.

The one way in for fixes, for the node and replay alike (as ``ingest`` for the
other inputs): ``msg_adapters.navsatfix`` reads the message, ``gnss`` checks
and converts it to local ENU metres about the datum (``gps_datum`` or the first
accepted fix), and the back end takes an x/y prior at the fix's stamp with the
heading unconstrained (yaw variance 0 = unknown axis). Fixes that cannot be used
are counted by the back end under kind ``gps_fix`` (``Backend.refuse``), with
a throttled warning naming the value and, where one helps, the parameter.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from typing import Any

import numpy as np

from msg_adapters.conversions import AdapterError
from msg_adapters.navsatfix import navsatfix_from_msg
from posegraph_ros.backend import Backend, gnss
from posegraph_ros.backend.status import Status

GPS_FIX = "gps_fix"  # input kind of the back end's counters
MALFORMED_MESSAGE = "malformed_message"
_WARN_PERIOD_SEC = 5.0


def gnss_params(config: Any) -> gnss.GnssParams:
    """The ``gps_*`` parameters of a Config as :class:`gnss.GnssParams`."""
    return gnss.GnssParams(
        datum=tuple(config.gps_datum),
        lever_arm_xy=(float(config.gps_lever_arm_xy[0]), float(config.gps_lever_arm_xy[1])),
        default_sigma_m=config.gps_default_sigma_m,
        max_sigma_m=config.gps_max_sigma_m,
    )


class GnssInput:
    """Feeds fixes to a Backend; keeps the datum for the life of the process.

    The datum is not reset with the graph (a clock jump or ``~/reset``), so
    the map stays one ENU frame for the whole run.

    Attributes:
        converter: the fix converter (holds the datum).
        counts: ``seen``, ``to_backend`` (became a prior call), ``taken``
            (that prior accepted or queued by the back end) and
            ``covariance_default`` (the default sigma replaced the fix's).
    """

    def __init__(self, config: Any, logger: logging.Logger | Any) -> None:
        """Converter from the Config's ``gps_*`` parameters; messages go to ``logger``.

        ``logger``: a ``logging.Logger`` or the node's rclpy logger (``info``, ``warning``).
        """
        self.converter = gnss.GnssConverter(gnss_params(config))
        self.counts: Counter[str] = Counter()
        self._log = logger
        self._last_warn = -float("inf")

    def add_msg(self, backend: Backend, msg: Any) -> Status:
        """Feed one ``sensor_msgs/NavSatFix`` (rclpy or rosbags message)."""
        self.counts["seen"] += 1
        try:
            fix = navsatfix_from_msg(msg)
        except AdapterError as exc:
            return backend.refuse(GPS_FIX, MALFORMED_MESSAGE, exc.reason)
        heading = var = None
        if self.converter.needs_heading:
            latest = backend.latest_pose()
            if latest is not None:
                heading, var = float(latest[1][2]), float(latest[2][2, 2])
        had_datum = self.converter.datum is not None
        out = self.converter.convert(
            gnss.stack_fixes([fix]),
            None if heading is None else np.array([heading]),
            None if var is None else np.array([var]),
        )
        if out.rejected.size:
            detail = f"fix at {fix.stamp_ns}: {out.details[0]}"
            return backend.refuse(GPS_FIX, out.reasons[0], detail)
        if not had_datum:
            d = self.converter.datum
            assert d is not None
            self._log.info(
                f"gps: map origin (datum) is the first fix {d.lat_deg:.8f}, {d.lon_deg:.8f}, "
                f"{d.alt_m:.3f} m; set gps_datum to keep one map across runs"
            )
        if out.defaulted[0]:
            self.counts["covariance_default"] += 1
            self._warn(
                f"gps fix at {fix.stamp_ns}: position_covariance_type "
                f"{fix.covariance_type} but its x/y covariance is not positive definite; "
                "gps_default_sigma_m used"
            )
        self.counts["to_backend"] += 1
        status = backend.add_pose_prior(
            int(out.stamps_ns[0]), out.prior_poses()[0], out.prior_covariances()[0]
        )
        if status.accepted or status.queued:
            self.counts["taken"] += 1  # in the graph, or waiting for odometry to cover it
        return status

    def _warn(self, text: str) -> None:
        now = time.monotonic()
        if now - self._last_warn >= _WARN_PERIOD_SEC:
            self._log.warning(text)
            self._last_warn = now

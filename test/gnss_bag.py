"""A small bag with odometry and a NavSatFix stream made from a simulated ground truth.

The truth is a Manhattan random walk placed in a local ENU frame about a datum
with its start far from the origin and turned (so odometry's frame is not the
map's). Fixes are the truth's antenna positions (a lever arm ahead of the
base) plus Gaussian noise, converted to WGS-84 by an iterative ECEF inverse
(independent of ``posegraph_ros.backend.gnss``, which goes the other way).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import NamedTuple

import numpy as np

from posegraph_ros.core import se2
from posegraph_ros.offline import bags
from posegraph_ros.offline.simulate import simulate_manhattan

A = 6378137.0
F = 1.0 / 298.257223563
E2 = F * (2.0 - F)
NAVSATFIX = "sensor_msgs/msg/NavSatFix"
DATUM = (47.3769, 8.5417, 408.0)
START_ENU = (40.0, -25.0, 0.8)  # first base pose in the map (m, m, rad)


def _ecef(lat_deg: float, lon_deg: float, h: float) -> np.ndarray:
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    n = A / math.sqrt(1 - E2 * math.sin(lat) ** 2)
    return np.array(
        [
            (n + h) * math.cos(lat) * math.cos(lon),
            (n + h) * math.cos(lat) * math.sin(lon),
            (n * (1 - E2) + h) * math.sin(lat),
        ]
    )


def _enu_axes(lat_deg: float, lon_deg: float) -> np.ndarray:
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    up = np.array([math.cos(lat) * math.cos(lon), math.cos(lat) * math.sin(lon), math.sin(lat)])
    east = np.cross([0.0, 0.0, 1.0], up)
    east /= np.linalg.norm(east)
    return np.array([east, np.cross(up, east), up])


def enu_to_geodetic(enu: np.ndarray, datum: tuple[float, float, float]) -> np.ndarray:
    """``(N, 3)`` lat, lon, alt of ENU points about ``datum`` (fixed-point latitude iteration)."""
    origin, axes = _ecef(*datum), _enu_axes(datum[0], datum[1])
    out = np.empty((enu.shape[0], 3))
    for k, p in enumerate(origin + enu @ axes):
        x, y, z = p
        r = math.hypot(x, y)
        lat = math.atan2(z, r * (1 - E2))
        for _ in range(20):
            n = A / math.sqrt(1 - E2 * math.sin(lat) ** 2)
            h = r / math.cos(lat) - n
            lat = math.atan2(z, r * (1 - E2 * n / (n + h)))
        n = A / math.sqrt(1 - E2 * math.sin(lat) ** 2)
        out[k] = math.degrees(lat), math.degrees(math.atan2(y, x)), r / math.cos(lat) - n
    return out


def navsatfix_msg(stamp_ns: int, lat: float, lon: float, alt: float, var: float, status: int = 0):
    """A rosbags ``sensor_msgs/NavSatFix`` with a diagonal-known covariance."""
    store = bags.TYPESTORE.types
    return store[NAVSATFIX](
        header=bags.header_msg(stamp_ns, "gps"),
        status=store["sensor_msgs/msg/NavSatStatus"](status=status, service=1),
        latitude=lat,
        longitude=lon,
        altitude=alt,
        position_covariance=np.diag([var, var, 4 * var]).ravel().astype(np.float64),
        position_covariance_type=2,
    )


class GnssBag(NamedTuple):
    """What a test needs to judge a replay of the bag."""

    path: Path
    stamps_ns: np.ndarray  # (N,) pose stamps
    truth_enu_xyt: np.ndarray  # (N, 3) base poses in the ENU map
    bad_fixes: dict[str, int]  # reason -> count of broken fixes written


def write_gnss_bag(
    path: Path,
    *,
    num_poses: int = 240,
    seed: int = 5,
    lever_xy: tuple[float, float] = (0.8, 0.3),
    fix_sigma_m: float = 0.4,
    fix_every: int = 2,
) -> GnssBag:
    """Write ``/odom`` (drifting odometry) and ``/gps/fix`` (every ``fix_every`` poses)."""
    sim = simulate_manhattan(
        num_poses,
        seed,
        step_m=1.0,
        rate_hz=2.0,
        odom_sigma_xyt=(0.03, 0.03, 0.04),
        loop_probability=0.0,
    )
    truth = se2.compose(
        np.broadcast_to(np.asarray(START_ENU), sim.poses_gt_xyt.shape), sim.poses_gt_xyt
    )
    stamps = sim.stamps_ns
    rng = np.random.default_rng(seed + 100)
    fix_idx = np.arange(0, num_poses, fix_every)
    c, s = np.cos(truth[fix_idx, 2]), np.sin(truth[fix_idx, 2])
    lever = np.asarray(lever_xy)
    antenna = truth[fix_idx, :2] + np.stack(
        [c * lever[0] - s * lever[1], s * lever[0] + c * lever[1]], axis=1
    )
    antenna += rng.normal(scale=fix_sigma_m, size=antenna.shape)
    enu = np.column_stack([antenna, rng.normal(scale=1.0, size=len(fix_idx))])
    geo = enu_to_geodetic(enu, DATUM)
    status = np.zeros(len(fix_idx), dtype=int)
    status[10] = -1  # no fix
    geo[20, 0] = float("nan")  # a NaN latitude

    def build(k: int):
        return navsatfix_msg(
            int(stamps[fix_idx[k]]), *geo[k], var=fix_sigma_m**2, status=int(status[k])
        )

    streams = [
        bags.odometry_stream("/odom", stamps, sim.poses_init_xyt),
        bags.Stream("/gps/fix", NAVSATFIX, stamps[fix_idx] + 5_000_000, build),
    ]
    with bags.BagWriter(path) as writer:
        bags.write_streams(writer, streams)
    return GnssBag(path, stamps, truth, {"no_fix": 1, "nonfinite_fix": 1})

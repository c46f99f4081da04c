"""backend.gnss: WGS-84 geodetic -> ENU against independent formulations, fix checks."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from msg_adapters.conversions import AdapterError
from msg_adapters.navsatfix import GnssFix, navsatfix_from_msg
from posegraph_ros.backend import gnss

A = 6378137.0
F = 1.0 / 298.257223563
B = A * (1.0 - F)  # semi-minor axis, 6356752.314245179 m (published)


# --------------------------------------------------- independent references
def ecef_reference(lat_deg: float, lon_deg: float, h: float) -> np.ndarray:
    """ECEF by the semi-axes form (N = a^2 / sqrt(a^2 cos^2 + b^2 sin^2), z uses b^2/a^2)."""
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    n = A * A / math.sqrt((A * math.cos(lat)) ** 2 + (B * math.sin(lat)) ** 2)
    return np.array(
        [
            (n + h) * math.cos(lat) * math.cos(lon),
            (n + h) * math.cos(lat) * math.sin(lon),
            (n * B * B / (A * A) + h) * math.sin(lat),
        ]
    )


def geodetic_from_ecef(p: np.ndarray) -> tuple[float, float, float]:
    """Inverse by fixed-point iteration on the latitude (an independent path back)."""
    x, y, z = p
    e2 = 1.0 - (B / A) ** 2
    lon = math.atan2(y, x)
    r = math.hypot(x, y)
    lat = math.atan2(z, r * (1.0 - e2))
    for _ in range(20):
        n = A / math.sqrt(1.0 - e2 * math.sin(lat) ** 2)
        h = r / math.cos(lat) - n
        lat = math.atan2(z, r * (1.0 - e2 * n / (n + h)))
    n = A / math.sqrt(1.0 - e2 * math.sin(lat) ** 2)
    return math.degrees(lat), math.degrees(lon), r / math.cos(lat) - n


def vincenty_inverse(lat1: float, lon1: float, lat2: float, lon2: float) -> tuple[float, float]:
    """Geodesic distance (m) and forward azimuth (rad, from north) on WGS-84 (Vincenty 1975)."""
    u1 = math.atan((1 - F) * math.tan(math.radians(lat1)))
    u2 = math.atan((1 - F) * math.tan(math.radians(lat2)))
    big_l = math.radians(lon2 - lon1)
    lam = big_l
    for _ in range(200):
        sin_sigma = math.hypot(
            math.cos(u2) * math.sin(lam),
            math.cos(u1) * math.sin(u2) - math.sin(u1) * math.cos(u2) * math.cos(lam),
        )
        cos_sigma = math.sin(u1) * math.sin(u2) + math.cos(u1) * math.cos(u2) * math.cos(lam)
        sigma = math.atan2(sin_sigma, cos_sigma)
        sin_alpha = math.cos(u1) * math.cos(u2) * math.sin(lam) / sin_sigma
        cos2_alpha = 1 - sin_alpha**2
        cos_2sm = cos_sigma - 2 * math.sin(u1) * math.sin(u2) / cos2_alpha
        c = F / 16 * cos2_alpha * (4 + F * (4 - 3 * cos2_alpha))
        lam_prev = lam
        lam = big_l + (1 - c) * F * sin_alpha * (
            sigma + c * sin_sigma * (cos_2sm + c * cos_sigma * (-1 + 2 * cos_2sm**2))
        )
        if abs(lam - lam_prev) < 1e-13:
            break
    u_sq = cos2_alpha * (A * A - B * B) / (B * B)
    big_a = 1 + u_sq / 16384 * (4096 + u_sq * (-768 + u_sq * (320 - 175 * u_sq)))
    big_b = u_sq / 1024 * (256 + u_sq * (-128 + u_sq * (74 - 47 * u_sq)))
    d_sigma = (
        big_b
        * sin_sigma
        * (
            cos_2sm
            + big_b
            / 4
            * (
                cos_sigma * (-1 + 2 * cos_2sm**2)
                - big_b / 6 * cos_2sm * (-3 + 4 * sin_sigma**2) * (-3 + 4 * cos_2sm**2)
            )
        )
    )
    dist = B * big_a * (sigma - d_sigma)
    az = math.atan2(
        math.cos(u2) * math.sin(lam),
        math.cos(u1) * math.sin(u2) - math.sin(u1) * math.cos(u2) * math.cos(lam),
    )
    return dist, az


def enu_axes_reference(lat_deg: float, lon_deg: float) -> np.ndarray:
    """ENU rows from geometry: up = ellipsoid normal, east = z x up, north = up x east."""
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    up = np.array([math.cos(lat) * math.cos(lon), math.cos(lat) * math.sin(lon), math.sin(lat)])
    east = np.cross([0.0, 0.0, 1.0], up)
    east /= np.linalg.norm(east)
    north = np.cross(up, east)
    return np.array([east, north, up])


# ------------------------------------------------------------------ geodesy
def test_ecef_published_points() -> None:
    pts = gnss.geodetic_to_ecef(
        [0.0, 0.0, 90.0, -90.0], [0.0, 90.0, 0.0, 0.0], [0.0, 0.0, 0.0, 10.0]
    )
    expected = [[A, 0, 0], [0, A, 0], [0, 0, 6356752.314245179], [0, 0, -6356762.314245179]]
    np.testing.assert_allclose(pts, expected, atol=1e-6)


def test_ecef_matches_semi_axes_form_and_inverts() -> None:
    rng = np.random.default_rng(1)
    lat = rng.uniform(-89.9, 89.9, 200)
    lon = rng.uniform(-180, 180, 200)
    alt = rng.uniform(-400, 9000, 200)
    got = gnss.geodetic_to_ecef(lat, lon, alt)
    for k in range(200):
        np.testing.assert_allclose(got[k], ecef_reference(lat[k], lon[k], alt[k]), atol=1e-6)
        back = geodetic_from_ecef(got[k])
        assert back[0] == pytest.approx(lat[k], abs=1e-10)
        assert back[1] == pytest.approx(lon[k], abs=1e-10)
        assert back[2] == pytest.approx(alt[k], abs=1e-5)


def test_enu_rotation_matches_geometric_axes() -> None:
    rng = np.random.default_rng(2)
    lat, lon = rng.uniform(-89, 89, 50), rng.uniform(-180, 180, 50)
    rot = gnss.enu_rotation(lat, lon)
    for k in range(50):
        np.testing.assert_allclose(rot[k], enu_axes_reference(lat[k], lon[k]), atol=1e-12)


@pytest.mark.parametrize(
    ("lat0", "lon0"), [(47.3769, 8.5417), (-33.86, 151.21), (0.0, -179.999), (78.2, 15.6)]
)
def test_enu_horizontal_matches_vincenty_geodesic(lat0: float, lon0: float) -> None:
    """Up to 2 km from the datum: ENU distance and bearing equal the geodesic's.

    The tangent-plane projection differs from the geodesic by about d^3 / R^2
    (3e-5 m at 2 km); a flat-earth (equirectangular) conversion is off by
    decimetres here at high latitude, so this also catches that shortcut.
    """
    datum = gnss.make_datum(lat0, lon0, 0.0)  # on the ellipsoid, where geodesics are
    rng = np.random.default_rng(3)
    bearings = rng.uniform(-math.pi, math.pi, 40)
    dists = rng.uniform(10.0, 2000.0, 40)
    # Points at those bearing/distances by small geodetic steps, then checked by Vincenty.
    m_radius = A * (1 - F * (2 - F)) / (1 - F * (2 - F) * math.sin(math.radians(lat0)) ** 2) ** 1.5
    n_radius = A / math.sqrt(1 - F * (2 - F) * math.sin(math.radians(lat0)) ** 2)
    lat = lat0 + np.degrees(dists * np.cos(bearings) / m_radius)
    lon = lon0 + np.degrees(dists * np.sin(bearings) / (n_radius * math.cos(math.radians(lat0))))
    enu = gnss.geodetic_to_enu(lat, lon, np.zeros(40), datum)
    for k in range(40):
        d, az = vincenty_inverse(lat0, lon0, lat[k], lon[k])
        assert math.hypot(enu[k, 0], enu[k, 1]) == pytest.approx(d, abs=1e-4)
        assert math.atan2(enu[k, 0], enu[k, 1]) == pytest.approx(az, abs=1e-6)
        # The ellipsoid curves away from the tangent plane: up = -d^2 / (2 R) to 1 %.
        assert enu[k, 2] == pytest.approx(-(d**2) / (2 * n_radius), rel=0.02, abs=1e-4)


def test_enu_small_offsets_follow_radii_of_curvature() -> None:
    lat0, lon0 = 52.0, 13.0
    datum = gnss.make_datum(lat0, lon0, 0.0)
    e2 = F * (2 - F)
    s = math.sin(math.radians(lat0))
    m_radius = A * (1 - e2) / (1 - e2 * s * s) ** 1.5
    n_radius = A / math.sqrt(1 - e2 * s * s)
    dlat, dlon = 1e-5, 2e-5  # degrees: about 1.1 m north, 1.4 m east
    enu = gnss.geodetic_to_enu([lat0 + dlat, lat0], [lon0, lon0 + dlon], [0.0, 3.0], datum)
    assert enu[0, 1] == pytest.approx(m_radius * math.radians(dlat), abs=1e-6)
    assert enu[0, 0] == pytest.approx(0.0, abs=1e-9)
    assert enu[1, 0] == pytest.approx(
        n_radius * math.cos(math.radians(lat0)) * math.radians(dlon), abs=1e-6
    )
    assert enu[1, 2] == pytest.approx(3.0, abs=1e-6)


def test_covariance_rotated_into_datum_axes() -> None:
    """1 deg of longitude east at 45 deg: the fix's north is turned by about dlon sin(lat)."""
    datum = gnss.make_datum(45.0, 10.0, 0.0)
    cov_fix = np.diag([1.0, 4.0, 9.0])
    got = gnss.covariance_to_datum(cov_fix[None], [45.0], [11.0], datum)[0]
    q = enu_axes_reference(45.0, 10.0) @ enu_axes_reference(45.0, 11.0).T
    np.testing.assert_allclose(got, q @ cov_fix @ q.T, atol=1e-12)
    angle = math.atan2(q[0, 1], q[0, 0])  # the fix's north axis expressed in the datum
    assert abs(angle) == pytest.approx(math.radians(1.0) * math.sin(math.radians(45.0)), rel=1e-3)
    assert got[0, 1] != pytest.approx(0.0, abs=1e-3)  # no longer diagonal


# ------------------------------------------------------------------ fixes
def fix(
    lat: float = 47.0,
    lon: float = 8.0,
    alt: float = 400.0,
    cov: list[float] | None = None,
    ctype: int = 2,
    status: int = 0,
    stamp: int = 1_000_000_000,
) -> GnssFix:
    c = np.diag([4.0, 9.0, 16.0]) if cov is None else np.asarray(cov, float).reshape(3, 3)
    return GnssFix(stamp, "gps", lat, lon, alt, c, ctype, status)


def test_first_fix_datum_and_status_nan_rejections() -> None:
    conv = gnss.GnssConverter(gnss.GnssParams(default_sigma_m=3.0))
    fixes = [
        fix(status=-1, lat=10.0),  # no fix: must not become the datum
        fix(lat=float("nan")),
        fix(lon=float("inf")),
        fix(lat=91.0),
        fix(),  # the datum
        fix(lat=47.0 + 1e-4),
        fix(cov=[float("nan")] * 9, ctype=3),
        fix(status=-2),  # Jazzy's STATUS_UNKNOWN, the default of an unset status
    ]
    out = conv.convert(gnss.stack_fixes(fixes))
    assert out.accepted.tolist() == [4, 5]
    assert dict(zip(out.rejected.tolist(), out.reasons, strict=True)) == {
        0: gnss.NO_FIX,
        1: gnss.NONFINITE_FIX,
        2: gnss.NONFINITE_FIX,
        3: gnss.FIX_OUT_OF_RANGE,
        6: gnss.NONFINITE_COVARIANCE,
        7: gnss.STATUS_UNKNOWN,
    }
    assert "status -1" in out.details[0]
    assert "did not set it" in out.details[-1]
    assert conv.datum is not None and conv.datum.lat_deg == 47.0
    np.testing.assert_allclose(out.xy[0], [0.0, 0.0], atol=1e-9)
    assert out.xy[1, 1] == pytest.approx(11.12, abs=0.01)  # 1e-4 deg of latitude
    np.testing.assert_allclose(out.prior_covariances()[0], np.diag([4.0, 9.0, 0.0]), atol=1e-12)
    np.testing.assert_array_equal(out.prior_poses()[:, 2], 0.0)


def test_configured_datum_and_covariance_types() -> None:
    conv = gnss.GnssConverter(gnss.GnssParams(datum=(47.0, 8.0, 400.0), default_sigma_m=3.0))
    full = [4.0, 1.0, 0.5, 1.0, 9.0, 0.2, 0.5, 0.2, 16.0]
    fixes = [
        fix(lat=47.001, ctype=0, cov=full),  # unknown: the default sigma
        fix(ctype=2, cov=full),  # diagonal known: off-diagonals dropped
        fix(ctype=3, cov=full),  # known: full
        fix(ctype=1, cov=full),  # approximated: used as given
        fix(ctype=3, cov=[0.0] * 9),  # known but zero: default, flagged
        fix(ctype=7, cov=full),  # undefined type: as unknown
    ]
    out = conv.convert(gnss.stack_fixes(fixes))
    assert out.accepted.tolist() == [0, 1, 2, 3, 4, 5]
    assert out.xy[0, 1] == pytest.approx(111.2, abs=0.1)
    np.testing.assert_allclose(out.cov_xy[0], 9.0 * np.eye(2))
    np.testing.assert_allclose(out.cov_xy[1], np.diag([4.0, 9.0]), atol=1e-12)
    np.testing.assert_allclose(out.cov_xy[2], [[4.0, 1.0], [1.0, 9.0]], atol=1e-12)
    np.testing.assert_allclose(out.cov_xy[3], [[4.0, 1.0], [1.0, 9.0]], atol=1e-12)
    np.testing.assert_allclose(out.cov_xy[4], 9.0 * np.eye(2))
    np.testing.assert_allclose(out.cov_xy[5], 9.0 * np.eye(2))
    assert out.defaulted.tolist() == [False, False, False, False, True, False]


def test_max_sigma_gate() -> None:
    conv = gnss.GnssConverter(gnss.GnssParams(datum=(47.0, 8.0, 0.0), max_sigma_m=2.5))
    out = conv.convert(
        gnss.stack_fixes(
            [fix(cov=[4, 0, 0, 0, 9, 0, 0, 0, 1]), fix(cov=[4, 0, 0, 0, 6, 0, 0, 0, 1])]
        )
    )
    assert out.accepted.tolist() == [1]
    assert out.reasons == [gnss.FIX_TOO_UNCERTAIN]
    assert "gps_max_sigma_m" in out.details[0]


def test_bad_datum_parameter() -> None:
    with pytest.raises(ValueError, match="gps_datum"):
        gnss.GnssConverter(gnss.GnssParams(datum=(47.0, 8.0)))
    with pytest.raises(ValueError):
        gnss.GnssConverter(gnss.GnssParams(datum=(95.0, 8.0, 0.0)))


# ------------------------------------------------------------------ lever arm
def test_lever_arm_recovers_base_with_true_heading() -> None:
    """Antenna 0.6 m ahead, 0.2 m left: the base comes back exactly with the true heading."""
    lever = np.array([0.6, 0.2])
    datum = gnss.make_datum(47.0, 8.0, 0.0)
    rng = np.random.default_rng(4)
    base = rng.uniform(-500, 500, (30, 2))
    theta = rng.uniform(-math.pi, math.pi, 30)
    antenna = base + np.stack(
        [
            np.cos(theta) * lever[0] - np.sin(theta) * lever[1],
            np.sin(theta) * lever[0] + np.cos(theta) * lever[1],
        ],
        axis=1,
    )
    # Antenna ENU -> geodetic by the independent inverse, through ECEF of the tangent point.
    lat, lon = [], []
    for e, n in antenna:
        p = datum.ecef + datum.rotation.T @ np.array([e, n, 0.0])
        la, lo, _ = geodetic_from_ecef(p)
        lat.append(la)
        lon.append(lo)
    alt = [
        geodetic_from_ecef(datum.ecef + datum.rotation.T @ np.array([e, n, 0.0]))[2]
        for e, n in antenna
    ]
    fixes = [fix(lat=lat[k], lon=lon[k], alt=alt[k], stamp=k + 1) for k in range(30)]
    conv = gnss.GnssConverter(gnss.GnssParams(datum=(47.0, 8.0, 0.0), lever_arm_xy=(0.6, 0.2)))
    out = conv.convert(gnss.stack_fixes(fixes), heading_rad=theta, heading_var=np.full(30, 1e-4))
    np.testing.assert_allclose(out.xy, base, atol=1e-6)
    plain = gnss.GnssConverter(gnss.GnssParams(datum=(47.0, 8.0, 0.0)))
    no_lever = plain.convert(gnss.stack_fixes(fixes))
    np.testing.assert_allclose(
        out.cov_xy - no_lever.cov_xy, np.broadcast_to(4e-5 * np.eye(2), (30, 2, 2)), atol=1e-12
    )
    # A heading error dtheta moves the base by |l| * 2 sin(dtheta / 2) (the documented bound).
    off = conv.convert(gnss.stack_fixes(fixes), heading_rad=theta + 0.1, heading_var=np.zeros(30))
    err = np.linalg.norm(off.xy - base, axis=1)
    np.testing.assert_allclose(err, np.linalg.norm(lever) * 2 * math.sin(0.05), atol=1e-6)
    # Unknown heading: the variance is capped at 2 rad^2 (|l|^2 = 0.4 m^2 -> +0.8 m^2).
    unknown = conv.convert(gnss.stack_fixes(fixes[:1]))
    np.testing.assert_allclose(unknown.cov_xy[0] - no_lever.cov_xy[0], 0.8 * np.eye(2), atol=1e-12)


def test_no_lever_arm_needs_no_heading() -> None:
    conv = gnss.GnssConverter(gnss.GnssParams(datum=(47.0, 8.0, 400.0)))
    assert not conv.needs_heading
    out = conv.convert(gnss.stack_fixes([fix()]))
    np.testing.assert_allclose(out.cov_xy[0], np.diag([4.0, 9.0]), atol=1e-12)


# ------------------------------------------------------------------ msg_adapters decoder
def _fill(msg, stamp_ns: int) -> None:
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(stamp_ns, 1_000_000_000)
    msg.header.frame_id = "gps"
    msg.latitude, msg.longitude, msg.altitude = 47.5, 8.25, 410.0
    msg.position_covariance_type = 2


def test_decoder_on_rosbags_and_rclpy_messages() -> None:
    store = get_typestore(Stores.ROS2_JAZZY)
    cls = store.types["sensor_msgs/msg/NavSatFix"]
    status_cls = store.types["sensor_msgs/msg/NavSatStatus"]
    header_cls = store.types["std_msgs/msg/Header"]
    time_cls = store.types["builtin_interfaces/msg/Time"]
    cov = np.arange(9, dtype=np.float64)
    rb = cls(
        header=header_cls(stamp=time_cls(sec=12, nanosec=5), frame_id="gps"),
        status=status_cls(status=-1, service=1),
        latitude=47.5,
        longitude=8.25,
        altitude=410.0,
        position_covariance=cov,
        position_covariance_type=2,
    )
    from sensor_msgs.msg import NavSatFix as RclpyFix

    rc = RclpyFix()
    _fill(rc, 12_000_000_005)
    rc.status.status = -1
    rc.position_covariance = cov.tolist()
    for msg in (rb, rc):
        got = navsatfix_from_msg(msg)
        assert got.stamp_ns == 12_000_000_005
        assert got.frame_id == "gps"
        assert (got.latitude_deg, got.longitude_deg, got.altitude_m) == (47.5, 8.25, 410.0)
        np.testing.assert_array_equal(got.position_covariance, cov.reshape(3, 3))
        assert got.covariance_type == 2 and got.status == -1


def test_decoder_refuses_malformed() -> None:
    bad = SimpleNamespace(
        header=SimpleNamespace(stamp=SimpleNamespace(sec=1, nanosec=0), frame_id="gps"),
        status=SimpleNamespace(status=0),
        latitude=1.0,
        longitude=2.0,
        altitude=3.0,
        position_covariance=[0.0] * 4,
        position_covariance_type=0,
    )
    with pytest.raises(AdapterError) as err:
        navsatfix_from_msg(bad)
    assert err.value.code == "malformed_cdr"
    bad.position_covariance = [0.0] * 9
    del bad.status
    with pytest.raises(AdapterError, match="unreadable NavSatFix"):
        navsatfix_from_msg(bad)


def test_back_end_covariance_type_codes_are_navsatfix_s():
    """The back end restates NavSatFix's covariance-type numbers (it imports no adapters)."""
    from sensor_msgs.msg import NavSatFix

    from msg_adapters import navsatfix
    from posegraph_ros.backend import gnss as backend_gnss

    for name in (
        "COVARIANCE_TYPE_APPROXIMATED",
        "COVARIANCE_TYPE_DIAGONAL_KNOWN",
        "COVARIANCE_TYPE_KNOWN",
    ):
        assert getattr(backend_gnss, name) == getattr(NavSatFix, name) == getattr(navsatfix, name)

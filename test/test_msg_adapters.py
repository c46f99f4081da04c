"""msg_adapters on rclpy and rosbags message classes alike."""

from __future__ import annotations

import sys
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from rosbags.typesys import Stores, get_typestore

import msg_adapters as ma

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
TYPE_NAMES = {
    "Odometry": "nav_msgs/msg/Odometry",
    "Path": "nav_msgs/msg/Path",
    "PoseWithCovarianceStamped": "geometry_msgs/msg/PoseWithCovarianceStamped",
    "TransformStamped": "geometry_msgs/msg/TransformStamped",
    "TFMessage": "tf2_msgs/msg/TFMessage",
    "MarkerArray": "visualization_msgs/msg/MarkerArray",
    "DiagnosticArray": "diagnostic_msgs/msg/DiagnosticArray",
}


def rclpy_types() -> dict[str, type]:
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PoseWithCovarianceStamped, TransformStamped
    from nav_msgs.msg import Odometry, Path
    from visualization_msgs.msg import MarkerArray

    types = {
        "Odometry": Odometry,
        "Path": Path,
        "PoseWithCovarianceStamped": PoseWithCovarianceStamped,
        "TransformStamped": TransformStamped,
        "MarkerArray": MarkerArray,
        "DiagnosticArray": DiagnosticArray,
    }
    try:
        from tf2_msgs.msg import TFMessage

        types["TFMessage"] = TFMessage
    except ImportError:  # generated at install time; absent in a bare venv
        pass
    return types


def rosbags_types() -> dict[str, type]:
    return {key: TYPESTORE.types[name] for key, name in TYPE_NAMES.items()}


@pytest.fixture(params=["rclpy", "rosbags"])
def types(request: pytest.FixtureRequest) -> dict[str, type]:
    return rclpy_types() if request.param == "rclpy" else rosbags_types()


def roundtrip_bytes(msg: object, key: str) -> bytes:
    """Serialize a built message (proves every field is set and well typed)."""
    if hasattr(type(msg), "get_fields_and_field_types"):
        from rclpy.serialization import serialize_message

        return serialize_message(msg)
    return bytes(TYPESTORE.serialize_cdr(msg, TYPE_NAMES[key]))


def odometry_msg(types: dict[str, type], stamp_ns: int, pose_xyt, cov36=None, frame="odom"):
    """An Odometry message with the given planar pose, built field by field."""
    msg = ma.loop_closure_to_msg(types["Odometry"], 0, stamp_ns, pose_xyt)
    msg.header.frame_id = frame
    msg.child_frame_id = "base_link"
    if cov36 is not None:
        msg.pose.covariance = np.asarray(cov36, dtype=np.float64)
    return msg


# ------------------------------------------------------------------ stamps
MAX_STAMP_NS = (2**31 - 1) * ma.NS_PER_SEC  # builtin_interfaces/Time has int32 seconds


@given(st.integers(min_value=0, max_value=MAX_STAMP_NS))
def test_stamp_ns_roundtrip(stamp_ns: int) -> None:
    sec, nanosec = ma.ns_to_sec_nanosec(stamp_ns)
    assert 0 <= nanosec < ma.NS_PER_SEC
    assert ma.stamp_to_ns(SimpleNamespace(sec=sec, nanosec=nanosec)) == stamp_ns


def test_stamp_beyond_int32_seconds_refused() -> None:
    with pytest.raises(ValueError, match="int32"):
        ma.ns_to_sec_nanosec(2**31 * ma.NS_PER_SEC)
    with pytest.raises(ValueError, match="int32"):
        ma.encode_path_cdr("map", [1, 2**31 * ma.NS_PER_SEC], np.zeros((2, 3)), header_stamp_ns=1)


def test_stamps_to_ns_vectorized() -> None:
    secs = np.array([0, 1, 1702312345])
    nanos = np.array([5, 999_999_999, 123456789])
    expected = [5, 1_999_999_999, 1702312345123456789]
    assert ma.stamps_to_ns(secs, nanos).tolist() == expected


# ------------------------------------------------------------- quaternions
def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ]
    )


angles = st.floats(min_value=-3.1, max_value=3.1)


@given(angles, st.floats(min_value=-1.5, max_value=1.5), angles)
def test_rpy_from_axis_rotations(roll: float, pitch: float, yaw: float) -> None:
    qx = np.array([np.sin(roll / 2), 0, 0, np.cos(roll / 2)])
    qy = np.array([0, np.sin(pitch / 2), 0, np.cos(pitch / 2)])
    qz = np.array([0, 0, np.sin(yaw / 2), np.cos(yaw / 2)])
    q = quat_mul(qz, quat_mul(qy, qx))  # ZYX: yaw applied last
    np.testing.assert_allclose(ma.quaternion_to_rpy(q), [roll, pitch, yaw], atol=1e-9)


@given(angles, st.floats(min_value=0.01, max_value=100.0))
def test_yaw_roundtrip_and_scale_invariance(yaw: float, scale: float) -> None:
    q = ma.yaw_to_quaternion(yaw)
    assert np.isclose(np.linalg.norm(q), 1.0)
    assert np.isclose(float(ma.quaternion_to_yaw(scale * q)), yaw, atol=1e-12)


def test_zero_quaternion_rejected() -> None:
    pose = SimpleNamespace(
        position=SimpleNamespace(x=0.0, y=0.0, z=0.0),
        orientation=SimpleNamespace(x=0.0, y=0.0, z=0.0, w=0.0),
    )
    with pytest.raises(ma.AdapterError, match="zero"):
        ma.pose_msg_to_xyt(pose)
    pose.orientation.w = 1.0
    pose.position.x = float("nan")
    with pytest.raises(ma.AdapterError, match="finite"):
        ma.pose_msg_to_xyt(pose)


# ------------------------------------------------------------- covariances
def test_planar_block_takes_rows_and_columns_0_1_5() -> None:
    full = np.array([[10 * r + c for c in range(6)] for r in range(6)], dtype=float)
    block = ma.planar_block(full.reshape(36))
    idx = [0, 1, 5]
    assert block.tolist() == [[10 * r + c for c in idx] for r in idx]
    stacked = ma.planar_block(np.stack([full.reshape(36), 2 * full.reshape(36)]))
    assert stacked.shape == (2, 3, 3) and np.array_equal(stacked[1], 2 * block)


def test_planar_to_covariance36_inverts_block() -> None:
    cov = np.array([[0.1, 0.02, 0.003], [0.02, 0.2, 0.004], [0.003, 0.004, 0.05]])
    full = ma.planar_to_covariance36(cov)
    assert np.array_equal(ma.planar_block(full), cov)
    assert np.count_nonzero(full) == 9
    assert not np.any(ma.planar_to_covariance36(None))


@pytest.mark.parametrize(
    "diag",
    [(0.0, 0.0, 0.0), (-1.0, 0.1, 0.1), (0.1, 0.1, -1.0), (0.1, 0.1, 0.0)],
    ids=["all-zero", "negative-x", "negative-yaw", "zero-yaw"],
)
def test_unknown_covariance_is_none(diag) -> None:
    assert ma.planar_covariance(ma.planar_to_covariance36(np.diag(diag))) is None


def test_non_finite_covariance_raises() -> None:
    with pytest.raises(ma.AdapterError, match="finite") as info:
        ma.planar_covariance(ma.planar_to_covariance36(np.diag([0.1, np.nan, 0.1])))
    assert info.value.code == "bad_covariance"


def test_covariance_is_symmetrized_not_judged() -> None:
    # Positive definiteness is the back end's business (it floors eigenvalues).
    cov = np.array([[1.0, 2.0, 0.0], [1.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    got = ma.planar_covariance(ma.planar_to_covariance36(cov))
    np.testing.assert_array_equal(got, 0.5 * (cov + cov.T))


# ---------------------------------------------------------------- odometry
def test_odometry_from_msg(types) -> None:
    cov = np.diag([0.01, 0.02, 0.03])
    msg = odometry_msg(types, 1_500_000_001, [1.0, -2.0, 0.5], ma.planar_to_covariance36(cov))
    msg.header.frame_id = "/odom"
    sample = ma.odometry_from_msg(msg)
    assert sample.stamp_ns == 1_500_000_001
    np.testing.assert_allclose(sample.pose_xyt, [1.0, -2.0, 0.5], atol=1e-12)
    np.testing.assert_array_equal(sample.cov_xyt, cov)
    assert (sample.frame_id, sample.child_frame_id, sample.cov_problem) == ("odom", "base_link", "")


def test_odometry_without_covariance(types) -> None:
    sample = ma.odometry_from_msg(odometry_msg(types, 7, [0.0, 0.0, 0.0]))
    assert sample.cov_xyt is None and sample.cov_problem == "covariance unknown"
    bad = ma.planar_to_covariance36(np.diag([1.0, np.inf, 1.0]))
    sample = ma.odometry_from_msg(odometry_msg(types, 7, [0.0, 0.0, 0.0], bad))
    assert sample.cov_xyt is None and "finite" in sample.cov_problem


# ----------------------------------------------------------- loop closures
@settings(max_examples=40, deadline=None)
@given(
    st.integers(min_value=0, max_value=MAX_STAMP_NS - 10**12),
    st.integers(min_value=1, max_value=10**12),
    st.tuples(
        st.floats(-50, 50), st.floats(-50, 50), st.floats(min_value=-3.14159, max_value=3.14159)
    ),
    st.booleans(),
    st.sampled_from(["rclpy", "rosbags"]),
)
def test_loop_closure_roundtrip(stamp_i, gap, z, with_cov, family) -> None:
    types = rclpy_types() if family == "rclpy" else rosbags_types()
    cov = (
        np.array([[0.04, 0.01, 0.0], [0.01, 0.09, 0.002], [0.0, 0.002, 0.01]]) if with_cov else None
    )
    msg = ma.loop_closure_to_msg(types["Odometry"], stamp_i, stamp_i + gap, np.array(z), cov)
    assert msg.header.frame_id == str(stamp_i)
    assert ma.stamp_to_ns(msg.header.stamp) == stamp_i + gap
    closure = ma.loop_closure_from_msg(msg)
    assert (closure.stamp_i_ns, closure.stamp_j_ns) == (stamp_i, stamp_i + gap)
    np.testing.assert_allclose(closure.z_xyt, z, atol=1e-12)
    if cov is None:
        assert closure.cov_xyt is None
    else:
        np.testing.assert_allclose(closure.cov_xyt, cov)
    roundtrip_bytes(msg, "Odometry")


def test_loop_closure_empty_child_uses_header_stamp(types) -> None:
    msg = ma.loop_closure_to_msg(types["Odometry"], 100, 2_000_000_300, [1.0, 0.0, 0.0])
    msg.child_frame_id = ""
    closure = ma.loop_closure_from_msg(msg)
    assert (closure.stamp_i_ns, closure.stamp_j_ns) == (100, 2_000_000_300)


def test_loop_closure_child_id_wins_over_header(types) -> None:
    msg = ma.loop_closure_to_msg(types["Odometry"], 100, 500, [1.0, 0.0, 0.0])
    msg.header.stamp.sec = 99  # publication time, not the state's
    assert ma.loop_closure_from_msg(msg).stamp_j_ns == 500


@pytest.mark.parametrize(
    ("frame_id", "child"),
    [
        ("odom", "500"),
        ("", "500"),
        ("1.5", "500"),
        ("-5", "500"),
        ("1e9", "500"),
        ("+100", "500"),
        ("99999999999999999999", "500"),  # beyond int64
        ("100", "base_link"),
        ("100", "12 34"),
    ],
)
def test_malformed_ids_rejected(types, frame_id, child) -> None:
    msg = ma.loop_closure_to_msg(types["Odometry"], 100, 500, [1.0, 0.0, 0.0])
    msg.header.frame_id = frame_id
    msg.child_frame_id = child
    with pytest.raises(ma.AdapterError, match="not a decimal nanosecond stamp") as info:
        ma.loop_closure_from_msg(msg)
    assert info.value.code == "malformed_id"


@pytest.mark.parametrize(("stamp_i", "stamp_j"), [(500, 500), (600, 500)])
def test_closure_i_must_be_older(types, stamp_i, stamp_j) -> None:
    msg = ma.loop_closure_to_msg(types["Odometry"], stamp_i, stamp_j, [1.0, 0.0, 0.0])
    with pytest.raises(ma.AdapterError, match="not older"):
        ma.loop_closure_from_msg(msg)


def test_closure_bad_covariance_rejected(types) -> None:
    msg = ma.loop_closure_to_msg(types["Odometry"], 1, 2, [1.0, 0.0, 0.0], np.diag([1, 1, np.nan]))
    with pytest.raises(ma.AdapterError, match="finite"):
        ma.loop_closure_from_msg(msg)


# ------------------------------------------------------------------ priors
def test_pose_prior(types) -> None:
    cov = np.diag([0.5, 0.5, 0.1])
    msg = ma.build_pose_with_covariance(
        types["PoseWithCovarianceStamped"], 42, "/map", [3.0, 4.0, -1.0], cov
    )
    prior = ma.pose_prior_from_msg(msg)
    assert prior.stamp_ns == 42
    np.testing.assert_allclose(prior.pose_xyt, [3.0, 4.0, -1.0], atol=1e-12)
    np.testing.assert_array_equal(prior.cov_xyt, cov)
    msg.header.frame_id = "odom"
    with pytest.raises(ma.AdapterError, match="not 'map'"):
        ma.pose_prior_from_msg(msg)
    assert ma.pose_prior_from_msg(msg, map_frame="odom").stamp_ns == 42
    # The reader leaves the frame to the back end and carries what it checks.
    read = ma.read_pose_prior(msg)
    assert not isinstance(read, ma.Refused)
    assert read.frame_id == "odom" and read.quaternion_xyzw[3] == pytest.approx(np.cos(-0.5))
    np.testing.assert_array_equal(read.cov_block_xyt, cov)


# ---------------------------------------------------------------- builders
def test_build_path(types) -> None:
    rng = np.random.default_rng(3)
    stamps = np.sort(rng.integers(0, 2**50, 25))
    poses = rng.uniform(-3, 3, (25, 3))
    msg = ma.build_path(types["Path"], "map", stamps, poses)
    assert msg.header.frame_id == "map" and ma.stamp_to_ns(msg.header.stamp) == stamps[-1]
    assert len(msg.poses) == 25
    got_stamps = [ma.stamp_to_ns(p.header.stamp) for p in msg.poses]
    got_poses = np.array([ma.pose_msg_to_xyt(p.pose) for p in msg.poses])
    assert got_stamps == stamps.tolist()
    assert {p.header.frame_id for p in msg.poses} == {"map"}
    np.testing.assert_allclose(got_poses, poses, atol=1e-12)
    roundtrip_bytes(msg, "Path")
    empty = ma.build_path(types["Path"], "map", np.zeros(0, np.int64), np.zeros((0, 3)))
    assert len(empty.poses) == 0 and ma.stamp_to_ns(empty.header.stamp) == 0


def test_build_transform_and_tf(types) -> None:
    msg = ma.build_transform(types["TransformStamped"], 10**9 + 5, "map", "odom", [1, 2, 0.25])
    assert (msg.header.frame_id, msg.child_frame_id) == ("map", "odom")
    assert ma.stamp_to_ns(msg.header.stamp) == 10**9 + 5
    t = msg.transform
    assert (t.translation.x, t.translation.y, t.translation.z) == (1.0, 2.0, 0.0)
    q = [t.rotation.x, t.rotation.y, t.rotation.z, t.rotation.w]
    assert np.isclose(float(ma.quaternion_to_yaw(q)), 0.25)
    roundtrip_bytes(msg, "TransformStamped")
    if "TFMessage" not in types:
        pytest.skip("tf2_msgs not generated in this venv (make install does it)")
    tf = ma.build_tf_message(types["TFMessage"], [msg])
    assert len(tf.transforms) == 1 and tf.transforms[0].child_frame_id == "odom"
    roundtrip_bytes(tf, "TFMessage")


def test_build_pose_with_covariance_sets_only_planar_entries(types) -> None:
    cov = np.array([[0.1, 0.01, 0.0], [0.01, 0.2, 0.0], [0.0, 0.0, 0.3]])
    msg = ma.build_pose_with_covariance(
        types["PoseWithCovarianceStamped"], 1, "map", [0, 0, 0], cov
    )
    full = np.asarray(msg.pose.covariance).reshape(6, 6)
    assert full[0, 0] == 0.1 and full[1, 1] == 0.2 and full[5, 5] == 0.3 and full[0, 1] == 0.01
    assert full[2, 2] == full[3, 3] == full[4, 4] == 0.0
    roundtrip_bytes(msg, "PoseWithCovarianceStamped")


def test_build_graph_markers(types) -> None:
    poses = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0]])
    odom_segments = np.stack([poses[:-1, :2], poses[1:, :2]], axis=1)
    accepted = np.array([[[1.0, 1.0], [0.0, 0.0]]])
    rejected = np.zeros((0, 2, 2))
    msg = ma.build_graph_markers(
        types["MarkerArray"], 77, "map", poses, odom_segments, accepted, rejected
    )
    by_ns = {m.ns: m for m in msg.markers}
    assert set(by_ns) == {
        ma.MARKER_POSES,
        ma.MARKER_ODOMETRY,
        ma.MARKER_ACCEPTED,
        ma.MARKER_REJECTED,
    }
    assert {m.header.frame_id for m in msg.markers} == {"map"}
    assert len(by_ns[ma.MARKER_POSES].points) == 3
    assert len(by_ns[ma.MARKER_ODOMETRY].points) == 4  # two segments, two ends each
    ends = [(p.x, p.y) for p in by_ns[ma.MARKER_ACCEPTED].points]
    assert ends == [(1.0, 1.0), (0.0, 0.0)]
    assert by_ns[ma.MARKER_REJECTED].action == 2 and by_ns[ma.MARKER_ACCEPTED].action == 0
    colours = {(m.color.r, m.color.g, m.color.b) for m in msg.markers}
    assert len(colours) == 4
    roundtrip_bytes(msg, "MarkerArray")


def test_build_diagnostics(types) -> None:
    values = {
        "poses": 12,
        "chi2": 0.5,
        "rejected": {"malformed_id": 2, "stale": 0},
        "paused": False,
    }
    msg = ma.build_diagnostic_array(types["DiagnosticArray"], 5, "posegraph", values, message="ok")
    (status,) = msg.status
    pairs = {kv.key: kv.value for kv in status.values}
    assert pairs == {
        "poses": "12",
        "chi2": "0.5",
        "rejected.malformed_id": "2",
        "rejected.stale": "0",
        "paused": "false",
    }
    assert status.name == "posegraph" and status.message == "ok"
    roundtrip_bytes(msg, "DiagnosticArray")


# --------------------------------------------------------------------- CDR
@pytest.mark.parametrize("n", [0, 1, 2, 7])
@pytest.mark.parametrize("frame", ["map", "", "m", "mapp", "world_frame"])
def test_encode_path_cdr_matches_serializers(n: int, frame: str) -> None:
    from nav_msgs.msg import Path
    from rclpy.serialization import deserialize_message

    rng = np.random.default_rng(n)
    stamps = np.sort(rng.integers(0, 2**55, n))
    poses = rng.uniform(-9, 9, (n, 3))
    raw = ma.encode_path_cdr(frame, stamps, poses)
    reference = ma.build_path(TYPESTORE.types["nav_msgs/msg/Path"], frame, stamps, poses)
    assert raw == bytes(TYPESTORE.serialize_cdr(reference, "nav_msgs/msg/Path"))
    # Fast DDS leaves padding bytes uninitialized, so compare rclpy by value.
    decoded = deserialize_message(raw, Path)
    assert decoded == ma.build_path(Path, frame, stamps, poses)


def _rosbags_cdr(msg, name: str) -> bytes:
    return bytes(TYPESTORE.serialize_cdr(msg, TYPE_NAMES[name]))


@pytest.mark.parametrize(("frame", "child"), [("map", "odom"), ("", ""), ("m", "base_link_x")])
def test_estimate_encoders_equal_rosbags_serialization_of_the_builders(frame, child) -> None:
    types = {name: TYPESTORE.types[t] for name, t in TYPE_NAMES.items()}
    rng = np.random.default_rng(len(frame) + 3 * len(child))
    for k in range(40):
        stamp = int(rng.integers(-(2**31), 2**31 - 1)) * ma.NS_PER_SEC + int(rng.integers(1e9))
        pose = rng.normal(size=3) * 50
        cov = None if k % 5 == 0 else rng.normal(size=(3, 3))
        msg = ma.build_pose_with_covariance(
            types["PoseWithCovarianceStamped"], stamp, frame, pose, cov
        )
        assert ma.encode_pose_with_covariance_cdr(stamp, frame, pose, cov) == _rosbags_cdr(
            msg, "PoseWithCovarianceStamped"
        )
        transform = ma.build_transform(types["TransformStamped"], stamp, frame, child, pose)
        assert ma.encode_transform_cdr(stamp, frame, child, pose) == _rosbags_cdr(
            transform, "TransformStamped"
        )
        tf = ma.build_tf_message(types["TFMessage"], [transform])
        assert ma.encode_tf_message_cdr(stamp, frame, child, pose) == _rosbags_cdr(tf, "TFMessage")
    with pytest.raises(ValueError, match="int32"):
        ma.encode_transform_cdr(2**31 * ma.NS_PER_SEC, frame, child, np.zeros(3))


@pytest.mark.parametrize("level", [0, 1, 3])
def test_encode_diagnostic_array_cdr_equals_rosbags_serialization(level: int) -> None:
    cls = TYPESTORE.types[TYPE_NAMES["DiagnosticArray"]]
    values = {
        "poses": 12,
        "changed": False,
        "last_solve": {"final_chi2": 0.123456789123, "reason": "rel_chi2", "applied": True},
        "rejected": {"loop_closure": {"chi2_gate": 2}, "odometry": {}},
        "mode": "mapping" * level,
        "ratio": np.float64(1.5e-7),
    }
    stamp = 1_700_000_000_123_456_789
    message = "last solve not applied: x" if level else ""
    msg = ma.build_diagnostic_array(
        cls, stamp, "posegraph_node: pose graph", values, level, message
    )
    raw = ma.encode_diagnostic_array_cdr(
        stamp, "posegraph_node: pose graph", values, level, message
    )
    assert raw == _rosbags_cdr(msg, "DiagnosticArray")
    decoded = TYPESTORE.deserialize_cdr(raw, TYPE_NAMES["DiagnosticArray"])
    assert decoded.status[0].values[2].key == "last_solve.final_chi2"


@pytest.mark.parametrize(("poses", "accepted", "rejected"), [(0, 0, 0), (1, 0, 2), (30, 9, 4)])
def test_pose_graph_markers_cdr_equals_rosbags_serialization(poses, accepted, rejected) -> None:
    rng = np.random.default_rng(poses + accepted)
    path = rng.normal(size=(poses, 3)) * 20
    edges = SimpleNamespace(
        accepted_xyt_i=rng.normal(size=(accepted, 3)),
        accepted_xyt_j=rng.normal(size=(accepted, 3)),
        rejected_xyt_i=rng.normal(size=(rejected, 3)),
        rejected_xyt_j=rng.normal(size=(rejected, 3)),
    )
    if rejected:  # a rejected closure outside the chain has NaN poses: its segment is dropped
        edges.rejected_xyt_j[0] = np.nan
    if poses > 2:
        path[1, 0] = np.nan  # drops both odometry segments at pose 1

    def segments(a, b) -> np.ndarray:
        seg = np.stack([a[:, :2], b[:, :2]], axis=1)
        return seg[np.isfinite(seg).all(axis=(1, 2))]

    reference = ma.build_graph_markers(
        TYPESTORE.types[TYPE_NAMES["MarkerArray"]],
        77,
        "map",
        path,
        segments(path[:-1], path[1:]),
        segments(edges.accepted_xyt_i, edges.accepted_xyt_j),
        segments(edges.rejected_xyt_i, edges.rejected_xyt_j),
    )
    raw = ma.encode_pose_graph_markers_cdr(77, "map", path, edges)
    assert raw == _rosbags_cdr(reference, "MarkerArray")
    lines = TYPESTORE.deserialize_cdr(raw, TYPE_NAMES["MarkerArray"]).markers
    assert len(lines[1].points) == 2 * max(poses - 1 - 2 * (poses > 2), 0)


# -------------------------------------------------------------------- bulk
def test_odometry_arrays_match_single_conversion(types) -> None:
    rng = np.random.default_rng(5)
    poses = rng.uniform(-5, 5, (6, 3))
    msgs = [
        odometry_msg(types, 1000 + k, poses[k], ma.planar_to_covariance36(np.eye(3) * (k + 1)))
        for k in range(6)
    ]
    msgs[3].pose.pose.orientation.w = 0.0
    msgs[3].pose.pose.orientation.z = 0.0
    arrays = ma.odometry_arrays(msgs)
    assert arrays.valid.tolist() == [True, True, True, False, True, True]
    assert arrays.stamps_ns.tolist() == [1000 + k for k in range(6)]
    for k in (0, 1, 2, 4, 5):
        single = ma.odometry_from_msg(msgs[k])
        np.testing.assert_allclose(arrays.poses_xyt[k], single.pose_xyt, atol=1e-12)
        np.testing.assert_array_equal(arrays.cov_xyt[k], single.cov_xyt)
        np.testing.assert_array_equal(arrays.quaternions_xyzw[k], single.quaternion_xyzw)
    assert np.all(np.isnan(arrays.poses_xyt[3]))
    assert arrays.quaternions_xyzw[3].tolist() == [0.0, 0.0, 0.0, 0.0]  # as received


def test_adapters_do_not_import_rclpy() -> None:
    import subprocess

    code = "import sys, msg_adapters; sys.exit(1 if 'rclpy' in sys.modules else 0)"
    assert subprocess.run([sys.executable, "-c", code], check=False).returncode == 0


frame_names = st.text(alphabet="abcdefghijklmnopqrstuvwxyz_/0123456789", max_size=12)


@settings(max_examples=60, deadline=None)
@given(
    st.integers(min_value=1, max_value=MAX_STAMP_NS),
    st.tuples(st.floats(-1e6, 1e6), st.floats(-1e6, 1e6), st.floats(-3.14, 3.14)),
    frame_names,
    frame_names,
    st.booleans(),
)
def test_decode_odometry_cdr_matches_message_path(stamp, pose, frame, child, with_cov) -> None:
    from rclpy.serialization import serialize_message

    cov36 = ma.planar_to_covariance36(np.diag([0.1, 0.2, 0.3])) if with_cov else None
    msg = odometry_msg(rclpy_types(), stamp, np.array(pose), cov36, frame=frame)
    msg.child_frame_id = child
    msg.twist.twist.linear.x = 7.0  # ignored, but must not shift anything
    expected = ma.odometry_from_msg(msg)
    got = ma.decode_odometry_cdr(serialize_message(msg))
    assert (got.stamp_ns, got.frame_id, got.child_frame_id, got.cov_problem) == (
        expected.stamp_ns,
        expected.frame_id,
        expected.child_frame_id,
        expected.cov_problem,
    )
    np.testing.assert_array_equal(got.pose_xyt, expected.pose_xyt)
    q = msg.pose.pose.orientation
    assert got.quaternion_xyzw == expected.quaternion_xyzw == (q.x, q.y, q.z, q.w)
    np.testing.assert_array_equal(got.cov_block_xyt, expected.cov_block_xyt)
    if with_cov:
        np.testing.assert_array_equal(got.cov_xyt, expected.cov_xyt)
    else:
        assert got.cov_xyt is None
    lean = ma.decode_odometry_cdr(serialize_message(msg), with_covariance=False)
    assert lean.cov_xyt is None and lean.cov_problem == "" and lean.stamp_ns == stamp
    assert lean.cov_block_xyt is None and lean.quaternion_xyzw == expected.quaternion_xyzw
    np.testing.assert_array_equal(lean.pose_xyt, expected.pose_xyt)


def test_decode_odometry_cdr_big_endian_and_bag_bytes() -> None:
    msg = odometry_msg(rosbags_types(), 123_456_789_012, [1.5, -2.5, 0.7], frame="odom")
    for little_endian in (True, False):
        data = bytes(
            TYPESTORE.serialize_cdr(msg, "nav_msgs/msg/Odometry", little_endian=little_endian)
        )
        got = ma.decode_odometry_cdr(data)
        assert got.stamp_ns == 123_456_789_012 and got.frame_id == "odom"
        np.testing.assert_allclose(got.pose_xyt, [1.5, -2.5, 0.7], atol=1e-12)


@pytest.mark.parametrize("cut", [3, 10, 20, 60, 200])
def test_decode_odometry_cdr_truncated(cut: int) -> None:
    from rclpy.serialization import serialize_message

    data = serialize_message(odometry_msg(rclpy_types(), 5, [0.0, 0.0, 0.0]))
    with pytest.raises(ma.AdapterError) as info:
        ma.decode_odometry_cdr(data[:cut])
    assert info.value.code == "malformed_cdr"


def test_decode_odometry_cdr_validates_like_messages() -> None:
    from rclpy.serialization import serialize_message

    msg = odometry_msg(rclpy_types(), 5, [0.0, 0.0, 0.0])
    msg.pose.pose.orientation.w = 0.0
    with pytest.raises(ma.AdapterError) as info:
        ma.decode_odometry_cdr(serialize_message(msg))
    assert info.value.code == "zero_quaternion"


def test_refusal_reasons_are_the_back_ends_reasons() -> None:
    """Every reason a reader gives is one the back end counts under (one vocabulary)."""
    from posegraph_ros.backend import status as association

    reasons = {v for k, v in vars(association).items() if k.isupper() and isinstance(v, str)}
    assert set(ma.REFUSAL_REASONS.values()) <= reasons
    assert {"malformed_message", "self_loop"} <= reasons

"""posegraph_msgs/LoopClosure: msg_adapters conversions (rclpy and rosbags) and bags."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.typesys import Stores, get_typestore

import msg_adapters as ma
from posegraph_ros.offline import bags

MAX_STAMP_NS = (2**31 - 1) * ma.NS_PER_SEC  # builtin_interfaces/Time has int32 seconds
COV = np.array([[0.04, 0.01, 0.0], [0.01, 0.09, 0.002], [0.0, 0.002, 0.01]])


def _rosbags_store():
    store = get_typestore(Stores.ROS2_JAZZY)
    ma.register_posegraph_types(store)
    return store


STORE = _rosbags_store()


def _classes() -> dict[str, type]:
    from posegraph_msgs.msg import LoopClosure

    return {"rclpy": LoopClosure, "rosbags": STORE.types[ma.LOOP_CLOSURE]}


@pytest.fixture(params=["rclpy", "rosbags"])
def cls(request: pytest.FixtureRequest) -> type:
    return _classes()[request.param]


@settings(max_examples=40, deadline=None)
@given(
    st.integers(0, MAX_STAMP_NS - 10**12),
    st.integers(1, 10**12),
    st.tuples(st.floats(-50, 50), st.floats(-50, 50), st.floats(-3.14159, 3.14159)),
    st.booleans(),
    st.one_of(st.none(), st.floats(-1e6, 1e6)),
    st.text(max_size=20),
    st.sampled_from(["rclpy", "rosbags"]),
)
def test_round_trip_through_plain_values(stamp_i, gap, z, with_cov, score, source, family):
    cls = _classes()[family]
    cov = COV if with_cov else None
    msg = ma.typed_loop_closure_msg(cls, stamp_i, stamp_i + gap, z, cov, score, source)
    assert ma.stamp_to_ns(msg.stamp_i) == stamp_i
    assert ma.stamp_to_ns(msg.stamp_j) == stamp_i + gap
    assert bool(msg.has_score) == (score is not None)
    closure = ma.loop_closure_from_typed_msg(msg)
    assert (closure.stamp_i_ns, closure.stamp_j_ns) == (stamp_i, stamp_i + gap)
    np.testing.assert_allclose(closure.z_xyt, z, atol=1e-12)
    if cov is None:
        assert closure.cov_xyt is None
    else:
        np.testing.assert_array_equal(closure.cov_xyt, COV)
    assert closure.score == score
    assert closure.source == source


def test_covariance_lands_at_the_planar_entries_of_the_6x6(cls):
    msg = ma.typed_loop_closure_msg(cls, 1, 2, [1.0, 2.0, 0.5], COV)
    full = np.asarray(msg.pose.covariance).reshape(6, 6)
    np.testing.assert_array_equal(full[np.ix_([0, 1, 5], [0, 1, 5])], COV)
    full[np.ix_([0, 1, 5], [0, 1, 5])] = 0.0
    assert not full.any()
    q = msg.pose.pose.orientation
    assert (q.x, q.y) == (0.0, 0.0)
    assert np.isclose(q.z, np.sin(0.25)) and np.isclose(q.w, np.cos(0.25))


def test_rclpy_bytes_decode_in_rosbags_and_back():
    """Both implementations agree on the wire format of the same definition."""
    rclpy_cls, rosbags_cls = _classes()["rclpy"], _classes()["rosbags"]
    msg = ma.typed_loop_closure_msg(
        rclpy_cls, 10**18, 10**18 + 5, [1.0, -2.0, 0.3], COV, 0.75, "icp"
    )
    decoded = STORE.deserialize_cdr(serialize_message(msg), ma.LOOP_CLOSURE)
    closure = ma.loop_closure_from_typed_msg(decoded)
    assert (closure.stamp_i_ns, closure.stamp_j_ns) == (10**18, 10**18 + 5)
    assert (closure.score, closure.source) == (0.75, "icp")
    np.testing.assert_array_equal(closure.cov_xyt, COV)
    back = ma.typed_loop_closure_msg(
        rosbags_cls, 10**18, 10**18 + 5, [1.0, -2.0, 0.3], COV, 0.75, "icp"
    )
    data = bytes(STORE.serialize_cdr(back, ma.LOOP_CLOSURE))
    assert deserialize_message(data, rclpy_cls) == msg


def test_stamp_outside_builtin_time_is_refused_when_encoding(cls):
    with pytest.raises(ValueError, match="int32 seconds"):
        ma.typed_loop_closure_msg(cls, 1, MAX_STAMP_NS + ma.NS_PER_SEC, [0.0, 0.0, 0.0])


@pytest.mark.parametrize(("stamp_i", "stamp_j"), [(500, 500), (600, 500)])
def test_stamp_i_must_be_older(cls, stamp_i, stamp_j):
    msg = ma.typed_loop_closure_msg(cls, stamp_i, stamp_j, [1.0, 0.0, 0.0])
    with pytest.raises(ma.AdapterError, match="not older") as info:
        ma.loop_closure_from_typed_msg(msg)
    assert info.value.code == "stamp_order"


def test_non_finite_score_is_refused_unless_unset(cls):
    msg = ma.typed_loop_closure_msg(cls, 1, 2, [1.0, 0.0, 0.0], score=1.0)
    msg.score = float("nan")
    with pytest.raises(ma.AdapterError, match="score") as info:
        ma.loop_closure_from_typed_msg(msg)
    assert info.value.code == "non_finite"
    msg.has_score = False
    assert ma.loop_closure_from_typed_msg(msg).score is None


@pytest.mark.parametrize(
    ("field", "code"),
    [
        ("covariance", "bad_covariance"),
        ("position", "non_finite"),
        ("quaternion", "zero_quaternion"),
    ],
)
def test_bad_pose_or_covariance_refused(cls, field, code):
    msg = ma.typed_loop_closure_msg(cls, 1, 2, [1.0, 0.0, 0.0], COV)
    if field == "covariance":
        cov = np.array(msg.pose.covariance, dtype=np.float64)
        cov[7] = np.inf
        msg.pose.covariance = cov
    elif field == "position":
        msg.pose.pose.position.x = float("nan")
    else:
        q = msg.pose.pose.orientation
        q.x = q.y = q.z = q.w = 0.0
    with pytest.raises(ma.AdapterError) as info:
        ma.loop_closure_from_typed_msg(msg)
    assert info.value.code == code


def test_negative_variance_means_unknown(cls):
    msg = ma.typed_loop_closure_msg(cls, 1, 2, [1.0, 0.0, 0.0], np.diag([0.1, -1.0, 0.1]))
    assert ma.loop_closure_from_typed_msg(msg).cov_xyt is None


def test_odometry_convention_gives_no_score_or_source():
    odom_cls = bags.TYPESTORE.types[bags.ODOMETRY]
    closure = ma.loop_closure_from_msg(ma.loop_closure_to_msg(odom_cls, 1, 2, [0.0, 0.0, 0.0]))
    assert (closure.score, closure.source) == (None, "")


def test_registration_is_idempotent_and_keeps_the_definition():
    store = get_typestore(Stores.ROS2_JAZZY)
    assert ma.LOOP_CLOSURE not in store.fielddefs
    ma.register_posegraph_types(store)
    ma.register_posegraph_types(store)
    names = [name for name, _ in store.fielddefs[ma.LOOP_CLOSURE][1]]
    assert names == ["stamp_i", "stamp_j", "pose", "has_score", "score", "source"]


def test_bag_stores_typed_closures_readable_without_our_code(tmp_path):
    path = tmp_path / "typed"
    stamps = [(10**18 + k, 10**18 + 10 + k) for k in range(3)]
    with bags.BagWriter(path) as writer:
        for k, (si, sj) in enumerate(stamps):
            msg = bags.typed_loop_closure_msg(si, sj, [k, 0.0, 0.1], COV, None if k else 0.5, "sim")
            writer.write("/loop_closures", sj, msg)
    read = [ma.loop_closure_from_typed_msg(m.msg) for m in bags.read_messages(path)]
    assert [(c.stamp_i_ns, c.stamp_j_ns) for c in read] == stamps
    assert [c.score for c in read] == [0.5, None, None]
    # The schema embedded in the MCAP alone decodes it (as Foxglove would).
    (mcap_file,) = path.glob("*.mcap")
    with open(mcap_file, "rb") as handle:
        reader = make_reader(handle, decoder_factories=[DecoderFactory()])
        schemas = {s.name for s in reader.get_summary().schemas.values()}
        decoded = [m for *_, m in reader.iter_decoded_messages()]
    assert ma.LOOP_CLOSURE in schemas
    assert [m.source for m in decoded] == ["sim"] * 3
    assert [m.pose.pose.position.x for m in decoded] == [0.0, 1.0, 2.0]
    assert bags.bag_summary(path).topics["/loop_closures"].msgtype == ma.LOOP_CLOSURE


# ------------------------------------------------------- reader and echoes
@pytest.mark.parametrize(
    ("stamps", "mutate", "reason"),
    [
        ((500, 500), None, "self_loop"),
        ((600, 500), None, "stamp_order"),
        ((1, 2), "nan_x", "nonfinite_pose"),
        ((1, 2), "inf_cov", "nonfinite_covariance"),
        ((1, 2), "zero_q", "zero_quaternion"),
    ],
)
def test_read_typed_loop_closure_refuses_in_the_back_ends_words(cls, stamps, mutate, reason):
    msg = ma.typed_loop_closure_msg(cls, *stamps, [1.0, 0.0, 0.0], COV)
    if mutate == "nan_x":
        msg.pose.pose.position.x = float("nan")
    elif mutate == "inf_cov":
        cov = np.array(msg.pose.covariance, dtype=np.float64)
        cov[0] = np.inf
        msg.pose.covariance = cov
    elif mutate == "zero_q":
        q = msg.pose.pose.orientation
        q.x = q.y = q.z = q.w = 0.0
    refused = ma.read_typed_loop_closure(msg)
    assert isinstance(refused, ma.Refused) and refused.reason == reason


def test_read_typed_loop_closure_keeps_score_source_and_the_raw_block(cls):
    msg = ma.typed_loop_closure_msg(cls, 10, 20, [1.0, 2.0, 0.5], COV, 0.25, "manual")
    closure = ma.read_typed_loop_closure(msg)
    assert isinstance(closure, ma.LoopClosure)
    assert (closure.stamp_i_ns, closure.stamp_j_ns, closure.score, closure.source) == (
        10,
        20,
        0.25,
        "manual",
    )
    np.testing.assert_array_equal(closure.cov_block_xyt, COV)
    assert closure.quaternion_xyzw is not None


def _decision_classes() -> dict[str, type]:
    from posegraph_msgs.msg import LoopClosureDecision

    return {"rclpy": LoopClosureDecision, "rosbags": STORE.types[ma.LOOP_CLOSURE_DECISION]}


@pytest.mark.parametrize("family", ["rclpy", "rosbags"])
def test_decision_carries_the_closure_and_the_reason(family):
    decision_cls = _decision_classes()[family]
    msg = ma.loop_closure_decision_msg(
        decision_cls, 10, 20, [1.0, 2.0, 0.5], COV, False, "chi2_gate", 0.5, "scan_matcher"
    )
    assert (msg.accepted, msg.reason) == (False, "chi2_gate")
    closure = ma.loop_closure_from_typed_msg(msg.loop_closure)
    assert (closure.stamp_i_ns, closure.stamp_j_ns, closure.score, closure.source) == (
        10,
        20,
        0.5,
        "scan_matcher",
    )
    np.testing.assert_allclose(closure.cov_xyt, COV)
    # A 19-digit stamp id fits no builtin_interfaces/Time: written as 0, not raised.
    far = ma.loop_closure_decision_msg(
        decision_cls, 10**19 - 1, 20, [np.nan] * 3, None, False, "before_first_pose"
    )
    assert (far.loop_closure.stamp_i.sec, far.loop_closure.stamp_i.nanosec) == (0, 0)
    assert ma.stamp_to_ns(far.loop_closure.stamp_j) == 20


@pytest.mark.parametrize("family", ["rclpy", "rosbags"])
def test_refused_echo_of_either_convention(family):
    decision_cls = _decision_classes()[family]
    closure_cls = _classes()[family]
    typed = ma.typed_loop_closure_msg(closure_cls, 30, 20, [1.0, 0.0, 0.0], source="x")
    echo = ma.refused_loop_closure_decision_msg(decision_cls, typed, "stamp_order")
    assert (echo.accepted, echo.reason) == (False, "stamp_order")
    assert echo.loop_closure is typed  # unchanged

    if family == "rclpy":
        from nav_msgs.msg import Odometry

        odom_cls: type = Odometry
    else:
        odom_cls = bags.TYPESTORE.types[bags.ODOMETRY]
    odom = ma.loop_closure_to_msg(odom_cls, 5 * ma.NS_PER_SEC, 7 * ma.NS_PER_SEC, [1.0, 2.0, 0.3])
    odom.header.frame_id = "odom"  # unreadable stamp id
    echo = ma.refused_loop_closure_decision_msg(decision_cls, odom, "malformed_id")
    assert echo.reason == "malformed_id"
    assert (echo.loop_closure.stamp_i.sec, echo.loop_closure.stamp_i.nanosec) == (0, 0)
    assert ma.stamp_to_ns(echo.loop_closure.stamp_j) == 7 * ma.NS_PER_SEC
    np.testing.assert_allclose(ma.pose_msg_to_xyt(echo.loop_closure.pose.pose), [1.0, 2.0, 0.3])
    assert not echo.loop_closure.has_score and echo.loop_closure.source == ""

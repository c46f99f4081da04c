"""Bad input: every case dropped with a named reason, counted, logged (throttled), graph unchanged.

Each case runs at adapter level (msg_adapters' readers on rclpy and rosbags
messages), at back-end level (``ingest.add_*_msg``: the readers, then the back
end's checks on the values) and at node level (an in-process node, one for the
whole module).
"""

from __future__ import annotations

import functools
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest
from geometry_msgs.msg import PoseWithCovarianceStamped
from hypothesis import given, settings
from hypothesis import strategies as st
from nav_msgs.msg import Odometry
from rosbags.typesys import Stores, get_typestore
from test_backend import square_odometry, stamp, tick

import msg_adapters as ma
from posegraph_ros.backend import Backend
from posegraph_ros.backend import covariance as cv
from posegraph_ros.backend.config import BackendConfig, Config
from posegraph_ros.core.graph import FactorKind
from posegraph_ros.driver import ingest

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
FLAVOURS = ("rclpy", "rosbags")
BASE = {"min_translation_m": 0.5, "min_rotation_rad": 0.5, "stamp_tolerance_sec": 0.001}
N_ODOM = 60  # odometry stamps stamp(0) .. stamp(59)
ODOM_POSES = square_odometry(N_ODOM)
LOOP_COV = np.diag([0.01, 0.02, 0.003])


# ------------------------------------------------------------------ messages
def odometry_cls(flavour: str) -> type:
    return Odometry if flavour == "rclpy" else TYPESTORE.types["nav_msgs/msg/Odometry"]


def prior_cls(flavour: str) -> type:
    if flavour == "rclpy":
        return PoseWithCovarianceStamped
    return TYPESTORE.types["geometry_msgs/msg/PoseWithCovarianceStamped"]


def odom_msg(flavour: str, stamp_ns: int, pose_xyt, frame="odom", child="base_link", cov=None):
    msg = ma.loop_closure_to_msg(odometry_cls(flavour), 0, stamp_ns, pose_xyt, cov)
    msg.header.frame_id = frame
    msg.child_frame_id = child
    return msg


def loop_msg(flavour: str, stamp_i: int, stamp_j: int, z=(0.1, 0.0, 0.0), cov=LOOP_COV):
    return ma.loop_closure_to_msg(odometry_cls(flavour), stamp_i, stamp_j, np.asarray(z), cov)


def prior_msg(flavour: str, stamp_ns: int, pose=(0.0, 0.0, 0.0), frame="map"):
    return ma.build_pose_with_covariance(
        prior_cls(flavour), stamp_ns, frame, np.asarray(pose), np.diag([0.1, 0.1, 0.01])
    )


def set_quaternion(msg: Any, x: float, y: float, z: float, w: float) -> Any:
    q = msg.pose.pose.orientation
    q.x, q.y, q.z, q.w = x, y, z, w
    return msg


def tilted(msg: Any, roll: float = 0.0, pitch: float = 0.0) -> Any:
    """Orientation with roll/pitch (ZYX, yaw 0)."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    return set_quaternion(msg, sr * cp, cr * sp, -sr * sp, cr * cp)


def with_position(msg: Any, x: float, y: float) -> Any:
    msg.pose.pose.position.x, msg.pose.pose.position.y = x, y
    return msg


def with_cov_entry(msg: Any, index: int, value: float) -> Any:
    cov = np.array(msg.pose.covariance, dtype=np.float64)
    cov[index] = value
    msg.pose.covariance = cov
    return msg


# ---------------------------------------------------------------- back end
def graph_arrays(backend: Backend) -> list[bytes]:
    """Every array of the graph, as bytes (bit-identical comparison)."""
    g = backend.graph_snapshot()
    arrays = (
        g.poses_xyt,
        g.stamps_ns,
        g.fixed,
        g.factor_i,
        g.factor_j,
        g.factor_z_xyt,
        g.factor_info,
        g.factor_kind,
    )
    return [np.ascontiguousarray(a).tobytes() for a in arrays]


def fed_backend(gap: bool = False, **overrides: Any) -> Backend:
    """Odometry stamp(0..59); with ``gap`` the odometry is silent from stamp(29) to stamp(60)."""
    b = Backend(Config.from_dict({**BASE, **overrides}))
    ks = [*range(30), *range(60, 90)] if gap else range(N_ODOM)
    poses = square_odometry(max(ks) + 1)
    for k in ks:
        assert b.add_odometry(stamp(k), poses[k]).accepted
    return b


@dataclass(frozen=True)
class Case:
    """One bad input.

    Attributes:
        name: test id.
        build: ``flavour -> message``.
        reason: the back end's rejection reason.
        adapter_code: AdapterError code when msg_adapters already refuses it, else None.
        config: parameter overrides.
        prepare: run on the fed back end before the bad input (e.g. send the original).
        gap: feed odometry with a silent stretch (see ``fed_backend``).
    """

    name: str
    build: Callable[[str], Any]
    reason: str
    adapter_code: str | None = None
    config: dict = field(default_factory=dict)
    prepare: Callable[[Backend, str], None] | None = None
    gap: bool = False


NEXT = stamp(N_ODOM)  # the next odometry stamp
NEXT_POSE = ODOM_POSES[-1] + np.array([0.1, 0.0, 0.0])

ODOMETRY_CASES = [
    Case("nan_x", lambda f: with_position(odom_msg(f, NEXT, NEXT_POSE), math.nan, 0.0),
         "nonfinite_pose", "non_finite"),
    Case("inf_y", lambda f: with_position(odom_msg(f, NEXT, NEXT_POSE), 0.0, math.inf),
         "nonfinite_pose", "non_finite"),
    Case("nan_quaternion",
         lambda f: set_quaternion(odom_msg(f, NEXT, NEXT_POSE), 0, 0, math.nan, 1),
         "nonfinite_pose", "non_finite"),
    Case("nan_covariance",
         lambda f: with_cov_entry(odom_msg(f, NEXT, NEXT_POSE, cov=np.eye(3) * 1e-4), 0, math.nan),
         "nonfinite_covariance", None, {"covariance_mode": "message"}),
    Case("inf_covariance_offdiag",
         lambda f: with_cov_entry(odom_msg(f, NEXT, NEXT_POSE, cov=np.eye(3) * 1e-4), 1, math.inf),
         "nonfinite_covariance", None, {"covariance_mode": "message"}),
    Case("zero_quaternion", lambda f: set_quaternion(odom_msg(f, NEXT, NEXT_POSE), 0, 0, 0, 0),
         "zero_quaternion", "zero_quaternion"),
    Case("non_unit_quaternion",
         lambda f: set_quaternion(odom_msg(f, NEXT, NEXT_POSE), 0, 0, 0, 1.5),
         "non_unit_quaternion"),
    Case("roll", lambda f: tilted(odom_msg(f, NEXT, NEXT_POSE), roll=0.5), "not_planar"),
    Case("pitch", lambda f: tilted(odom_msg(f, NEXT, NEXT_POSE), pitch=-0.5), "not_planar"),
    Case("upside_down", lambda f: tilted(odom_msg(f, NEXT, NEXT_POSE), roll=math.pi), "not_planar"),
    Case("huge_x", lambda f: with_position(odom_msg(f, NEXT, NEXT_POSE), 1e12, 0.0),
         "out_of_range_pose"),
    Case("stamp_zero", lambda f: odom_msg(f, 0, NEXT_POSE), "zero_stamp"),
    Case("stamp_backwards", lambda f: odom_msg(f, stamp(55), NEXT_POSE), "stamp_not_increasing"),
    Case("duplicate_stamp", lambda f: odom_msg(f, stamp(59), NEXT_POSE), "duplicate_stamp"),
    Case("wrong_frame", lambda f: odom_msg(f, NEXT, NEXT_POSE, frame="map"), "wrong_frame"),
    Case("wrong_child_frame", lambda f: odom_msg(f, NEXT, NEXT_POSE, child="laser"),
         "wrong_child_frame"),
]  # fmt: skip


def _send_original_loop(b: Backend, flavour: str) -> None:
    assert ingest.add_loop_closure_msg(b, loop_msg(flavour, stamp(4), stamp(50))).accepted


def _loop_with_ids(flavour: str, frame_id: str, child: str) -> Any:
    msg = loop_msg(flavour, stamp(4), stamp(50))
    msg.header.frame_id, msg.child_frame_id = frame_id, child
    return msg


LOOP_CASES = [
    Case("malformed_id", lambda f: _loop_with_ids(f, "not-a-stamp", str(stamp(50))),
         "malformed_id", "malformed_id"),
    Case("malformed_child_id", lambda f: _loop_with_ids(f, str(stamp(4)), "1.5e18"),
         "malformed_id", "malformed_id"),
    Case("negative_id", lambda f: _loop_with_ids(f, "-5", str(stamp(50))),
         "malformed_id", "malformed_id"),
    Case("stamp_zero", lambda f: _loop_with_ids(f, "0", str(stamp(50))), "zero_stamp"),
    Case("reversed_ids", lambda f: loop_msg(f, stamp(50), stamp(4)), "stamp_order", "stamp_order"),
    Case("self_loop", lambda f: loop_msg(f, stamp(30), stamp(30)), "self_loop", "stamp_order"),
    Case("unknown_in_odom_gap", lambda f: loop_msg(f, stamp(45), stamp(80)), "in_odom_gap",
         gap=True),
    Case("future_beyond_timeout", lambda f: loop_msg(f, stamp(10), stamp(59) + 10 * 10**9),
         "future_stamp"),
    Case("older_than_first_pose", lambda f: loop_msg(f, stamp(-10), stamp(50)),
         "before_first_pose"),
    Case("exact_duplicate", lambda f: loop_msg(f, stamp(4), stamp(50)), "duplicate",
         prepare=_send_original_loop),
    Case("nan_pose", lambda f: with_position(loop_msg(f, stamp(4), stamp(50)), math.nan, 0.0),
         "nonfinite_pose", "non_finite"),
    Case("huge_y", lambda f: with_position(loop_msg(f, stamp(4), stamp(50)), 0.0, -1e300),
         "out_of_range_pose"),
    Case("nan_covariance", lambda f: with_cov_entry(loop_msg(f, stamp(4), stamp(50)), 35, math.nan),
         "nonfinite_covariance", "bad_covariance"),
    Case("zero_quaternion", lambda f: set_quaternion(loop_msg(f, stamp(4), stamp(50)), 0, 0, 0, 0),
         "zero_quaternion", "zero_quaternion"),
    Case("non_unit_quaternion",
         lambda f: set_quaternion(loop_msg(f, stamp(4), stamp(50)), 0, 0, 0.1, 0.5),
         "non_unit_quaternion"),
    Case("not_planar", lambda f: tilted(loop_msg(f, stamp(4), stamp(50)), pitch=0.6), "not_planar"),
]  # fmt: skip

PRIOR_CASES = [
    # The frame is the back end's check (its configured map_frame), not the adapter's.
    Case("wrong_frame", lambda f: prior_msg(f, stamp(20), frame="odom"), "wrong_frame"),
    Case("empty_frame", lambda f: prior_msg(f, stamp(20), frame=""), "wrong_frame"),
    Case("nan_pose", lambda f: with_position(prior_msg(f, stamp(20)), 1.0, math.nan),
         "nonfinite_pose", "non_finite"),
    Case("zero_quaternion", lambda f: set_quaternion(prior_msg(f, stamp(20)), 0, 0, 0, 0),
         "zero_quaternion", "zero_quaternion"),
    Case("non_unit_quaternion", lambda f: set_quaternion(prior_msg(f, stamp(20)), 0, 0, 0, 0.9),
         "non_unit_quaternion"),
    Case("not_planar", lambda f: tilted(prior_msg(f, stamp(20)), roll=-0.4), "not_planar"),
    Case("stamp_zero", lambda f: prior_msg(f, 0), "zero_stamp"),
    Case("older_than_first_pose", lambda f: prior_msg(f, stamp(-3)), "before_first_pose"),
]  # fmt: skip

KINDS = {
    "odometry": (ODOMETRY_CASES, ma.read_odometry, ingest.add_odometry_msg),
    "loop_closure": (LOOP_CASES, ma.read_loop_closure, ingest.add_loop_closure_msg),
    "pose_prior": (PRIOR_CASES, ma.read_pose_prior, ingest.add_pose_prior_msg),
}
ALL_CASES = [
    pytest.param(kind, case, id=f"{kind}-{case.name}")
    for kind, (cases, _, _) in KINDS.items()
    for case in cases
]
ADAPTERS = {
    "odometry": ma.odometry_from_msg,
    "loop_closure": ma.loop_closure_from_msg,
    "pose_prior": lambda msg: ma.pose_prior_from_msg(msg, map_frame=None),
}


# ================================================================ adapter level
@pytest.mark.parametrize("flavour", FLAVOURS)
@pytest.mark.parametrize(("kind", "case"), ALL_CASES)
def test_adapter_level_refuses_or_passes_on_to_validation(kind, case, flavour):
    msg = case.build(flavour)
    read = KINDS[kind][1]
    decoded = read(msg)
    if case.adapter_code is not None:
        with pytest.raises(ma.AdapterError) as err:
            ADAPTERS[kind](msg)
        assert err.value.code == case.adapter_code
        assert isinstance(decoded, ma.Refused)
        assert decoded.reason == case.reason and decoded.detail
    else:
        # The adapter converts it; the configured checks in the back end decide.
        ADAPTERS[kind](msg)
        assert not isinstance(decoded, ma.Refused)


# =============================================================== back-end level
@pytest.mark.parametrize("flavour", FLAVOURS)
@pytest.mark.parametrize(("kind", "case"), ALL_CASES)
def test_backend_drops_counts_warns_once_and_keeps_graph(kind, case, flavour, caplog):
    b = fed_backend(gap=case.gap, **case.config)
    if case.prepare is not None:
        case.prepare(b, flavour)
    before = graph_arrays(b)
    latest = b.latest_pose()[0]
    queue = b.diagnostics()["loop_queue"]
    add = functools.partial(KINDS[kind][2], b)
    with caplog.at_level(logging.WARNING, logger="posegraph_ros.backend"):
        first = add(case.build(flavour))
        second = add(case.build(flavour))  # within log_throttle_sec: no second warning
    for status in (first, second):
        assert not status.accepted and status.reason == case.reason
    assert graph_arrays(b) == before
    assert b.latest_pose()[0] == latest
    d = b.diagnostics()
    assert d["loop_queue"] == queue
    assert d["rejected"][kind] == {case.reason: 2}
    warnings = [r.getMessage() for r in caplog.records if f"({case.reason})" in r.getMessage()]
    assert len(warnings) == 1, warnings
    assert kind in warnings[0]


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_backend_array_api_checks_frames_and_quaternion_when_given(flavour):
    b = fed_backend()
    before = graph_arrays(b)
    pose = NEXT_POSE
    tilt = tilted(odom_msg(flavour, NEXT, pose), roll=0.5).pose.pose.orientation
    q_tilt = (tilt.x, tilt.y, tilt.z, tilt.w)
    assert b.add_odometry(NEXT, pose, quaternion_xyzw=q_tilt).reason == "not_planar"
    assert b.add_odometry(NEXT, pose, frame_id="odom", child_frame_id="x").reason == (
        "wrong_child_frame"
    )
    assert b.add_pose_prior(stamp(20), np.zeros(3), frame_id="odom").reason == "wrong_frame"
    assert b.add_loop_closure(
        stamp(4), stamp(50), np.zeros(3), quaternion_xyzw=(0, 0, 0, 0)
    ).reason == ("zero_quaternion")
    assert graph_arrays(b) == before
    # Without the optional information the existing calls behave as before.
    assert b.add_odometry(NEXT, pose).accepted


@pytest.mark.parametrize("scale", [0.5, 2.0], ids=["below", "above"])
def test_decoder_and_back_end_draw_the_zero_quaternion_line_at_one_norm(scale):
    """msg_adapters' decoder and the back end's checks draw the zero-quaternion line at one norm."""
    from msg_adapters import conversions
    from posegraph_ros.backend import checks as validation
    from posegraph_ros.core import se2

    w = scale * se2.MIN_QUATERNION_NORM
    q = type("Quaternion", (), {"x": 0.0, "y": 0.0, "z": 0.0, "w": w})()
    decoder_says_zero = False
    try:
        conversions.quaternion_msg_to_yaw(q)
    except conversions.AdapterError as err:
        decoder_says_zero = err.code == "zero_quaternion"
    reason, _ = validation.quaternion_problem((0.0, 0.0, 0.0, w), BackendConfig())
    assert decoder_says_zero == (scale < 1.0)
    assert (reason == "zero_quaternion") == (scale < 1.0)


# ============================================================ accepted by policy
@pytest.mark.parametrize("flavour", FLAVOURS)
def test_empty_or_slash_frames_and_nearly_unit_quaternion_are_accepted(flavour):
    b = fed_backend()
    msg = odom_msg(flavour, NEXT, NEXT_POSE, frame="", child="")
    assert ingest.add_odometry_msg(b, msg).accepted
    msg = odom_msg(flavour, stamp(61), NEXT_POSE, frame="/odom", child="/base_link")
    assert ingest.add_odometry_msg(b, msg).accepted
    # |q| = 1.005 is within quaternion_norm_tolerance: normalized, same heading.
    msg = odom_msg(flavour, stamp(62), NEXT_POSE)
    q = msg.pose.pose.orientation
    set_quaternion(msg, 1.005 * q.x, 1.005 * q.y, 1.005 * q.z, 1.005 * q.w)
    assert ingest.add_odometry_msg(b, msg).accepted
    assert b.latest_pose()[0] == stamp(62)
    unit = Backend(Config.from_dict(BASE))
    assert ingest.add_odometry_msg(unit, odom_msg(flavour, stamp(62), NEXT_POSE)).accepted
    np.testing.assert_allclose(unit.latest_pose()[1], NEXT_POSE, atol=1e-12)
    assert not b.diagnostics()["rejected"]
    # A small tilt below max_tilt_rad is planar enough.
    assert ingest.add_odometry_msg(
        b, tilted(odom_msg(flavour, stamp(63), NEXT_POSE), roll=0.2)
    ).accepted


def _expected_floor(cov: np.ndarray, floor: float) -> np.ndarray:
    values, vectors = np.linalg.eigh(0.5 * (cov + cov.T))
    return vectors @ np.diag(np.maximum(values, floor)) @ vectors.T


@pytest.mark.parametrize("flavour", FLAVOURS)
@pytest.mark.parametrize(
    ("name", "cov", "adjustment"),
    [
        ("asymmetric", np.array([[0.01, 0.004, 0.0], [0.0, 0.02, 0.0], [0.0, 0.0, 0.003]]),
         "covariance_asymmetric"),
        ("indefinite", np.array([[0.01, 0.05, 0.0], [0.05, 0.02, 0.0], [0.0, 0.0, 0.003]]),
         "covariance_floored"),
        ("all_zero", np.zeros((3, 3)), "covariance_default"),
    ],
)  # fmt: skip
def test_loop_covariance_policy_default_or_floor_is_applied_and_counted(
    name, cov, adjustment, flavour
):
    floor = 1e-6
    b = fed_backend(min_covariance_eigenvalue=floor)
    z = np.array([0.3, -0.1, 0.2])
    msg = loop_msg(flavour, stamp(4), stamp(50), z=z, cov=None)
    msg.pose.covariance = ma.planar_to_covariance36(cov)
    assert ingest.add_loop_closure_msg(b, msg).accepted
    g = b.graph_snapshot()
    info = g.factor_info[g.factor_kind == FactorKind.LOOP][0]
    cfg = b.config
    if name == "all_zero":
        used = np.diag([cfg.loop_sigma_x_m**2, cfg.loop_sigma_y_m**2, cfg.loop_sigma_yaw_rad**2])
    elif name == "asymmetric":
        used = 0.5 * (cov + cov.T)
    else:
        used = _expected_floor(cov, floor)
        assert np.linalg.eigvalsh(used).min() == pytest.approx(floor)
    t = cv.rotation_block(z[2])
    expected_info = np.linalg.inv(t.T @ used @ t)
    # Round-off of the 3x3 inverse: relative to the matrix's scale, not entry by entry.
    np.testing.assert_allclose(info, expected_info, rtol=1e-9, atol=1e-12 * expected_info.max())
    assert b.diagnostics()["adjusted"]["loop_closure"] == {adjustment: 1}


@pytest.mark.parametrize("flavour", FLAVOURS)
def test_message_mode_zero_covariance_falls_back_to_motion_scaled(flavour):
    b = fed_backend(covariance_mode="message")
    assert ingest.add_odometry_msg(b, odom_msg(flavour, NEXT, NEXT_POSE)).accepted
    assert b.diagnostics()["adjusted"]["odometry"] == {"covariance_default": 1}


# ==================================================================== node level
@pytest.fixture(scope="module")
def ros_node():
    """One node (and driver) for every node-level case: start-up costs seconds."""
    from rclpy.parameter import Parameter
    from rclpy_helpers import RosEnv

    from posegraph_ros.ros.node import PoseGraphNode

    params = {**BASE, "covariance_mode": "message", "optimize_period_sec": 1000.0}
    with RosEnv() as env:
        node = PoseGraphNode(
            context=env.context,
            namespace=env.namespace,
            parameter_overrides=[Parameter(k, value=v) for k, v in params.items()],
        )
        env.add(node)
        driver = env.node("driver")
        pubs = {
            "odometry": driver.create_publisher(Odometry, "odom", 100),
            # The Odometry-convention cases: on the node's topic for that convention.
            "loop_closure": driver.create_publisher(Odometry, "loop_closures_odom", 100),
            "pose_prior": driver.create_publisher(PoseWithCovarianceStamped, "pose_priors", 100),
        }
        assert env.spin_until(lambda: all(p.get_subscription_count() for p in pubs.values()))
        for k in range(N_ODOM):
            pubs["odometry"].publish(odom_msg("rclpy", stamp(k), ODOM_POSES[k]))
        assert env.spin_until(lambda: node.backend.latest_pose() is not None
                              and node.backend.latest_pose()[0] == stamp(N_ODOM - 1))  # fmt: skip
        yield env, node, pubs


def _handled(d: dict, kind: str) -> int:
    """Inputs of a kind the node has decided on (rejected, accepted or queued)."""
    queued = d["loop_queue"] if kind != "odometry" else 0
    return sum(d["rejected"].get(kind, {}).values()) + d["accepted"].get(kind, 0) + queued


NODE_CASES = [
    pytest.param(kind, case, id=f"{kind}-{case.name}")
    for kind, (cases, _, _) in KINDS.items()
    for case in cases
    # Cases that need their own odometry history run at back-end level only.
    if not case.gap and not case.config.get("odom_buffer_size") and case.prepare is None
]


@pytest.mark.parametrize(("kind", "case"), NODE_CASES)
def test_node_drops_counts_and_keeps_graph(ros_node, kind, case):
    env, node, pubs = ros_node
    before = graph_arrays(node.backend)
    d0 = node.diagnostics()
    handled0 = _handled(d0, kind)
    pubs[kind].publish(case.build("rclpy"))
    assert env.spin_until(lambda: _handled(node.diagnostics(), kind) > handled0)
    d = node.diagnostics()
    got = d["rejected"].get(kind, {}).get(case.reason, 0) - d0["rejected"].get(kind, {}).get(
        case.reason, 0
    )
    assert got == 1, d["rejected"]
    assert graph_arrays(node.backend) == before
    assert "odometry" in d["received"]  # diagnostics carry the per-kind counters


def test_node_publishes_per_reason_counters_on_diagnostics(ros_node):
    """Runs last in this module: it moves the node's odometry far ahead."""
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy_helpers import Inbox
    from std_srvs.srv import Trigger

    env, node, pubs = ros_node
    driver = env.nodes[-1]
    inbox = Inbox(driver, DiagnosticArray, "/diagnostics")
    client = driver.create_client(Trigger, "posegraph_node/optimize")
    # The solve below publishes the one /diagnostics message (no timer solve comes): the
    # node's publisher must already know the new subscription, or it goes to nobody.
    assert env.spin_until(lambda: node._outputs.diagnostics.get_subscription_count() > 0)
    pubs["odometry"].publish(odom_msg("rclpy", 0, NEXT_POSE))  # zero stamp: dropped
    later = stamp(1000)
    pubs["odometry"].publish(odom_msg("rclpy", later, NEXT_POSE))
    assert env.spin_until(lambda: node.backend.latest_pose()[0] == later)
    assert env.call(client, Trigger.Request()).success

    def counters() -> dict[str, str]:
        found: dict[str, str] = {}
        for msg in list(inbox.messages):
            for status in msg.status:
                found.update({kv.key: kv.value for kv in status.values})
        return found

    assert env.spin_until(lambda: "rejected.odometry.zero_stamp" in counters())
    values = counters()
    assert int(values["rejected.odometry.zero_stamp"]) >= 1
    # The gap before the last message is reported there too.
    assert int(values["time_events.odom_gap"]) >= 1


# ========================================================================= fuzz
_floats = st.one_of(
    st.floats(-10.0, 10.0),
    st.sampled_from([math.nan, math.inf, -math.inf, 1e300, -1e12, 0.0, 5e-324]),
)
_stamps = st.one_of(
    st.integers(0, 400).map(lambda k: stamp(k / 4)),
    st.sampled_from([0, -1, 1, 2**63 - 1]),
)
_covs = st.one_of(
    st.none(),
    st.lists(_floats, min_size=9, max_size=9).map(lambda v: np.array(v).reshape(3, 3)),
    st.just(np.eye(2)),
)
_calls = st.one_of(
    st.tuples(
        st.just("odom"),
        _stamps,
        st.lists(_floats, min_size=3, max_size=3),
        _covs,
        st.one_of(st.none(), st.lists(_floats, min_size=4, max_size=4)),
        st.sampled_from([None, "", "odom", "/odom", "map"]),
    ),
    st.tuples(st.just("loop"), _stamps, _stamps, st.lists(_floats, min_size=3, max_size=3), _covs),
    st.tuples(st.just("prior"), _stamps, st.lists(_floats, min_size=3, max_size=3), _covs),
    st.tuples(st.just("tick"), _stamps),
    st.tuples(st.just("clock"), _stamps),
    st.tuples(st.just("optimize")),
)


@settings(max_examples=40, deadline=None)
@given(
    mode=st.sampled_from(["fixed", "motion_scaled", "message"]),
    calls=st.lists(_calls, min_size=1, max_size=30),
)
def test_random_input_never_raises_and_estimate_stays_finite(mode, calls):
    b = Backend(Config.from_dict({**BASE, "covariance_mode": mode, "max_odom_gap_sec": 5.0}))
    # A valid start, so that later inputs meet a non-empty graph.
    for k in range(8):
        b.add_odometry(stamp(k), ODOM_POSES[k])
    for call in calls:
        op = call[0]
        if op == "odom":
            _, t, pose, cov, quat, frame = call
            b.add_odometry(t, pose, cov, frame_id=frame, quaternion_xyzw=quat)
        elif op == "loop":
            b.add_loop_closure(call[1], call[2], call[3], call[4])
        elif op == "prior":
            b.add_pose_prior(call[1], call[2], call[3])
        elif op == "tick":
            tick(b, call[1])
        elif op == "clock":
            b.handle_clock(call[1])
        else:
            b.optimize()
    b.optimize()
    g = b.graph_snapshot()
    assert np.all(np.isfinite(g.poses_xyt))
    assert np.all(np.isfinite(g.factor_z_xyt)) and np.all(np.isfinite(g.factor_info))
    assert np.all(np.isfinite(b.path()[1]))
    assert np.all(np.isfinite(b.map_to_odom()))
    latest = b.latest_pose()
    assert latest is None or np.all(np.isfinite(latest[2]))

"""Frames that explain themselves: the ERROR naming the parameter, replay's exit code and summary.

Each failure of issue 13 is reproduced on a small bag written here (a
TurtleBot-like ``odom`` -> ``base_footprint`` odometry with the defaults,
odometry in frame ``wheel_odometry``, a prior in frame ``gps``), then run again
with the parameter set as the error advises. Expected texts are the
parameter names and the frames the bags were written with.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest
from nav_msgs.msg import Odometry
from rclpy.parameter import Parameter
from rclpy_helpers import RosEnv

import msg_adapters as ma
from posegraph_ros.backend import Backend
from posegraph_ros.backend.config import BackendConfig, Config, ConfigError
from posegraph_ros.driver import ingest
from posegraph_ros.offline import bags, replay
from posegraph_ros.ros.node import PoseGraphNode

README = (Path(__file__).resolve().parent.parent / "doc" / "robots.md").read_text()
T0 = 1_700_000_000_000_000_000
N = 40
STAMPS = T0 + 100_000_000 * np.arange(N)  # 10 Hz
# 0.1 m per message along x, then a gentle turn: keyframes every few messages.
POSES = np.column_stack([0.1 * np.arange(N), np.zeros(N), 0.01 * np.arange(N)])


def errors(caplog: pytest.LogCaptureFixture) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.levelno == logging.ERROR]


def quoted_in_readme(line: str) -> bool:
    """doc/robots.md ("Bringing up a new robot") copies the messages the code prints."""
    return f"    {line}\n" in README


def feed_odometry(backend: Backend, frame: str, child: str, n: int = N, start: int = 0) -> list:
    return [
        backend.add_odometry(int(STAMPS[k]), POSES[k], frame_id=frame, child_frame_id=child)
        for k in range(start, start + n)
    ]


# ================================================================ back end
def test_turtlebot_child_frame_error_names_base_frame_once(caplog):
    b = Backend(BackendConfig())
    with caplog.at_level(logging.INFO):
        statuses = feed_odometry(b, "odom", "base_footprint")
    assert {s.reason for s in statuses} == {"wrong_child_frame"}
    errs = errors(caplog)
    assert len(errs) == 1, errs
    assert "child_frame_id is 'base_footprint', not base_frame 'base_link'" in errs[0]
    assert "set base_frame:=base_footprint" in errs[0]
    assert "odom_frame" not in errs[0]  # header.frame_id 'odom' matched
    assert b.frame_advice == [("odometry", errs[0])]
    # As advised, the same messages are taken.
    fixed = Backend(BackendConfig(base_frame="base_footprint"))
    with caplog.at_level(logging.INFO):
        caplog.clear()
        assert all(s.accepted for s in feed_odometry(fixed, "odom", "base_footprint"))
    assert errors(caplog) == [] and fixed.frame_advice == []


def test_wheel_odometry_frame_error_names_odom_frame(caplog):
    b = Backend(BackendConfig())
    with caplog.at_level(logging.INFO):
        statuses = feed_odometry(b, "wheel_odometry", "base_link")
    assert {s.reason for s in statuses} == {"wrong_frame"}
    (err,) = errors(caplog)
    assert "header.frame_id is 'wheel_odometry', not odom_frame 'odom'" in err
    assert "set odom_frame:=wheel_odometry" in err and "base_frame" not in err
    fixed = Backend(BackendConfig(odom_frame="wheel_odometry"))
    assert all(s.accepted for s in feed_odometry(fixed, "wheel_odometry", "base_link"))


def test_both_odometry_frames_wrong_are_named_in_one_error(caplog):
    b = Backend(BackendConfig())
    with caplog.at_level(logging.INFO):
        feed_odometry(b, "/wheel_odometry", "base_footprint", n=5)
    (err,) = errors(caplog)
    # The rejection reason is the first check's, the advice names both (leading '/' dropped).
    assert b.diagnostics()["rejected"]["odometry"] == {"wrong_frame": 5}
    assert "set odom_frame:=wheel_odometry and base_frame:=base_footprint" in err
    fixed = Backend(BackendConfig(odom_frame="wheel_odometry", base_frame="base_footprint"))
    assert all(s.accepted for s in feed_odometry(fixed, "/wheel_odometry", "base_footprint"))


def test_no_error_once_the_input_was_accepted(caplog):
    b = Backend(BackendConfig())
    with caplog.at_level(logging.INFO):
        assert all(s.accepted for s in feed_odometry(b, "odom", "base_link", n=5))
        # A stray message in another frame is a warning (dropped), not the advice.
        assert feed_odometry(b, "odom", "laser", n=1, start=5)[0].reason == "wrong_child_frame"
    assert errors(caplog) == []
    assert any("wrong_child_frame" in r.getMessage() for r in caplog.records)


def test_error_after_other_rejections_too(caplog):
    """'Every message so far rejected', whatever the first reasons were."""
    b = Backend(BackendConfig())
    with caplog.at_level(logging.INFO):
        assert not b.add_odometry(int(STAMPS[0]), [np.nan, 0, 0]).accepted
        feed_odometry(b, "odom", "base_footprint", n=3, start=1)
    (err,) = errors(caplog)
    assert "(2 received)" in err and "base_frame:=base_footprint" in err


def test_prior_in_gps_frame_error_names_map_frame(caplog):
    b = Backend(BackendConfig())
    feed_odometry(b, "odom", "base_link")
    with caplog.at_level(logging.INFO):
        for k in (5, 15, 25):
            status = b.add_pose_prior(int(STAMPS[k]), POSES[k], frame_id="gps")
            assert status.reason == "wrong_frame"
    (err,) = errors(caplog)
    assert "header.frame_id is 'gps', not map_frame 'map'" in err
    assert "set map_frame:=gps" in err
    assert b.frame_advice == [("pose_prior", err)]
    fixed = Backend(BackendConfig(map_frame="gps"))
    feed_odometry(fixed, "odom", "base_link")
    assert fixed.add_pose_prior(int(STAMPS[5]), POSES[5], frame_id="gps").accepted


def test_prior_without_frame_is_told_to_state_map_frame(caplog):
    b = Backend(BackendConfig())
    feed_odometry(b, "odom", "base_link")
    with caplog.at_level(logging.INFO):
        assert b.add_pose_prior(int(STAMPS[5]), POSES[5], frame_id="").reason == "wrong_frame"
    (err,) = errors(caplog)
    assert "header.frame_id is empty, not map_frame 'map'" in err
    assert "header.frame_id 'map'" in err and "map_frame:=" not in err


def test_closure_with_frame_names_instead_of_stamps_gets_the_wire_convention(caplog):
    b = Backend(BackendConfig())
    feed_odometry(b, "odom", "base_link")
    msg = bags.loop_closure_msg(int(STAMPS[2]), int(STAMPS[30]), POSES[30] - POSES[2])
    msg.header.frame_id, msg.child_frame_id = "odom", "base_link"
    with caplog.at_level(logging.INFO):
        assert ingest.add_loop_closure_msg(b, msg).reason == "malformed_id"
        assert ingest.add_loop_closure_msg(b, msg).reason == "malformed_id"
    (err,) = errors(caplog)
    assert "frame_id 'odom' is not a decimal nanosecond stamp" in err
    assert "header.frame_id = stamp i, child_frame_id = stamp j" in err


def test_empty_base_frame_takes_the_first_messages_child_frame(caplog):
    b = Backend(BackendConfig(base_frame=""))
    with caplog.at_level(logging.INFO):
        # An unstated child frame is accepted and adopts nothing; the first stated one is kept.
        assert b.add_odometry(int(STAMPS[0]), POSES[0], frame_id="odom", child_frame_id="").accepted
        assert all(s.accepted for s in feed_odometry(b, "odom", "base_footprint", n=5, start=1))
        other = feed_odometry(b, "odom", "laser", n=1, start=6)[0]
    assert other.reason == "wrong_child_frame"
    assert any("child_frame_id 'base_footprint'" in r.getMessage() for r in caplog.records)
    assert errors(caplog) == []
    b.reset()  # the robot is the same: the adopted frame stays
    assert feed_odometry(b, "odom", "laser", n=1, start=7)[0].reason == "wrong_child_frame"
    assert feed_odometry(b, "odom", "base_footprint", n=1, start=8)[0].accepted


def test_default_frames_are_rep105():
    cfg = BackendConfig()
    assert (cfg.map_frame, cfg.odom_frame, cfg.base_frame) == ("map", "odom", "base_link")


@pytest.mark.parametrize(
    ("values", "fragment"),
    [
        ({"odom_frame": "map"}, "'map_frame' 'map' and 'odom_frame' 'map' name one frame"),
        ({"base_frame": "/odom"}, "'odom_frame' 'odom' and 'base_frame' '/odom' name one"),
        ({"map_frame": "base_link"}, "'map_frame' 'base_link' and 'base_frame' 'base_link'"),
        ({"odom_frame": ""}, "'odom_frame' must name a frame"),
        ({"map_frame": " "}, "'map_frame' must name a frame"),
    ],
)
def test_frames_that_break_the_rep105_chain_are_refused(values, fragment):
    with pytest.raises(ConfigError, match=r"REP-105|must name a frame") as err:
        Config.from_dict(values)
    assert fragment in str(err.value)
    if values == {"odom_frame": "map"}:
        assert quoted_in_readme(str(err.value))
    # The advised settings themselves pass the check.
    Config.from_dict({"base_frame": "", "odom_frame": "wheel_odometry"})


# ================================================================== replay
def write_bag(
    path: Path, frame: str = "odom", child: str = "base_link", prior_frame: str | None = None
) -> Path:
    with bags.BagWriter(path) as writer:
        bags.write_odometry(writer, "/odom", STAMPS, POSES, frame_id=frame, child_frame_id=child)
        if prior_frame is not None:
            k = np.array([10, 20, 30])
            bags.write_pose_stamped_covariances(
                writer, "/pose_priors", STAMPS[k] + 1, POSES[k], frame_id=prior_frame
            )
    return path


def run(bag: Path, out: Path, *extra: str) -> tuple[int, dict]:
    code = replay.main(
        [str(bag), "--out", str(out), "--progress", "off", "--no-plot", "--no-output-bag", *extra]
    )
    return code, json.loads((out / "report.json").read_text())


def summary_lines(printed: str) -> dict[str, str]:
    labels = ("odometry:", "loop closures:", "pose priors:")
    return {line.split(":")[0]: line for line in printed.splitlines() if line.startswith(labels)}


def test_replay_turtlebot_frames_exit_3_then_advised_setting_succeeds(tmp_path, capsys, caplog):
    bag = write_bag(tmp_path / "tb", child="base_footprint")
    with caplog.at_level(logging.WARNING):
        code, report = run(bag, tmp_path / "out")
    captured = capsys.readouterr()
    assert code == replay.EXIT_NOTHING_ACCEPTED == 3
    lines = summary_lines(captured.out)
    assert lines["odometry"] == (
        f"odometry: {N} seen, 0 accepted, {N} rejected (wrong_child_frame {N})"
    )
    assert lines["loop closures"] == "loop closures: 0 seen, 0 accepted, 0 rejected (none)"
    assert lines["pose priors"] == "pose priors: 0 seen, 0 accepted, 0 rejected (none)"
    assert "set base_frame:=base_footprint" in captured.out  # the summary repeats the advice
    assert "no message accepted on /odom (odometry)" in captured.err
    (err,) = errors(caplog)
    assert "base_frame:=base_footprint" in err and err in report["warnings"]
    assert quoted_in_readme(f"ERROR posegraph_ros.offline.replay: {err}")
    assert all(quoted_in_readme(line) for line in lines.values())
    code, report = run(bag, tmp_path / "fixed", "-p", "base_frame:=base_footprint")
    assert code == replay.EXIT_OK
    assert report["inputs"]["odometry"]["accepted"] == N and report["graph"]["poses"] > 1
    # base_frame '' takes it from the first message: the same result.
    code, again = run(bag, tmp_path / "empty", "-p", "base_frame:=''")
    assert code == replay.EXIT_OK and again["graph"]["poses"] == report["graph"]["poses"]


def test_replay_wheel_odometry_frame_exit_3_then_advised_setting_succeeds(tmp_path, capsys, caplog):
    bag = write_bag(tmp_path / "car", frame="wheel_odometry")
    with caplog.at_level(logging.WARNING):
        code, report = run(bag, tmp_path / "out")
    printed = capsys.readouterr().out
    assert code == 3
    (err,) = errors(caplog)
    assert quoted_in_readme(f"ERROR posegraph_ros.offline.replay: {err}")
    assert summary_lines(printed)["odometry"].endswith(f"(wrong_frame {N})")
    assert any("set odom_frame:=wheel_odometry" in w for w in report["warnings"])
    code, report = run(bag, tmp_path / "fixed", "-p", "odom_frame:=wheel_odometry")
    assert code == 0 and report["inputs"]["odometry"]["rejected_total"] == 0


def test_replay_prior_in_gps_frame_exit_3_then_advised_setting_succeeds(tmp_path, capsys, caplog):
    bag = write_bag(tmp_path / "gps", prior_frame="gps")
    with caplog.at_level(logging.WARNING):
        code, report = run(bag, tmp_path / "out")
    captured = capsys.readouterr()
    assert code == 3
    (err,) = errors(caplog)
    assert quoted_in_readme(f"ERROR posegraph_ros.offline.replay: {err}")
    lines = summary_lines(captured.out)
    assert quoted_in_readme(lines["pose priors"])
    assert lines["pose priors"] == "pose priors: 3 seen, 0 accepted, 3 rejected (wrong_frame 3)"
    assert lines["odometry"] == f"odometry: {N} seen, {N} accepted, 0 rejected (none)"
    assert "no message accepted on /pose_priors (pose_prior)" in captured.err
    assert any("set map_frame:=gps" in w for w in report["warnings"])
    code, report = run(bag, tmp_path / "fixed", "-p", "map_frame:=gps")
    assert code == 0
    assert report["inputs"]["pose_prior"]["accepted"] == 3
    assert report["graph"]["prior_factors"] >= 3


def test_readme_quotes_the_warnings_of_position_only_priors_far_from_the_origin(tmp_path, caplog):
    bag = tmp_path / "far"
    k = np.array([10, 20, 30])
    with bags.BagWriter(bag) as writer:
        bags.write_odometry(writer, "/odom", STAMPS, POSES)
        cov = np.tile(np.diag([0.25, 0.25, 0.0]), (3, 1, 1))  # yaw variance 0: unknown
        bags.write_pose_stamped_covariances(
            writer, "/pose_priors", STAMPS[k] + 1, POSES[k] + [100.0, 50.0, 0.0], cov
        )
    with caplog.at_level(logging.WARNING):
        code, report = run(bag, tmp_path / "out")
    assert code == 0 and report["inputs"]["pose_prior"]["accepted"] == 3
    logged = [f"WARNING posegraph_ros.offline.replay: {r.getMessage()}" for r in caplog.records]
    assert sum(quoted_in_readme(line) for line in logged) == 2, logged


def test_replay_closures_with_frame_names_exit_3_with_the_wire_convention(tmp_path, capsys, caplog):
    bag = tmp_path / "closures"
    with bags.BagWriter(bag) as writer:
        bags.write_odometry(writer, "/odom", STAMPS, POSES)
        writer.add_topic("/loop_closures", bags.ODOMETRY)
        for k in (30, 35):
            msg = bags.loop_closure_msg(int(STAMPS[2]), int(STAMPS[k]), POSES[k] - POSES[2])
            msg.header.frame_id, msg.child_frame_id = "odom", "base_link"
            writer.write("/loop_closures", int(STAMPS[k]) + 1, msg)
    with caplog.at_level(logging.WARNING):
        code, report = run(bag, tmp_path / "out")
    lines = summary_lines(capsys.readouterr().out)
    assert code == 3
    assert (
        lines["loop closures"] == "loop closures: 2 seen, 0 accepted, 2 rejected (malformed_id 2)"
    )
    (err,) = errors(caplog)
    assert quoted_in_readme(f"ERROR posegraph_ros.offline.replay: {err}")
    assert quoted_in_readme(lines["loop closures"])
    assert report["inputs"]["loop_closure"]["rejected"] == {"malformed_id": 2}


def test_replay_counts_a_closure_still_waiting_at_the_end(tmp_path, capsys):
    """A closure ahead of the last odometry (inside the queue timeout): not taken, not dropped."""
    bag = tmp_path / "ahead"
    with bags.BagWriter(bag) as writer:
        bags.write_odometry(writer, "/odom", STAMPS, POSES)
        msg = bags.loop_closure_msg(int(STAMPS[2]), int(STAMPS[-1]) + 2 * 10**9, (1.0, 0, 0))
        writer.write("/loop_closures", int(STAMPS[-1]) + 1, msg)
    code, report = run(bag, tmp_path / "out")
    lines = summary_lines(capsys.readouterr().out)
    assert code == 3  # the closure topic had a message and none was accepted
    assert lines["loop closures"] == (
        "loop closures: 1 seen, 0 accepted, 0 rejected (none), 1 still queued"
    )
    assert any("(still queued 1)" in w for w in report["warnings"])


# ==================================================================== node
def test_node_logs_the_advice_once_and_takes_base_frame_from_the_first_message(capfd):
    def odometry(k: int, child: str) -> Odometry:
        msg = ma.loop_closure_to_msg(Odometry, 0, int(STAMPS[k]), POSES[k])
        msg.header.frame_id, msg.child_frame_id = "odom", child
        return msg

    with RosEnv() as env:
        nodes = {
            name: env.add(
                PoseGraphNode(
                    context=env.context,
                    namespace=f"{env.namespace}/{name}",
                    parameter_overrides=[Parameter("base_frame", value=value)],
                )
            )
            for name, value in (("defaults", "base_link"), ("empty", ""))
        }
        driver = env.node("driver")
        pubs = {
            name: driver.create_publisher(Odometry, f"{env.namespace}/{name}/odom", 100)
            for name in nodes
        }
        assert env.spin_until(lambda: all(p.get_subscription_count() for p in pubs.values()))
        for k in range(10):
            for pub in pubs.values():
                pub.publish(odometry(k, "base_footprint"))
        defaults, empty = nodes["defaults"].backend, nodes["empty"].backend
        assert env.spin_until(
            lambda: (
                defaults.diagnostics()["rejected"].get("odometry", {}).get("wrong_child_frame")
                == 10
                and empty.diagnostics()["accepted"].get("odometry") == 10
            )
        )
    ((kind, text),) = defaults.frame_advice
    assert kind == "odometry" and "set base_frame:=base_footprint" in text
    # rcutils writes the node's log to stderr: the ERROR once, naming the parameter.
    logged = [line for line in capfd.readouterr().err.splitlines() if "[ERROR]" in line]
    assert len(logged) == 1 and text in logged[0], logged
    assert empty.frame_advice == [] and empty.num_poses > 1

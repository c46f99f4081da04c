"""posegraph-node as a process: params file, DDS round trip, clean exit on signals."""

from __future__ import annotations

import signal
import subprocess

import numpy as np
import pytest
from nav_msgs.msg import Path as PathMsg
from rclpy_helpers import LATCHED, REPO_ROOT, Inbox, RosEnv, next_domain_id, start_node_process
from rclpy_helpers import odometry as odometry_msg

import msg_adapters as ma

PARAMS = REPO_ROOT / "config" / "posegraph.yaml"
# A process start-up (interpreter, rclpy, DDS discovery) takes ~2 s here unloaded and
# several times that on a loaded 2-core machine; the bound only ends a hopeless wait.
PROCESS_WAIT_SEC = 90.0


def start_node(domain_id: int, *ros_args: str) -> subprocess.Popen:
    return start_node_process(domain_id, list(ros_args))


def stop(proc: subprocess.Popen, sig: int) -> tuple[int, str]:
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        out, _ = proc.communicate(timeout=PROCESS_WAIT_SEC)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
        pytest.fail(f"posegraph-node ignored signal {sig}:\n{out}")
    return proc.returncode, out


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["sigint", "sigterm"])
def test_process_publishes_path_over_dds_and_exits_cleanly(sig) -> None:
    domain = next_domain_id()
    proc = start_node(domain, "--params-file", str(PARAMS))
    try:
        with RosEnv(domain_id=domain) as env:
            driver = env.node("driver")
            odom = driver.create_publisher(type(odometry_msg(1, [0, 0, 0])), "/odom", 100)
            path = Inbox(driver, PathMsg, "/posegraph_node/path", LATCHED)
            assert env.spin_until(lambda: odom.get_subscription_count() > 0, PROCESS_WAIT_SEC), (
                "posegraph-node not discovered"
            )
            n = 30
            stamps = 1_000_000_000 + 50_000_000 * np.arange(1, n + 1)
            for k, stamp in enumerate(stamps):
                odom.publish(odometry_msg(int(stamp), [0.1 * k, 0.0, 0.0]))

            def has_latest() -> bool:
                last = path.last
                return bool(last and last.poses) and (
                    ma.stamp_to_ns(last.poses[-1].header.stamp) == stamps[-1]
                )

            assert env.spin_until(has_latest, PROCESS_WAIT_SEC), "no Path with the latest odometry"
            msg = path.last
            assert msg.header.frame_id == "map"
            # Defaults: a keyframe every 0.2 m of the 0.1 m steps, plus the latest pose.
            assert 2 < len(msg.poses) < n
            last = ma.pose_msg_to_xyt(msg.poses[-1].pose)
            np.testing.assert_allclose(last, [0.1 * (n - 1), 0.0, 0.0], atol=1e-9)
    finally:
        code, out = stop(proc, sig)
    assert code == 0, out


def test_invalid_parameter_exits_with_message() -> None:
    proc = start_node(next_domain_id(), "-p", "covariance_mode:=bogus")
    try:
        out, _ = proc.communicate(timeout=PROCESS_WAIT_SEC)
    except subprocess.TimeoutExpired:
        proc.kill()
        pytest.fail("posegraph-node kept running with an invalid parameter")
    assert proc.returncode == 1, out
    assert "covariance_mode" in out

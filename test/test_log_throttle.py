"""Throttled back-end warnings: one per reason per ``log_throttle_sec``, then re-armed.

doc/bad-input.md: "A dropped one gets a warning naming the reason, at most
one per reason per ``log_throttle_sec``". The throttle reads the steady clock;
the test replaces it with one it advances, so nothing depends on how long the
test takes.
"""

from __future__ import annotations

import logging
import math
import types

import numpy as np
import pytest

from posegraph_ros.backend import Backend
from posegraph_ros.backend import inputs as backend_inputs
from posegraph_ros.backend.config import Config

T0 = 1_700_000_000_000_000_000
LOGGER = "posegraph_ros.test_log_throttle"


class Clock:
    def __init__(self) -> None:
        self.now = 1000.0
        self.module = types.SimpleNamespace(monotonic=lambda: self.now)


@pytest.fixture
def clock(monkeypatch) -> Clock:
    c = Clock()
    monkeypatch.setattr(backend_inputs, "time", c.module)
    return c


def warnings_of(caplog, reason: str) -> list[str]:
    return [r.getMessage() for r in caplog.records if f"({reason})" in r.getMessage()]


def test_warning_throttle_per_reason_and_re_armed_after_log_throttle_sec(clock, caplog):
    backend = Backend(Config.from_dict({"log_throttle_sec": 5.0}), logging.getLogger(LOGGER))
    assert backend.add_odometry(T0, [0.0, 0.0, 0.0]).accepted
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        assert backend.add_odometry(T0 + 1, [math.nan, 0.0, 0.0]).reason == "nonfinite_pose"
        assert len(warnings_of(caplog, "nonfinite_pose")) == 1
        # Within the period: counted, not logged; another reason has its own throttle.
        clock.now += 4.999
        backend.add_odometry(T0 + 2, [math.nan, 0.0, 0.0])
        backend.add_odometry(T0 + 3, [math.inf, 0.0, 0.0])
        assert len(warnings_of(caplog, "nonfinite_pose")) == 1
        assert backend.add_odometry(T0, [0.0, 0.0, 0.0]).reason == "duplicate_stamp"
        assert len(warnings_of(caplog, "duplicate_stamp")) == 1
        # log_throttle_sec after the first warning: logged again, naming what was suppressed.
        clock.now += 0.001
        backend.add_odometry(T0 + 4, [math.nan, 0.0, 0.0])
        logged = warnings_of(caplog, "nonfinite_pose")
        assert len(logged) == 2
        assert "(2 similar suppressed)" in logged[1]
        assert "suppressed" not in logged[0]
        # The period restarts at that warning.
        clock.now += 4.0
        backend.add_odometry(T0 + 5, [math.nan, 0.0, 0.0])
        assert len(warnings_of(caplog, "nonfinite_pose")) == 2
        clock.now += 1.0
        backend.add_odometry(T0 + 6, [math.nan, 0.0, 0.0])
        assert len(warnings_of(caplog, "nonfinite_pose")) == 3
        assert "(1 similar suppressed)" in warnings_of(caplog, "nonfinite_pose")[2]
    assert backend.diagnostics()["rejected"]["odometry"] == {
        "nonfinite_pose": 6,
        "duplicate_stamp": 1,
    }


def test_log_throttle_zero_logs_every_rejection(clock, caplog):
    backend = Backend(Config.from_dict({"log_throttle_sec": 0.0}), logging.getLogger(LOGGER))
    backend.add_odometry(T0, np.zeros(3))
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        for k in range(1, 4):
            backend.add_odometry(T0 + k, [math.nan, 0.0, 0.0])
    assert len(warnings_of(caplog, "nonfinite_pose")) == 3


def test_a_changed_log_throttle_sec_applies_at_once(clock, caplog):
    backend = Backend(Config.from_dict({"log_throttle_sec": 100.0}), logging.getLogger(LOGGER))
    backend.add_odometry(T0, np.zeros(3))
    with caplog.at_level(logging.WARNING, logger=LOGGER):
        backend.add_odometry(T0 + 1, [math.nan, 0.0, 0.0])
        clock.now += 2.0
        backend.add_odometry(T0 + 2, [math.nan, 0.0, 0.0])
        assert len(warnings_of(caplog, "nonfinite_pose")) == 1
        backend.update_config(Config.from_dict({"log_throttle_sec": 1.0}))
        backend.add_odometry(T0 + 3, [math.nan, 0.0, 0.0])
    assert len(warnings_of(caplog, "nonfinite_pose")) == 2

"""Shared pytest fixtures and paths; the other-processor pass's self-check."""

import os
from pathlib import Path

import pytest

DATA_DIR = Path(__file__).parent / "data"
GRAPHS_DIR = DATA_DIR / "graphs"
REPO_ROOT = Path(__file__).resolve().parent.parent


def pytest_report_header(config: pytest.Config) -> str:
    """Which SIMD kernels and OpenBLAS kernel this run computes with (rounding depends on it)."""
    from other_cpu import runtime_summary

    return runtime_summary()


def pytest_sessionstart(session: pytest.Session) -> None:
    """Under ``test/other_cpu.py``: stop at once unless both overrides took effect."""
    from other_cpu import EXPECT_ENV, override_problems, runtime_summary

    if os.environ.get(EXPECT_ENV):
        problems = override_problems()
        if problems:
            pytest.exit("other-CPU pass: override did not take effect: " + "; ".join(problems), 4)
        reporter = session.config.pluginmanager.get_plugin("terminalreporter")
        if reporter is not None:
            reporter.write_line(f"other-CPU pass in effect: {runtime_summary()}")


@pytest.fixture
def data_dir() -> Path:
    return DATA_DIR


@pytest.fixture
def graphs_dir() -> Path:
    return GRAPHS_DIR

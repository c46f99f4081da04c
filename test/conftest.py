"""Shared pytest fixtures and paths."""

from pathlib import Path

import pytest

DATA_DIR = Path(__file__).parent / "data"
GRAPHS_DIR = DATA_DIR / "graphs"
REPO_ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture
def data_dir() -> Path:
    return DATA_DIR


@pytest.fixture
def graphs_dir() -> Path:
    return GRAPHS_DIR

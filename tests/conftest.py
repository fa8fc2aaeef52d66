"""Shared pytest fixtures and settings."""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

# Real-part fixtures (MongoDB wire server, KONSENS) shared by test modules.
pytest_plugins = ["realparts_mongo", "realparts_konsens"]

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "tests" / "data"

# CI machines are small and shared: no deadline flakiness, same examples every run.
settings.register_profile(
    "rfkon", deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow]
)
settings.load_profile("rfkon")


@pytest.fixture(scope="session")
def data_dir() -> Path:
    """``tests/data``: recorded logs and captured outputs."""
    return DATA

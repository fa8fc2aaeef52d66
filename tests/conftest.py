"""Shared pytest fixtures and settings."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Callable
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


def _run_haskond(
    *argv: str, env: dict[str, str] | None = None, cwd: Path | None = None, timeout_s: float = 120
) -> subprocess.CompletedProcess[str]:
    """``python -m haskond ARGV`` in a subprocess (this tree's package), ``env`` added to
    the environment; asserts that no traceback reached stderr (every error path of the
    command line is one line)."""
    proc = subprocess.run(
        [sys.executable, "-m", "haskond", *argv],
        capture_output=True,
        text=True,
        env={**os.environ, **(env or {})},
        cwd=cwd,
        timeout=timeout_s,
        check=False,
    )
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    return proc


@pytest.fixture(scope="session")
def run_haskond() -> Callable[..., subprocess.CompletedProcess[str]]:
    """``run_haskond(*argv, env=None, cwd=None)``: ``python -m haskond`` in a subprocess,
    asserting no traceback on stderr."""
    return _run_haskond

"""Shared fixtures. Tests run from any directory; paths are resolved from the repo root."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest
from hypothesis import settings

REPO = Path(__file__).resolve().parent.parent

settings.register_profile("ci", deadline=None, max_examples=100, derandomize=True)
settings.register_profile("dev", deadline=None, max_examples=100)
settings.load_profile("ci" if os.environ.get("CI") else "dev")


@pytest.fixture
def repo() -> Path:
    return REPO


@pytest.fixture
def python_out() -> Callable[[str], str]:
    """What ``code`` prints, run by a new interpreter from the repo root (for what a test's
    own process cannot show: which modules an import brings, an import without numba)."""

    def run(code: str) -> str:
        r = subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=REPO
        )
        return r.stdout.strip()

    return run

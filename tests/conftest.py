"""Test-wide fixtures: the loopback-only guard (``tests/loopback.py``) around every test session."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import pytest

sys.path.insert(0, str(Path(__file__).parent))
from loopback import loopback_only  # noqa: E402


@pytest.fixture(autouse=True, scope="session")
def _loopback_only() -> Any:
    yield from loopback_only()

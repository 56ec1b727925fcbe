"""pytest fixtures for the mock autopilot tests (see harness.py)."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from harness import Companion, start_mock  # noqa: E402


@pytest.fixture
def mock(tmp_path):
    """mock(*cli_args, **start_mock_kwargs) -> MockHandle; every mock is stopped at teardown."""
    handles = []

    def start(*args, **kw):
        kw.setdefault("workdir", tmp_path)
        h = start_mock(*args, **kw)
        handles.append(h)
        return h

    yield start
    for h in handles:
        h.stop()


@pytest.fixture
def companion():
    """companion(port, **kw) -> Companion; every client is closed at teardown."""
    clients = []

    def make(port, **kw):
        c = Companion(port, **kw)
        clients.append(c)
        return c

    yield make
    for c in clients:
        c.close()

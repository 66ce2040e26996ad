"""Shared pytest fixtures.

netns part (owned by the drivers work): puts ``tests/`` on sys.path so any test can
``from netns import ...`` and offers the ``netns`` fixture (see tests/netns.py).
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

_TESTS = str(Path(__file__).resolve().parent)
if _TESTS not in sys.path:
    sys.path.insert(0, _TESTS)

import netns as _netns  # noqa: E402


@pytest.fixture
def netns():
    """The :mod:`netns` helper module; skips the test if no loopback-only namespace can be made."""
    if not _netns.netns_available():
        pytest.skip("needs a loopback-only network namespace (unshare -rn); unavailable here")
    return _netns

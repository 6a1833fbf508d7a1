"""Multi-host farm tests in network namespaces (``-m netns``; root and iproute2 needed)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from .hosts import netns_usable, remove_leftovers  # noqa: E402


@pytest.fixture(scope="session", autouse=True)
def _namespaces_possible():
    why = netns_usable()
    if why:
        pytest.skip(why)
    remove_leftovers()
    yield
    remove_leftovers()

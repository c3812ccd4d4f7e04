"""Fixtures shared by the test files."""

from __future__ import annotations

import pytest
from mavlink_rig import Rig


@pytest.fixture
def rig():
    """``rig(autopilot, sim={...}, link={...})`` -> (simulated vehicle, autopilot link); stopped after the test."""
    with Rig() as r:
        yield r.make

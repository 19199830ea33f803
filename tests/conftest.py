"""Shared fixtures of the test suite (keep small: each test file builds what it needs)."""

from __future__ import annotations

import numpy as np
import pytest

from auvctl.environment import WaveModel, WaveParameters
from auvctl.vehicle import Vehicle, load_vehicle


@pytest.fixture(scope="session")
def vehicle() -> Vehicle:
    """The shipped Naminow-D vehicle."""
    return load_vehicle()


@pytest.fixture
def no_waves() -> WaveModel:
    """A disabled wave model (zero force, draws no random numbers)."""
    return WaveModel(WaveParameters(), 0.01, np.random.default_rng(0), enabled=False)

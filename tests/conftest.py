"""Shared fixtures. Tests import the installed package (pytest runs in importlib mode)."""

import numpy as np
import pytest


@pytest.fixture
def rng():
    return np.random.default_rng(12345)

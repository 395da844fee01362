"""Shared fixtures."""

import pytest

from vp3d.phantoms import default_phantom


@pytest.fixture(scope="session")
def phantom():
    """The default five-task phantom (built once per test session)."""
    return default_phantom()

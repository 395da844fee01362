"""Fixtures shared by the perception tests."""

import numpy as np
import pytest

from vp3d.tree import VesselTree


@pytest.fixture(scope="session")
def y_tree() -> VesselTree:
    """A trunk (r 5 mm) that splits into two tapering branches."""
    trunk = np.linspace([0, 0, -60], [0, 0, 0], 61)
    left = np.linspace([0, 0, 0], [30, 5, 40], 51)[1:]
    right = np.linspace([0, 0, 0], [-25, -5, 45], 52)[1:]
    parents = np.concatenate([[-1], np.arange(60), [60], 61 + np.arange(49), [60],
                              111 + np.arange(50)])
    radii = np.concatenate([np.full(61, 5.0), np.linspace(4, 3, 50), np.linspace(4, 3, 51)])
    return VesselTree.from_arrays(np.concatenate([trunk, left, right]), parents, radii)

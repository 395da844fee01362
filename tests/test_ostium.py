"""A side branch's entry stretch: its first nodes inside the lumen of the vessel it leaves."""

import numpy as np
import pytest

from vp3d.errors import InputError
from vp3d.ostium import entry_stretch
from vp3d.tree import VesselTree


def _fork(side_radius_mm: float, angle_deg: float = 30.0):
    """A trunk of radius 8 up z to a fork at (0, 0, 50) going on up (A), and a side branch B
    of ``side_radius_mm`` leaving at ``angle_deg`` to it: B's centerline is within 8 mm of
    A's axis for its first 8 / sin(angle) mm (16 mm at 30 degrees)."""
    trunk = np.array([[0.0, 0.0, z] for z in range(0, 51)])
    a = np.array([[0.0, 0.0, 50.0 + z] for z in range(1, 61)])
    s = np.arange(1.0, 51.0)
    t = np.radians(angle_deg)
    b = np.stack([s * np.sin(t), 0 * s, 50 + s * np.cos(t)], 1)
    pts = np.concatenate([trunk, a, b])
    par = np.concatenate([[-1], np.arange(50), [50], 51 + np.arange(len(a) - 1),
                          [50], 51 + len(a) + np.arange(len(b) - 1)])
    radii = np.concatenate([np.full(51 + len(a), 8.0), np.full(len(b), side_radius_mm)])
    return VesselTree.from_arrays(pts, par, radii), np.arange(51 + len(a), len(pts)), s


def test_a_narrow_side_branch_has_its_first_nodes_inside_the_parent_as_its_stretch():
    tree, b_nodes, s = _fork(2.0)
    stretch = entry_stretch(tree, 0.7)
    in_b = stretch[b_nodes]
    # Contiguous from the fork, as far as B's centerline stays within a parent node's radius
    # (the nearest parent node is about s * sin(30 deg) = s / 2 away).
    assert in_b[:14].all() and not in_b[17:].any()
    assert not stretch[:len(tree) - len(b_nodes)].any()     # the trunk and A have none


def test_a_branch_about_as_wide_as_its_fork_is_a_continuation_without_a_stretch():
    tree, b_nodes, _ = _fork(7.0)
    assert not entry_stretch(tree, 0.7)[b_nodes].any()
    assert entry_stretch(tree, 0.9)[b_nodes[:10]].all()


def test_ratio_zero_turns_it_off_and_bad_ratios_are_refused():
    tree, _, _ = _fork(2.0)
    assert not entry_stretch(tree, 0.0).any()
    with pytest.raises(InputError, match="narrower_than"):
        entry_stretch(tree, -1.0)
    with pytest.raises(InputError, match="narrower_than"):
        entry_stretch(tree, float("nan"))

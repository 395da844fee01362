"""Where a side branch's centerline runs inside the lumen of the vessel it leaves.

A centerline tree forks on the parent's axis, so a narrow side branch's first nodes lie inside
the parent's lumen, between the parent's axis and its wall. A wire does not travel along that
stretch the way it travels along a vessel: at the wall it enters the ostium at once, on the
axis it crosses the lumen first. :func:`entry_stretch` finds those nodes; the lifting filter's
motion model (:class:`vp3d.tip_filter.TipFilter`) lets a push count anything between none and
all of their length as the wire's travel.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from vp3d.errors import InputError
from vp3d.tree import VesselTree

__all__ = ["entry_stretch"]


def _descendants(branch_parent: NDArray[np.int64]) -> NDArray[np.bool_]:
    """(B, B): ``[b, c]`` is True when branch c is b or lies below it."""
    n = len(branch_parent)
    below = np.eye(n, dtype=bool)
    for c in range(n):
        b = int(branch_parent[c])
        while b >= 0:
            below[b, c] = True
            b = int(branch_parent[b])
    return below


def entry_stretch(tree: VesselTree, narrower_than: float) -> NDArray[np.bool_]:
    """(N,) True on each side branch's entry stretch: for a branch whose median radius is
    below ``narrower_than`` times the radius at its fork node, its nodes from the fork on for
    as long as each lies inside the lumen (the node's sphere of radius) of some node outside
    the branch's subtree. A branch about as wide as the vessel it leaves is that vessel's
    continuation (or two halves of one lumen in a skeletonized map), not an ostium, and has
    none. ``narrower_than`` 0: no node (the stretch model off)."""
    if not np.isfinite(narrower_than) or narrower_than < 0:
        raise InputError(f"must be a finite number >= 0, got {narrower_than}",
                         field="narrower_than")
    out = np.zeros(len(tree), bool)
    if narrower_than == 0 or tree.n_branches < 2:
        return out
    pts, radii, parents = tree.points_mm, tree.radii_mm, tree.parents
    branch_of = tree.branch_ids
    below = _descendants(tree.branch_parent)
    kd = cKDTree(pts)
    reach = float(radii.max())
    for b in range(tree.n_branches):
        nodes = tree.branch_nodes(b)
        fork = int(parents[nodes[0]])
        if fork < 0 or np.median(radii[nodes]) >= narrower_than * radii[fork]:
            continue
        for j in nodes:
            near = np.asarray(kd.query_ball_point(pts[j], reach), np.int64)
            near = near[~below[b, branch_of[near]]]
            if not len(near) or not (np.linalg.norm(pts[near] - pts[j], axis=1)
                                     < radii[near]).any():
                break
            out[j] = True
    return out

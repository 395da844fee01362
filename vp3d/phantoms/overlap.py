"""False intersections: vessels that overlap in a C-arm view but not in 3D.

They are why VascularPilot3D navigates in 3D: in the image two lumens cross and look like a
junction the wire could pass, while in the body they are apart. A pair of centerline nodes is a
false intersection in a view when their projected lumens overlap (image distance below the sum
of the projected radii), their 3D lumens are at least ``min_gap_mm`` apart, and they are not
neighbours along the tree (near a real junction lumens merge by design).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from vp3d.geometry import Camera
from vp3d.tree import VesselTree

__all__ = ["FalseIntersection", "false_intersections", "arc_length_from_root"]


@dataclass(frozen=True)
class FalseIntersection:
    """One crossing: nodes ``a`` and ``b`` of branches ``branches``; where it shows in the image
    (``pixel``, the midpoint of the two projections), and how far apart the lumens are in 3D."""

    a: int
    b: int
    branches: tuple[int, int]
    pixel: tuple[float, float]
    gap_3d_mm: float


def arc_length_from_root(tree: VesselTree) -> NDArray[np.float64]:
    """Arc length (mm) along the tree from the root to every node."""
    arc = np.zeros(len(tree))
    par = tree.parents
    seg = np.zeros(len(tree))
    child = par >= 0
    seg[child] = np.linalg.norm(tree.points_mm[child] - tree.points_mm[par[child]], axis=1)
    arc_list, par_list, seg_list = arc.tolist(), par.tolist(), seg.tolist()
    order = np.argsort(tree.depth, kind="stable").tolist()
    for v in order[1:]:
        arc_list[v] = arc_list[par_list[v]] + seg_list[v]
    return np.asarray(arc_list)


def false_intersections(tree: VesselTree, camera: Camera, *, min_gap_mm: float = 1.0,
                        nodes: NDArray[np.int64] | None = None) -> list[FalseIntersection]:
    """The false intersections visible in ``camera``, one per pair of branches (the deepest
    overlap of that pair), sorted by branch pair.

    ``nodes`` restricts the search to pairs with at least one node in that set (a route, say).
    """
    pts, r = tree.points_mm, tree.radii_mm
    uv = camera.project(pts)
    depth = camera.depth_mm(pts)
    visible = np.flatnonzero(camera.in_image(uv) & (depth > 0))
    if len(visible) < 2:
        return []
    f = camera.K[0, 0]
    r_px = r[visible] * f / depth[visible]
    pairs = cKDTree(uv[visible]).query_pairs(2 * float(r_px.max()), output_type="ndarray")
    if len(pairs) == 0:
        return []
    i, j = visible[pairs[:, 0]], visible[pairs[:, 1]]
    overlap_px = r_px[pairs[:, 0]] + r_px[pairs[:, 1]] - np.linalg.norm(uv[i] - uv[j], axis=1)
    gap = np.linalg.norm(pts[i] - pts[j], axis=1) - r[i] - r[j]
    keep = (overlap_px > 0) & (gap >= min_gap_mm)
    if nodes is not None:
        mask = np.zeros(len(tree), bool)
        mask[np.asarray(nodes, np.int64)] = True
        keep &= mask[i] | mask[j]
    i, j, overlap_px, gap = i[keep], j[keep], overlap_px[keep], gap[keep]
    if len(i) == 0:
        return []
    arc = arc_length_from_root(tree)
    branch = tree.branch_ids
    best: dict[tuple[int, int], tuple[float, FalseIntersection]] = {}
    for a, b, ov, g in zip(i.tolist(), j.tolist(), overlap_px.tolist(), gap.tolist()):
        lca = tree.lowest_common_ancestor(a, b)
        if arc[a] + arc[b] - 2 * arc[lca] <= 3 * (r[a] + r[b]) + 10.0:
            continue  # neighbours along the tree: a real junction, not an illusion
        key = tuple(sorted((int(branch[a]), int(branch[b]))))
        if key in best and best[key][0] >= ov:
            continue
        mid = (uv[a] + uv[b]) / 2
        best[key] = (ov, FalseIntersection(a=a, b=b, branches=key,
                                           pixel=(float(mid[0]), float(mid[1])), gap_3d_mm=g))
    return [best[k][1] for k in sorted(best)]

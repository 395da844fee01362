"""Lifting the 2D guidewire tip onto the registered 3D vessel tree.

The registered centerline (``registration.transform`` applied to ``points_mm +
displacements_mm``, see :class:`vp3d.registration.RegistrationResult`) is projected. Where two
vessels cross in the image but not in 3D (a false intersection) the nearest projected point may
lie on the wrong vessel. :func:`lift_tip` therefore only considers the edges the wire could
have reached since the last frame: those whose nodes lie within ``max_travel_mm`` of path
length along the tree from ``previous_node`` (the wire moves along the lumen, not across the
image); after a retraction only the way the wire came (the previous node's ancestors), after an
advance none that lie more than a little behind it (``back_slack_mm``). Among
those it takes the edge whose projected tube holds the tip deepest, as a fraction of the
projected radius (distance to the projected centerline over the projected radius, minus 1: the
2D analogue of :meth:`VesselTree.containing_node`, scaled so that a narrow branch inside a wide
vessel's shadow can win). Edges scoring within ``tie`` of the best tie: a tie between the
previous node's branch and one that is not its child or parent (a crossing) goes to the
previous branch, else to the branch nearest ``previous_node`` along the tree; a child or
parent (the tip passing a junction) keeps the best score. On a first frame (no previous node)
a tube nearer the entry by more than ``FIRST_FRAME_MARGIN_MM`` of tree length wins over the
deepest (the shorter way in). The reported node is then the one whose tube holds the 3D
estimate deepest, when reachable (so junctions are labelled as the tree labels them), else the
edge's end nearest the lifted point. When no reachable edge holds the tip (a score above
``relocate``), an earlier lifting went astray and the tip is lifted again as on a first frame.
:func:`lift_tip_naive` is the unconstrained nearest point, for comparison. Both are pure and
vectorised (one pass over the edges plus a bounded Dijkstra on the tree).

The 3D tip estimate ``tip_mm`` refines the centerline point with what the image shows: the tip
lies on the viewing ray through ``tip_px``, so the point is moved to the ray's closest point
(perpendicular to the ray, at most the local radius: the tip is inside the lumen); the depth
along the ray stays the centerline's.
"""

from __future__ import annotations

import dataclasses
import weakref
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import sparse
from scipy.sparse import csgraph

from vp3d.errors import InputError
from vp3d.geometry import Camera
from vp3d.tree import VesselTree

__all__ = ["Lifted", "LiftingParams", "along_ambiguity_mm", "lift_tip", "lift_tip_naive",
           "reachable_nodes"]


class _Registration(Protocol):
    transform: NDArray[np.float64]
    displacements_mm: NDArray[np.float64]


@dataclass(frozen=True)
class LiftingParams:
    """``max_travel_mm``: how far along the tree the tip may have moved since the frame that
    gave ``previous_node`` (one robot command moves the tip at most ~12 mm). ``tie``: edges
    whose score (the tip's distance from the projected centerline as a fraction of the
    projected radius, minus 1) is within this of the best still compete (then the previous
    branch wins unless the best is a child or the parent of it); 2 radii, measured with the
    score on the physics world (see ``_lift``). ``relocate``: when even the best reachable
    edge scores worse than this (the tip lies outside every reachable tube by this many
    projected radii), the previous node was wrong and the tip is lifted as on a first frame.
    ``back_slack_mm``: after an advance, how far back toward the entry the tip may still have
    gone (see ``lift_tip(advancing=)``)."""

    max_travel_mm: float = 20.0
    tie: float = 2.0
    relocate: float = 1.0
    back_slack_mm: float = 8.0

    def __post_init__(self) -> None:
        for name in ("max_travel_mm", "tie", "relocate", "back_slack_mm"):
            value = getattr(self, name)
            if not np.isfinite(value) or value < 0:
                raise InputError(f"must be a finite number >= 0, got {value}", field=name)


@dataclass(frozen=True, eq=False)
class Lifted:
    """A lifted tip: ``node`` (see the module docstring; for the naive lifting the end of the
    nearest edge nearest the lifted point),
    ``point_mm`` (3,) on the pre-operative centerline (tree frame, what planning uses),
    ``registered_mm`` (3,) the same point in the registered (intra-operative) frame,
    ``distance_px`` from the 2D tip to the projected centerline, ``branch_id``: the branch the
    tree names for the estimate, as for any point (:meth:`~vp3d.tree.VesselTree.containing_node`):
    that of the edge holding ``tip_mm`` deepest where ``node`` is its child, else the branch whose
    lumen holds ``node``'s point (:attr:`~vp3d.tree.VesselTree.lumen_branch_ids`: its own but on
    a side branch's first nodes, which lie inside the parent at the ostium),
    ``n_candidates`` nodes that were allowed; ``tip_mm`` (3,) the 3D tip estimate (tree frame):
    ``point_mm`` moved to the viewing ray through the tip pixel (see the module docstring);
    ``tip_registered_mm`` the same in the registered frame; ``score``: the chosen edge's
    distance to the tip over its projected radius, minus 1 (< 0: the tip is inside its
    projected tube; the naive lifting reports it too); ``relocated``: the reachable edges
    could not explain the tip and it was lifted as on a first frame."""

    node: int
    point_mm: NDArray[np.float64]
    registered_mm: NDArray[np.float64]
    distance_px: float
    branch_id: int
    n_candidates: int
    tip_mm: NDArray[np.float64]
    tip_registered_mm: NDArray[np.float64]
    score: float = float("nan")
    relocated: bool = False


# On a first frame, a tube holding the tip this much nearer the entry (along the tree) than the
# deepest one is taken instead: more than a junction's few mm, less than a false crossing's
# detour (the vessel that crosses must leave the wire's and come back).
FIRST_FRAME_MARGIN_MM = 10.0

_GRAPHS: weakref.WeakKeyDictionary[VesselTree, sparse.csr_matrix] = weakref.WeakKeyDictionary()
_DEFAULT = LiftingParams()


def _edge_lengths_mm(tree: VesselTree) -> NDArray[np.float64]:
    e = tree.edges
    return np.linalg.norm(tree.points_mm[e[:, 0]] - tree.points_mm[e[:, 1]], axis=1)


def _edge_graph(tree: VesselTree, weights: NDArray[np.float64]) -> sparse.csr_matrix:
    """The symmetric sparse graph of ``tree.edges`` with ``weights`` (> 0: explicit zeros
    are no edge to scipy's graph routines)."""
    e, n = tree.edges, len(tree)
    g = sparse.coo_matrix((weights, (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    return g.maximum(g.T).tocsr()


def _graph(tree: VesselTree) -> sparse.csr_matrix:
    g = _GRAPHS.get(tree)
    if g is None:
        g = _GRAPHS[tree] = _edge_graph(tree, _edge_lengths_mm(tree))
    return g


def _path_lengths(tree: VesselTree, node: int, max_travel_mm: float) -> NDArray[np.float64]:
    if not 0 <= int(node) < len(tree):
        raise InputError(f"node {node} outside [0, {len(tree) - 1}]", field="previous_node")
    return csgraph.dijkstra(_graph(tree), directed=False, indices=int(node), limit=max_travel_mm)


_ROOT_MM: weakref.WeakKeyDictionary[VesselTree, NDArray[np.float64]] = \
    weakref.WeakKeyDictionary()


def _from_root_mm(tree: VesselTree) -> NDArray[np.float64]:
    d = _ROOT_MM.get(tree)
    if d is None:
        d = csgraph.dijkstra(_graph(tree), directed=False, indices=tree.root)
        _ROOT_MM[tree] = d
    return d


def _back_mm(tree: VesselTree, node: int, path_mm: NDArray[np.float64]) -> NDArray[np.float64]:
    """For every node, how far back towards the entry (mm of tree length) the way from
    ``node`` to it goes before it turns away again: the distance from ``node`` up to their
    lowest common ancestor (``path_mm``: tree distances from ``node``)."""
    root = _from_root_mm(tree)
    return 0.5 * (path_mm + root[int(node)] - root)


def reachable_nodes(tree: VesselTree, node: int, max_travel_mm: float) -> NDArray[np.int64]:
    """Nodes within ``max_travel_mm`` of path length along the tree from ``node``."""
    return np.flatnonzero(np.isfinite(_path_lengths(tree, node, max_travel_mm)))


def _registered(tree: VesselTree, registration: _Registration | None) -> NDArray[np.float64]:
    p = tree.points_mm
    if registration is None:
        return np.array(p)
    T = np.asarray(registration.transform, np.float64)
    r = np.asarray(registration.displacements_mm, np.float64)
    if r.shape != p.shape:
        raise InputError(f"displacements {r.shape} do not match the tree {p.shape}",
                         field="registration")
    return (p + r) @ T[:3, :3].T + T[:3, 3]


def _lift(tip_px: ArrayLike, tree: VesselTree, camera: Camera,
          registration: _Registration | None, path_mm: NDArray[np.float64] | None,
          previous_node: int | None, tie: float, first: bool = False) -> Lifted:
    tip = np.asarray(tip_px, np.float64).reshape(-1)
    if tip.shape != (2,) or not np.isfinite(tip).all():
        raise InputError(f"must be a finite (u, v) pixel, got {tip_px!r}", field="tip_px")
    reg = _registered(tree, registration)
    uv = camera.project(reg)
    edges = tree.edges
    mask = np.ones(len(tree), bool) if path_mm is None else np.isfinite(path_mm)
    keep = mask[edges[:, 0]] & mask[edges[:, 1]]
    keep &= np.isfinite(uv[edges[:, 0]]).all(1) & np.isfinite(uv[edges[:, 1]]).all(1)
    ea, eb = edges[keep, 0], edges[keep, 1]
    n_cand = int(mask.sum())
    p = tree.points_mm
    if len(ea) == 0:   # a single allowed node (or none in front of the source)
        nodes = np.flatnonzero(mask & np.isfinite(uv).all(1))
        if len(nodes) == 0:
            raise InputError("no allowed centerline point projects into the image",
                             field="tip_px")
        i = int(nodes[np.argmin(np.linalg.norm(uv[nodes] - tip, axis=1))])
        ea, eb, t, d, k = np.array([i]), np.array([i]), np.zeros(1), \
            np.array([np.linalg.norm(uv[i] - tip)]), 0
        r_px = camera.K[0, 0] * tree.radii_mm[i] / max(float(camera.depth_mm(reg[i][None])[0]),
                                                       1e-6)
        score = d / max(r_px, 1e-6) - 1.0
    else:
        a, b = uv[ea], uv[eb]
        seg = b - a
        t = np.clip(((tip - a) * seg).sum(1) / np.maximum((seg * seg).sum(1), 1e-12), 0.0, 1.0)
        d = np.linalg.norm(a + t[:, None] * seg - tip, axis=1)
        depth = camera.depth_mm(reg[ea] + t[:, None] * (reg[eb] - reg[ea]))
        r_mm = tree.radii_mm[ea] * (1 - t) + tree.radii_mm[eb] * t
        r_px = np.maximum(camera.K[0, 0] * r_mm / np.maximum(depth, 1e-6), 1e-6)
        score = d / r_px - 1.0
        if path_mm is None:
            k = int(np.argmin(d))
        else:
            # How deep the tip lies inside each projected tube, as a fraction of the tube's
            # projected radius (< 0 inside): a wire against a wide vessel's wall can be
            # nearer the centerline of a narrow neighbour than its own, and a narrow branch
            # inside a wide vessel's shadow must still be able to win (an absolute depth in
            # px always favours the wide vessel). Measured on the physics world, 3 seeds x 5
            # tasks: the pilot reached 8 of 15 with this score, 6 with the absolute one.
            k = int(np.argmin(score))
            if first:
                # No earlier frame: a tube that holds the tip and lies much nearer the entry
                # along the tree wins over the deepest one (the wire took the shorter way in;
                # a vessel crossing it in the image lies farther along the tree).
                along = path_mm[ea] + t * (path_mm[eb] - path_mm[ea])
                inside = np.flatnonzero((score < 0) & (along < along[k] - FIRST_FRAME_MARGIN_MM))
                if len(inside):
                    k = int(inside[np.argmin(along[inside])])
            if previous_node is not None and tie > 0:
                k = _break_tie(tree, ea, eb, score, k, path_mm, previous_node, tie)
    tk = float(t[k])
    node = int(eb[k] if tk >= 0.5 else ea[k])
    point = p[ea[k]] + tk * (p[eb[k]] - p[ea[k]])
    point_reg = reg[ea[k]] + tk * (reg[eb[k]] - reg[ea[k]])
    radius = float(tree.radii_mm[ea[k]] + tk * (tree.radii_mm[eb[k]] - tree.radii_mm[ea[k]]))
    tip_reg = _onto_ray(camera, tip, point_reg, radius)
    R = np.eye(3) if registration is None else np.asarray(registration.transform)[:3, :3]
    tip_tree = point + R.T @ (tip_reg - point_reg)
    branch = int(tree.lumen_branch_ids[node])
    if path_mm is not None:
        # Label the vessel as the tree does (the tube holding the estimate deepest), which
        # settles the junctions where the tip lies inside two tubes; reachable ones only.
        inside = int(tree.containing_node(tip_tree)[0])
        if np.isfinite(path_mm[inside]):
            node, branch = inside, int(tree.branch_ids[inside])
    return Lifted(node, point, point_reg, float(d[k]), branch, n_cand, tip_tree, tip_reg,
                  float(score[k]))


def _break_tie(tree: VesselTree, ea: NDArray[np.int64], eb: NDArray[np.int64],
               d: NDArray[np.float64], k: int, path_mm: NDArray[np.float64] | None,
               previous_node: int, tie: float) -> int:
    """The edge among those scoring within ``tie`` of the best ``d[k]``. When the best
    is on a child or the parent of the previous node's branch, it stays (the tip crossing a
    junction); otherwise on the previous node's branch if one ties, else on the branch nearest
    ``previous_node`` along the tree; the best scoring there."""
    ties = np.flatnonzero(d <= d[k] + tie)
    if len(ties) == 1:
        return k
    br = tree.branch_ids
    edge_branch = br[eb[ties]]          # an edge (parent, child) belongs to the child's branch
    prev_branch = br[int(previous_node)]
    best_branch = br[eb[k]]
    bp = tree.branch_parent
    if bp[best_branch] == prev_branch or bp[prev_branch] == best_branch:
        # Into a child or back to the parent: the ordinary way through a junction, where the
        # tip sits inside both tubes; the deeper one (the score) decides, as in 3D.
        return k
    same = ties[edge_branch == prev_branch]
    if len(same):
        return int(same[np.argmin(d[same])])
    if path_mm is None:
        return k
    along = np.minimum(path_mm[ea[ties]], path_mm[eb[ties]])
    best_branch = edge_branch[int(np.argmin(along))]
    pick = ties[edge_branch == best_branch]
    return int(pick[np.argmin(d[pick])])


def _onto_ray(camera: Camera, tip_px: NDArray[np.float64], point: NDArray[np.float64],
              radius_mm: float) -> NDArray[np.float64]:
    """``point`` (CT frame) moved perpendicular to the viewing ray through ``tip_px`` onto
    the ray, by at most ``radius_mm``."""
    to_ct = np.linalg.inv(camera.ct_to_world)
    src = camera.source_ct_mm
    ray = to_ct[:3, :3] @ camera.rays(tip_px[None])[0]
    rel = point - src
    foot = src + (rel @ ray) * ray
    off = foot - point
    n = float(np.linalg.norm(off))
    if n > radius_mm:
        off *= radius_mm / n
    return point + off


def lift_tip(tip_px: ArrayLike, tree: VesselTree, camera: Camera,
             registration: _Registration | None, *, previous_node: int | None = None,
             max_travel_mm: float | None = None, retracting: bool = False,
             advancing: bool = False, params: LiftingParams = _DEFAULT) -> Lifted:
    """The tip pixel ``tip_px`` (u, v) lifted onto the centerline edges reachable along the
    tree within ``max_travel_mm`` (default ``params.max_travel_mm``) of ``previous_node``,
    ties broken as the module docstring says. ``previous_node`` None (a first frame): every
    edge; the projected tube that holds the tip deepest, unless one that also holds it lies
    more than ``FIRST_FRAME_MARGIN_MM`` nearer the entry along the tree (then the nearest
    such).
    ``retracting``: the robot pulled the wire back since that frame, so the tip can only have
    gone back along the way it came: the candidates are ``previous_node`` and its ancestors
    (where two vessels overlap in the image, the one the wire came from).
    ``advancing``: the robot pushed the wire since that frame, so the tip has not gone back
    towards the entry by more than ``params.back_slack_mm`` (the slack of a wire that buckles
    or whose J tip flips): nodes whose way from ``previous_node`` first goes back farther are
    dropped (where the ascending and descending aorta overlap in the image, the one ahead).
    ``registration``: anything with
    ``transform`` (4, 4) and ``displacements_mm`` (N, 3), e.g. a RegistrationResult (None:
    the calibrated pose)."""
    if previous_node is None:
        return _lift(tip_px, tree, camera, registration,
                     _path_lengths(tree, tree.root, np.inf), None, 0.0, first=True)
    travel = params.max_travel_mm if max_travel_mm is None else float(max_travel_mm)
    if not np.isfinite(travel) or travel < 0:
        raise InputError(f"must be a finite number >= 0, got {max_travel_mm}",
                         field="max_travel_mm")
    path_mm = _path_lengths(tree, previous_node, travel)
    if retracting:
        back = np.full(len(tree), np.inf)
        way = tree.path(tree.root, int(previous_node))
        back[way] = path_mm[way]
        path_mm = back
    elif advancing:
        path_mm = np.where(_back_mm(tree, int(previous_node), path_mm) <= params.back_slack_mm,
                           path_mm, np.inf)
    lifted = _lift(tip_px, tree, camera, registration, path_mm, int(previous_node), params.tie)
    if lifted.score > params.relocate:
        # No reachable vessel holds the tip: an earlier lifting went astray (or the wire
        # jumped), and staying inside its window would never recover.
        fresh = lift_tip(tip_px, tree, camera, registration, params=params)
        if fresh.score < lifted.score:
            return dataclasses.replace(fresh, relocated=True)
    return lifted


def lift_tip_naive(tip_px: ArrayLike, tree: VesselTree, camera: Camera,
                   registration: _Registration | None) -> Lifted:
    """The unconstrained lifting: the nearest point of the whole projected centerline."""
    return _lift(tip_px, tree, camera, registration, None, None, 0.0)


def along_ambiguity_mm(camera: Camera, point_mm: ArrayLike, direction: ArrayLike,
                       radius_mm: float) -> float:
    """How far along a vessel one image position leaves the tip: at ``point_mm`` on a vessel of
    radius ``radius_mm`` whose axis runs along ``direction`` (both in the CT frame), a
    tip anywhere across the lumen projects up to ``radius_mm * tan(inclination)`` along the
    projected axis, the inclination being the axis's angle to the image plane (normal to the
    ray through the point). 0 for a vessel in the image plane, inf for one along the ray."""
    d = np.asarray(direction, np.float64)
    ray = np.asarray(point_mm, np.float64) - camera.source_ct_mm
    sin = abs(float(d @ ray)) / max(float(np.linalg.norm(d) * np.linalg.norm(ray)), 1e-12)
    cos = float(np.sqrt(max(1.0 - sin * sin, 0.0)))
    return float(radius_mm) * sin / cos if cos > 1e-9 else float("inf")

"""A 3D centerline tree from a binary lumen mask: skeleton -> voxel graph -> pruned, smoothed tree.

The mask is thinned with :func:`skimage.morphology.skeletonize` (Lee's 3D method, which keeps
the topology). The skeleton voxels become a graph over their 26-neighbourhoods; a minimum
spanning tree of it (edge weight: length / local radius, so a cycle is cut where the lumen is
thinnest) removes both the little cliques at junctions and any skeleton loop. Spurs, leaf
branches shorter than ``prune_radii`` times the radius at the junction they hang from, are cut
shortest first (never the last continuation of a junction). The surviving chains between junctions
and ends are smoothed and resampled to ``step_mm``, and the tree is rooted at the skeleton node
nearest the entry (or at the lowest-z end when no entry is given).

Radii are distances to the nearest background voxel centre, taken on the distance ridge next to
each skeleton voxel (see :func:`_voxel_radii_mm`); the nearest background centre lies just
outside the surface, so no half-voxel correction is applied (it biased radii low by 0.4 voxel on
the default phantom).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage as ndi
from scipy import sparse
from scipy.sparse import csgraph
from scipy.spatial import cKDTree
from skimage.morphology import skeletonize

from vp3d.errors import InputError
from vp3d.tree import VesselTree

__all__ = ["SkeletonParams", "centerline_tree"]

_NEIGHBOUR_REACH = 1.75  # in voxel index units: covers the 26-neighbourhood (sqrt 3 = 1.73)
# Lumen voxels more than this many voxels outside every inscribed ball of the skeleton are
# "uncovered"; a skeleton that leaves more than this fraction uncovered is retried (0.3 % to
# 1.3 % are on the default phantom and its variants, at the vessel caps the thinning retracts
# from; an erased straight trunk of a small Y tree left 40 %).
_COVER_SLACK_VOXELS = 2.0
_COVER_TOLERANCE = 0.05
_COVER_SAMPLES = 100_000


@dataclass(frozen=True)
class SkeletonParams:
    """How the skeleton becomes a tree.

    ``prune_radii``: a leaf branch shorter than this many local radii (the radius at the
    junction it leaves) is a spur and is cut. ``smooth_mm``: Gaussian sigma of the smoothing of
    each chain's points and radii, along its arc length (0: none). ``step_mm``: the resampled
    node spacing (at most this).
    """

    prune_radii: float = 2.0
    smooth_mm: float = 1.5
    step_mm: float = 1.0

    def __post_init__(self) -> None:
        for name in ("prune_radii", "smooth_mm", "step_mm"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not np.isfinite(value) or value < 0:
                raise InputError(f"must be a finite number >= 0, got {value!r}", field=name)
        if self.step_mm <= 0:
            raise InputError(f"must be > 0, got {self.step_mm!r}", field="step_mm")


def _voxel_radii_mm(mask: NDArray[np.bool_], idx: NDArray[np.int64],
                    spacing: NDArray[np.float64]) -> NDArray[np.float64]:
    """Lumen radius (mm) at each skeleton voxel in ``idx``: the largest distance to the nearest
    background voxel centre over the voxel's 3 x 3 x 3 neighbourhood.

    The neighbourhood maximum puts the estimate back on the distance ridge (a thinned skeleton
    voxel sits up to a voxel off the medial axis). A k-d tree over the background shell answers
    only these queries, far cheaper than a full-volume distance transform.
    """
    shell_idx = np.argwhere(ndi.binary_dilation(mask) & ~mask)
    offsets = np.stack(np.meshgrid(*[[-1, 0, 1]] * 3, indexing="ij"), -1).reshape(-1, 3)
    query = ((idx[:, None, :] + offsets[None]) * spacing).reshape(-1, 3)
    d, _ = cKDTree(shell_idx * spacing).query(query)
    return np.maximum(d.reshape(len(idx), -1).max(axis=1), 0.5 * float(spacing.min()))


def _uncovered(mask_idx: NDArray[np.int64], idx: NDArray[np.int64], spacing: NDArray,
               radii: NDArray) -> float:
    """Fraction of (a sample of) lumen voxels outside every inscribed ball of the skeleton
    (the 8 nearest skeleton voxels' radii, plus slack): where the skeleton fails to explain
    the lumen."""
    if len(idx) == 0:
        return 1.0
    sample = mask_idx[::max(1, len(mask_idx) // _COVER_SAMPLES)]
    d, near = cKDTree(idx * spacing).query(sample * spacing, k=min(8, len(idx)))
    d, near = d.reshape(len(sample), -1), near.reshape(len(sample), -1)
    excess = (d - radii[near]).min(axis=1)
    return float(np.mean(excess > _COVER_SLACK_VOXELS * float(spacing.max())))


def _skeleton(mask: NDArray[np.bool_], spacing: NDArray[np.float64]
              ) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.float64]]:
    """Skeleton voxels (as float index positions and integer indices) and their radii.

    scikit-image's Lee thinning can erase a whole straight run of even thickness (issue
    scikit-image#3757: a 4 x 4 column vanishes, a 5 x 4 one does not). When the skeleton leaves
    part of the lumen uncovered, the thinning is retried on the mask united with itself shifted
    by one voxel along each axis in turn (which makes that thickness odd); the best-covering
    skeleton is kept, moved back by the half voxel the union shifted the medial axis.
    """
    mask_idx = np.argwhere(mask)
    best = None
    for axis in (None, 0, 1, 2):
        if axis is None:
            idx = np.argwhere(skeletonize(mask))
        else:
            grown = mask.copy()
            grown[(slice(None),) * axis + (slice(1, None),)] |= mask[
                (slice(None),) * axis + (slice(None, -1),)]
            idx = np.argwhere(skeletonize(grown))
        radii = _voxel_radii_mm(mask, np.clip(idx, 0, np.array(mask.shape) - 1), spacing) \
            if len(idx) else np.zeros(0)
        miss = _uncovered(mask_idx, idx, spacing, radii)
        if best is None or miss < best[0]:
            pos = idx.astype(np.float64)
            if axis is not None:
                pos[:, axis] -= 0.5
            best = (miss, pos, idx, radii)
        if miss <= _COVER_TOLERANCE:
            break
    return best[1], best[2], best[3]


def _spanning_tree(idx: NDArray[np.int64], spacing: NDArray[np.float64],
                   radii: NDArray[np.float64], root: int) -> tuple[NDArray, NDArray, NDArray]:
    """Parents (BFS from ``root``) of a minimum spanning tree of the 26-neighbour skeleton graph,
    restricted to the root's component; returns (nodes kept, parents, edge length to parent)."""
    pairs = cKDTree(idx).query_pairs(_NEIGHBOUR_REACH, output_type="ndarray")
    n = len(idx)
    if len(pairs) == 0:
        return np.array([root]), np.array([-1]), np.array([0.0])
    a, b = pairs[:, 0], pairs[:, 1]
    length = np.linalg.norm((idx[a] - idx[b]) * spacing, axis=1)
    weight = length / (0.5 * (radii[a] + radii[b]))
    graph = sparse.coo_matrix((weight, (a, b)), shape=(n, n)).tocsr()
    mst = csgraph.minimum_spanning_tree(graph)
    order, pred = csgraph.breadth_first_order(mst, root, directed=False)
    keep = np.sort(order)
    remap = np.full(n, -1, np.int64)
    remap[keep] = np.arange(len(keep))
    parents = np.where(pred[keep] < 0, -1, remap[np.maximum(pred[keep], 0)])
    parents[remap[root]] = -1
    seg = np.zeros(len(keep))
    child = parents >= 0
    seg[child] = np.linalg.norm((idx[keep][child] - idx[keep][parents[child]]) * spacing, axis=1)
    return keep, parents, seg


def _prune(parents: NDArray[np.int64], seg_mm: NDArray[np.float64], radii: NDArray[np.float64],
           root: int, factor: float) -> NDArray[np.bool_]:
    """Alive mask after cutting spurs: leaf branches shorter than ``factor`` x the radius at
    their junction, shortest first, while the junction keeps at least two other neighbours."""
    n = len(parents)
    alive = np.ones(n, bool)
    degree = np.bincount(parents[parents >= 0], minlength=n) + (parents >= 0)
    par = parents.tolist()
    while True:
        spurs = []
        for leaf in np.flatnonzero(alive & (degree == 1)).tolist():
            if leaf == root:
                continue
            nodes, length, v = [], 0.0, leaf
            while v != root and degree[v] <= 2:
                nodes.append(v)
                length += seg_mm[v]
                v = par[v]
            if degree[v] >= 3 and length < factor * radii[v]:
                spurs.append((length, v, nodes))
        removed = False
        for _, junction, nodes in sorted(spurs, key=lambda s: s[0]):
            if degree[junction] >= 3:
                alive[nodes] = False
                degree[junction] -= 1
                removed = True
        if not removed:
            return alive


def _smooth(values: NDArray[np.float64], sigma: float, fix_ends: bool) -> NDArray[np.float64]:
    """Gaussian smoothing along a chain; ``fix_ends`` pads by point reflection so both ends (and
    straight runs) stay where they are."""
    if sigma <= 0 or len(values) < 3:
        return values
    pad = min(len(values) - 1, int(np.ceil(3 * sigma)))
    if fix_ends:
        head = 2 * values[0] - values[pad:0:-1]
        tail = 2 * values[-1] - values[-2:-pad - 2:-1]
    else:
        head, tail = values[pad:0:-1], values[-2:-pad - 2:-1]
    padded = np.concatenate([head, values, tail])
    out = ndi.gaussian_filter1d(padded, sigma, axis=0, mode="nearest")[pad:pad + len(values)]
    if fix_ends:
        out[0], out[-1] = values[0], values[-1]
    return out


def _chains(parents: NDArray[np.int64], alive: NDArray[np.bool_], root: int) -> list[list[int]]:
    """Chains of alive nodes from each key node (root, junction) down to the next key node or
    leaf, in breadth-first order from the root; each chain starts at its key node."""
    n = len(parents)
    children: list[list[int]] = [[] for _ in range(n)]
    for v in np.flatnonzero(alive & (parents >= 0)).tolist():
        children[int(parents[v])].append(v)
    chains, stack = [], [root]
    while stack:
        key = stack.pop(0)
        for c in children[key]:
            chain = [key, c]
            while len(children[chain[-1]]) == 1:
                chain.append(children[chain[-1]][0])
            chains.append(chain)
            if children[chain[-1]]:
                stack.append(chain[-1])
    return chains


def _resample(points: NDArray, radii: NDArray, step: float) -> tuple[NDArray, NDArray]:
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    n = max(int(np.ceil(s[-1] / step)), 1)
    t = np.linspace(0.0, s[-1], n + 1)
    pts = np.stack([np.interp(t, s, points[:, a]) for a in range(3)], axis=1)
    return pts, np.interp(t, s, radii)


def _tree_from_graph(idx: NDArray[np.int64], world: NDArray[np.float64],
                     radii: NDArray[np.float64], spacing: NDArray[np.float64], root: int,
                     params: SkeletonParams) -> VesselTree:
    """Spanning tree, spur pruning, smoothing and resampling of the skeleton rooted at ``root``."""
    keep, parents, seg = _spanning_tree(idx, spacing, radii, root)
    world, radii = world[keep], radii[keep]
    root = int(np.flatnonzero(parents < 0)[0])
    alive = _prune(parents, seg, radii, root, params.prune_radii)
    sigma_steps = params.smooth_mm / float(spacing.mean())

    points: list[NDArray] = [world[root][None]]
    out_radii: list[NDArray] = [radii[root:root + 1]]
    out_parents: list[NDArray] = [np.array([-1])]
    out_index = {root: 0}
    count = 1
    for chain in _chains(parents, alive, root):
        p = _smooth(world[chain], sigma_steps, fix_ends=True)
        r = _smooth(radii[chain], sigma_steps, fix_ends=False)
        p, r = _resample(p, r, params.step_mm)
        k = len(p) - 1
        points.append(p[1:])
        out_radii.append(r[1:])
        out_parents.append(np.concatenate([[out_index[chain[0]]], count + np.arange(k - 1)]))
        count += k
        out_index[chain[-1]] = count - 1
    pts = np.concatenate(points)
    rad = np.concatenate(out_radii)
    par = np.concatenate(out_parents).astype(np.int64)
    child = par >= 0
    length = float(np.linalg.norm(pts[child] - pts[par[child]], axis=1).sum())
    if length < 2 * float(rad.max()):
        raise InputError(f"the lumen gives no vessel tree: its centerline ({length:.1f} mm) is "
                         f"shorter than twice its largest radius ({rad.max():.1f} mm)")
    return VesselTree.from_arrays(pts, par, rad)


def centerline_tree(mask: NDArray[np.bool_], voxel_to_lps: NDArray[np.float64],
                    entry_mm: NDArray[np.float64] | None,
                    params: SkeletonParams = SkeletonParams()) -> VesselTree:
    """The centerline tree (LPS mm) of one connected lumen ``mask`` (3-D bool).

    ``voxel_to_lps`` (4, 4) maps a voxel index of ``mask`` to LPS mm. The root is the skeleton
    node nearest ``entry_mm`` (LPS mm) or, when it is None, the end of the pruned tree with the
    lowest z. Node spacing is at most ``params.step_mm``; radii are in mm. Raises
    :class:`InputError` when the skeleton gives no vessel: a centerline shorter than twice its
    largest radius.
    """
    mask = np.pad(np.asarray(mask, bool), 1)
    m = np.asarray(voxel_to_lps, np.float64) @ np.block(
        [[np.eye(3), -np.ones((3, 1))], [np.zeros((1, 3)), 1.0]])  # undo the pad
    spacing = np.linalg.norm(m[:3, :3], axis=0)
    pos, idx, radii = _skeleton(mask, spacing)
    if len(idx) < 2:
        raise InputError("the lumen has no centerline (its skeleton is a single point)")
    world = pos @ m[:3, :3].T + m[:3, 3]
    if entry_mm is not None:
        root = int(np.argmin(np.linalg.norm(world - np.asarray(entry_mm, float), axis=1)))
        return _tree_from_graph(idx, world, radii, spacing, root, params)
    # No entry: grow from the highest skeleton voxel, then re-root at the lowest leaf that
    # survives pruning (so a spur end is never the root, which pruning would protect).
    tree = _tree_from_graph(idx, world, radii, spacing, int(np.argmax(world[:, 2])), params)
    ends = tree.leaves if len(tree.leaves) else np.array([tree.root])
    lowest = tree.points_mm[ends[np.argmin(tree.points_mm[ends, 2])]]
    root = int(np.argmin(np.linalg.norm(world - lowest, axis=1)))
    return _tree_from_graph(idx, world, radii, spacing, root, params)

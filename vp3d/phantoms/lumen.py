"""The lumen of a vessel tree as an implicit field and as a surface mesh.

The field: every tree edge is a tapered tube, the distance to the edge's segment minus the radius
interpolated along it. Edges are grouped into *vessels*, chains that continue through each
bifurcation into the widest child. Within a vessel the tubes join by a plain minimum (no seams
along a vessel); vessels join by a polynomial smooth minimum of width ``blend_mm``, which rounds
each junction into a fillet and adds at most ``blend_mm / 4`` there. A side vessel's first edge
has the side vessel's radius at both ends, so it does not start as a sphere of the parent's
radius. Each vessel is simplified to fewer tubes within ``SIMPLIFY_MM`` (position plus radius).

The evaluation is a narrow band: space is cut into cells of ``BAND_CELL``^3 voxels, each tube is
splatted onto the cells within reach of it, and the tube's distance at a cell's centre bounds it
over the whole cell (each tube's distance is Lipschitz). Cells certainly inside or outside are
only classified; the cells near the surface are evaluated exactly, each against the few tubes
that can matter there.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import trimesh
from numpy.typing import ArrayLike, NDArray
from skimage.measure import marching_cubes

from vp3d.errors import InputError
from vp3d.tree import VesselTree

__all__ = ["BAND_CELL", "MAX_VOXELS", "SIMPLIFY_MM", "LumenBand", "lumen_band", "lumen_mesh",
           "lumen_sdf_mm"]

BAND_CELL = 4              # voxels per cell edge in the narrow band
MAX_VOXELS = 250_000_000   # larger grids are refused (the float32 grid alone would pass 1 GB)
SIMPLIFY_MM = 0.05         # vessels become tubes within this error (position + radius)
_CHUNK = 1 << 21           # (point, tube) pairs handled at once: bounds the temporaries
_FAR = 1e6                 # where the sentinel tube that pads candidate lists lies


class _Tubes(NamedTuple):
    """(E + 1,) tubes from a to a + ab, radius ra + s * dr; the last one is the sentinel."""

    a: NDArray[np.float64]
    ab: NDArray[np.float64]
    inv_len2: NDArray[np.float64]  # 0 for a sphere
    ra: NDArray[np.float64]
    dr: NDArray[np.float64]
    vessel: NDArray[np.int64]
    lip: NDArray[np.float64]       # Lipschitz constant of the tube's distance


class LumenBand(NamedTuple):
    """The field on a voxel grid in narrow-band form (see :func:`lumen_band`)."""

    state: NDArray[np.int8]      # per cell of BAND_CELL^3 voxels: -1 inside, +1 outside, 0 near
    voxels: NDArray[np.int64]    # (M, 3) indices of every voxel of the near cells
    sdf_mm: NDArray[np.float32]  # (M,) the field there


def _number(value: float, field: str, *, zero_ok: bool = False) -> float:
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise InputError(f"must be a number, got {value!r}", field=field) from None
    if not np.isfinite(value) or value < 0 or (value == 0 and not zero_ok):
        raise InputError(f"must be {'>= 0' if zero_ok else '> 0'} and finite, got {value:g}",
                         field=field)
    return value


def _vessel_of_node(tree: VesselTree) -> NDArray[np.int64]:
    par = tree.parents
    child = np.flatnonzero(par >= 0)
    widest = child[np.lexsort((child, -tree.radii_mm[child], par[child]))]
    first = np.ones(len(widest), bool)
    first[1:] = par[widest][1:] != par[widest][:-1]
    continues = np.zeros(len(par), bool)
    continues[widest[first]] = True
    vessel, count = np.zeros(len(par), np.int64), 0
    for v in np.argsort(tree.depth, kind="stable").tolist():
        if continues[v]:
            vessel[v] = vessel[par[v]]
        else:
            vessel[v], count = count, count + 1
    return vessel


def _simplify(p: NDArray, r: NDArray, tol: float) -> NDArray[np.int64]:
    """Douglas-Peucker on a tube: the nodes to keep so that position + radius error <= tol."""
    keep = np.zeros(len(p), bool)
    keep[[0, -1]] = True
    stack = [(0, len(p) - 1)]
    while stack:
        i, j = stack.pop()
        if j - i < 2:
            continue
        ab, q = p[j] - p[i], p[i + 1:j] - p[i]
        s = np.clip(q @ ab / max(ab @ ab, 1e-12), 0.0, 1.0)
        err = (np.linalg.norm(q - s[:, None] * ab, axis=1)
               + np.abs(r[i + 1:j] - (r[i] + s * (r[j] - r[i]))))
        m = i + 1 + int(np.argmax(err))
        if err[m - i - 1] > tol:
            keep[m] = True
            stack += [(i, m), (m, j)]
    return np.flatnonzero(keep)


def _tubes(tree: VesselTree) -> _Tubes:
    if not isinstance(tree, VesselTree):
        raise InputError(f"expected a VesselTree, got {type(tree).__name__}", field="tree")
    par, pts, radii = tree.parents, tree.points_mm, tree.radii_mm
    vessel_of = _vessel_of_node(tree)
    order = np.lexsort((tree.depth, vessel_of))
    bounds = np.flatnonzero(np.r_[True, np.diff(vessel_of[order]) != 0, True])
    ends, r_ends, vessel = [], [], []
    for v, (i, j) in enumerate(zip(bounds[:-1], bounds[1:], strict=True)):
        nodes = order[i:j]
        r = radii[nodes]
        if par[nodes[0]] >= 0:  # a side vessel starts at its parent node, with its own radius
            nodes, r = np.r_[par[nodes[0]], nodes], np.r_[r[0], r]
        keep = _simplify(pts[nodes], r, SIMPLIFY_MM)
        keep = np.r_[keep, keep] if len(keep) == 1 else keep  # a lone root: a sphere
        ends.append(np.stack([pts[nodes[keep[:-1]]], pts[nodes[keep[1:]]]], axis=1))
        r_ends.append(np.stack([r[keep[:-1]], r[keep[1:]]], axis=1))
        vessel.append(np.full(len(keep) - 1, v))
    ends, r_ends = np.concatenate(ends), np.concatenate(r_ends)
    # A cone steeper than 45 degrees lies inside the sphere at its wide end: using that sphere
    # keeps every tube's Lipschitz constant below sqrt(2).
    nested = np.abs(r_ends[:, 1] - r_ends[:, 0]) >= np.linalg.norm(ends[:, 1] - ends[:, 0], axis=1)
    wide = np.argmax(r_ends, axis=1)
    rows = np.flatnonzero(nested)
    ends[rows] = ends[rows, wide[rows]][:, None]
    r_ends[rows] = r_ends[rows, wide[rows]][:, None]
    ab = ends[:, 1] - ends[:, 0]
    len2 = (ab * ab).sum(1)
    inv = np.where(len2 > 0, 1.0 / np.maximum(len2, 1e-12), 0.0)
    dr = r_ends[:, 1] - r_ends[:, 0]
    pad = lambda x, v: np.concatenate([x, np.full((1,) + x.shape[1:], v)])  # noqa: E731
    return _Tubes(pad(ends[:, 0], _FAR), pad(ab, 0.0), pad(inv, 0.0), pad(r_ends[:, 0], 0.0),
                  pad(dr, 0.0), pad(np.concatenate(vessel), 0), pad(np.sqrt(1 + dr**2 * inv), 1.0))


def _distance(w: NDArray, ab: NDArray, inv: NDArray, ra: NDArray, dr: NDArray) -> NDArray:
    """Tube distances at offsets ``w = q - a`` (..., 3); the other arguments broadcast."""
    s = np.clip((w * ab).sum(-1) * inv, 0.0, 1.0)
    return np.linalg.norm(w - s[..., None] * ab, axis=-1) - (ra + s * dr)


def _smin_fold(values: NDArray, k: float) -> NDArray:
    """Polynomial smooth minimum over the last axis, folded in ascending order."""
    values = np.sort(values, axis=-1)
    out = values[..., 0]
    for j in range(1, values.shape[-1]):
        h = np.maximum(k - (values[..., j] - out), 0.0) / k
        out = out - h * h * (k / 4)
    return out


class _Cells(NamedTuple):
    start: NDArray[np.int64]      # (C + 1,) offsets of each cell's candidates
    tube: NDArray[np.int64]       # the candidates, by cell then vessel
    local: NDArray[np.int64]      # rank of the candidate's vessel within its cell
    n_vessels: NDArray[np.int64]  # (C,) vessels among each cell's candidates
    min_lb: NDArray[np.float64]   # (C,) lower bound over the cell of the least tube distance
    min_ub: NDArray[np.float64]   # (C,) upper bound of the same


def _splat(t: _Tubes, tubes: NDArray, origin: NDArray, cell_mm: float, shape: NDArray,
           reach: float) -> tuple[NDArray, NDArray]:
    """(tube, cell ijk) for every cell of ``shape`` within ``reach`` of a tube's bounding box."""
    a, b = t.a[tubes], t.a[tubes] + t.ab[tubes]
    grow = (np.maximum(t.ra[tubes], t.ra[tubes] + t.dr[tubes]) + reach)[:, None]
    lo = np.floor((np.minimum(a, b) - grow - origin) / cell_mm).astype(np.int64)
    hi = np.floor((np.maximum(a, b) + grow - origin) / cell_mm).astype(np.int64)
    keep = ((hi >= 0) & (lo < shape)).all(1)
    lo, hi = np.clip(lo, 0, shape - 1)[keep], np.clip(hi, 0, shape - 1)[keep]
    ext = hi - lo + 1
    count = ext.prod(1)
    which = np.repeat(np.arange(len(lo)), count)
    rank = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
    ey, ez = ext[which, 1], ext[which, 2]
    ijk = lo[which] + np.stack([rank // (ey * ez), (rank // ez) % ey, rank % ez], axis=1)
    return tubes[keep][which], ijk


def _cells(t: _Tubes, origin: NDArray, cell_mm: float, shape: NDArray, ids: NDArray,
           half_diag: float, reach: float, k: float) -> _Cells:
    """Candidate tubes of the cells ``ids`` (sorted flat indices into the cell grid ``shape``)."""
    e = len(t.a) - 1
    size = np.linalg.norm(t.ab[:e], axis=1) + 2 * (np.maximum(t.ra, t.ra + t.dr)[:e] + reach)
    batches = np.searchsorted(np.cumsum((size / cell_mm + 2) ** 3),
                              np.arange(0, ((size / cell_mm + 2) ** 3).sum(), _CHUNK))
    parts = []
    for lo, hi in zip(batches, np.r_[batches[1:], e], strict=True):
        tube, ijk = _splat(t, np.arange(lo, hi), origin, cell_mm, shape, reach)
        flat = (ijk[:, 0] * shape[1] + ijk[:, 1]) * shape[2] + ijk[:, 2]
        whole = len(ids) == shape.prod()  # every cell of the grid: a flat index is a position
        pos = flat if whole else np.minimum(np.searchsorted(ids, flat), len(ids) - 1)
        hit = ids[pos] == flat
        pos, tube, ijk = pos[hit], tube[hit], ijk[hit]
        d = _distance(origin + (ijk + 0.5) * cell_mm - t.a[tube], t.ab[tube], t.inv_len2[tube],
                      t.ra[tube], t.dr[tube])
        near = d - t.lip[tube] * half_diag <= reach
        parts.append((pos[near], tube[near], d[near]))
    pos, tube, d = (np.concatenate(x) for x in zip(*parts, strict=True))
    lb, ub = d - t.lip[tube] * half_diag, d + t.lip[tube] * half_diag
    min_lb, min_ub = np.full(len(ids), np.inf), np.full(len(ids), np.inf)
    np.minimum.at(min_lb, pos, lb)
    np.minimum.at(min_ub, pos, ub)
    # A tube k above the cell's best upper bound cannot change the smooth minimum anywhere in it.
    useful = lb <= min_ub[pos] + k
    pos, tube = pos[useful], tube[useful]
    order = np.lexsort((t.vessel[tube], pos))
    pos, tube = pos[order], tube[order]
    vessel = t.vessel[tube]
    new_cell, new_vessel = np.ones(len(pos), bool), np.ones(len(pos), bool)
    new_cell[1:] = pos[1:] != pos[:-1]
    new_vessel[1:] = new_cell[1:] | (vessel[1:] != vessel[:-1])
    group = np.cumsum(new_vessel)
    local = group - np.maximum.accumulate(np.where(new_cell, group, 0))
    n_vessels = np.zeros(len(ids), np.int64)
    np.maximum.at(n_vessels, pos, local + 1)
    start = np.searchsorted(pos, np.arange(len(ids) + 1))
    return _Cells(start, tube, local, n_vessels, min_lb, min_ub)


def _evaluate(t: _Tubes, c: _Cells, cell_of: NDArray, q: NDArray, centre: NDArray,
              k: float) -> NDArray[np.float32]:
    """The field at points ``q`` (G, P, 3); group g lies in cell ``cell_of[g]`` of ``centre``."""
    count, nv = np.diff(c.start)[cell_of], c.n_vessels[cell_of]
    order = np.lexsort((count, nv))  # similar groups together: little padding
    out = np.empty(q.shape[:2], np.float32)
    i, p = 0, q.shape[1]
    while i < len(order):
        g = order[i:i + max(1, _CHUNK // (p * int(count[order[i]])))]
        fits = np.maximum.accumulate(count[g]) * np.arange(1, len(g) + 1) * p <= _CHUNK
        g = g[:max(1, int(fits.sum()))]
        width, g_nv = int(count[g].max()), int(nv[g].max())
        valid = np.arange(width) < count[g][:, None]
        slot = np.where(valid, c.start[cell_of[g]][:, None] + np.arange(width), 0)
        tube = np.where(valid, c.tube[slot], len(t.a) - 1)
        local = np.where(valid, c.local[slot], 0)[:, None]
        # Coordinates relative to the cell centre keep float32 exact to ~1e-5 mm.
        a = (t.a[tube] - centre[g][:, None]).astype(np.float32)
        w = (q[g] - centre[g][:, None]).astype(np.float32)[:, :, None] - a[:, None]
        d = _distance(w, *(x[tube].astype(np.float32)[:, None] for x in t[1:5]))
        if g_nv == 1:
            out[g] = d.min(-1)
        else:
            per = np.stack([np.where(local == j, d, np.inf).min(-1) for j in range(g_nv)], -1)
            out[g] = _smin_fold(per, k) if k > 0 else per.min(-1)
        i += len(g)
    return out


def lumen_band(tree: VesselTree, origin_mm: ArrayLike, spacing_mm: float, shape: ArrayLike, *,
               level_mm: float, blend_mm: float = 2.0) -> LumenBand:
    """The field on the voxel grid ``origin_mm + spacing_mm * (i, j, k)`` (mm).

    ``shape`` must be a multiple of ``BAND_CELL`` on every axis. Cells where the field is
    certainly below ``-level_mm`` get state -1, certainly above ``+level_mm`` state +1; every
    voxel of the other cells is listed with its exact value.
    """
    t = _tubes(tree)
    s, k = _number(spacing_mm, "spacing_mm"), _number(blend_mm, "blend_mm", zero_ok=True)
    level = _number(level_mm, "level_mm")
    shape = np.asarray(shape, np.int64)
    if shape.shape != (3,) or (shape <= 0).any() or (shape % BAND_CELL).any():
        raise InputError(f"must be 3 positive multiples of {BAND_CELL}, got {shape.tolist()}",
                         field="shape")
    if shape.prod() > MAX_VOXELS:
        raise InputError(f"the grid would hold {shape.prod():,} voxels (limit {MAX_VOXELS:,}); "
                         "use a coarser spacing", field="spacing_mm")
    origin, ncell = np.asarray(origin_mm, np.float64), shape // BAND_CELL
    half = np.sqrt(3.0) * (BAND_CELL - 1) / 2 * s
    # The fold of smooth minima lies below the plain minimum by less than k (for < ~10 vessels
    # meeting at one point); a tube farther than `reach` from a cell cannot matter there.
    reach = level + 2 * k + 2 * t.lip.max() * half
    c = _cells(t, origin - s / 2, BAND_CELL * s, ncell, np.arange(ncell.prod()), half, reach, k)
    state = np.where(c.min_ub < -level, -1, np.where(c.min_lb - k > level, 1, 0))
    near = np.flatnonzero(state == 0)
    cijk = np.stack(np.unravel_index(near, ncell), axis=1)
    offsets = np.stack(np.meshgrid(*[np.arange(BAND_CELL)] * 3, indexing="ij"), -1)
    voxels = cijk[:, None] * BAND_CELL + offsets.reshape(-1, 3)
    centre = origin + s * (cijk * BAND_CELL + (BAND_CELL - 1) / 2)
    values = _evaluate(t, c, near, origin + s * voxels, centre, k)
    return LumenBand(state.reshape(ncell).astype(np.int8), voxels.reshape(-1, 3),
                     values.reshape(-1))


def lumen_sdf_mm(tree: VesselTree, query_xyz_mm: ArrayLike, *, blend_mm: float = 2.0,
                 far_mm: float = 10.0) -> NDArray[np.float64]:
    """The lumen field (see the module docstring) at points (M, 3) in mm: negative inside.

    Exact inside the lumen and up to ``far_mm`` outside it; farther points read ``far_mm`` (a
    truncated signed distance). Raises :class:`InputError` for bad points or arguments.
    """
    t = _tubes(tree)
    k, far = _number(blend_mm, "blend_mm", zero_ok=True), _number(far_mm, "far_mm")
    q = np.asarray(query_xyz_mm, np.float64)
    if q.ndim != 2 or q.shape[1] != 3 or not np.isfinite(q).all():
        raise InputError(f"expected finite points of shape (M, 3), got {q.shape}",
                         field="query_xyz_mm")
    out = np.full(len(q), far)
    if len(q) == 0:
        return out
    cell_mm, origin = 3.0, q.min(0)
    ijk = np.floor((q - origin) / cell_mm).astype(np.int64)
    shape = ijk.max(0) + 1
    ids, cell_of = np.unique((ijk[:, 0] * shape[1] + ijk[:, 1]) * shape[2] + ijk[:, 2],
                             return_inverse=True)
    half = np.sqrt(3.0) / 2 * cell_mm
    c = _cells(t, origin, cell_mm, shape, ids, half, far + 2 * k + 2 * t.lip.max() * half, k)
    sel = np.flatnonzero(c.min_lb[cell_of] - k <= far)
    centre = origin + (np.stack(np.unravel_index(ids[cell_of[sel]], shape), 1) + 0.5) * cell_mm
    values = _evaluate(t, c, cell_of[sel], q[sel][:, None], centre, k)[:, 0]
    out[sel] = np.minimum(values, far)
    return out


def lumen_mesh(tree: VesselTree, *, spacing_mm: float = 0.8,
               blend_mm: float = 2.0) -> trimesh.Trimesh:
    """The lumen surface in mm: the zero level set of the field, by marching cubes.

    The grid has ``spacing_mm`` voxels and a margin outside the lumen, so the surface is closed
    (the field rounds the vessel ends); faces point outward, and a connected tree gives one
    connected, watertight surface without internal faces (one scalar field, one level set).
    Raises :class:`InputError` for a non-positive spacing, a negative blend, or a grid of more
    than ``MAX_VOXELS`` voxels.
    """
    t = _tubes(tree)
    s, k = _number(spacing_mm, "spacing_mm"), _number(blend_mm, "blend_mm", zero_ok=True)
    r, pad = tree.radii_mm[:, None], k + 2 * s  # the tubes lie within the nodes' spheres
    origin = (tree.points_mm - r).min(0) - pad
    shape = np.ceil(((tree.points_mm + r).max(0) + pad - origin) / s).astype(np.int64) + 1
    shape = -(-shape // BAND_CELL) * BAND_CELL
    level = 1.01 * s * float(t.lip.max())  # both voxels of a sign change lie within it
    band = lumen_band(tree, origin, s, shape, level_mm=level, blend_mm=k)
    grid = np.empty(tuple(shape), np.float32)
    n = shape // BAND_CELL
    cells = grid.reshape(n[0], BAND_CELL, n[1], BAND_CELL, n[2], BAND_CELL)
    cells[...] = (2 * level * band.state)[:, None, :, None, :, None]
    # A voxel exactly on the level set would put several vertices on one point (degenerate,
    # non-manifold faces): move it off by a thousandth of a voxel.
    eps = 1e-3 * s
    grid[tuple(band.voxels.T)] = np.where(np.abs(band.sdf_mm) < eps, eps, band.sdf_mm)
    verts, faces, _, _ = marching_cubes(grid, level=0.0, spacing=(s, s, s))
    del grid, cells
    mesh = trimesh.Trimesh(verts + origin, faces, process=True)
    if mesh.volume < 0:
        mesh.invert()
    return mesh

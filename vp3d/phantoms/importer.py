"""Bring your own anatomy: a phantom from a lumen mesh plus 3D Slicer centerline markups, or
from the mesh alone.

With markups, they give the tree (merged, rooted at the entry, see :mod:`vp3d.phantoms.markups`)
and the mesh gives the walls; every curve end other than the entry becomes a named target. A mesh
alone is voxelized (:func:`voxelize_mesh`) and its centerline tree extracted by the CTA
mapping module (:func:`vp3d.perception.mapping.map_mask`); every tree end other than the root
becomes a target ``end_1``, ``end_2``, ... Either way one AP view centred on the tree is added;
tasks are left for the user to write into ``phantom.json``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import trimesh
from numpy.typing import NDArray

from vp3d.errors import InputError
from vp3d.geometry import CarmView
from vp3d.phantoms.folder import load_mesh
from vp3d.phantoms.markups import merge_curves, read_markups
from vp3d.phantoms.phantom import Entry, Phantom
from vp3d.tree import VesselTree

__all__ = ["ImportReport", "MeshVoxels", "import_phantom", "voxelize_mesh"]

# The bounding box of the centerlines must lie inside the mesh's, up to this margin.
_BBOX_MARGIN_MM = 5.0
# A mesh alone: the voxel grid's bounding box holds at most about this many voxels (memory and
# time), at a pitch of at least this.
_MAX_VOXELS = 10_000_000
_MIN_PITCH_MM = 0.25
# Mesh pieces with fewer faces than this fraction of the largest piece are dropped as debris.
_DEBRIS_FRACTION = 0.01


@dataclass(frozen=True)
class ImportReport:
    """What the importer did, for the user to read."""

    phantom: Phantom
    notes: tuple[str, ...]


class MeshVoxels(NamedTuple):
    """A mesh on a voxel grid. ``lumen``: the vessel lumen (bool, indexed i, j, k);
    ``voxel_to_mm`` (4, 4): voxel index -> the mesh's coordinates; ``is_wall``: the mesh was
    read as a vessel wall (two sheets), so ``lumen`` is the space the wall encloses."""

    lumen: NDArray[np.bool_]
    voxel_to_mm: NDArray[np.float64]
    is_wall: bool


def _ray_counts(triangles: NDArray, origin: NDArray, pitch: float, shape: NDArray,
                axis: int) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """Along rays parallel to ``axis`` through the voxel centres: per voxel, whether an odd
    number of surface crossings lies before it (inside a closed surface) and whether an even
    number, at least two, lies on each side (enclosed between two sheets)."""
    u, v = (a for a in range(3) if a != axis)
    p = (triangles - origin) / pitch
    # The rays are shifted by a tiny irrational fraction of a voxel so that none runs exactly
    # through a shared edge or vertex (which would count one crossing twice).
    pu, pv, pw = p[..., u] - 1.3e-4, p[..., v] - 1.7e-4, p[..., axis]
    u0, v0 = np.ceil(pu.min(1)).astype(np.int64), np.ceil(pv.min(1)).astype(np.int64)
    nu = np.maximum(np.floor(pu.max(1)).astype(np.int64) - u0 + 1, 0)
    nv = np.maximum(np.floor(pv.max(1)).astype(np.int64) - v0 + 1, 0)
    counts = nu * nv  # the rays through each triangle's bounding box
    tri = np.repeat(np.arange(len(p)), counts)
    local = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    cu, cv = u0[tri] + local // nv[tri], v0[tri] + local % nv[tri]
    au, av, aw = pu[tri], pv[tri], pw[tri]

    def edge(i: int, j: int) -> NDArray:
        return (au[:, j] - au[:, i]) * (cv - av[:, i]) - (av[:, j] - av[:, i]) * (cu - au[:, i])

    e0, e1, e2 = edge(1, 2), edge(2, 0), edge(0, 1)
    area = e0 + e1 + e2
    hit = ((((e0 >= 0) & (e1 >= 0) & (e2 >= 0)) | ((e0 <= 0) & (e1 <= 0) & (e2 <= 0)))
           & (np.abs(area) > 1e-12))
    w = (e0 * aw[:, 0] + e1 * aw[:, 1] + e2 * aw[:, 2])[hit] / area[hit]
    first_after = np.clip(np.floor(w).astype(np.int64) + 1, 0, shape[axis])
    cross = np.zeros((shape[u], shape[v], shape[axis] + 1), np.uint16)
    np.add.at(cross, (cu[hit], cv[hit], first_after), 1)
    before = np.cumsum(cross[..., :-1], axis=2, dtype=np.uint16)
    after = cross.sum(axis=2, dtype=np.uint16)[..., None] - before
    odd = (before & 1).astype(bool)
    enclosed = ~odd & (before >= 2) & (after >= 2)
    back = [u, v, axis]
    return np.moveaxis(odd, [0, 1, 2], back), np.moveaxis(enclosed, [0, 1, 2], back)


def voxelize_mesh(mesh: trimesh.Trimesh, pitch_mm: float) -> MeshVoxels:
    """The lumen of a vessel mesh on a grid of ``pitch_mm`` voxels (mesh units, mm).

    Rays along x, y and z through every voxel centre count surface crossings; a voxel is
    *inside* when at least two of the three axes see an odd count before it (a majority vote,
    so a hole in a surface that is not watertight only spoils the rays through it), *enclosed*
    when at least two axes see an even count of two or more on both sides. A lumen surface gives
    inside voxels and next to no enclosed ones. A vessel wall (inner and outer sheet, as meshes
    for 3D-printed phantoms are) gives a thin inside shell and the lumen as the enclosed space,
    open where the tubes end: the mesh is read as a wall when the enclosed voxels outnumber a
    fifth of the inside ones.
    """
    lo = mesh.bounds[0] - 2 * pitch_mm
    shape = np.ceil((mesh.bounds[1] + 2 * pitch_mm - lo) / pitch_mm).astype(np.int64) + 1
    triangles = np.asarray(mesh.triangles, np.float64)
    inside = np.zeros(tuple(shape), np.uint8)
    enclosed = np.zeros(tuple(shape), np.uint8)
    for axis in range(3):
        odd, between = _ray_counts(triangles, lo, pitch_mm, shape, axis)
        inside += odd
        enclosed += between
    solid, hollow = inside >= 2, enclosed >= 2
    is_wall = bool(hollow.sum() > 0.2 * solid.sum())
    transform = np.eye(4)
    transform[:3, :3] *= pitch_mm
    transform[:3, 3] = lo
    return MeshVoxels(lumen=hollow if is_wall else solid, voxel_to_mm=transform, is_wall=is_wall)


def _mesh_in_mm(mesh: trimesh.Trimesh, path: Path, centerline_extent_mm: float,
                notes: list[str]) -> trimesh.Trimesh:
    """Detect a mesh written in metres (as many STL exports are) and scale it to mm."""
    extent = float(np.ptp(mesh.vertices, axis=0).max())
    if extent < 2.0 < centerline_extent_mm:
        notes.append(f"{path.name}: extent {extent:.3f} looks like metres; scaled by 1000 to mm")
        mesh = mesh.copy()
        mesh.apply_scale(1000.0)
    return mesh


def import_phantom(mesh_path: str | Path, centerline_paths: Sequence[str | Path], *,
                   entry: str | Sequence[float] | None = None, name: str | None = None,
                   snap_mm: float = 1.0, voxel_mm: float | None = None) -> ImportReport:
    """A phantom from ``mesh_path`` (STL/OBJ/PLY) and one or more ``.mrk.json`` files, or from
    the mesh alone when ``centerline_paths`` is empty.

    With markups, ``entry`` is a curve end ("NAME", "NAME:start", "NAME:end") or a point in mm;
    by default the start of the first curve. A mesh alone takes ``entry`` as a point in mm (in
    the mesh's frame after unit scaling, read as LPS), by default the lowest-z end of the
    extracted tree (the inferior end of an aorta/iliac in LPS); ``voxel_mm`` sets the voxel
    pitch (default: the finest pitch, at least 0.25 mm, whose grid holds at most about 10
    million voxels; 0.65 mm for a 14 x 23 x 7 cm abdominal aorta).
    Raises InputError naming the file and field on any problem, including a mesh that gives no
    usable tree.
    """
    mesh_path = Path(mesh_path)
    if not centerline_paths:
        return _import_mesh_alone(mesh_path, entry=entry, name=name, voxel_mm=voxel_mm)
    curves = [c for p in centerline_paths for c in read_markups(p)]
    if not curves:
        raise InputError("no curve markups found", field="--centerlines")
    entry_spec = curves[0].name if entry is None else entry
    tree = merge_curves(curves, entry=entry_spec, snap_mm=snap_mm)
    notes: list[str] = [f"merged {len(curves)} curves into {len(tree)} nodes, "
                        f"{len(tree.bifurcations)} bifurcations"
                        + (f", {len(tree.loop_edges)} loop edges" if tree.has_loops else "")]
    pts = tree.points_mm
    mesh = _mesh_in_mm(load_mesh(mesh_path), mesh_path, float(np.ptp(pts, axis=0).max()), notes)
    lo, hi = mesh.bounds
    if (pts.min(0) < lo - _BBOX_MARGIN_MM).any() or (pts.max(0) > hi + _BBOX_MARGIN_MM).any():
        raise InputError("the centerlines leave the mesh's bounding box (different units or "
                         "coordinate systems? markups are read as LPS mm)", file=mesh_path)

    root = tree.root
    targets: dict[str, np.ndarray] = {}
    for curve in curves:
        for end in (curve.points_mm[0], curve.points_mm[-1]):
            node = int(tree.nearest_node(end))
            if node != root and len(tree.children(node)) == 0:
                targets.setdefault(curve.name, pts[node])
    source = (f"imported from {mesh_path.name} and "
              f"{', '.join(Path(p).name for p in centerline_paths)}")
    return _report(tree, mesh, targets, name or mesh_path.stem, source, notes)


def _report(tree: VesselTree, mesh: trimesh.Trimesh, targets: dict[str, np.ndarray], name: str,
            source: str, notes: list[str]) -> ImportReport:
    """The phantom (entry at the root, one AP view framing the tree) and the notes."""
    pts, root = tree.points_mm, tree.root
    child = int(tree.children(root)[0])
    centre = tuple(float(x) for x in np.round((pts.min(0) + pts.max(0)) / 2, 1))
    extent = float(np.ptp(pts[:, [0, 2]], axis=0).max())
    # Choose the detector pitch so that the AP view frames the whole tree with a 10 % margin.
    view = CarmView(isocenter_mm=centre,
                    pixel_mm=round(max(extent * 1.1 * 1100.0 / 800.0 / 512, 0.1), 3))
    phantom = Phantom(
        name=name, tree=tree,
        entry=Entry(point_mm=pts[root], direction=pts[child] - pts[root]),
        targets=targets, views={"ap": view}, tasks={}, source=source, lumen_mesh=mesh)
    notes.append(f"targets: {', '.join(sorted(targets)) or 'none'}; add tasks to phantom.json")
    return ImportReport(phantom=phantom, notes=tuple(notes))


def _main_pieces(mesh: trimesh.Trimesh, notes: list[str], path: Path) -> trimesh.Trimesh:
    """The mesh without debris: pieces far smaller than the largest one."""
    merged = mesh.copy()
    merged.merge_vertices()
    pieces = merged.split(only_watertight=False)
    if len(pieces) <= 1:
        return merged
    largest = max(len(p.faces) for p in pieces)
    kept = [p for p in pieces if len(p.faces) >= _DEBRIS_FRACTION * largest]
    dropped = len(pieces) - len(kept)
    if dropped:
        faces = len(merged.faces) - sum(len(p.faces) for p in kept)
        notes.append(f"{path.name}: {len(pieces)} pieces; dropped {dropped} small ones "
                     f"({faces} faces) before voxelizing")
    return trimesh.util.concatenate(kept)


def _entry_point(entry: str | Sequence[float] | None) -> np.ndarray | None:
    if entry is None:
        return None
    if isinstance(entry, str):
        raise InputError(f"a mesh alone has no named curve ends; give the entry as x,y,z in mm, "
                         f"got {entry!r}", field="--entry")
    point = np.asarray(entry, np.float64)
    if point.shape != (3,) or not np.isfinite(point).all():
        raise InputError("expected three finite numbers x,y,z in mm", field="--entry")
    return point


def _import_mesh_alone(mesh_path: Path, *, entry: str | Sequence[float] | None,
                       name: str | None, voxel_mm: float | None) -> ImportReport:
    from vp3d.perception.mapping import map_mask

    entry_mm = _entry_point(entry)
    notes: list[str] = []
    # A vessel tree is never under 2 mm across, so a mesh that small was written in metres.
    mesh = _mesh_in_mm(load_mesh(mesh_path), mesh_path, float("inf"), notes)
    body = _main_pieces(mesh, notes, mesh_path)
    if voxel_mm is None:
        volume_mm3 = float(np.prod(np.ptp(body.vertices, axis=0)))
        voxel_mm = max(float(np.cbrt(volume_mm3 / _MAX_VOXELS)), _MIN_PITCH_MM)
        voxel_mm = float(np.ceil(voxel_mm * 20) / 20)  # to 0.05 mm
    elif (isinstance(voxel_mm, bool) or not isinstance(voxel_mm, (int, float))
          or not np.isfinite(voxel_mm) or voxel_mm <= 0):
        raise InputError(f"must be a positive number, got {voxel_mm!r}", field="voxel_mm")
    grid = voxelize_mesh(body, voxel_mm)
    kind = ("a vessel wall (inner and outer surface): the lumen is the space it encloses"
            if grid.is_wall else "a lumen surface")
    notes.append(f"voxelized at {voxel_mm:g} mm into {grid.lumen.shape} voxels; read as {kind}")
    try:
        tree = map_mask(grid.lumen, grid.voxel_to_mm, entry_mm)
    except InputError as exc:
        field = "--entry" if exc.field == "entry_mm" else exc.field
        raise InputError(f"no usable vessel tree from the mesh alone: {exc.problem}",
                         file=mesh_path, field=field) from None
    if len(tree.leaves) == 0 or len(tree.children(tree.root)) == 0:
        raise InputError("no usable vessel tree from the mesh alone: the centerline has no end "
                         "besides the root", file=mesh_path)
    notes.append(f"extracted {len(tree)} nodes, {len(tree.bifurcations)} bifurcations, "
                 f"{len(tree.leaves)} ends; root at "
                 f"{np.round(tree.points_mm[tree.root], 1).tolist()} mm")
    leaves = tree.leaves
    targets = {f"end_{k + 1}": tree.points_mm[v] for k, v in enumerate(leaves.tolist())}
    return _report(tree, mesh, targets, name or mesh_path.stem,
                   f"imported from {mesh_path.name} alone (centerlines by vp3d's mapping)", notes)

"""Bring your own anatomy: a phantom from a lumen mesh plus 3D Slicer centerline markups.

The markups give the tree (merged, rooted at the entry, see :mod:`vp3d.phantoms.markups`); the
mesh gives the walls. Every curve end other than the entry becomes a named target, and one AP
view centred on the tree is added; tasks are left for the user to write into ``phantom.json``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from vp3d.errors import InputError
from vp3d.geometry import CarmView
from vp3d.phantoms.folder import load_mesh
from vp3d.phantoms.markups import merge_curves, read_markups
from vp3d.phantoms.phantom import Entry, Phantom

__all__ = ["ImportReport", "import_phantom"]

# The bounding box of the centerlines must lie inside the mesh's, up to this margin.
_BBOX_MARGIN_MM = 5.0


@dataclass(frozen=True)
class ImportReport:
    """What the importer did, for the user to read."""

    phantom: Phantom
    notes: tuple[str, ...]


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
                   snap_mm: float = 1.0) -> ImportReport:
    """A phantom from ``mesh_path`` (STL/OBJ/PLY) and one or more ``.mrk.json`` files.

    ``entry`` is a curve end ("NAME", "NAME:start", "NAME:end") or a point in mm; by default the
    start of the first curve. Raises InputError naming the file and field on any problem.
    """
    mesh_path = Path(mesh_path)
    if not centerline_paths:
        raise InputError("a mesh alone cannot be imported yet: the CTA mapping module that "
                         "extracts centerlines from a mesh is not built; give --centerlines "
                         "FILE.mrk.json", field="--centerlines")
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
    child = int(tree.children(root)[0])
    targets: dict[str, np.ndarray] = {}
    for curve in curves:
        for end in (curve.points_mm[0], curve.points_mm[-1]):
            node = int(tree.nearest_node(end))
            if node != root and len(tree.children(node)) == 0:
                targets.setdefault(curve.name, pts[node])
    centre = tuple(float(x) for x in np.round((pts.min(0) + pts.max(0)) / 2, 1))
    extent = float(np.ptp(pts[:, [0, 2]], axis=0).max())
    # Choose the detector pitch so that the AP view frames the whole tree with a 10 % margin.
    view = CarmView(isocenter_mm=centre,
                    pixel_mm=round(max(extent * 1.1 * 1100.0 / 800.0 / 512, 0.1), 3))
    phantom = Phantom(
        name=name or mesh_path.stem, tree=tree,
        entry=Entry(point_mm=pts[root], direction=pts[child] - pts[root]),
        targets=targets, views={"ap": view}, tasks={},
        source=f"imported from {mesh_path.name} and "
               f"{', '.join(Path(p).name for p in centerline_paths)}",
        lumen_mesh=mesh)
    notes.append(f"targets: {', '.join(sorted(targets)) or 'none'}; add tasks to phantom.json")
    return ImportReport(phantom=phantom, notes=tuple(notes))

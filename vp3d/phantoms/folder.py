"""Reading and writing the phantom folder format.

```
phantom.json     {"name", "units": "mm", "entry": {"point": [x,y,z], "direction": [dx,dy,dz]},
                  "targets": {"NAME": [x,y,z]}, "views": {"NAME": {CarmView fields}},
                  "tasks": {"1": {"name", "target", "view"}}, "source": "..."}
centerline.json  {"points_mm": [[x,y,z],...], "parents": [int, -1 for root], "radii_mm": [...],
                  "loop_edges": [[i, j], ...] (optional)}
lumen.stl|obj|ply  lumen surface in mm (optional: built from the centerline when absent)
```

Every problem raises :class:`~vp3d.errors.InputError` naming the file and the field. Writing is
atomic: the folder appears complete or not at all.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from dataclasses import fields
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from vp3d.errors import InputError
from vp3d.geometry import CarmView
from vp3d.jsonfile import read_json
from vp3d.phantoms.phantom import Entry, Phantom, Task
from vp3d.tree import VesselTree

__all__ = ["load_phantom", "save_phantom", "load_mesh", "MESH_NAMES"]

MESH_NAMES = ("lumen.stl", "lumen.obj", "lumen.ply")
_VIEW_FIELDS = {f.name for f in fields(CarmView)}


def _require(obj: Any, key: str, kind: type | tuple[type, ...], where: str) -> Any:
    if not isinstance(obj, dict) or key not in obj:
        raise InputError("missing", field=f"{where}{key}")
    value = obj[key]
    if not isinstance(value, kind) or isinstance(value, bool):
        names = kind.__name__ if isinstance(kind, type) else "/".join(k.__name__ for k in kind)
        raise InputError(f"must be a {names}, got {type(value).__name__}", field=f"{where}{key}")
    return value


def _parse_view(name: str, spec: Any) -> CarmView:
    where = f"views.{name}"
    if not isinstance(spec, dict):
        raise InputError("must be an object", field=where)
    unknown = set(spec) - _VIEW_FIELDS
    if unknown:
        raise InputError(f"unknown keys {sorted(unknown)} (known: {sorted(_VIEW_FIELDS)})",
                         field=where)
    spec = dict(spec)
    if isinstance(spec.get("size_px"), list):
        spec["size_px"] = tuple(spec["size_px"])
    if isinstance(spec.get("isocenter_mm"), list):
        spec["isocenter_mm"] = tuple(spec["isocenter_mm"])
    try:
        return CarmView(**spec)
    except InputError as exc:
        raise exc.at(field=where) from None
    except (TypeError, ValueError) as exc:
        raise InputError(str(exc), field=where) from None


def _load_tree(path: Path) -> VesselTree:
    data = read_json(path)
    try:
        if not isinstance(data, dict):
            raise InputError("must be a JSON object")
        for key in ("points_mm", "parents", "radii_mm"):
            _require(data, key, list, "")
        try:
            points = np.asarray(data["points_mm"], dtype=np.float64)
            parents = np.asarray(data["parents"], dtype=np.float64)
            radii = np.asarray(data["radii_mm"], dtype=np.float64)
            loops = np.asarray(data.get("loop_edges", []), dtype=np.int64).reshape(-1, 2)
        except (TypeError, ValueError) as exc:
            raise InputError(f"non-numeric or ragged values ({exc})") from None
        return VesselTree(points, parents, radii, loop_edges=loops)
    except InputError as exc:
        raise exc.at(file=path) from None


def load_mesh(path: Path) -> trimesh.Trimesh:
    """A surface mesh (STL/OBJ/PLY); InputError if unreadable, empty or not finite."""
    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as exc:  # trimesh raises many kinds on a corrupt file
        raise InputError(f"cannot read mesh: {exc}", file=path) from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise InputError("mesh has no faces", file=path)
    if not np.isfinite(mesh.vertices).all():
        raise InputError("mesh has NaN or infinite vertices", file=path)
    return mesh


def load_phantom(path: str | Path) -> Phantom:
    """Load a phantom folder (or its ``phantom.json``); raises InputError on any problem."""
    folder = Path(path)
    if folder.is_file() and folder.name == "phantom.json":
        folder = folder.parent
    if not folder.is_dir():
        raise InputError("not a phantom folder (no such directory)", file=folder)
    meta_path = folder / "phantom.json"
    meta = read_json(meta_path)
    tree = _load_tree(folder / "centerline.json")
    mesh_path = next((folder / n for n in MESH_NAMES if (folder / n).exists()), None)
    mesh = None if mesh_path is None else load_mesh(mesh_path)
    try:
        if not isinstance(meta, dict):
            raise InputError("must be a JSON object")
        name = _require(meta, "name", str, "")
        units = _require(meta, "units", str, "")
        if units != "mm":
            raise InputError(f"only 'mm' is supported, got {units!r}", field="units")
        entry_spec = _require(meta, "entry", dict, "")
        entry = Entry(point_mm=_require(entry_spec, "point", list, "entry."),
                      direction=_require(entry_spec, "direction", list, "entry."))
        targets = _require(meta, "targets", dict, "") if "targets" in meta else {}
        views = {str(k): _parse_view(str(k), v)
                 for k, v in (_require(meta, "views", dict, "") if "views" in meta else {}).items()}
        tasks = {}
        for key, spec in (_require(meta, "tasks", dict, "") if "tasks" in meta else {}).items():
            if not str(key).isdigit():
                raise InputError(f"task keys must be integers, got {key!r}", field="tasks")
            tasks[int(key)] = Task(name=_require(spec, "name", str, f"tasks.{key}."),
                                   target=_require(spec, "target", str, f"tasks.{key}."),
                                   view=_require(spec, "view", str, f"tasks.{key}."))
        source = meta.get("source", "")
        return Phantom(name=name, tree=tree, entry=entry, targets=targets, views=views,
                       tasks=tasks, source=str(source), lumen_mesh=mesh)
    except InputError as exc:
        raise exc.at(file=meta_path) from None


def phantom_json(phantom: Phantom) -> dict:
    """The ``phantom.json`` content of a phantom."""
    return {
        "name": phantom.name,
        "units": "mm",
        "entry": {"point": phantom.entry.point_mm.tolist(),
                  "direction": phantom.entry.direction.tolist()},
        "targets": {k: v.tolist() for k, v in phantom.targets.items()},
        "views": {k: v.to_json() for k, v in phantom.views.items()},
        "tasks": {str(k): {"name": t.name, "target": t.target, "view": t.view}
                  for k, t in sorted(phantom.tasks.items())},
        "source": phantom.source,
    }


def centerline_json(tree: VesselTree) -> dict:
    """The ``centerline.json`` content of a tree."""
    data = {"points_mm": tree.points_mm.round(6).tolist(), "parents": tree.parents.tolist(),
            "radii_mm": tree.radii_mm.round(6).tolist()}
    if tree.has_loops:
        data["loop_edges"] = tree.loop_edges.tolist()
    return data


def save_phantom(phantom: Phantom, out: str | Path, *, with_lumen: bool = True,
                 overwrite: bool = False) -> Path:
    """Write ``phantom`` as a folder at ``out`` (atomically); returns the folder.

    ``with_lumen`` writes ``lumen.stl`` (building the mesh if the phantom has none yet). An
    existing non-empty ``out`` is an error unless ``overwrite``.
    """
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())) and not overwrite:
        raise InputError("already exists and is not empty (choose another --out)", file=out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        (tmp / "phantom.json").write_text(json.dumps(phantom_json(phantom), indent=1))
        (tmp / "centerline.json").write_text(json.dumps(centerline_json(phantom.tree)))
        if with_lumen:
            phantom.lumen.export(tmp / "lumen.stl")
        if out.exists():
            shutil.rmtree(out)
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out

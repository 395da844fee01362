"""The phantom: a vessel anatomy with its entry, named targets, C-arm views and tasks.

A :class:`Phantom` is what a benchmark task needs to know about the anatomy: the centerline tree,
the lumen surface (for the simulator's walls), where the wire enters, the named destinations, the
C-arm views and the numbered tasks that pair a target with a view. It is validated at
construction: the entry and every target must lie inside the lumen and every task must name a
known target and view.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from functools import cached_property
from types import MappingProxyType

import numpy as np
import trimesh
from numpy.typing import ArrayLike, NDArray

from vp3d.errors import InputError
from vp3d.geometry import Camera, CarmView
from vp3d.tree import VesselTree

__all__ = ["Entry", "Task", "Phantom", "LUMEN_TOLERANCE_MM"]

# A point counts as inside the lumen if it lies within this distance outside the tubular model
# (the tubes' smooth union at junctions is slightly wider than either tube).
LUMEN_TOLERANCE_MM = 0.5


def _vec3(value: ArrayLike, field_name: str) -> NDArray[np.float64]:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"must be three numbers, got {value!r}", field=field_name) from None
    if arr.shape != (3,) or not np.isfinite(arr).all():
        raise InputError(f"must be three finite numbers, got {value!r}", field=field_name)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class Entry:
    """Where the wire enters the anatomy: a point (mm) and a unit direction into the vessel."""

    point_mm: NDArray[np.float64]
    direction: NDArray[np.float64]

    def __post_init__(self) -> None:
        object.__setattr__(self, "point_mm", _vec3(self.point_mm, "entry.point"))
        d = _vec3(self.direction, "entry.direction")
        norm = float(np.linalg.norm(d))
        if norm < 1e-9:
            raise InputError("must not be zero", field="entry.direction")
        d = d / norm
        d.setflags(write=False)
        object.__setattr__(self, "direction", d)


@dataclass(frozen=True)
class Task:
    """A benchmark task: reach the target ``target`` (a name in ``Phantom.targets``) under the
    C-arm view ``view`` (a name in ``Phantom.views``). ``name`` is for people."""

    name: str
    target: str
    view: str


@dataclass(frozen=True, eq=False)
class Phantom:
    """A vessel anatomy for navigation (see :mod:`vp3d.phantoms` for the folder format).

    ``lumen`` is the surface mesh in mm; when none is given it is built from the tree on first
    use by ``lumen_factory`` (the smooth union of the tree's tubes by default).
    """

    name: str
    tree: VesselTree
    entry: Entry
    targets: Mapping[str, NDArray[np.float64]]
    views: Mapping[str, CarmView]
    tasks: Mapping[int, Task] = field(default_factory=dict)
    source: str = ""
    lumen_mesh: trimesh.Trimesh | None = None
    lumen_factory: Callable[[VesselTree], trimesh.Trimesh] | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name.strip():
            raise InputError("must be a non-empty string", field="name")
        targets = {str(k): _vec3(v, f"targets.{k}") for k, v in dict(self.targets).items()}
        object.__setattr__(self, "targets", MappingProxyType(targets))
        object.__setattr__(self, "views", MappingProxyType(dict(self.views)))
        object.__setattr__(self, "tasks", MappingProxyType(dict(self.tasks)))
        if self.lumen_mesh is not None and len(self.lumen_mesh.faces) == 0:
            raise InputError("mesh has no faces", field="lumen")
        self._validate()

    def _validate(self) -> None:
        tree = self.tree
        root_gap = float(np.linalg.norm(self.entry.point_mm - tree.points_mm[tree.root]))
        if root_gap > tree.radii_mm[tree.root] + LUMEN_TOLERANCE_MM:
            raise InputError(f"lies {root_gap:.1f} mm from the tree's root; the entry must be "
                             "the root end of the access vessel", field="entry.point")
        self._require_inside(self.entry.point_mm, "entry.point")
        for name, point in self.targets.items():
            self._require_inside(point, f"targets.{name}")
        for key, task in self.tasks.items():
            if not isinstance(key, int):
                raise InputError(f"task keys must be integers, got {key!r}", field="tasks")
            if task.target not in self.targets:
                raise InputError(f"unknown target {task.target!r} (known: "
                                 f"{', '.join(sorted(self.targets))})", field=f"tasks.{key}.target")
            if task.view not in self.views:
                raise InputError(f"unknown view {task.view!r} (known: "
                                 f"{', '.join(sorted(self.views))})", field=f"tasks.{key}.view")

    def _require_inside(self, point: NDArray[np.float64], field_name: str) -> None:
        clearance = float(self.tree.lumen_clearance_mm(point)[0])
        if clearance > LUMEN_TOLERANCE_MM:
            raise InputError(f"point {np.round(point, 2).tolist()} lies {clearance:.1f} mm outside "
                             "the lumen", field=field_name)

    @cached_property
    def lumen(self) -> trimesh.Trimesh:
        """The lumen surface (mm): the given mesh, or one built from the tree on first use."""
        if self.lumen_mesh is not None:
            return self.lumen_mesh
        if self.lumen_factory is not None:
            return self.lumen_factory(self.tree)
        from vp3d.phantoms.lumen import lumen_mesh

        return lumen_mesh(self.tree)

    def target_mm(self, target: str) -> NDArray[np.float64]:
        """The point of a named target; an unknown name raises InputError listing the known ones."""
        if target not in self.targets:
            known = ", ".join(sorted(self.targets))
            raise InputError(f"unknown target {target!r} (known: {known})",
                             field="target")
        return self.targets[target]

    def task(self, number: int) -> Task:
        """Task ``number``; an unknown one raises InputError listing the known ones."""
        if number not in self.tasks:
            raise InputError(f"unknown task {number} (known: {sorted(self.tasks)})", field="task")
        return self.tasks[number]

    def task_view(self, task: int | None) -> tuple[Task | None, str]:
        """The task (None for none) and the name of the view to image it in: the task's own
        view, or the first view when no task is given."""
        chosen = None if task is None else self.task(task)
        view = chosen.view if chosen else next(iter(self.views), None)
        if view is None:
            raise InputError(f"phantom {self.name} has no C-arm view", field="views")
        return chosen, view

    def camera(self, view: str) -> Camera:
        """The camera of a named view."""
        if view not in self.views:
            raise InputError(f"unknown view {view!r} (known: {', '.join(sorted(self.views))})",
                             field="view")
        return self.views[view].camera()

    def route(self, target: str) -> NDArray[np.int64]:
        """Tree nodes from the entry (root) to the node nearest the target."""
        return self.tree.path(self.tree.root, self.tree.nearest_node(self.target_mm(target)))

"""The default five-task phantom and its procedural variants.

The five tasks are five destinations of rising difficulty, reached from the right femoral access.
Each has the C-arm view a clinician might choose, centred on the end of the route, and in each
view some vessels cross in 2D while they are apart in 3D (see :mod:`vp3d.phantoms.overlap`):

1. left renal artery, AP: a 90 degree side branch; the SMA crosses the aorta and the renals.
2. left common carotid artery, RAO 30: the arch folds onto itself in the image.
3. right subclavian artery, LAO 60: through the brachiocephalic trunk; carotid and subclavian
   overlap.
4. superior mesenteric artery, lateral: a reverse-angle take-off (anterior, then caudal); the two
   renal arteries project onto the aorta.
5. left vertebral artery, RAO 45 CAUD 15: two bifurcations and a small vessel; it crosses the
   left common carotid in the image.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from vp3d.geometry import CarmView
from vp3d.phantoms.anatomy import Anatomy, AnatomyParams, build_anatomy
from vp3d.phantoms.phantom import Entry, Phantom, Task
from vp3d.tree import VesselTree

__all__ = ["default_phantom", "generate_phantom", "phantom_from_anatomy", "TASK_SPECS",
           "TARGET_FRACTION"]

# Task number -> (task name, target vessel, view name, primary_deg, secondary_deg).
TASK_SPECS: dict[int, tuple[str, str, str, float, float]] = {
    1: ("Left renal artery", "left_renal", "ap", 0.0, 0.0),
    2: ("Left common carotid artery", "left_common_carotid", "rao30", -30.0, 0.0),
    3: ("Right subclavian artery via the brachiocephalic trunk", "right_subclavian", "lao60",
        60.0, 0.0),
    4: ("Superior mesenteric artery (reverse-angle take-off)", "superior_mesenteric", "lateral",
        90.0, 0.0),
    5: ("Left vertebral artery via the left subclavian", "left_vertebral", "rao45_caud15",
        -45.0, -15.0),
}

# Targets sit this far along their vessel (by arc length): past the ostium, short of the end.
TARGET_FRACTION = 0.6
_EXTRA_TARGETS = ("right_renal", "celiac", "right_common_carotid", "left_subclavian")
# The view's isocentre is the centroid of this much of the route's end, so the last bifurcation
# and the target are in the field of view.
_ROUTE_END_MM = 110.0


def _view_centre(tree: VesselTree, target_mm: np.ndarray) -> tuple[float, float, float]:
    route = tree.path(tree.root, tree.nearest_node(target_mm))
    pts = tree.points_mm[route]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    centre = pts[s >= s[-1] - _ROUTE_END_MM].mean(axis=0)
    return tuple(float(x) for x in np.round(centre, 1))


def phantom_from_anatomy(anatomy: Anatomy, name: str, source: str) -> Phantom:
    """The five-task phantom of a generated anatomy (entry at the right femoral access)."""
    tree = anatomy.tree
    root = tree.root
    first_child = int(tree.children(root)[0])
    entry = Entry(point_mm=tree.points_mm[root],
                  direction=tree.points_mm[first_child] - tree.points_mm[root])
    vessels = [spec[1] for spec in TASK_SPECS.values()] + list(_EXTRA_TARGETS)
    targets = {v: anatomy.point_along(v, TARGET_FRACTION) for v in vessels}
    views, tasks = {}, {}
    for number, (task_name, vessel, view_name, primary, secondary) in TASK_SPECS.items():
        views[view_name] = CarmView(primary_deg=primary, secondary_deg=secondary,
                                    isocenter_mm=_view_centre(tree, targets[vessel]))
        tasks[number] = Task(name=task_name, target=vessel, view=view_name)
    return Phantom(name=name, tree=tree, entry=entry, targets=targets, views=views, tasks=tasks,
                   source=source)


@lru_cache(maxsize=1)
def default_phantom() -> Phantom:
    """The default five-task phantom (deterministic; its lumen mesh is built on first use)."""
    anatomy = build_anatomy(AnatomyParams(), seed=0)
    return phantom_from_anatomy(
        anatomy, "vp3d-default",
        "vp3d procedural anatomy (arch type I, seed 0); written for this project, MIT")


def generate_phantom(params: AnatomyParams, seed: int, name: str | None = None) -> Phantom:
    """A procedural variant: ``params`` fixes the anatomy's type, ``seed`` its random details."""
    anatomy = build_anatomy(params, seed=seed)
    name = name or f"vp3d-variant-{params.arch_type}-{seed}"
    return phantom_from_anatomy(anatomy, name, f"vp3d procedural anatomy {params}, seed {seed}")

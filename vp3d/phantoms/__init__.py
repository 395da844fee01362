"""Phantoms: vessel anatomies with entry, targets, C-arm views and tasks.

``default_phantom()`` is the five-task anatomy the benchmark runs on; ``generate_phantom`` makes
seeded procedural variants; ``load_phantom`` / ``save_phantom`` read and write the folder format
(see :mod:`vp3d.phantoms.folder`).
"""

from vp3d.phantoms.anatomy import AnatomyParams, random_params
from vp3d.phantoms.default import default_phantom, generate_phantom
from vp3d.phantoms.folder import load_phantom, save_phantom
from vp3d.phantoms.overlap import FalseIntersection, false_intersections
from vp3d.phantoms.phantom import Entry, Phantom, Task

__all__ = ["AnatomyParams", "Entry", "FalseIntersection", "Phantom", "Task", "default_phantom",
           "false_intersections", "generate_phantom", "load_phantom", "random_params",
           "save_phantom"]

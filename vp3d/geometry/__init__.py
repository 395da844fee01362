"""Geometry: SE(3) transforms and the C-arm camera (pure functions and frozen values)."""

from vp3d.geometry import se3
from vp3d.geometry.camera import Camera, CarmView, carm_rotation

__all__ = ["Camera", "CarmView", "carm_rotation", "se3"]

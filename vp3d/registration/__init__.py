"""RKHS 3D-2D vessel registration (rigid SE(3) + non-rigid, IRLS with Levenberg-Marquardt).

``register(points_mm, parents, points_px, camera, init=None, nonrigid=True)`` aligns the
pre-operative centerline to the 2D centerline of one frame; see :mod:`vp3d.registration.rkhs`.
"""

from vp3d.registration.params import RegistrationParams, RegistrationResult
from vp3d.registration.rkhs import register

__all__ = ["RegistrationParams", "RegistrationResult", "register"]

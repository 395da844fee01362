"""Which way the wire's angled tip points, from one frame.

An angled (J) tip lies bent in the vessel; where it points decides which branch it enters at a
fork, and a roll of the wire turns it. The image shows the projection of that direction: the
wire's last few millimetres, from a little behind the tip to the tip. :func:`distal_direction_px`
measures it on the wire mask; :func:`lift_direction` turns it into a 3D direction in the tree's
frame, perpendicular to the viewing ray (the image cannot tell how much of the bend points
toward or away from the source: that component is left out, not guessed).

:func:`visible_tip_direction` answers only where the wire's end runs clearly across the vessel
(a tip straightened along the vessel, or bent toward the source, shows no side in the image).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from vp3d.geometry import Camera

__all__ = ["BendParams", "distal_direction_px", "lift_direction", "viewing_ray",
           "visible_tip_direction"]


@dataclass(frozen=True)
class BendParams:
    """``near_px``/``far_px``: the ring of wire pixels behind the tip whose centroid gives the
    image direction (about 1-3.5 mm at the default C-arm geometry); ``min_across``: the lifted
    unit direction must have at least this component across the vessel axis; ``axis_mm``: the
    vessel axis is taken over this much centerline behind the tip's node."""

    near_px: float = 4.0
    far_px: float = 12.0
    min_across: float = 0.5
    axis_mm: float = 4.0

    def __post_init__(self) -> None:
        if not (0 <= self.near_px < self.far_px and self.axis_mm > 0
                and 0 <= self.min_across <= 1):
            raise ValueError("BendParams: need 0 <= near_px < far_px, axis_mm > 0 and "
                             "0 <= min_across <= 1")


def distal_direction_px(mask: NDArray[np.bool_], tip_px: ArrayLike, *, near_px: float = 4.0,
                        far_px: float = 12.0, min_pixels: int = 3) -> NDArray[np.float64] | None:
    """The unit image direction (du, dv) in which the wire ends at ``tip_px`` (u, v): from the
    centroid of the wire pixels ``near_px`` to ``far_px`` from the tip to the tip. Only the wire
    piece that holds the tip inside the ``far_px`` window counts (a wire crossing nearby is
    another piece there). None when fewer than ``min_pixels`` pixels lie in that ring or the
    tip is not on (or next to) the mask."""
    tip = np.asarray(tip_px, np.float64).reshape(-1)
    h, w = mask.shape
    r = int(math.ceil(far_px)) + 1
    u, v = int(round(tip[0])), int(round(tip[1]))
    y0, y1, x0, x1 = max(v - r, 0), min(v + r + 1, h), max(u - r, 0), min(u + r + 1, w)
    if y0 >= y1 or x0 >= x1:
        return None
    window = np.ascontiguousarray(mask[y0:y1, x0:x1], dtype=np.uint8)
    n, labels = cv2.connectedComponents(window, connectivity=8)
    if n < 2:
        return None
    ys, xs = np.nonzero(labels)
    pts = np.stack([xs + x0, ys + y0], axis=1).astype(np.float64)
    dist = np.linalg.norm(pts - tip, axis=1)
    nearest = int(np.argmin(dist))
    if dist[nearest] > 2.0:
        return None
    piece = labels[ys, xs] == labels[ys[nearest], xs[nearest]]
    ring = piece & (dist >= near_px) & (dist <= far_px)
    if int(ring.sum()) < min_pixels:
        return None
    vec = tip - pts[ring].mean(axis=0)
    norm = float(np.linalg.norm(vec))
    return vec / norm if norm > 1e-9 else None


def viewing_ray(camera: Camera, tip_registered_mm: ArrayLike,
                registration_rotation: ArrayLike | None = None) -> NDArray[np.float64]:
    """The unit viewing ray (source to tip) at ``tip_registered_mm`` (registered CT frame),
    rotated back into the tree's frame by ``registration_rotation`` (identity when None)."""
    ray = np.asarray(tip_registered_mm, np.float64) - camera.source_ct_mm
    if registration_rotation is not None:
        ray = np.asarray(registration_rotation, np.float64).T @ ray
    return ray / float(np.linalg.norm(ray))


def lift_direction(camera: Camera, tip_px: ArrayLike, direction_px: ArrayLike,
                   tip_registered_mm: ArrayLike, registration_rotation: ArrayLike | None = None,
                   step_px: float = 10.0) -> NDArray[np.float64] | None:
    """The image direction ``direction_px`` at ``tip_px`` as a unit 3D direction in the tree's
    frame: the displacement, at the depth of ``tip_registered_mm`` (the 3D tip in the
    registered CT frame), between the viewing rays through the tip and through a point
    ``step_px`` along the direction, rotated back by ``registration_rotation`` (3, 3; the
    registration's rotation, identity when None). Perpendicular to the viewing ray; None when
    degenerate."""
    tip = np.asarray(tip_px, np.float64).reshape(2)
    d = np.asarray(direction_px, np.float64).reshape(2)
    to_ct = np.linalg.inv(camera.ct_to_world)
    src = camera.source_ct_mm
    rays = camera.rays(np.stack([tip, tip + step_px * d])) @ to_ct[:3, :3].T
    depth = float((np.asarray(tip_registered_mm, np.float64) - src) @ rays[0])
    vec = depth * (rays[1] / float(rays[1] @ rays[0]) - rays[0])
    if registration_rotation is not None:
        vec = np.asarray(registration_rotation, np.float64).T @ vec
    norm = float(np.linalg.norm(vec))
    return vec / norm if math.isfinite(norm) and norm > 1e-9 else None


def visible_tip_direction(mask: NDArray[np.bool_], tip_px: ArrayLike, camera: Camera,
                          tip_registered_mm: ArrayLike, axis_mm: ArrayLike,
                          registration_rotation: ArrayLike | None = None,
                          params: BendParams = BendParams()) -> NDArray[np.float64] | None:
    """The tip's direction (unit, tree frame, perpendicular to the viewing ray) where the image
    shows it (see the module docstring), else None. ``tip_registered_mm``: the 3D tip in the
    registered CT frame (:attr:`vp3d.lifting.Lifted.tip_registered_mm`); ``axis_mm``: the
    vessel's direction at the tip (tree frame, any length and sense)."""
    axis = np.asarray(axis_mm, np.float64)
    norm = float(np.linalg.norm(axis))
    if not norm > 1e-9:
        return None
    direction_px = distal_direction_px(mask, tip_px, near_px=params.near_px,
                                       far_px=params.far_px)
    if direction_px is None:
        return None
    direction = lift_direction(camera, tip_px, direction_px, tip_registered_mm,
                               registration_rotation)
    if direction is None:
        return None
    across = direction - float(direction @ axis) / norm ** 2 * axis
    return direction if float(np.linalg.norm(across)) >= params.min_across else None

"""Where the wire's base goes: along the vessel centerline, toward where the wire ahead is.

Only the distal wire is dynamic; its base is the point where the robot's push and twist enter.
The proximal shaft is taut along the centerline of the tree path the wire has taken, and the
drawn wire is that shaft plus the dynamic chain, so picture and physics agree.
Pure numpy; quaternions are (x, y, z, w) as PyBullet's.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = ["BaseTrack", "quat_multiply", "quat_about_z", "quat_from_z"]

Vec = NDArray[np.float64]

def quat_multiply(a: Vec, b: Vec) -> Vec:
    """Hamilton product ``a * b`` of (x, y, z, w) quaternions (apply b, then a)."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz])


def quat_about_z(angle_rad: float) -> Vec:
    """Rotation about the local z axis (the wire's axis)."""
    return np.array([0.0, 0.0, np.sin(angle_rad / 2), np.cos(angle_rad / 2)])


def quat_from_z(direction: Vec) -> Vec:
    """A rotation whose z axis is ``direction`` (x chosen perpendicular to world y or x)."""
    z = direction / np.linalg.norm(direction)
    helper = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=1)
    w = np.sqrt(max(1.0 + np.trace(R), 1e-12)) / 2
    if w > 1e-3:
        return np.array([(R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w),
                         (R[1, 0] - R[0, 1]) / (4 * w), w])
    i = int(np.argmax(np.diag(R)))
    j, k = (i + 1) % 3, (i + 2) % 3
    s = np.sqrt(max(1.0 + R[i, i] - R[j, j] - R[k, k], 1e-12)) * 2
    q = np.zeros(4)
    q[i] = s / 4
    q[j] = (R[j, i] + R[i, j]) / s
    q[k] = (R[k, i] + R[i, k]) / s
    q[3] = (R[k, j] - R[j, k]) / s
    return q / np.linalg.norm(q)


def _min_rotation(a: Vec, b: Vec) -> Vec:
    """The smallest rotation (quaternion) taking unit vector ``a`` to unit vector ``b``."""
    axis = np.cross(a, b)
    w = 1.0 + float(np.dot(a, b))
    if w < 1e-9:  # opposite: any perpendicular axis
        perp = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(perp) < 1e-6:
            perp = np.cross(a, [0.0, 1.0, 0.0])
        q = np.array([*perp, 0.0])
    else:
        q = np.array([*axis, w])
    return q / np.linalg.norm(q)


class BaseTrack:
    """The base's target pose on the centerline, the tree path it runs on, and the insertion.

    The proximal shaft is modelled taut along the vessel centerline: the base slides along the
    tree path from the entry toward the vessel that the wire ahead of it occupies, so loops the
    distal wire forms are never frozen into the shaft, and the base never leaves the lumen.
    Orientation is parallel-transported along the path (no spurious twist), then rolled.
    """

    def __init__(self, points_mm: Vec, path: NDArray[np.int64], start_mm: float,
                 radii_mm: Vec | None = None, offset_mm: float = 0.0, margin_mm: float = 0.0):
        self._points = points_mm
        self._radii = np.zeros(len(points_mm)) if radii_mm is None else np.asarray(radii_mm)
        self._offset_mm, self._margin_mm = float(offset_mm), float(margin_mm)
        self._set_path(np.asarray(path, np.int64))
        self.arc_mm = float(start_mm)
        self._start_mm = float(start_mm)
        self.roll_rad = 0.0
        self._tangent = self._tangent_at(self.arc_mm)
        self._frame = quat_from_z(self._tangent)
        self._place()

    def _place(self) -> None:
        """The base on the centerline, shifted toward the side the tip bends to (the material
        -y axis) by ``offset_mm``, at most the local radius less ``margin_mm``."""
        self.centerline_mm = self._at(self.arc_mm)
        self.position_mm = self.centerline_mm
        if self._offset_mm != 0:
            r = float(np.interp(self.arc_mm, self._arc, self._path_radii))
            shift = np.sign(self._offset_mm) * min(abs(self._offset_mm),
                                                   max(r - self._margin_mm, 0.0))
            if shift != 0:
                x, y, z, w = self.quat
                side = -np.array([2 * (x * y - z * w), 1 - 2 * (x * x + z * z),
                                  2 * (y * z + x * w)])
                self.position_mm = self.centerline_mm + shift * side

    def _set_path(self, path: NDArray[np.int64]) -> None:
        self.path = path
        pts = self._points[path]
        self._path_points = pts
        self._path_radii = self._radii[path]
        self._arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])

    def _at(self, s: float) -> Vec:
        arc, pts = self._arc, self._path_points
        if len(arc) == 1:
            return pts[0].copy()
        i = int(np.clip(np.searchsorted(arc, s, side="right") - 1, 0, len(arc) - 2))
        f = min(max((s - arc[i]) / max(arc[i + 1] - arc[i], 1e-12), 0.0), 1.0)
        return pts[i] + f * (pts[i + 1] - pts[i])

    def _tangent_at(self, s: float, half_mm: float = 3.0) -> Vec:
        d = self._at(min(s + half_mm, self._arc[-1])) - self._at(max(s - half_mm, 0.0))
        return d / max(np.linalg.norm(d), 1e-9)

    @property
    def insertion_mm(self) -> float:
        return self.arc_mm - self._start_mm

    @property
    def quat(self) -> Vec:
        """Base orientation: the transported frame, rolled about the wire's axis."""
        return quat_multiply(self._frame, quat_about_z(self.roll_rad))

    @property
    def length_mm(self) -> float:
        """Arc length of the current path (the furthest the base can go on it)."""
        return float(self._arc[-1])

    def roll(self, angle_rad: float) -> None:
        self.roll_rad += angle_rad
        self._place()

    def steer(self, path: NDArray[np.int64]) -> None:
        """Follow ``path`` (from the root) if it runs through the base's position."""
        path = np.asarray(path, np.int64)
        n = min(len(path), len(self.path))
        same = np.flatnonzero(path[:n] != self.path[:n])
        common = n if len(same) == 0 else int(same[0])
        if common >= 1 and self._arc[common - 1] >= self.arc_mm - 1e-9 or (
                common == len(self.path) and len(path) > len(self.path)):
            self._set_path(path)

    def move(self, ds_mm: float) -> None:
        """Slide ``ds_mm`` along the path (negative: back), within [start, path end]."""
        self.arc_mm = float(np.clip(self.arc_mm + ds_mm, self._start_mm, self._arc[-1]))
        tangent = self._tangent_at(self.arc_mm)
        self._frame = quat_multiply(_min_rotation(self._tangent, tangent), self._frame)
        self._frame /= np.linalg.norm(self._frame)
        self._tangent = tangent
        self._place()

    def trail_mm(self) -> Vec:
        """(K, 3) the proximal shaft: the centerline from the entry to the base."""
        i = int(np.searchsorted(self._arc, self.arc_mm))
        return np.vstack([self._points[self.path[:i]], self.position_mm])

"""Where the wire's base goes: along the vessel centerline, toward where the wire's tip is.

Only the distal wire is dynamic; its base is the point where the robot's push and twist enter.
The proximal shaft is taut along the centerline of the tree path the wire's tip has taken
(follow the leader: the simulator switches the path into a side branch once the tip end is
committed to it), cutting across a wide parent vessel to a side branch's ostium on a straight
chord (:class:`OstiumChords`), as a wire pulled taut, or a catheter advanced over it, would.
The drawn wire is that shaft plus the dynamic chain, so picture and physics agree.
Pure numpy (the chords read a ``VesselTree``); quaternions are (x, y, z, w) as PyBullet's.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = ["BaseTrack", "OstiumChords", "quat_multiply", "quat_about_z", "quat_from_z"]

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


def tube_clearance_mm(nodes: Vec, radii: Vec, point_mm: Vec) -> float:
    """Distance (mm) of ``point_mm`` outside the tubes of a polyline with radii at its nodes
    (negative: inside the deepest one)."""
    if len(nodes) == 1:
        return float(np.linalg.norm(point_mm - nodes[0]) - radii[0])
    pa, seg = nodes[:-1], np.diff(nodes, axis=0)
    len2 = np.maximum((seg * seg).sum(-1), 1e-12)
    t = np.clip(((point_mm - pa) * seg).sum(-1) / len2, 0.0, 1.0)
    dist = np.linalg.norm(point_mm - (pa + t[:, None] * seg), axis=-1)
    return float((dist - (radii[:-1] * (1 - t) + radii[1:] * t)).min())


class OstiumChords:
    """Where a path turns from a wide vessel into a side branch, the shaft cuts the corner.

    A wire pushed into a side branch does not run down the parent's centerline to the fork and
    then turn a right angle in mid-lumen: pulled taut by the push, it runs diagonally across the
    parent to the ostium, as a catheter advanced over it would. At each fork of a path where the
    path leaves the parent by more than ``min_turn_deg`` into a branch narrower than the parent,
    the centerline nodes from one parent radius before the fork to the first branch node outside
    the parent's radius are replaced by a straight chord, provided every point of the chord
    keeps ``margin_mm`` inside the lumen (``tree.lumen_clearance_mm``); else the centerline is
    kept. ``tree`` is a :class:`vp3d.tree.VesselTree`; results are cached per fork, so the first
    path through a fork decides it (one that ends less than a parent radius past the fork gets
    no chord there); the simulator makes a fresh instance per episode.
    """

    def __init__(self, tree, margin_mm: float = 0.6, min_turn_deg: float = 45.0):
        self._tree, self._margin = tree, float(margin_mm)
        self._cos = float(np.cos(np.radians(min_turn_deg)))
        self._forks = set(int(n) for n in tree.bifurcations)
        self._cache: dict[tuple[int, int], tuple[int, int] | None] = {}

    def cut(self, path: NDArray[np.int64]) -> tuple[Vec, Vec]:
        """(points (K, 3), node_s (len(path),)): the path's polyline with chords, and each path
        node's arc position on it (a cut node gets the arc of the chord's end)."""
        pts = self._tree.points_mm[path]
        keep = np.ones(len(path), bool)
        for i in range(1, len(path) - 1):
            node = int(path[i])
            if node not in self._forks:
                continue
            if self._tree.radii_mm[path[i + 1]] > 0.8 * self._tree.radii_mm[node]:
                continue  # the path goes on in the main vessel here
            key = (node, int(path[i + 1]))
            if key not in self._cache:
                self._cache[key] = self._chord(path, i)
            span = self._cache[key]
            if span is None:
                continue
            back, ahead = span  # nodes strictly between path[i - back] and path[i + ahead] go
            if i - back < 0 or i + ahead >= len(path):
                continue
            keep[i - back + 1: i + ahead] = False
        kept = np.flatnonzero(keep)
        out = pts[kept]
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(out, axis=0), axis=1))])
        node_s = arc[np.minimum(np.searchsorted(kept, np.arange(len(path))), len(kept) - 1)]
        return out, node_s

    def _chord(self, path: NDArray[np.int64], i: int) -> tuple[int, int] | None:
        tree = self._tree
        pts, r = tree.points_mm[path], tree.radii_mm[path]
        R = float(r[i])
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        back, s = 0, 0.0
        while i - back - 1 >= 0 and s < R:
            s += seg[i - back - 1]
            back += 1
        ahead = 1
        while i + ahead < len(path) - 1 and np.linalg.norm(pts[i + ahead] - pts[i]) <= R:
            ahead += 1
        if back == 0 or np.linalg.norm(pts[i + ahead] - pts[i]) <= R:
            return None
        d_in = pts[i] - pts[i - back]
        d_out = pts[i + ahead] - pts[i]
        cos = float(d_in @ d_out) / max(np.linalg.norm(d_in) * np.linalg.norm(d_out), 1e-9)
        if cos > self._cos or r[i + ahead] >= R:
            return None
        a, b = pts[i - back], pts[i + ahead]
        samples = a + np.linspace(0.0, 1.0, 24)[:, None] * (b - a)
        if float(tree.lumen_clearance_mm(samples).max()) > -self._margin:
            return None
        return back, ahead


class BaseTrack:
    """The base's target pose on the centerline, the tree path it runs on, and the insertion.

    The proximal shaft is modelled taut along the vessel centerline: the base slides along the
    tree path from the entry toward the vessel that the wire's tip occupies (``steer``), so
    loops the distal wire forms are never frozen into the shaft, and the base never leaves the
    lumen; with ``chords``, the path cuts across to side-branch ostia (:class:`OstiumChords`).
    Orientation is parallel-transported along the path (no spurious twist), then rolled.
    """

    def __init__(self, points_mm: Vec, path: NDArray[np.int64], start_mm: float,
                 radii_mm: Vec | None = None, offset_mm: float = 0.0, margin_mm: float = 0.0,
                 chords: OstiumChords | None = None):
        self._points = points_mm
        self._chords = chords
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

    def _geometry(self, path: NDArray[np.int64], chords: bool) -> tuple[Vec, Vec, Vec, Vec]:
        """(points, arc, node arc, radii along the polyline) of ``path``."""
        if self._chords is None or not chords:
            pts = self._points[path]
            arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
            return pts, arc, arc, self._radii[path]
        pts, node_arc = self._chords.cut(path)
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
        return pts, arc, node_arc, np.interp(arc, node_arc, self._radii[path])

    def _set_path(self, path: NDArray[np.int64],
                  geometry: tuple[Vec, Vec, Vec, Vec] | None = None) -> None:
        self.path = path
        pts, self._arc, self._node_arc, self._path_radii = (
            self._geometry(path, True) if geometry is None else geometry)
        self._path_points = pts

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
        """Follow ``path`` (from the root) if it runs through the base's position: its polyline
        coincides with the current one from the entry up to the base (so the base does not
        jump). With ostium chords, a path whose chord would start behind the base is taken with
        the centerline corner instead."""
        path = np.asarray(path, np.int64)
        if len(path) == len(self.path) and np.array_equal(path, self.path):
            return
        old = self._path_points
        for chords in (True, False):
            geometry = self._geometry(path, chords)
            pts, arc = geometry[0], geometry[1]
            n = min(len(pts), len(old))
            differ = np.flatnonzero((pts[:n] != old[:n]).any(axis=1))
            k = n if len(differ) == 0 else int(differ[0])
            if k >= 1 and arc[k - 1] >= self.arc_mm - 1e-9 or (k == len(old) and len(pts) > k):
                self._set_path(path, geometry)
                return
            if self._chords is None:
                return

    def move(self, ds_mm: float) -> None:
        """Slide ``ds_mm`` along the path (negative: back), within [start, path end]."""
        self.arc_mm = float(np.clip(self.arc_mm + ds_mm, self._start_mm, self._arc[-1]))
        tangent = self._tangent_at(self.arc_mm)
        self._frame = quat_multiply(_min_rotation(self._tangent, tangent), self._frame)
        self._frame /= np.linalg.norm(self._frame)
        self._tangent = tangent
        self._place()

    def clearance_mm(self, point_mm: Vec, path: NDArray[np.int64] | None = None,
                     from_node: int = 0) -> float:
        """How far ``point_mm`` lies outside the tubes around this track's path (or ``path``
        from its node ``from_node`` on) (mm; negative: inside): is a point in those vessels?
        (The vessels' centerline tubes, not the chords.)"""
        path = self.path if path is None else np.asarray(path)[from_node:]
        return tube_clearance_mm(self._points[path], self._radii[path], point_mm)

    def common_nodes(self, path: NDArray[np.int64]) -> int:
        """How many leading nodes ``path`` shares with this track's path."""
        n = min(len(path), len(self.path))
        differ = np.flatnonzero(np.asarray(path[:n]) != self.path[:n])
        return n if len(differ) == 0 else int(differ[0])

    def trail_mm(self) -> Vec:
        """(K, 3) the proximal shaft: the centerline from the entry to the base."""
        i = int(np.searchsorted(self._arc, self.arc_mm))
        return np.vstack([self._path_points[:i], self.position_mm])

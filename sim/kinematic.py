"""A kinematic FAKE of :class:`~vp3d.sim.simulator.Simulator`, for fast downstream unit tests.

**Not a simulator.** No physics, no contact, no PyBullet stepping: the tip slides along the tree's
centerline. Use it where a test needs a world that moves predictably in milliseconds (backend,
harness, environment and pilot plumbing); judge navigation only on the real :class:`Simulator`.

Model. The state is the node path from the root the tip has travelled and the tip's arc length
along it. ``command(translate_mm, rotate_deg)``: the rotation adds to the tip's roll angle;
advancing slides the tip ``translate_mm`` along the centerline (it stops at a vessel end or at
the wire's length); at a bifurcation it takes the child whose initial direction is best aligned
with the tip's *bend direction*: a unit vector perpendicular to the incoming centerline, at the
roll angle about it (the roll starts at a seeded random angle and is measured in a frame that is
parallel-transported along the travelled path, as a wire without twist carries it). Retracting
slides back along the travelled path (never behind the start). Ground truth, time (same speeds
and time step as :class:`~vp3d.sim.params.PhysicsParams`), argument validation and frames (the
same :class:`~vp3d.sim.fluoro.FluoroRenderer`) match the Simulator's surface.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from vp3d.geometry import Camera
from vp3d.interfaces import Frame
from vp3d.phantoms import Phantom
from vp3d.sim.fluoro import FluoroParams, FluoroRenderer, Rendered
from vp3d.sim.params import PhysicsParams, WireParams
from vp3d.sim.simulator import CommandResult, SimulationError

__all__ = ["KinematicWorld"]

Vec = NDArray[np.float64]

# As vp3d.sim.simulator.START_DEPTH_MM: the wire's base starts this far inside the access vessel,
# so the tip starts START_DEPTH_MM + the dynamic wire length from the root.
START_DEPTH_MM = 6.0
# The reported tip direction leans this far from the centerline towards the bend (an angled tip
# held by the vessel wall); the branch choice uses the bend direction itself.
TIP_TILT_DEG = 40.0
# A tip this close past a node has not left it (float noise must not pick a branch).
_EPS_MM = 1e-9
_WIRE, _PHYSICS, _FLUORO = WireParams(), PhysicsParams(), FluoroParams()   # frozen defaults


def _unit(v: Vec) -> Vec:
    return v / max(float(np.linalg.norm(v)), 1e-12)


def _transport(ref: Vec, t0: Vec, t1: Vec) -> Vec:
    """Parallel transport of ``ref`` (perpendicular to ``t0``) onto ``t1``: the smallest rotation
    taking ``t0`` to ``t1``, then re-orthogonalised against ``t1``."""
    axis = np.cross(t0, t1)
    s, c = float(np.linalg.norm(axis)), float(np.dot(t0, t1))
    if s > 1e-12:
        k = axis / s
        ref = ref * c + np.cross(k, ref) * s + k * float(np.dot(k, ref)) * (1 - c)
    ref = ref - float(np.dot(ref, t1)) * t1
    return _unit(ref)


def _perpendicular(t: Vec) -> Vec:
    helper = np.array([0.0, 1.0, 0.0]) if abs(t[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    return _unit(np.cross(helper, t))


class KinematicWorld:
    """A FAKE world for tests: the tip slides along the centerline of ``phantom``'s tree (see the
    module docstring), seen in the view of ``task`` (or the first view). Same constructor
    arguments and ground-truth attributes as :class:`~vp3d.sim.simulator.Simulator`; ``seed``
    draws the initial roll and the imaging noise (one seed, one trajectory)."""

    def __init__(self, phantom: Phantom, task: int | None = None, seed: int = 0, *,
                 wire: WireParams = _WIRE, physics: PhysicsParams = _PHYSICS,
                 fluoro: FluoroParams = _FLUORO):
        self.phantom, self.wire_params, self.physics_params = phantom, wire, physics
        self.fluoro_params = fluoro
        self.task, self.view = phantom.task_view(task)
        self.camera: Camera = phantom.camera(self.view)
        self._renderer: FluoroRenderer | None = None
        self._start_s = START_DEPTH_MM + wire.dynamic_length_mm
        self._max_insertion_mm = wire.length_mm - wire.dynamic_length_mm - START_DEPTH_MM
        self._closed = False
        self.reset(seed)

    # ------------------------------------------------------------------ episode
    def reset(self, seed: int | None = None) -> None:
        """Back to the start: tip at the start depth, time 0; a new ``seed`` redraws the roll."""
        if seed is not None:
            self.seed = int(seed)
        seeds = np.random.SeedSequence(self.seed).spawn(3)   # the Simulator's split
        self._rng_imaging = np.random.default_rng(seeds[0])
        self.roll_rad = float(np.random.default_rng(seeds[1]).uniform(0.0, 2 * math.pi))
        pts, root = self.phantom.tree.points_mm, self.phantom.tree.root
        child = self.phantom.tree.children(root)
        if len(child) == 0:
            raise ValueError("the tree has no edge to slide along")
        t = _unit(pts[child[0]] - pts[root])
        self._path: list[int] = [root]
        self._arc: list[float] = [0.0]       # arc length of each path node from the root
        self._refs: list[Vec] = [_perpendicular(t)]   # roll frame on the edge into each node
        self._s = 0.0
        self._slide(self._start_s)
        self.sim_time_s = 0.0
        self.last = CommandResult(0, 0.0, 0.0, 0.0)

    def command(self, translate_mm: float, rotate_deg: float) -> CommandResult:
        """Advance (> 0) or retract (< 0) the tip along the centerline and roll it; ValueError
        (nothing moves) for NaN/inf/non-numbers or values beyond the PhysicsParams limits."""
        self._check_open()
        p = self.physics_params
        p.check_command(translate_mm, rotate_deg)
        n = p.steps_for(translate_mm, rotate_deg)
        self.roll_rad += math.radians(float(rotate_deg))
        lo, hi = self._start_s, self._start_s + self._max_insertion_mm
        self._slide(float(np.clip(self._s + float(translate_mm), lo, hi)) - self._s)
        self.last = CommandResult(steps=n, max_force_n=0.0, duration_s=n * p.dt_s,
                                  insertion_mm=self.insertion_mm)
        self.sim_time_s += self.last.duration_s
        return self.last

    def _bend(self) -> Vec:
        t, ref = self._tangent(), self._refs[-1]
        return math.cos(self.roll_rad) * ref + math.sin(self.roll_rad) * np.cross(t, ref)

    def _slide(self, ds: float) -> None:
        tree, pts = self.phantom.tree, self.phantom.tree.points_mm
        target = self._s + ds
        while target > self._arc[-1] + _EPS_MM:    # advance node by node
            children = tree.children(self._path[-1])
            if len(children) == 0:
                target = self._arc[-1]             # a vessel end: the tip stops
                break
            here = pts[self._path[-1]]
            dirs = np.array([_unit(pts[c] - here) for c in children])
            node = int(children[int(np.argmax(dirs @ self._bend()))]) if len(children) > 1 \
                else int(children[0])
            t_new = _unit(pts[node] - here)
            self._refs.append(_transport(self._refs[-1], self._tangent(), t_new))
            self._arc.append(self._arc[-1] + float(np.linalg.norm(pts[node] - here)))
            self._path.append(node)
        while len(self._path) > 1 and target <= self._arc[-2] + _EPS_MM:   # retract
            self._path.pop(), self._arc.pop(), self._refs.pop()
        self._s = target

    def _tangent(self) -> Vec:
        pts, path = self.phantom.tree.points_mm, self._path
        if len(path) < 2:
            return _unit(pts[self.phantom.tree.children(path[0])[0]] - pts[path[0]])
        return _unit(pts[path[-1]] - pts[path[-2]])

    def _check_open(self) -> None:
        if self._closed:
            raise SimulationError("the kinematic world is closed")

    # ------------------------------------------------------------------ ground truth
    @property
    def node_path(self) -> NDArray[np.int64]:
        """Tree nodes from the root to the end of the edge the tip is on (the travelled path)."""
        return np.array(self._path, np.int64)

    @property
    def tip_mm(self) -> Vec:
        """The true tip position (3,), mm: on the centerline."""
        pts, path = self.phantom.tree.points_mm, self._path
        if len(path) < 2:
            return pts[path[0]].copy()
        a, b = self._arc[-2], self._arc[-1]
        f = (self._s - a) / (b - a)
        return pts[path[-2]] + f * (pts[path[-1]] - pts[path[-2]])

    @property
    def tip_direction(self) -> Vec:
        """Unit direction of the tip: the centerline tangent leaned TIP_TILT_DEG towards the
        bend direction."""
        a = math.radians(TIP_TILT_DEG)
        return _unit(math.cos(a) * self._tangent() + math.sin(a) * self._bend())

    @property
    def bend_direction(self) -> Vec:
        """Unit vector perpendicular to the centerline at the tip, at the roll angle: the side
        the angled tip points to (it picks the child at a bifurcation)."""
        return _unit(self._bend())

    @property
    def wire_mm(self) -> Vec:
        """The wire inside the body, entry to tip (M, 3), mm: the travelled centerline."""
        pts = self.phantom.tree.points_mm[self._path[:-1]]
        entry = self.phantom.entry.point_mm
        if len(pts) and np.linalg.norm(pts[0] - entry) < 1e-6:
            pts = pts[1:]
        return np.vstack([entry[None], pts, self.tip_mm[None]])

    @property
    def insertion_mm(self) -> float:
        """How far the wire has been pushed since the start (mm)."""
        return self._s - self._start_s

    @property
    def branch_id(self) -> int:
        """The tree branch the tip is in (that of the edge it is on)."""
        return int(self.phantom.tree.branch_ids[self._path[-1]])

    # ------------------------------------------------------------------ imaging
    def render(self) -> Rendered:
        """A fluoroscopy frame with its ground truth (wire mask, tip pixel, vessel mask)."""
        self._check_open()
        if self._renderer is None:
            self._renderer = FluoroRenderer(self.phantom.tree, self.camera, self.fluoro_params,
                                            seed=self.seed)
        elif self._renderer.seed != self.seed:    # reset to another seed: its background
            self._renderer.reseed(self.seed)
        return self._renderer.render(self.wire_mm, self._rng_imaging)

    def frame(self) -> Frame:
        """What the C-arm delivers: the image, the calibrated camera, the time stamp."""
        rendered = self.render()
        self.last_rendered = rendered
        return Frame(image=rendered.image, camera=self.camera, t_s=self.sim_time_s)

    def close(self) -> None:
        """Mark the world closed (later commands and frames raise SimulationError); safe twice."""
        self._closed = True

    def __enter__(self) -> KinematicWorld:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

"""The simulated world: a guidewire in a phantom, driven by robot commands, seen by a C-arm.

``Simulator`` owns the physics (:mod:`vp3d.sim.physics`), the base track, vessel motion and the
fluoroscopy renderer. Its ground truth (tip, wire, branch, contact force) is for the harness;
the pilot only ever receives ``frame()`` through a backend.

Coordinates: ``tip_mm`` and ``wire_mm`` are in the phantom's own (anatomy) frame, where targets
live and success is judged; with vessel motion on, ``frame()`` shows anatomy and wire moved by
``motion_transform()``.
"""

from __future__ import annotations

import hashlib
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from vp3d.geometry import Camera
from vp3d.interfaces import BackendError, Frame
from vp3d.phantoms import Phantom
from vp3d.sim.fluoro import FluoroParams, FluoroRenderer, Rendered
from vp3d.sim.params import MotionParams, PhysicsParams, WireParams
from vp3d.sim.physics import WirePhysics
from vp3d.sim.track import BaseTrack, OstiumChords, quat_from_z

__all__ = ["Simulator", "SimulationError", "CommandResult", "lumen_obj_path"]

Vec = NDArray[np.float64]

# The wire's base starts this far inside the access vessel, past the closed end of the mesh.
START_DEPTH_MM = 6.0
# How far the robot's grip may lead the wire's actual base before pushing stalls.
MAX_LEAD_MM = 3.0
# Pushing stalls while the last joint is this close to a vessel's closed end (beyond its radius).
END_STALL_MM = 3.0
# Every STEER_EVERY steps the base re-aims at the vessel holding the tip end (or joint
# PhysicsParams.steer_link, if that is below n_links).
STEER_EVERY = 8
# A tip this much deeper inside another vessel than inside any on the base's path commits too.
COMMIT_DEPTH_MM = 3.0


class SimulationError(BackendError):
    """The physics failed (NaN, the wire left the lumen): the episode is a failure."""


# The contact force metric is the median over this many consecutive steps (~21 ms): the Dantzig
# solver resolves a fresh penetration with a one- or two-step impulse spike (seen up to 1e10 N)
# that is no force the wire could sustain; a real contact lasts many steps and passes.
FORCE_WINDOW_STEPS = 5


@dataclass(frozen=True)
class CommandResult:
    """What one command did: steps taken, the largest wall contact force on one link (N;
    sustained over ``FORCE_WINDOW_STEPS`` steps, see below), the simulated time it took (s),
    and the insertion actually reached (mm; clamped at the limits). ``peak_force_n`` is the raw
    one-step maximum (solver impulse spikes included: not a physical force) and
    ``push_force_n`` the largest force the robot's grip applied to the wire (N)."""

    steps: int
    max_force_n: float
    duration_s: float
    insertion_mm: float
    peak_force_n: float = 0.0
    push_force_n: float = 0.0


def _sustained_max(forces: NDArray[np.float64]) -> float:
    """The largest force held over FORCE_WINDOW_STEPS consecutive steps (rolling median)."""
    if len(forces) < FORCE_WINDOW_STEPS:
        return float(np.median(forces))
    windows = np.lib.stride_tricks.sliding_window_view(forces, FORCE_WINDOW_STEPS)
    return float(np.median(windows, axis=1).max())


def _cache_dir() -> Path:
    root = os.environ.get("VP3D_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "vp3d")
    path = Path(root)
    path.mkdir(parents=True, exist_ok=True)
    return path


def lumen_obj_path(phantom: Phantom) -> Path:
    """The phantom's lumen as an OBJ file for PyBullet, cached by content."""
    tree = phantom.tree
    digest = hashlib.sha1()
    for arr in (tree.points_mm, tree.parents, tree.radii_mm):
        digest.update(np.ascontiguousarray(arr).tobytes())
    if phantom.lumen_mesh is not None:
        digest.update(np.ascontiguousarray(phantom.lumen_mesh.vertices).tobytes())
        digest.update(np.ascontiguousarray(phantom.lumen_mesh.faces).tobytes())
    path = _cache_dir() / f"lumen-{digest.hexdigest()[:16]}.obj"
    if not path.exists():
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_text(phantom.lumen.export(file_type="obj"))
        tmp.replace(path)
    return path


class Simulator:
    """A guidewire in ``phantom``, seen in the view of ``task`` (or the first view).

    ``seed`` draws the wire's initial roll, the motion phases and the imaging noise; one seed
    gives identical trajectories on one machine. ``command`` validates its arguments (ValueError,
    nothing moves) and raises :class:`SimulationError` if the physics fails.
    """

    def __init__(self, phantom: Phantom, task: int | None = None, seed: int = 0, *,
                 wire: WireParams = WireParams(), physics: PhysicsParams = PhysicsParams(),
                 motion: MotionParams = MotionParams(), fluoro: FluoroParams = FluoroParams()):
        self.phantom, self.wire_params, self.physics_params = phantom, wire, physics
        self.motion, self.fluoro_params = motion, fluoro
        self.task, self.view = phantom.task_view(task)
        self.camera: Camera = phantom.camera(self.view)
        self._renderer: FluoroRenderer | None = None
        chain, direction = self._initial_chain()
        self._start_position, self._start_direction = chain[0], direction
        self._start_chain = chain
        self._physics: WirePhysics | None = None   # built by reset
        self._max_insertion_mm = wire.length_mm - wire.dynamic_length_mm
        leaves = phantom.tree.leaves
        self._ends_mm = phantom.tree.points_mm[leaves]
        self._end_radii_mm = phantom.tree.radii_mm[leaves]
        self.reset(seed)

    def _new_physics(self) -> WirePhysics:
        return WirePhysics(lumen_obj_path(self.phantom), self.wire_params, self.physics_params,
                           self._start_chain, quat_from_z(self._start_direction))

    def _initial_chain(self) -> tuple[Vec, Vec]:
        """Joint positions along the access vessel's centerline, from START_DEPTH_MM on."""
        tree = self.phantom.tree
        pts = tree.points_mm[tree.path(tree.root, int(np.argmax(tree.depth)))]
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
        w = self.wire_params
        depth = START_DEPTH_MM + np.arange(w.n_links + 1) * w.link_mm
        if depth[-1] > s[-1]:
            raise ValueError("the access vessel is shorter than the dynamic wire")
        chain = np.stack([np.interp(depth, s, pts[:, k]) for k in range(3)], axis=1)
        # Equal link lengths along the (curved) centerline.
        for i in range(1, len(chain)):
            d = chain[i] - chain[i - 1]
            chain[i] = chain[i - 1] + d / np.linalg.norm(d) * w.link_mm
        return chain, chain[1] - chain[0]

    # ------------------------------------------------------------------ episode
    def reset(self, seed: int | None = None) -> None:
        """Back to the start: wire at the entry, time 0; a new ``seed`` redraws the random parts."""
        if seed is not None:
            self.seed = int(seed)
        seeds = np.random.SeedSequence(self.seed).spawn(3)
        self._rng_imaging = np.random.default_rng(seeds[0])
        rng_wire, rng_motion = np.random.default_rng(seeds[1]), np.random.default_rng(seeds[2])
        # An episode starts from nothing the last one left: a fresh PyBullet world (a
        # restoreState keeps the contact caches, bullet3 #2982) and fresh ostium chords (each
        # fork's chord is decided by the first path through it, and cached).
        if self._physics is not None:
            self._physics.close()
        self._physics = self._new_physics()
        p = self.physics_params
        self._chords = (OstiumChords(self.phantom.tree, p.chord_margin_mm)
                        if p.ostium_chords else None)
        roll = float(rng_wire.uniform(0.0, 2 * math.pi))
        tree = self.phantom.tree
        ahead = int(tree.containing_node(self._start_position + 12.0 * self._start_direction)[0])
        self._track = BaseTrack(tree.points_mm, tree.path(tree.root, ahead), START_DEPTH_MM,
                                tree.radii_mm, p.shaft_offset_mm, p.shaft_margin_mm,
                                self._chords)
        self._motion_phase = rng_motion.uniform(0.0, 2 * math.pi, size=2)
        self.sim_time_s = 0.0
        self.last = CommandResult(0, 0.0, 0.0, 0.0)
        # The initial roll is a command like any other: the wire settles in the vessel.
        self._execute(0.0, roll)
        self.sim_time_s = 0.0
        self._update_truth()

    def command(self, translate_mm: float, rotate_deg: float) -> CommandResult:
        """Advance (> 0) or retract (< 0) the wire and roll it, at the configured speeds."""
        p = self.physics_params
        p.check_command(translate_mm, rotate_deg)
        self.last = self._execute(float(translate_mm), math.radians(float(rotate_deg)))
        self.sim_time_s += self.last.duration_s
        self._update_truth()
        return self.last

    def _execute(self, translate_mm: float, rotate_rad: float) -> CommandResult:
        p, track, phys = self.physics_params, self._track, self._physics
        n = p.steps_for(translate_mm, math.degrees(rotate_rad))
        ds, dphi = translate_mm / n, rotate_rad / n
        forces = np.zeros(n)
        push = 0.0
        at_end = False
        for i in range(n):
            if ds > 0 and i % STEER_EVERY == 0:
                at_end = self._tip_at_vessel_end()
            if ds != 0 and i % STEER_EVERY == 0:
                self._steer()
            if ds > 0:
                step = min(ds, self._max_insertion_mm - track.insertion_mm)
                # A jammed wire does not advance: the grip never runs more than MAX_LEAD_MM
                # ahead of the wire's base (else it drags the wire through the wall).
                lead = np.linalg.norm(track.position_mm - phys.joint_position_mm(0))
                if step > 0 and lead < MAX_LEAD_MM and not at_end:
                    track.move(step)
            elif ds < 0:
                track.move(ds)
            if dphi:
                track.roll(dphi)
                phys.roll_material(dphi)
            phys.drive(track.position_mm, track.quat)
            forces[i] = phys.step()
            push = max(push, phys.base_force_n())
        phys.release()
        return CommandResult(steps=n, max_force_n=_sustained_max(forces), duration_s=n * p.dt_s,
                             insertion_mm=track.insertion_mm, peak_force_n=float(forces.max()),
                             push_force_n=push)

    def _steer(self) -> None:
        """Aim the base's track at the vessel the wire's tip end is in (follow the leader).

        The track leaves its current path for one that branches off it only once the tip end
        is committed to the new vessel: ``commit_mm`` outside the tubes of every vessel on the
        current path (hooked into an ostium, not grazing it), or at least
        ``COMMIT_DEPTH_MM`` deeper inside the new vessel than inside any of the current path's
        (back out of a side branch, well into the main vessel). As an operator advancing a
        catheter over the wire would, the shaft then follows the tip."""
        p, tree, track, phys = self.physics_params, self.phantom.tree, self._track, self._physics
        if p.steer_link < self.wire_params.n_links:
            ahead = phys.joint_position_mm(p.steer_link)
            track.steer(tree.path(tree.root, int(tree.containing_node(ahead)[0])))
            return
        tip = phys.chain_mm()[-1]
        path = tree.path(tree.root, int(tree.containing_node(tip)[0]))
        common = track.common_nodes(path)
        if common < min(len(path), len(track.path)):  # it branches off the current path
            here = track.clearance_mm(tip)
            there = track.clearance_mm(tip, path, max(common - 1, 0))
            if here < p.commit_mm and there > here - COMMIT_DEPTH_MM:
                return
        track.steer(path)

    def _tip_at_vessel_end(self) -> bool:
        """Is the tip at the closed end of a truncated vessel? The phantom's vessels stop where
        real ones go on; pushing a wire into the mesh's end cap only pokes it through, so the
        robot's push stalls there as at any jam."""
        tip = self._physics.joint_position_mm(self.wire_params.n_links - 1)
        d = np.linalg.norm(self._ends_mm - tip, axis=1)
        return bool((d < self._end_radii_mm + END_STALL_MM).any())

    def _update_truth(self) -> None:
        chain = self._physics.chain_mm()
        if not np.isfinite(chain).all():
            raise SimulationError("physics produced NaN")
        clearance = self.phantom.tree.lumen_clearance_mm(chain)
        worst = float(clearance.max())
        if worst > self.physics_params.escape_mm:
            raise SimulationError(f"the wire left the lumen by {worst:.1f} mm")
        self._chain = chain
        self._clearance = clearance

    # ------------------------------------------------------------------ ground truth
    @property
    def tip_mm(self) -> Vec:
        """The true tip position (3,), anatomy frame, mm."""
        return self._chain[-1].copy()

    @property
    def tip_direction(self) -> Vec:
        """The unit direction the tip points (3,), anatomy frame."""
        return self._physics.tip_direction()

    @property
    def chain_mm(self) -> Vec:
        """The dynamic distal wire: base, joints, tip (n_links + 2, 3), mm."""
        return self._chain.copy()

    @property
    def wire_mm(self) -> Vec:
        """The whole wire inside the body, entry to tip (M, 3), mm: the trail, then the chain."""
        trail = self._track.trail_mm()[:-1]
        return np.vstack([self.phantom.entry.point_mm[None], trail, self._chain])

    @property
    def insertion_mm(self) -> float:
        """How far the robot has pushed the wire since the start (mm)."""
        return self._track.insertion_mm

    @property
    def max_clearance_mm(self) -> float:
        """The worst wire point's distance outside the lumen tubes after the last command (mm;
        negative: every point inside)."""
        return float(self._clearance.max())

    @property
    def branch_id(self) -> int:
        """The tree branch the tip is in."""
        tree = self.phantom.tree
        return int(tree.branch_ids[tree.containing_node(self._chain[-1])[0]])

    # ------------------------------------------------------------------ motion and imaging
    def motion_transform(self, t_s: float | None = None) -> tuple[Vec, float]:
        """(4x4 rigid transform of the anatomy at time t, radius scale)."""
        t = self.sim_time_s if t_s is None else t_s
        m = self.motion
        T = np.eye(4)
        if m.breath_amplitude_mm > 0:
            axis = np.asarray(m.breath_axis, float)
            T[:3, 3] = axis / np.linalg.norm(axis) * m.breath_amplitude_mm * math.sin(
                2 * math.pi * t / m.breath_period_s + self._motion_phase[0])
        scale = 1.0 + m.pulse_amplitude * math.sin(2 * math.pi * t / m.pulse_period_s
                                                   + self._motion_phase[1])
        return T, scale

    def render(self) -> Rendered:
        """A fluoroscopy frame with its ground truth (wire mask, tip pixel, vessel mask)."""
        if self._renderer is None:
            self._renderer = FluoroRenderer(self.phantom.tree, self.camera, self.fluoro_params,
                                            seed=self.seed)
        elif self._renderer.seed != self.seed:    # reset to another seed: its background
            self._renderer.reseed(self.seed)
        T, scale = self.motion_transform()
        wire = self.wire_mm @ T[:3, :3].T + T[:3, 3]
        if self.motion.enabled:
            return self._renderer.render(wire, self._rng_imaging, vessel_transform=T,
                                         radius_scale=scale)
        return self._renderer.render(wire, self._rng_imaging)

    def frame(self) -> Frame:
        """What the C-arm delivers: the image, the calibrated camera, the time stamp."""
        rendered = self.render()
        self.last_rendered = rendered
        return Frame(image=rendered.image, camera=self.camera, t_s=self.sim_time_s)

    def close(self) -> None:
        """Release the physics client; safe to call twice."""
        self._physics.close()

    def __enter__(self) -> Simulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

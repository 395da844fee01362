"""Labelled fluoroscopy frames for guidewire segmentation, rendered from the simulator.

Wire poses are real simulator states: the ground-truth :class:`~vp3d.sim.oracle.Oracle` drives
the PyBullet wire toward a task's target, with random commands mixed in (wrong branches,
retractions, rolls), on the default phantom and on procedural variants. Each episode is imaged
in ``views_per_episode`` C-arm views drawn near its task's view (angles, isocentre), with
imaging parameters (dose, contrast, background) and vessel motion drawn per episode.

Splits are disjoint by construction (``split`` 0 = train, 1 = validation): episode ``e`` of a
split uses the simulator seed ``2 * (seed * 100_000 + e) + split`` and variant ``k`` the phantom
seed ``2 * (seed * 100_000 + k) + split`` (even for train, odd for validation), and every other
random draw (views, tasks, commands, imaging) comes from ``SeedSequence([seed, split])``, so no
simulator seed, variant or view is shared. One ``(n_frames, split, seed, params)`` gives
identical arrays on one machine.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from vp3d.geometry import Camera
from vp3d.phantoms import Phantom, default_phantom
from vp3d.phantoms.anatomy import random_params
from vp3d.phantoms.default import generate_phantom
from vp3d.sim.fluoro import FluoroParams, FluoroRenderer
from vp3d.sim.oracle import Oracle
from vp3d.sim.params import MotionParams
from vp3d.sim.simulator import SimulationError, Simulator

__all__ = ["DatasetParams", "LabelledFrames", "generate_dataset", "save_dataset", "load_dataset"]

_STRIDE = 100_000


@dataclass(frozen=True)
class DatasetParams:
    """How frames are drawn.

    ``episodes_per_phantom`` episodes (distinct tasks) per phantom; every other phantom is a
    procedural variant (``variant_every`` = 2), the rest the default phantom. An episode first
    lets the oracle advance (at most ``approach_commands``) until the wire shows in the task
    view, then runs ``record_commands`` commands, a fraction ``random_command_prob`` of them
    random, and records a candidate pose every ``record_every`` commands; ``frames_per_view``
    of the candidates in which at least ``min_wire_px`` wire pixels are visible are kept, evenly
    spaced, in each of ``views_per_episode`` views. Views differ from the task view by up to
    ``primary_jitter_deg`` / ``secondary_jitter_deg`` and ``isocenter_jitter_mm`` per axis.
    """

    episodes_per_phantom: int = 3
    variant_every: int = 2
    approach_commands: int = 80
    record_commands: int = 60
    record_every: int = 3
    random_command_prob: float = 0.3
    frames_per_view: int = 10
    views_per_episode: int = 2
    min_wire_px: int = 40
    primary_jitter_deg: float = 12.0
    secondary_jitter_deg: float = 8.0
    isocenter_jitter_mm: float = 25.0

    def __post_init__(self) -> None:
        for name in ("episodes_per_phantom", "variant_every", "record_commands", "record_every",
                     "frames_per_view", "views_per_episode", "min_wire_px"):
            if getattr(self, name) < 1:
                raise ValueError(f"DatasetParams.{name} must be >= 1")
        if not 0 <= self.random_command_prob <= 1:
            raise ValueError("DatasetParams.random_command_prob must lie in [0, 1]")


@dataclass(frozen=True, eq=False)
class LabelledFrames:
    """``images`` float16 (N, H, W) in [0, 1] (the renderer's float32 output, rounded);
    ``wire_masks`` bool (N, H, W); ``tip_px`` float64 (N, 2) (u, v), may lie outside the image;
    ``episode`` int (N,) index of the episode a frame comes from; ``info`` one dict per episode
    (phantom, task, simulator seed, views)."""

    images: NDArray[np.float16]
    wire_masks: NDArray[np.bool_]
    tip_px: NDArray[np.float64]
    episode: NDArray[np.int64]
    info: tuple[dict, ...]

    def __len__(self) -> int:
        return len(self.images)


def _jittered_camera(phantom: Phantom, view: str, rng: np.random.Generator,
                     p: DatasetParams) -> tuple[Camera, dict]:
    base = phantom.views[view]
    iso = np.asarray(base.isocenter_mm) + rng.uniform(-1, 1, 3) * p.isocenter_jitter_mm
    carm = replace(base,
                   primary_deg=float(np.clip(base.primary_deg + rng.uniform(-1, 1)
                                             * p.primary_jitter_deg, -180, 180)),
                   secondary_deg=float(np.clip(base.secondary_deg + rng.uniform(-1, 1)
                                               * p.secondary_jitter_deg, -60, 60)),
                   isocenter_mm=tuple(float(x) for x in iso))
    return carm.camera(), carm.to_json()


def _imaging(rng: np.random.Generator) -> FluoroParams:
    return FluoroParams(photons_per_px=float(rng.uniform(800.0, 4000.0)),
                        contrast_mu_per_mm=float(rng.uniform(0.02, 0.04)),
                        background_strength=float(rng.uniform(0.6, 1.1)),
                        blur_sigma_px=float(rng.uniform(0.5, 0.9)))


def _motion(rng: np.random.Generator) -> MotionParams:
    if rng.random() < 0.5:
        return MotionParams()
    return MotionParams(breath_amplitude_mm=float(rng.uniform(0.0, 5.0)),
                        pulse_amplitude=float(rng.uniform(0.0, 0.05)))


def _act(sim: Simulator, oracle: Oracle, rng: np.random.Generator, random_prob: float) -> None:
    if rng.random() < random_prob:
        sim.command(float(rng.uniform(-8.0, 8.0)), float(rng.uniform(-90.0, 90.0)))
    else:
        sim.command(*oracle.act(sim.tip_mm, sim.tip_direction))


def _visible(camera: Camera, wire_mm: NDArray[np.float64]) -> bool:
    return bool(camera.in_image(camera.project(wire_mm[-5:])).any())


def _poses(sim: Simulator, oracle: Oracle, camera: Camera, rng: np.random.Generator,
           p: DatasetParams) -> list[tuple[NDArray[np.float64], NDArray[np.float64], float]]:
    """Candidate (moved wire, vessel transform, radius scale) poses of one episode."""
    poses = []
    try:
        for _ in range(p.approach_commands):
            if _visible(camera, sim.wire_mm):
                break
            sim.command(*oracle.act(sim.tip_mm, sim.tip_direction))
        for k in range(p.record_commands):
            _act(sim, oracle, rng, p.random_command_prob)
            if k % p.record_every == 0:
                T, scale = sim.motion_transform()
                poses.append((sim.wire_mm @ T[:3, :3].T + T[:3, 3], T, scale))
    except SimulationError:
        pass  # the physics failed: keep the poses recorded so far
    return poses


def _episode(phantom: Phantom, task: int, sim_seed: int, rng: np.random.Generator,
             p: DatasetParams, sim: Simulator, out: list, info: list[dict]) -> None:
    view = phantom.task(task).view
    target = phantom.target_mm(phantom.task(task).target)
    sim.reset(sim_seed)
    oracle = Oracle(phantom.tree, target)
    poses = _poses(sim, oracle, phantom.camera(view), rng, p)
    views = []
    for _ in range(p.views_per_episode):
        camera, carm = _jittered_camera(phantom, view, rng, p)
        fluoro = _imaging(rng)
        renderer = FluoroRenderer(phantom.tree, camera, fluoro, seed=int(rng.integers(2**31)))
        frames = []
        for wire, T, scale in poses:
            moving = sim.motion.enabled
            r = renderer.render(wire, rng, vessel_transform=T if moving else None,
                                radius_scale=scale if moving else 1.0)
            if int(r.wire_mask.sum()) >= p.min_wire_px:
                frames.append(r)
        keep = np.unique(np.linspace(0, len(frames) - 1, p.frames_per_view).round().astype(int)) \
            if frames else []
        for i in keep:
            out.append((frames[i], len(info)))
        views.append({"carm": carm, "photons_per_px": fluoro.photons_per_px,
                      "frames": len(keep)})
    info.append({"phantom": phantom.name, "task": task, "sim_seed": sim_seed, "views": views})


def generate_dataset(n_frames: int, split: int, seed: int, params: DatasetParams = DatasetParams(),
                     progress: Callable[[int], None] | None = None) -> LabelledFrames:
    """Render ``n_frames`` labelled frames of ``split`` (0 train, 1 validation) for ``seed``.

    ``progress(k)`` is called with the number of frames collected so far after each episode.
    """
    if split not in (0, 1) or n_frames < 1:
        raise ValueError(f"need split 0 or 1 and n_frames >= 1, got {split}, {n_frames}")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), split]))
    base = int(seed) * _STRIDE
    out: list = []
    info: list[dict] = []
    k = 0
    while len(out) < n_frames:
        if k % params.variant_every == 1:
            variant_seed = 2 * (base + k) + split
            phantom = generate_phantom(random_params(np.random.default_rng(variant_seed)),
                                       variant_seed)
        else:
            phantom = default_phantom()
        tasks = rng.permutation(sorted(phantom.tasks))[:params.episodes_per_phantom]
        with Simulator(phantom, int(tasks[0]), seed=0, motion=_motion(rng)) as sim:
            for task in tasks:
                if len(out) >= n_frames:
                    break
                _episode(phantom, int(task), 2 * (base + len(info)) + split, rng, params, sim,
                         out, info)
                if progress is not None:
                    progress(min(len(out), n_frames))
        k += 1
    out = out[:n_frames]
    return LabelledFrames(
        images=np.stack([r.image for r, _ in out]).astype(np.float16),
        wire_masks=np.stack([r.wire_mask for r, _ in out]),
        tip_px=np.stack([r.tip_px for r, _ in out]).astype(np.float64),
        episode=np.array([e for _, e in out], np.int64), info=tuple(info))


def save_dataset(path: str | Path, data: LabelledFrames) -> Path:
    """Write ``data`` to one compressed ``.npz`` (masks bit-packed); returns the path."""
    import json

    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp.npz")
    np.savez_compressed(tmp, images=data.images, wire_masks=np.packbits(data.wire_masks, axis=-1),
                        shape=np.array(data.wire_masks.shape), tip_px=data.tip_px,
                        episode=data.episode, info=np.array(json.dumps(list(data.info))))
    tmp.replace(path)
    return path


def load_dataset(path: str | Path) -> LabelledFrames:
    """Read a file written by :func:`save_dataset`."""
    import json

    with np.load(path) as z:
        shape = tuple(int(s) for s in z["shape"])
        masks = np.unpackbits(z["wire_masks"], axis=-1, count=shape[-1]).astype(bool)
        return LabelledFrames(images=z["images"], wire_masks=masks.reshape(shape),
                              tip_px=z["tip_px"], episode=z["episode"],
                              info=tuple(json.loads(str(z["info"]))))

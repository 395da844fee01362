"""Observation builders of the navigation environment: fluoroscopy images or a stEVE-like state.

Each builder has a Gymnasium ``space``, ``reset(world)`` (the first observation of an episode)
and ``step(world, command)`` (the observation after ``command`` was executed). The builders only
read the world; they never move it.

* :class:`ImageObservation` — the last ``n_frames`` fluoroscopy frames (``world.frame().image``,
  float32 512 x 512 in [0, 1]) downsampled by area averaging to ``size_px`` square, as uint8
  ``round(255 * I)``, channel-first ``(n_frames, size_px, size_px)``, oldest frame first (what
  SB3's ``CnnPolicy`` takes). At reset the first frame fills every slot.
* :class:`StateObservation` — a float32 vector, stEVE's ``Tracking2D`` + memory + target +
  last action. The tracked points are the **true** wire (``world.wire_mm``) resampled every
  ``spacing_mm`` of arc length back from the tip, projected with the task camera: stEVE's RL
  baseline gets them from the simulator too; here they are given as state, not estimated from
  images. Coordinates are normalised image coordinates ``(u - (W - 1) / 2) / (W / 2)`` (the
  detector spans [-1, 1]; points off the detector keep their coordinates up to
  ``[-STATE_BOUND, STATE_BOUND]`` = [-10, 10], then are clipped). Vessel motion is not applied.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from vp3d.errors import InputError
from vp3d.geometry import Camera
from vp3d.interfaces import Frame

__all__ = ["ObservationParams", "ObservationBuilder", "ImageObservation", "StateObservation",
           "STATE_BOUND", "downsample_u8", "tip_points_mm", "normalized_px"]

# Normalised image coordinates are clipped to this (the detector spans [-1, 1]). The wire enters
# far outside the task views (the default phantom's tree spans up to 9.3 half-widths below the
# arch views' centre), so the bound is wide enough for the state to tell where it is.
STATE_BOUND = 10.0


@dataclass(frozen=True)
class ObservationParams:
    """``size_px``, ``n_frames``: the image stack; ``n_points``, ``spacing_mm``: the tracked wire
    points of the state (stEVE's Tracking2D defaults: 3 points, 2 mm apart)."""

    size_px: int = 84
    n_frames: int = 4
    n_points: int = 3
    spacing_mm: float = 2.0

    def __post_init__(self) -> None:
        for name in ("size_px", "n_frames", "n_points"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise InputError(f"must be a positive integer, got {value!r}",
                                 field=f"ObservationParams.{name}")
        if not isinstance(self.spacing_mm, int | float) or not math.isfinite(self.spacing_mm) \
                or self.spacing_mm <= 0:
            raise InputError(f"must be a positive finite number, got {self.spacing_mm!r}",
                             field="ObservationParams.spacing_mm")


class _World(Protocol):
    camera: Camera

    @property
    def wire_mm(self) -> NDArray[np.float64]: ...

    def frame(self) -> Frame: ...


class ObservationBuilder(Protocol):
    """Builds the observations of one episode from the world."""

    space: spaces.Box

    def reset(self, world: _World) -> np.ndarray:
        """The first observation after the world was reset."""
        ...

    def step(self, world: _World, command: tuple[float, float]) -> np.ndarray:
        """The observation after ``command`` (translate_mm, rotate_deg) was executed."""
        ...


def downsample_u8(image: NDArray[np.float32], size_px: int) -> NDArray[np.uint8]:
    """A float image in [0, 1] area-averaged to ``size_px`` x ``size_px``, as uint8 0..255."""
    small = cv2.resize(np.asarray(image, np.float32), (size_px, size_px),
                       interpolation=cv2.INTER_AREA)
    return np.clip(small * 255.0 + 0.5, 0.0, 255.0).astype(np.uint8)


def tip_points_mm(wire_mm: NDArray[np.float64], n_points: int,
                  spacing_mm: float) -> NDArray[np.float64]:
    """Points (n_points, 3) on the polyline ``wire_mm`` (entry first, tip last) at arc lengths
    0, spacing_mm, 2 spacing_mm, ... back from the tip; clamped at the entry."""
    back = np.asarray(wire_mm, np.float64)[::-1]
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(back, axis=0), axis=1))])
    s = np.arange(n_points) * float(spacing_mm)
    return np.stack([np.interp(s, arc, back[:, k]) for k in range(3)], axis=1)


def normalized_px(camera: Camera, points_mm: NDArray[np.float64]) -> NDArray[np.float64]:
    """Normalised image coordinates (N, 2) of world points: the detector spans [-1, 1]; clipped
    to ``[-STATE_BOUND, STATE_BOUND]`` (a point behind the source maps to the bound)."""
    w, h = camera.size_px
    uv = camera.project(points_mm).reshape(-1, 2)
    centre = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    norm = (uv - centre) / np.array([w / 2.0, h / 2.0])
    norm = np.nan_to_num(norm, nan=STATE_BOUND)
    return np.clip(norm, -STATE_BOUND, STATE_BOUND)


class ImageObservation:
    """The last ``n_frames`` downsampled fluoroscopy frames, uint8 ``(n_frames, H, W)``."""

    def __init__(self, params: ObservationParams):
        self.params = params
        shape = (params.n_frames, params.size_px, params.size_px)
        self.space = spaces.Box(0, 255, shape=shape, dtype=np.uint8)
        self._stack = np.zeros(shape, np.uint8)
        self.last_image: NDArray[np.float32] | None = None   # the last full-size frame

    def _grab(self, world: _World) -> NDArray[np.uint8]:
        self.last_image = world.frame().image
        return downsample_u8(self.last_image, self.params.size_px)

    def reset(self, world: _World) -> np.ndarray:
        self._stack[:] = self._grab(world)[None]
        return self._stack.copy()

    def step(self, world: _World, command: tuple[float, float]) -> np.ndarray:
        self._stack = np.roll(self._stack, -1, axis=0)
        self._stack[-1] = self._grab(world)
        return self._stack.copy()


class StateObservation:
    """float32 vector ``[now (n_points, 2), before (n_points, 2), target (2,), last (2,)]``:
    the tracked wire points now and after the previous command (tip first, normalised image
    coordinates), the target's projection, and the last command as ``(translate_mm /
    max_translate_mm, rotate_deg / max_rotate_deg)`` clipped to [-1, 1] (zeros after reset;
    "before" equals "now" after reset)."""

    def __init__(self, params: ObservationParams, camera: Camera,
                 target_mm: NDArray[np.float64], max_translate_mm: float,
                 max_rotate_deg: float):
        self.params, self.camera = params, camera
        self._target = normalized_px(camera, np.asarray(target_mm, float)[None])[0]
        self._scale = np.array([max_translate_mm, max_rotate_deg], np.float64)
        n = 4 * params.n_points + 4
        self.space = spaces.Box(-STATE_BOUND, STATE_BOUND, shape=(n,), dtype=np.float32)
        self._now = np.zeros((params.n_points, 2))

    def _track(self, world: _World) -> NDArray[np.float64]:
        p = self.params
        return normalized_px(self.camera, tip_points_mm(world.wire_mm, p.n_points, p.spacing_mm))

    def _vector(self, now: NDArray[np.float64], before: NDArray[np.float64],
                last: NDArray[np.float64]) -> np.ndarray:
        return np.concatenate([now.ravel(), before.ravel(), self._target,
                               np.clip(last, -1.0, 1.0)]).astype(np.float32)

    def reset(self, world: _World) -> np.ndarray:
        self._now = self._track(world)
        return self._vector(self._now, self._now, np.zeros(2))

    def step(self, world: _World, command: tuple[float, float]) -> np.ndarray:
        before, self._now = self._now, self._track(world)
        return self._vector(self._now, before, np.asarray(command, float) / self._scale)

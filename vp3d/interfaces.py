"""The two interfaces between the pilot and the world: an :class:`Imager` that delivers X-ray
frames and a :class:`Robot` that executes translate/rotate commands.

The simulator backend (:mod:`vp3d.sim`) and the hardware backend (ROS) implement exactly these,
so the pilot cannot tell them apart, and cannot see ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from vp3d.geometry import Camera

__all__ = ["Frame", "Imager", "Robot", "BackendError"]


class BackendError(RuntimeError):
    """The robot or the imager failed (hardware fault, lost connection, physics failure)."""


@dataclass(frozen=True, eq=False)
class Frame:
    """One fluoroscopy frame: ``image`` float32 (H, W), brighter = less attenuation (as a
    detector reads), the calibrated ``camera`` it was taken with, and its time stamp ``t_s``."""

    image: NDArray[np.float32]
    camera: Camera
    t_s: float


@runtime_checkable
class Imager(Protocol):
    """Delivers the current X-ray frame."""

    def frame(self) -> Frame:
        """Acquire and return one frame (blocks for the imaging latency)."""
        ...


@runtime_checkable
class Robot(Protocol):
    """Drives the guidewire: translation along its axis and rotation about it."""

    def command(self, translate_mm: float, rotate_deg: float) -> None:
        """Execute one command (advance > 0, retract < 0; rotation about the wire axis, degrees)
        and return when it is done; raise ValueError for NaN/inf/out-of-range values (nothing
        moves) and BackendError when the device fails."""
        ...

    def stop(self) -> None:
        """Stop all motion now."""
        ...

    def close(self) -> None:
        """Release the device; safe to call twice."""
        ...

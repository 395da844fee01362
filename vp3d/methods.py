"""The one interface every navigation method is scored through: briefing and frames in,
commands out.

The benchmark harness gives a method what a real system has before the first frame (a
:class:`Briefing`: the pre-operative map, the C-arm calibration and the operator's target; never
ground truth), then one :class:`~vp3d.interfaces.Frame` per control loop, and executes the
:class:`Action` it answers on the robot. The built-in methods (``vp3d``, ``vp3d-plus``, ``rl``,
``operator``) implement it, and so can a user's own strategy or trained policy: pass
``--methods package.module:factory`` to ``vp3d bench``, where ``factory(seed)`` returns a
:class:`Method`.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from vp3d.errors import InputError
from vp3d.geometry import Camera
from vp3d.interfaces import Frame
from vp3d.tree import VesselTree

__all__ = ["Briefing", "Action", "Method", "load_factory"]


@dataclass(frozen=True, eq=False)
class Briefing:
    """What a method knows before the first frame.

    ``tree``: the pre-operative vessel map (centerlines with radii, in the pre-operative CT
    frame, mm); ``camera``: the calibrated C-arm of this procedure; ``target_mm`` (3,) and
    ``target_name``: the operator's destination; ``r_th_mm``: the reach radius the harness
    judges success with; ``max_loops``: the harness's loop limit; ``click_tip``: the
    operator's one click on the first frame, ``click_tip(candidates_px (K, 2), image_shape) ->
    index`` of the wire end that is the tip (a surgeon clicks it on the screen; in simulation a
    scripted operator picks the candidate nearest the true tip), or None.
    """

    tree: VesselTree
    camera: Camera
    target_mm: NDArray[np.float64]
    target_name: str
    r_th_mm: float
    max_loops: int
    click_tip: Callable[[NDArray[np.float64], tuple[int, int]], int] | None = None


@dataclass(frozen=True)
class Action:
    """One control loop's answer.

    ``translate_mm`` (advance > 0) and ``rotate_deg`` go to the robot; ``done`` says the method
    believes it has arrived (the episode then ends and is judged); ``estimated_tip_mm`` (3,) or
    None is the method's own belief, recorded for analysis; ``timings_ms`` its per-module compute
    time this loop.
    """

    translate_mm: float
    rotate_deg: float
    done: bool = False
    estimated_tip_mm: tuple[float, float, float] | None = None
    timings_ms: dict[str, float] = field(default_factory=dict)


@runtime_checkable
class Method(Protocol):
    """A navigation method: reset once per episode, then one action per frame."""

    name: str

    def reset(self, briefing: Briefing) -> None:
        """Start an episode with this briefing (a method keeps its own seeded generator)."""
        ...

    def act(self, frame: Frame) -> Action:
        """The next command, given the current frame."""
        ...


def load_factory(spec: str) -> Callable[[int], Method]:
    """``package.module:factory`` -> the factory; InputError naming ``--methods`` if it cannot
    be imported or is not callable."""
    module_name, sep, attr = spec.partition(":")
    if not sep or not module_name or not attr:
        raise InputError(f"{spec!r} is not a built-in method or 'package.module:factory'",
                         field="--methods")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise InputError(f"cannot import {module_name!r}: {exc}", field="--methods") from None
    factory = getattr(module, attr, None)
    if not callable(factory):
        raise InputError(f"{module_name!r} has no callable {attr!r}", field="--methods")
    return factory

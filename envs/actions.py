"""Action maps of the navigation environment: an agent's action -> one robot command.

A robot command is ``(translate_mm, rotate_deg)``: advance (> 0) or retract (< 0) the wire by
``translate_mm`` and roll it by ``rotate_deg`` about its axis, as
:meth:`vp3d.interfaces.Robot.command` takes it.

* :class:`DiscreteActions` — the pilot's own command set (Algorithm 1 of the VascularPilot3D
  paper), so the RL baseline and the classical pilot act through the same commands: forward
  ``c``, backward ``c``, forward and rotate, backward and rotate, rotate. ``c`` is drawn
  uniformly in ``[step_min_mm, step_max_mm]`` (the paper: 8-12 mm) from the generator the
  environment passes in; "rotate" is one roll step of ``rotate_step_deg``.
* :class:`ContinuousActions` — ``Box([-max_translate_mm, -max_rotate_deg],
  [max_translate_mm, max_rotate_deg])`` in physical units; actions outside are clipped.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from gymnasium import spaces
from numpy.typing import ArrayLike

from vp3d.errors import InputError

__all__ = ["ActionParams", "ActionMap", "Command", "DiscreteActions", "ContinuousActions",
           "DISCRETE_COMMANDS", "make_action_map"]

Command = tuple[float, float]   # (translate_mm, rotate_deg)

# Discrete action index -> (translation sign, roll steps): Algorithm 1's command set.
DISCRETE_COMMANDS: tuple[tuple[str, int, int], ...] = (
    ("forward", 1, 0),
    ("backward", -1, 0),
    ("forward_rotate", 1, 1),
    ("backward_rotate", -1, 1),
    ("rotate", 0, 1),
)


@dataclass(frozen=True)
class ActionParams:
    """Command sizes. Discrete: translation ``c`` uniform in ``[step_min_mm, step_max_mm]``,
    one roll of ``rotate_step_deg``. Continuous: the Box half-widths ``max_translate_mm`` and
    ``max_rotate_deg`` (also the scale of the last action in the state observation)."""

    step_min_mm: float = 8.0
    step_max_mm: float = 12.0
    rotate_step_deg: float = 30.0
    max_translate_mm: float = 12.0
    max_rotate_deg: float = 180.0

    def __post_init__(self) -> None:
        for name in ("step_min_mm", "step_max_mm", "rotate_step_deg", "max_translate_mm",
                     "max_rotate_deg"):
            value = getattr(self, name)
            if not isinstance(value, int | float) or not math.isfinite(value) or value <= 0:
                raise InputError(f"must be a positive finite number, got {value!r}",
                                 field=f"ActionParams.{name}")
        if self.step_max_mm < self.step_min_mm:
            raise InputError("must be >= step_min_mm", field="ActionParams.step_max_mm")
        if self.step_max_mm > self.max_translate_mm:
            raise InputError("must be <= max_translate_mm", field="ActionParams.step_max_mm")
        if self.rotate_step_deg > self.max_rotate_deg:
            raise InputError("must be <= max_rotate_deg", field="ActionParams.rotate_step_deg")


class ActionMap(Protocol):
    """Turns an action of ``space`` into one robot command."""

    space: spaces.Space
    params: ActionParams

    def to_command(self, action: object, rng: np.random.Generator) -> Command:
        """The command for ``action``; ``rng`` supplies any randomness (the step size ``c``)."""
        ...


class DiscreteActions:
    """``Discrete(5)``: 0 forward ``c``, 1 backward ``c``, 2 forward ``c`` and roll, 3 backward
    ``c`` and roll, 4 roll only; a roll is ``+rotate_step_deg`` (Algorithm 1 always rolls one
    way; a full turn is 360 / rotate_step_deg rolls)."""

    def __init__(self, params: ActionParams = ActionParams()):
        self.params = params
        self.space = spaces.Discrete(len(DISCRETE_COMMANDS))

    def to_command(self, action: object, rng: np.random.Generator) -> Command:
        try:
            value = np.asarray(action, np.float64).reshape(-1)
        except (TypeError, ValueError):
            value = np.array([np.nan])
        if value.size != 1 or not float(value[0]).is_integer() \
                or not 0 <= value[0] < self.space.n:
            raise InputError(f"must be an integer in [0, {self.space.n - 1}], got {action!r}",
                             field="action")
        index = int(value[0])
        _, sign, rolls = DISCRETE_COMMANDS[index]
        p = self.params
        translate = sign * float(rng.uniform(p.step_min_mm, p.step_max_mm)) if sign else 0.0
        return translate, rolls * p.rotate_step_deg


class ContinuousActions:
    """``Box(2,)`` float32 ``[translate_mm, rotate_deg]`` in ``[-max_translate_mm,
    max_translate_mm] x [-max_rotate_deg, max_rotate_deg]``; values outside are clipped, NaN
    raises. For PPO-style Gaussian policies wrap the env in
    ``gymnasium.wrappers.RescaleAction(env, -1, 1)``."""

    def __init__(self, params: ActionParams = ActionParams()):
        self.params = params
        high = np.array([params.max_translate_mm, params.max_rotate_deg], np.float32)
        self.space = spaces.Box(-high, high, dtype=np.float32)

    def to_command(self, action: ArrayLike, rng: np.random.Generator) -> Command:
        a = np.asarray(action, np.float64).reshape(-1)
        if a.shape != (2,) or not np.isfinite(a).all():
            raise InputError(f"must be two finite numbers [translate_mm, rotate_deg], got "
                             f"{action!r}", field="action")
        a = np.clip(a, self.space.low, self.space.high)
        return float(a[0]), float(a[1])


def make_action_map(kind: str, params: ActionParams = ActionParams()) -> ActionMap:
    """``"discrete"`` or ``"continuous"``."""
    if kind == "discrete":
        return DiscreteActions(params)
    if kind == "continuous":
        return ContinuousActions(params)
    raise InputError(f"must be 'discrete' or 'continuous', got {kind!r}", field="action")

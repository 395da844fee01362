"""``vp3d/Navigate-v0``: drive a guidewire to a task's target, a thin Gymnasium loop over a world.

The world (:class:`vp3d.sim.Simulator`, or the fast fake :class:`vp3d.sim.KinematicWorld`, or any
object with their surface) owns the physics and the imaging; the action map, the observation
builder and the route progress are injected parts (:mod:`vp3d.envs.actions`,
:mod:`vp3d.envs.observations`, :mod:`vp3d.envs.rewards`). See :class:`NavigateEnv` for the spec.
"""

from __future__ import annotations

import os
from functools import lru_cache
from typing import Any, Protocol

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from vp3d.envs.actions import ActionParams, make_action_map
from vp3d.envs.observations import ImageObservation, ObservationParams, StateObservation
from vp3d.envs.rewards import RewardParams, RouteProgress, step_reward
from vp3d.errors import InputError
from vp3d.geometry import Camera
from vp3d.interfaces import Frame
from vp3d.phantoms import Phantom, default_phantom, load_phantom
from vp3d.sim import KinematicWorld, SimulationError, Simulator
from vp3d.sim.simulator import CommandResult

__all__ = ["NavigateEnv", "World", "resolve_phantom"]

_ACTIONS, _OBS, _REWARD = ActionParams(), ObservationParams(), RewardParams()   # frozen defaults


@lru_cache(maxsize=1)
def _default_phantom() -> Phantom:
    # A Phantom is immutable: every env of a process (a vectorised training) shares one.
    return default_phantom()


def resolve_phantom(phantom: Phantom | str | os.PathLike | None) -> Phantom:
    """None or ``"default"``: the default phantom (built once per process); a path: a phantom
    folder (:func:`vp3d.phantoms.load_phantom`); a Phantom: itself. Paths keep ``gym.make``
    kwargs picklable (a Phantom object is not: SubprocVecEnv and ``env.spec.make`` copy them)."""
    if phantom is None or (isinstance(phantom, str) and phantom == "default"):
        return _default_phantom()
    if isinstance(phantom, str | os.PathLike):
        return load_phantom(phantom)
    if not isinstance(phantom, Phantom):
        raise InputError(f"must be a Phantom, a phantom folder or 'default', got {phantom!r}",
                         field="phantom")
    return phantom


class World(Protocol):
    """What the environment needs of a simulated world (Simulator and KinematicWorld have it)."""

    phantom: Phantom
    camera: Camera
    sim_time_s: float

    @property
    def tip_mm(self) -> NDArray[np.float64]: ...

    @property
    def wire_mm(self) -> NDArray[np.float64]: ...

    def reset(self, seed: int | None = None) -> None: ...

    def command(self, translate_mm: float, rotate_deg: float) -> CommandResult: ...

    def frame(self) -> Frame: ...

    def close(self) -> None: ...


class NavigateEnv(gym.Env):
    """Navigate a guidewire from the femoral access to the target of task ``task``.

    **Arguments.** ``task``: the phantom's task number (its target and C-arm view). ``obs``:
    ``"image"`` or ``"state"``. ``action``: ``"discrete"`` or ``"continuous"``. ``world``:
    ``"sim"`` (a :class:`~vp3d.sim.Simulator`, built once here), ``"kinematic"`` (the
    :class:`~vp3d.sim.KinematicWorld` test fake), or a world object to use (its phantom and
    view; the env does not close a world it did not build). ``max_steps``: truncation.
    ``phantom``: None or ``"default"`` for the default phantom, a phantom folder, or a
    :class:`~vp3d.phantoms.Phantom` (not picklable: prefer a path in ``gym.make``).
    ``actions``, ``observation``, ``reward``: the parameters of :mod:`~vp3d.envs.actions`,
    :mod:`~vp3d.envs.observations`, :mod:`~vp3d.envs.rewards`. ``render_mode``: None or
    ``"rgb_array"`` (the last full-size frame, grey as RGB uint8).

    **Actions** (one action = one robot command; 10 mm take 0.29 s of simulated time at
    35 mm/s, a 30 deg roll 0.17 s):

    =========== ====================================================================
    discrete    ``Discrete(5)``: 0 forward c, 1 backward c, 2 forward c + roll,
                3 backward c + roll, 4 roll; c ~ U[8, 12] mm (from ``np_random``),
                roll = +30 deg (``actions.step_min_mm/step_max_mm/rotate_step_deg``)
    continuous  ``Box(2,)`` float32 [translate_mm in [-12, 12] (> 0 advances),
                rotate_deg in [-180, 180]]; clipped to the box
    =========== ====================================================================

    **Observations** (defaults; :class:`~vp3d.envs.observations.ObservationParams` sets the
    sizes). In the default phantom the wire starts below every task's view (the femoral access):
    the first frames show no wire and the state's tip has |v| > 1.

    ======= =================================================================================
    image   uint8 ``(4, 84, 84)`` in [0, 255]: the last 4 fluoroscopy frames (oldest first),
            area-downsampled from 512 x 512, ``round(255 * intensity)``
    state   float32 ``(16,)`` in [-10, 10]: [0:6] the true wire's tip, tip - 2 mm, tip - 4 mm
            (arc length) projected with the task camera, (u, v) normalised so the detector
            spans [-1, 1] (off-detector points keep their coordinates, clipped at +-10: the
            wire enters below the task views); [6:12] the same before the last command;
            [12:14] the target, same units; [14:16] last command (translate_mm / 12,
            rotate_deg / 180), in [-1, 1]
    ======= =================================================================================

    **Reward** (stEVE): ``+1`` on reaching the target, ``-0.005`` per step, ``+0.001`` per mm of
    route progress (the decrease of the remaining centerline path from the tip's node to the
    target's node; negative when the wire moves away), see :mod:`~vp3d.envs.rewards`.

    **Episode end.** *terminated*: the true tip is within ``reward.reach_mm`` (5 mm, the
    oracle's radius) of the target (success), or the world raised
    :class:`~vp3d.sim.SimulationError` (failure: ``info["error"]`` holds the message, the
    observation is the previous one, the reward is the step penalty only). *truncated*: after
    ``max_steps`` steps. A ``SimulationError`` in ``reset`` propagates.

    **Seeding.** ``reset(seed=...)`` seeds ``np_random`` (Gymnasium), then draws the world's seed
    and later the step sizes c from it: one seed, one episode. No global random state.

    **info** (per step, the episode-record fields of DESIGN §5): ``tip_mm`` (3,) true tip,
    ``success``, ``final_error_mm`` (distance tip-target now), ``max_force_n`` (largest wall
    force of the episode so far), ``sim_time_s``, ``loops`` (commands so far), ``error`` (None
    or the message), ``command`` (translate_mm, rotate_deg), ``remaining_mm``, ``progress_mm``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(self, task: int = 1, obs: str = "state", action: str = "discrete",
                 world: str | World = "sim", max_steps: int = 300,
                 phantom: Phantom | str | os.PathLike | None = None, *,
                 actions: ActionParams = _ACTIONS,
                 observation: ObservationParams = _OBS, reward: RewardParams = _REWARD,
                 render_mode: str | None = None):
        if not isinstance(max_steps, int) or max_steps < 1:
            raise InputError(f"must be a positive integer, got {max_steps!r}", field="max_steps")
        if render_mode not in (None, "rgb_array"):
            raise InputError(f"must be None or 'rgb_array', got {render_mode!r}",
                             field="render_mode")
        if obs not in ("image", "state"):
            raise InputError(f"must be 'image' or 'state', got {obs!r}", field="obs")
        self._world, self._owns_world = self._make_world(world, phantom, task)
        self.phantom: Phantom = self._world.phantom
        self.task_number, self.max_steps, self.render_mode = task, max_steps, render_mode
        self.target_mm = self.phantom.target_mm(self.phantom.task(task).target)
        self.reward_params = reward
        self._actions = make_action_map(action, actions)
        if obs == "image":
            self._obs: ImageObservation | StateObservation = ImageObservation(observation)
        else:
            self._obs = StateObservation(observation, self._world.camera, self.target_mm,
                                         actions.max_translate_mm, actions.max_rotate_deg)
        self._progress = RouteProgress(self.phantom.tree, self.target_mm)
        self.action_space = self._actions.space
        self.observation_space = self._obs.space
        self._last_obs: np.ndarray | None = None

    @staticmethod
    def _make_world(world: str | World, phantom: Phantom | str | os.PathLike | None,
                    task: int) -> tuple[World, bool]:
        if not isinstance(world, str):
            if phantom is not None and phantom is not world.phantom:
                raise InputError("an injected world brings its own phantom; pass phantom=None",
                                 field="phantom")
            world.phantom.task(task)   # an unknown task raises InputError
            return world, False
        phantom = resolve_phantom(phantom)
        if world == "sim":
            return Simulator(phantom, task=task), True
        if world == "kinematic":
            return KinematicWorld(phantom, task=task), True
        raise InputError(f"must be 'sim', 'kinematic' or a world object, got {world!r}",
                         field="world")

    @property
    def world(self) -> World:
        """The world (ground truth for the harness and the oracle; never for a pilot)."""
        return self._world

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode: the wire at the entry; ``options`` is unused."""
        super().reset(seed=seed)
        self._world.reset(int(self.np_random.integers(2**31 - 1)))
        self._steps, self._max_force_n, self._done = 0, 0.0, False
        self._remaining_mm = self._progress.remaining_mm(self._world.tip_mm)
        self._last_obs = self._obs.reset(self._world)
        return self._last_obs, self._info(None, (0.0, 0.0), 0.0)

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Execute one command; see the class docstring for reward and episode end."""
        if self._last_obs is None or self._done:
            raise RuntimeError("call reset() before step() (and after an episode ends)")
        command = self._actions.to_command(action, self.np_random)
        self._steps += 1
        try:
            result = self._world.command(*command)
            obs = self._obs.step(self._world, command)
        except SimulationError as exc:
            self._done = True
            info = self._info(f"{type(exc).__name__}: {exc}", command, 0.0)
            return self._last_obs, step_reward(self.reward_params, False, 0.0), True, False, info
        self._max_force_n = max(self._max_force_n, float(result.max_force_n))
        remaining = self._progress.remaining_mm(self._world.tip_mm)
        progress, self._remaining_mm = self._remaining_mm - remaining, remaining
        info = self._info(None, command, progress)
        terminated = bool(info["success"])
        truncated = not terminated and self._steps >= self.max_steps
        self._done = terminated or truncated
        self._last_obs = obs
        return obs, step_reward(self.reward_params, terminated, progress), terminated, \
            truncated, info

    def _info(self, error: str | None, command: tuple[float, float],
              progress_mm: float) -> dict[str, Any]:
        tip = self._world.tip_mm
        distance = float(np.linalg.norm(tip - self.target_mm))
        return {"tip_mm": tip, "success": error is None and distance <= self.reward_params.reach_mm,
                "final_error_mm": distance, "max_force_n": self._max_force_n,
                "sim_time_s": float(self._world.sim_time_s), "loops": self._steps, "error": error,
                "command": command, "remaining_mm": self._remaining_mm,
                "progress_mm": float(progress_mm)}

    def render(self) -> np.ndarray | None:
        """``"rgb_array"``: the last full-size frame (H, W, 3) uint8; None without a mode."""
        if self.render_mode is None:
            return None
        image = getattr(self._obs, "last_image", None)
        if image is None:
            image = self._world.frame().image
        grey = np.clip(np.asarray(image) * 255.0 + 0.5, 0, 255).astype(np.uint8)
        return np.repeat(grey[:, :, None], 3, axis=2)

    def close(self) -> None:
        """Close the world if this env built it; safe to call twice."""
        if self._owns_world:
            self._world.close()

"""Environment speed for ``vp3d perf``: steps per second of ``vp3d/Navigate-v0`` on one core.

:func:`bench_env` builds one :class:`~vp3d.sim.Simulator` (default phantom, ``task``) and injects
it into a state and an image environment (discrete actions), then drives each with one fixed
random policy: ``n_steps`` actions drawn uniformly from the five discrete commands by
``np.random.default_rng(seed)``, the env reset with ``seed`` (and ``seed + k`` after the k-th
episode end). A step is one 8-12 mm command, about 0.3 s of simulated time.

* ``env_steps_per_s_state`` / ``env_steps_per_s_image``: steps / wall seconds inside ``step()``
  (resets not counted);
* ``env_world_commands_per_s``: the same commands the state run executed, replayed on the bare
  simulator in the same process: the ceiling the env can reach;
* ``*_per_cpu_s_*``: the same rates per CPU second of this process (everything runs in one
  thread), steadier than wall time on a shared machine;
* ``env_episode_ends``: episode ends (success, ``SimulationError`` or ``max_steps``) in both runs;
* ``env_sim_s_per_step``: simulated seconds per step in the state run's last episode.

OpenCV runs single-threaded during the benchmark (restored after).
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from vp3d.envs.navigate import NavigateEnv, resolve_phantom
from vp3d.perf import Metrics
from vp3d.sim import SimulationError, Simulator

__all__ = ["bench_env"]


class _Clock:
    """Accumulates wall and CPU seconds (this process) over ``with`` blocks."""

    def __init__(self) -> None:
        self.wall_s = self.cpu_s = 0.0

    def __enter__(self) -> None:
        self._t = (time.perf_counter(), time.process_time())

    def __exit__(self, *exc: object) -> None:
        self.wall_s += time.perf_counter() - self._t[0]
        self.cpu_s += time.process_time() - self._t[1]


def _run(env: NavigateEnv, actions: np.ndarray, seed: int) -> tuple[_Clock, int, list]:
    """Time in step(), episode ends, and the commands executed (by episode)."""
    env.reset(seed=seed)
    clock, ends, episodes = _Clock(), 0, [[]]
    for action in actions.tolist():
        with clock:
            _, _, terminated, truncated, info = env.step(action)
        episodes[-1].append(info["command"])
        if terminated or truncated:
            ends += 1
            env.reset(seed=seed + ends)
            episodes.append([])
    return clock, ends, episodes


def _replay(sim: Simulator, env: NavigateEnv, episodes: list, seed: int) -> tuple[_Clock, int]:
    """Time and count of the bare simulator executing the same commands."""
    clock, n = _Clock(), 0
    for k, commands in enumerate(episodes):
        env.reset(seed=seed + k)          # the same world seed as in the env's run
        for translate, rotate in commands:
            try:
                with clock:
                    sim.command(translate, rotate)
            except SimulationError:
                break
            n += 1
    return clock, n


def bench_env(n_steps: int = 100, seed: int = 0, task: int = 1, max_steps: int = 300) -> Metrics:
    """Steps per second of the state and image environments over one simulator (see module)."""
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    sim = Simulator(resolve_phantom(None), task=task, seed=seed)
    try:
        actions = np.random.default_rng(seed).integers(0, 5, size=n_steps)
        state = NavigateEnv(task, obs="state", world=sim, max_steps=max_steps)
        image = NavigateEnv(task, obs="image", world=sim, max_steps=max_steps)
        clock_state, ends_state, episodes = _run(state, actions, seed)
        sim_s_per_step = sim.sim_time_s / max(len(episodes[-1]), 1)
        clock_world, n_world = _replay(sim, state, episodes, seed)
        clock_image, ends_image, _ = _run(image, actions, seed)
    finally:
        sim.close()
        cv2.setNumThreads(threads)

    def rate(n: int, seconds: float) -> dict[str, float | str]:
        return {"value": round(n / seconds, 1), "unit": "1/s"}

    return {
        "env_steps_per_s_state": rate(n_steps, clock_state.wall_s),
        "env_steps_per_s_image": rate(n_steps, clock_image.wall_s),
        "env_world_commands_per_s": rate(n_world, clock_world.wall_s),
        "env_steps_per_cpu_s_state": rate(n_steps, clock_state.cpu_s),
        "env_steps_per_cpu_s_image": rate(n_steps, clock_image.cpu_s),
        "env_world_commands_per_cpu_s": rate(n_world, clock_world.cpu_s),
        "env_episode_ends": {"value": ends_state + ends_image, "unit": "episodes"},
        "env_sim_s_per_step": {"value": round(sim_s_per_step, 3), "unit": "s"},
    }

"""Oracle demonstrations for behaviour cloning, and the episode start the benchmark uses.

* :class:`InViewWorld` wraps a world (a :class:`~vp3d.sim.Simulator` or
  :class:`~vp3d.sim.KinematicWorld`) so that ``reset`` also drives the wire from the femoral
  access into the task's field of view with the ground-truth oracle, as the benchmark harness
  does before a method's first frame: both call :func:`vp3d.sim.oracle.bring_into_view`.
* :func:`oracle_action` maps one oracle command ``(translate_mm, rotate_deg)`` to the env's
  discrete action (:data:`vp3d.envs.actions.DISCRETE_COMMANDS`).
* :func:`record_demos` runs the oracle through ``vp3d/Navigate-v0`` (image observations,
  discrete actions) on training seeds and returns the transitions.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from vp3d.envs.navigate import NavigateEnv
from vp3d.phantoms import Phantom
from vp3d.sim import KinematicWorld, Simulator
from vp3d.sim.oracle import Oracle, bring_into_view

__all__ = ["InViewWorld", "Demos", "oracle_action", "record_demos", "make_world"]

# The shipped policy's demonstrations started 40 px inside the image (the harness now starts
# trials 100 px inside: HarnessConfig.view_margin_px); kept so that training reproduces.
VIEW_MARGIN_PX = 40.0
MAX_SETUP_COMMANDS = 150
R_TH_MM = 5.0


def make_world(phantom: Phantom, task: int, world: str, seed: int = 0):
    """A bare world of kind ``"sim"`` (PyBullet) or ``"kinematic"`` (the fast fake)."""
    if world == "sim":
        return Simulator(phantom, task=task, seed=seed)
    if world == "kinematic":
        return KinematicWorld(phantom, task=task, seed=seed)
    raise ValueError(f"world must be 'sim' or 'kinematic', got {world!r}")


class InViewWorld:
    """``world`` whose ``reset(seed)`` also advances the wire into the view of its task.

    Everything else (``command``, ``frame``, ground truth) is the wrapped world's. The setup
    stops when the true tip is on the oracle's route and ``VIEW_MARGIN_PX`` inside the image, or
    within ``3 * R_TH_MM`` of the target, or after ``MAX_SETUP_COMMANDS`` commands (then the
    episode simply starts where the wire is).
    """

    def __init__(self, world, target_mm: NDArray[np.float64]):
        self._world = world
        self.phantom, self.camera = world.phantom, world.camera
        self.target_mm = np.asarray(target_mm, np.float64)
        self.setup_commands = 0

    def __getattr__(self, name: str):
        return getattr(self._world, name)

    @property
    def tip_mm(self) -> NDArray[np.float64]:
        return self._world.tip_mm

    @property
    def wire_mm(self) -> NDArray[np.float64]:
        return self._world.wire_mm

    @property
    def sim_time_s(self) -> float:
        return self._world.sim_time_s

    def reset(self, seed: int | None = None) -> None:
        self._world.reset(seed)
        k = bring_into_view(self._world, self.phantom.tree, self.target_mm,
                            margin_px=VIEW_MARGIN_PX, near_mm=3 * R_TH_MM,
                            max_commands=MAX_SETUP_COMMANDS)
        self.setup_commands = MAX_SETUP_COMMANDS if k is None else k

    def command(self, translate_mm: float, rotate_deg: float):
        return self._world.command(translate_mm, rotate_deg)

    def frame(self):
        return self._world.frame()

    def close(self) -> None:
        self._world.close()


def oracle_action(translate_mm: float, rotate_deg: float) -> int:
    """The discrete action nearest an oracle command: 0 forward, 1 backward, 2 forward + roll,
    3 backward + roll, 4 roll (a command that does nothing maps to forward)."""
    rolls = rotate_deg != 0.0
    if translate_mm > 0:
        return 2 if rolls else 0
    if translate_mm < 0:
        return 3 if rolls else 1
    return 4 if rolls else 0


@dataclass(frozen=True, eq=False)
class Demos:
    """Transitions of oracle episodes: ``obs``/``next_obs`` uint8 (N, 4, 84, 84), ``actions``
    int64 (N,) the actions executed, ``labels`` int64 (N,) the oracle's action in ``obs`` (what
    cloning learns; differs from ``actions`` where noise was injected), ``rewards`` float32
    (N,), ``dones`` bool (N,) (terminated, not truncated); ``episodes``: one dict per episode
    (task, seed, success, steps)."""

    obs: NDArray[np.uint8]
    next_obs: NDArray[np.uint8]
    actions: NDArray[np.int64]
    labels: NDArray[np.int64]
    rewards: NDArray[np.float32]
    dones: NDArray[np.bool_]
    episodes: list[dict]

    def __len__(self) -> int:
        return len(self.actions)


def make_env(phantom: Phantom, task: int, world: str, max_steps: int) -> NavigateEnv:
    """An image/discrete ``NavigateEnv`` whose episodes start in the task's view."""
    target = phantom.target_mm(phantom.task(task).target)
    inner = InViewWorld(make_world(phantom, task, world), target)
    env = NavigateEnv(task=task, obs="image", action="discrete", world=inner,
                      max_steps=max_steps)
    env._owns_world = True   # the wrapper is ours: close it with the env
    return env


def record_demos(phantom: Phantom, tasks: Sequence[int], episodes_per_task: int, seed: int,
                 world: str = "kinematic", max_steps: int = 200, noise: float = 0.0,
                 progress: Callable[[int], None] | None = None) -> Demos:
    """Run the oracle (reading the true tip) through the env for ``episodes_per_task`` episodes
    per task, env seeds drawn from ``seed``; each oracle command is executed as its discrete
    action (:func:`oracle_action`; the env draws the step size). With probability ``noise`` a
    uniformly random action is executed instead while the oracle's stays the label (DART-style
    noise injection: the demonstrations then show how the expert recovers from wrong branches,
    which a clean oracle run almost never enters). ``progress(k)`` after the k-th episode."""
    if not 0.0 <= noise <= 1.0:
        raise ValueError(f"noise must be in [0, 1], got {noise!r}")
    rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(1)[0])
    obs, nxt, acts, labels, rews, dones, eps = [], [], [], [], [], [], []
    done_count = 0
    for task in tasks:
        env = make_env(phantom, task, world, max_steps)
        try:
            for _ in range(episodes_per_task):
                ep_seed = int(rng.integers(2**31 - 1))
                o, _ = env.reset(seed=ep_seed)
                w = env.world
                oracle = Oracle(phantom.tree, env.target_mm)
                steps, success = 0, False
                while True:
                    label = oracle_action(*oracle.act(w.tip_mm, w.tip_direction))
                    a = int(rng.integers(5)) if rng.random() < noise else label
                    o2, r, term, trunc, info = env.step(a)
                    obs.append(o), nxt.append(o2), acts.append(a), labels.append(label)
                    rews.append(r)
                    dones.append(term)
                    o, steps = o2, steps + 1
                    if term or trunc:
                        success = bool(info["success"])
                        break
                eps.append({"task": task, "seed": ep_seed, "success": success, "steps": steps})
                done_count += 1
                if progress is not None:
                    progress(done_count)
        finally:
            env.close()
    return Demos(obs=np.asarray(obs, np.uint8), next_obs=np.asarray(nxt, np.uint8),
                 actions=np.asarray(acts, np.int64), labels=np.asarray(labels, np.int64),
                 rewards=np.asarray(rews, np.float32),
                 dones=np.asarray(dones, bool), episodes=eps)

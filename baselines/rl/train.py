"""Train the RL baseline: behaviour cloning on oracle demonstrations, then SB3 DQN (or PPO).

1. **Demonstrations.** The ground-truth oracle drives ``bc_episodes`` episodes per task through
   ``vp3d/Navigate-v0`` (image observations, discrete actions; episodes start with the wire in
   the task's view, as the benchmark's do), on seeds drawn from the run seed. Cached in
   ``OUT/demos_*.npz``.
2. **Behaviour cloning** (:mod:`vp3d.baselines.rl.bc`) pre-trains the SB3 policy network.
3. **RL fine-tuning.** DQN (``CnnPolicy``, NatureCNN) on one env per task in a ``DummyVecEnv``
   (one process: the machine is shared), its replay buffer pre-filled with the demonstrations;
   or PPO. Every finished training episode is one row of ``OUT/episodes.csv``; checkpoints in
   ``OUT/checkpoints/``; TensorBoard logs in ``OUT/tb/`` only if tensorboard is installed.
4. **Outputs.** ``OUT/policy.pt`` + ``OUT/policy.json`` (the network the ``rl`` method loads,
   and the budget: demos, steps, wall time, seed), ``OUT/policy_bc.pt`` (after cloning only),
   ``OUT/learning_curve.png``.
"""

from __future__ import annotations

import csv
import importlib.util
import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from vp3d.baselines.rl.bc import BCParams, bc_loss, behaviour_clone
from vp3d.baselines.rl.curve import flatness, plot_curve, read_episodes
from vp3d.baselines.rl.demos import Demos, make_env, record_demos
from vp3d.baselines.rl.method import POLICY_KWARGS, PPO_POLICY_KWARGS, PolicyLogits, save_q_net
from vp3d.errors import InputError
from vp3d.phantoms import default_phantom

__all__ = ["TrainConfig", "train"]


@dataclass(frozen=True)
class TrainConfig:
    """One training run. ``tasks``: one env per task; ``world``: "kinematic" or "sim";
    ``bc_episodes``: oracle episodes per task, ``demo_noise`` the share of random actions
    injected into them (:func:`~vp3d.baselines.rl.demos.record_demos`); ``steps``: RL
    environment steps (all envs together); ``max_steps``: episode limit in training; DQN:
    ``buffer_size``, ``learning_rate``, ``exploration_initial_eps`` ->
    ``exploration_final_eps`` over ``exploration_fraction`` of the steps,
    ``target_update_interval`` (steps); ``checkpoint_every``: steps; ``threads``: torch threads."""

    seed: int = 0
    tasks: tuple[int, ...] = (1, 2, 3, 4, 5)
    world: str = "kinematic"
    algo: str = "dqn"
    bc_episodes: int = 20
    demo_noise: float = 0.3
    steps: int = 36_000
    max_steps: int = 100
    bc: BCParams = field(default_factory=lambda: BCParams(epochs=8))
    buffer_size: int = 20_000
    learning_rate: float = 1e-4
    batch_size: int = 32
    gamma: float = 0.99
    exploration_initial_eps: float = 0.1
    exploration_final_eps: float = 0.02
    exploration_fraction: float = 0.3
    target_update_interval: int = 1000
    checkpoint_every: int = 4000
    threads: int = 1

    def __post_init__(self) -> None:
        if self.world not in ("sim", "kinematic"):
            raise InputError(f"must be 'sim' or 'kinematic', got {self.world!r}", field="--world")
        if self.algo not in ("dqn", "ppo"):
            raise InputError(f"must be 'dqn' or 'ppo', got {self.algo!r}", field="--algo")
        if not 0.0 <= self.demo_noise <= 1.0:
            raise InputError(f"must be in [0, 1], got {self.demo_noise}", field="--demo-noise")
        if not self.tasks:
            raise InputError("needs at least one task", field="--tasks")
        for name in ("bc_episodes", "seed"):
            if getattr(self, name) < 0:
                raise InputError(f"must be non-negative, got {getattr(self, name)}",
                                 field=f"--{name.replace('_', '-')}")
        for name in ("steps", "max_steps", "buffer_size", "checkpoint_every", "threads"):
            if getattr(self, name) < 1:
                raise InputError(f"must be at least 1, got {getattr(self, name)}",
                                 field=f"--{name.replace('_', '-')}")


def _demos(cfg: TrainConfig, out: Path, progress: Callable[[str, int, int], None]) -> Demos:
    tasks = "-".join(map(str, cfg.tasks))
    path = out / (f"demos_seed{cfg.seed}_tasks{tasks}_{cfg.world}_n{cfg.bc_episodes}"
                  f"_noise{cfg.demo_noise:g}.npz")
    if path.is_file():
        z = np.load(path, allow_pickle=False)
        return Demos(z["obs"], z["next_obs"], z["actions"], z["labels"], z["rewards"],
                     z["dones"], json.loads(str(z["episodes"])))
    total = cfg.bc_episodes * len(cfg.tasks)
    demos = record_demos(default_phantom(), cfg.tasks, cfg.bc_episodes, cfg.seed, cfg.world,
                         cfg.max_steps, cfg.demo_noise,
                         progress=lambda k: progress("demonstrations", k, total))
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, obs=demos.obs, next_obs=demos.next_obs, actions=demos.actions,
                        labels=demos.labels, rewards=demos.rewards, dones=demos.dones,
                        episodes=json.dumps(demos.episodes))
    tmp.replace(path)
    return demos


def _vec_env(cfg: TrainConfig):
    from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor

    phantom = default_phantom()
    fns = [lambda t=t: make_env(phantom, t, cfg.world, cfg.max_steps) for t in cfg.tasks]
    env = VecMonitor(DummyVecEnv(fns), info_keywords=("success",))
    env.seed(int(np.random.default_rng(np.random.SeedSequence(cfg.seed).spawn(2)[1])
                 .integers(2**31 - 1 - 100)))
    return env


def _network(model, algo: str):
    return model.q_net if algo == "dqn" else PolicyLogits(model.policy)


def _prefill(model, demos: Demos, n_envs: int) -> int:
    """Put the demonstrations into DQN's replay buffer, ``n_envs`` transitions per row."""
    buffer, n = model.replay_buffer, (len(demos) // n_envs) * n_envs
    n = min(n, buffer.buffer_size * n_envs // 2)   # keep room for the agent's own experience
    for i in range(0, n, n_envs):
        s = slice(i, i + n_envs)
        buffer.add(demos.obs[s], demos.next_obs[s], demos.actions[s, None], demos.rewards[s],
                   demos.dones[s].astype(np.float32), [{} for _ in range(n_envs)])
    return n


def _callback(out: Path, tasks: tuple[int, ...], cfg: TrainConfig,
              progress: Callable[[str, int, int], None], total_steps: int):
    from stable_baselines3.common.callbacks import BaseCallback

    class Recorder(BaseCallback):
        """Appends finished episodes to episodes.csv, checkpoints, reports progress."""

        def _on_training_start(self) -> None:
            new = not (out / "episodes.csv").is_file()
            self._file = open(out / "episodes.csv", "a", newline="")
            self._csv = csv.writer(self._file)
            if new:
                self._csv.writerow(["timesteps", "task", "return", "length", "success"])
            self._next_ckpt = (self.num_timesteps // cfg.checkpoint_every + 1) \
                * cfg.checkpoint_every

        def _on_step(self) -> bool:
            for k, info in enumerate(self.locals["infos"]):
                ep = info.get("episode")
                if ep is not None:
                    self._csv.writerow([self.num_timesteps, tasks[k], round(float(ep["r"]), 4),
                                        int(ep["l"]), int(bool(info.get("success")))])
            self._file.flush()
            if self.num_timesteps >= self._next_ckpt:
                self.model.save(out / "checkpoints" / f"step_{self.num_timesteps:08d}.zip")
                self._next_ckpt += cfg.checkpoint_every
            progress("RL fine-tuning", self.num_timesteps, total_steps)
            return True

        def _on_training_end(self) -> None:
            self._file.close()

    return Recorder()


def _latest_checkpoint(out: Path) -> Path | None:
    found = sorted((out / "checkpoints").glob("step_*.zip"))
    return found[-1] if found else None


def train(cfg: TrainConfig, out: str | Path, *, resume: bool = False,
          progress: Callable[[str, int, int], None] | None = None) -> dict:
    """Run ``cfg`` into ``out`` (see the module docstring); returns the report also written
    to ``OUT/policy.json``. ``resume``: continue from the newest checkpoint (demonstrations
    from the cache, no second cloning). ``progress(stage, done, total)`` reports."""
    from stable_baselines3 import DQN, PPO

    progress = progress or (lambda *_: None)
    out = Path(out)
    (out / "checkpoints").mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)   # the training entry point: SB3 also seeds from cfg.seed
    t0 = time.perf_counter()
    demos = _demos(cfg, out, progress) if cfg.bc_episodes else None
    demo_s = time.perf_counter() - t0
    env = _vec_env(cfg)
    tb = str(out / "tb") if importlib.util.find_spec("tensorboard") else None
    algo_cls = DQN if cfg.algo == "dqn" else PPO
    ckpt = _latest_checkpoint(out) if resume else None
    bc_history: list[float] = []
    bc_before = bc_after = None
    if ckpt is not None:
        model = algo_cls.load(ckpt, env=env, tensorboard_log=tb)
    elif cfg.algo == "dqn":
        model = DQN("CnnPolicy", env, learning_rate=cfg.learning_rate,
                    buffer_size=cfg.buffer_size, learning_starts=cfg.batch_size,
                    batch_size=cfg.batch_size, gamma=cfg.gamma, train_freq=1,
                    target_update_interval=cfg.target_update_interval,
                    exploration_fraction=cfg.exploration_fraction,
                    exploration_initial_eps=cfg.exploration_initial_eps,
                    exploration_final_eps=cfg.exploration_final_eps,
                    replay_buffer_kwargs={"handle_timeout_termination": False},
                    policy_kwargs=POLICY_KWARGS, tensorboard_log=tb, seed=cfg.seed)
    else:
        model = PPO("CnnPolicy", env, learning_rate=cfg.learning_rate, n_steps=128,
                    batch_size=64, gamma=cfg.gamma, ent_coef=0.01,
                    policy_kwargs=PPO_POLICY_KWARGS, tensorboard_log=tb, seed=cfg.seed)
    net = _network(model, cfg.algo)
    if ckpt is None and demos is not None:
        temperature = cfg.bc.temperature if cfg.algo == "dqn" else 1.0
        bc = BCParams(cfg.bc.epochs, cfg.bc.batch_size, cfg.bc.learning_rate, temperature)
        progress("behaviour cloning", 0, 1)
        bc_before = bc_loss(net, demos.obs, demos.labels, temperature)
        bc_history = behaviour_clone(net, demos.obs, demos.labels, bc, seed=cfg.seed)
        bc_after = bc_loss(net, demos.obs, demos.labels, temperature)
        progress("behaviour cloning", 1, 1)
        if cfg.algo == "dqn":
            model.q_net_target.load_state_dict(model.q_net.state_dict())
        save_q_net(net, out / "policy_bc.pt", {"algo": cfg.algo, "stage": "bc"})
    if cfg.algo == "dqn" and demos is not None:
        _prefill(model, demos, env.num_envs)
    t1 = time.perf_counter()
    done_steps = int(model.num_timesteps)
    remaining = max(cfg.steps - done_steps, 0)
    if remaining:
        model.learn(remaining, callback=_callback(out, cfg.tasks, cfg, progress, cfg.steps),
                    reset_num_timesteps=ckpt is None, tb_log_name=cfg.algo)
        model.save(out / "checkpoints" / f"step_{model.num_timesteps:08d}.zip")
    rl_s = time.perf_counter() - t1
    env.close()
    episodes = read_episodes(out / "episodes.csv")
    curve = plot_curve(episodes, out / "learning_curve.png",
                       title=f"{cfg.algo.upper()} after BC, tasks {list(cfg.tasks)}, "
                             f"{cfg.world} world")
    previous = {}
    if ckpt is not None and (out / "policy.json").is_file():
        previous = json.loads((out / "policy.json").read_text())
    report = {
        "algo": cfg.algo, "seed": cfg.seed, "world": cfg.world, "tasks": list(cfg.tasks),
        "config": asdict(cfg), "tensorboard": tb is not None,
        "bc_demo_episodes": len(demos.episodes) if demos else 0,
        "bc_demo_transitions": len(demos) if demos else 0,
        "bc_demo_success_rate": float(np.mean([e["success"] for e in demos.episodes]))
        if demos else None,
        "bc_demo_noise": cfg.demo_noise,
        "bc_loss_before": bc_before if bc_before is not None else previous.get("bc_loss_before"),
        "bc_loss_after": bc_after if bc_after is not None else previous.get("bc_loss_after"),
        "bc_loss_per_epoch": bc_history or previous.get("bc_loss_per_epoch", []),
        "rl_steps": int(model.num_timesteps), "train_episodes": int(len(episodes["timesteps"])),
        "wall_s": {"demos": round(demo_s, 1), "rl": round(rl_s, 1)
                   + float(previous.get("wall_s", {}).get("rl", 0.0)),
                   "total": round(time.perf_counter() - t0, 1)
                   + float(previous.get("wall_s", {}).get("total", 0.0))},
        "flatness_last_20pct": flatness(episodes),
        "learning_curve": str(curve), "resumed_from": str(ckpt) if ckpt else None,
    }
    save_q_net(net, out / "policy.pt", report)
    return report

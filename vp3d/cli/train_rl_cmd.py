"""``vp3d train-rl``: train the Behr-style RL baseline (behaviour cloning on oracle
demonstrations, then stable-baselines3 DQN or PPO) into a folder.

Writes ``DIR/policy.pt`` + ``DIR/policy.json`` (load with ``vp3d.baselines.rl.make_rl(seed,
path=DIR/policy.pt)``), ``DIR/policy_bc.pt``, ``DIR/episodes.csv``, ``DIR/learning_curve.png``,
``DIR/checkpoints/`` and the demonstration cache; see :mod:`vp3d.baselines.rl.train`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from vp3d.errors import InputError


def _tasks(text: str) -> tuple[int, ...]:
    try:
        tasks = tuple(int(t) for t in text.split(",") if t.strip())
    except ValueError:
        raise InputError(f"must be comma-separated task numbers, got {text!r}",
                         field="--tasks") from None
    if not tasks or len(set(tasks)) != len(tasks):
        raise InputError(f"must list distinct task numbers, got {text!r}", field="--tasks")
    return tasks


def _run(args: argparse.Namespace) -> int:
    tasks = _tasks(args.tasks)
    from vp3d.phantoms import default_phantom

    phantom = default_phantom()
    for t in tasks:
        phantom.task(t)   # an unknown task is a user error, before anything is written
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise InputError("exists and is not a folder", file=out)
    from rich.progress import Progress

    from vp3d.baselines.rl.train import TrainConfig, train

    cfg = TrainConfig(seed=args.seed, tasks=tasks, world=args.world, algo=args.algo,
                      bc_episodes=args.bc_episodes, demo_noise=args.demo_noise,
                      steps=args.steps, max_steps=args.max_steps, threads=args.threads)
    out.mkdir(parents=True, exist_ok=True)
    with Progress() as bar:
        bars: dict[str, object] = {}

        def progress(stage: str, done: int, total: int) -> None:
            if stage not in bars:
                bars[stage] = bar.add_task(stage, total=total)
            bar.update(bars[stage], completed=done)

        report = train(cfg, out, resume=args.resume, progress=progress)
    flat = report["flatness_last_20pct"]
    tail = (f"; training success over the last 20% of steps {flat['success_first_half']:.2f}"
            f" -> {flat['success_second_half']:.2f}") if flat else ""
    print(f"[train-rl] {report['bc_demo_episodes']} demos, {report['rl_steps']} RL steps, "
          f"{report['wall_s']['total']:.0f} s{tail}; -> {out / 'policy.pt'}, "
          f"{report['learning_curve']}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train-rl", help="train the RL baseline (behaviour cloning + DQN/PPO)")
    p.add_argument("--out", required=True, help="output folder (demos, checkpoints, policy, "
                   "learning curve)")
    p.add_argument("--seed", type=int, default=0, help="run seed (demos, envs, networks)")
    p.add_argument("--tasks", default="1,2,3,4,5", help="comma-separated tasks, one env each")
    p.add_argument("--world", choices=("sim", "kinematic"), default="kinematic",
                   help="PyBullet simulator or the fast kinematic world (default)")
    p.add_argument("--bc-episodes", type=int, default=20,
                   help="oracle demonstration episodes per task (0: no cloning)")
    p.add_argument("--demo-noise", type=float, default=0.3,
                   help="share of random actions injected into the demonstrations (the "
                   "oracle's action stays the label; default 0.3)")
    p.add_argument("--steps", type=int, default=36_000, help="RL environment steps (default 36000)")
    p.add_argument("--algo", choices=("dqn", "ppo"), default="dqn")
    p.add_argument("--max-steps", type=int, default=100, help="episode limit in training")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--resume", action="store_true", help="continue from the newest checkpoint")
    p.set_defaults(run=_run)

"""Smoke comparison of the navigation strategies in the kinematic FAKE world (no physics).

For each task and seed, a :class:`vp3d.sim.KinematicWorld` (the tip slides along the centerline
and picks a branch by its roll) is driven by a strategy until it says ``done`` or ``max_loops``
pass. The observation is made from the world's true tip (node = ``tree.nearest_node(tip_mm)``):
fine for a smoke test of the control logic, which is all this is; the real comparison runs on
the physics simulator through the full pipeline. Success is ground truth: the true tip within
``r_th_mm`` (5 mm) of the target when the strategy stops.

Methods: ``vp3d`` (Algorithm 1), ``vp3d-plus``, and ``vp3d-plus+dir``: vp3d-plus also given the
world's *true* tip direction (an upper bound for a pilot that estimates it; not a pilot).

    .venv/bin/python experiments/strategy_kinematic.py --seeds 10
    .venv/bin/python experiments/strategy_kinematic.py --seeds 10 --json FILE.json
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from vp3d.phantoms import default_phantom
from vp3d.sim import KinematicWorld
from vp3d.strategy import BackwardForward, Observation, VP3DPlus

METHODS = ("vp3d", "vp3d-plus", "vp3d-plus+dir")


@dataclass(frozen=True)
class Config:
    seeds: int = 10
    tasks: tuple[int, ...] = (1, 2, 3, 4, 5)
    methods: tuple[str, ...] = METHODS
    max_loops: int = 300


def run_episode(phantom, task: int, seed: int, method: str, max_loops: int) -> dict:
    """One episode; returns success, loops, final error and the rules used."""
    tree = phantom.tree
    target_mm = phantom.target_mm(phantom.task(task).target)
    strategy = BackwardForward() if method == "vp3d" else VP3DPlus()
    strategy.reset(tree, tree.nearest_node(target_mm), np.random.default_rng(seed),
                   target_mm=target_mm)
    world = KinematicWorld(phantom, task=task, seed=seed)
    rules: Counter[str] = Counter()
    history: list[np.ndarray] = []
    loops = 0
    for loops in range(max_loops + 1):
        tip = world.tip_mm
        obs = Observation.from_tip(tree, tip, tip_history_mm=np.array(history[-5:]),
                                   tip_direction=world.tip_direction
                                   if method.endswith("+dir") else None)
        cmd = strategy.step(obs)
        rules[cmd.rule.split(" ")[0]] += 1
        if cmd.done or loops == max_loops:
            break
        history.append(tip)
        world.command(*cmd.pair)
    error = float(np.linalg.norm(world.tip_mm - target_mm))
    return {"task": task, "seed": seed, "method": method, "loops": loops,
            "success": bool(error <= strategy.params.r_th_mm), "final_error_mm": round(error, 2),
            "rules": dict(rules)}


def table(rows: list[dict], cfg: Config) -> str:
    lines = ["| task | " + " | ".join(f"{m} success | {m} loops" for m in cfg.methods) + " |",
             "|---" * (1 + 2 * len(cfg.methods)) + "|"]
    for task in cfg.tasks:
        cells = [str(task)]
        for m in cfg.methods:
            sel = [r for r in rows if r["task"] == task and r["method"] == m]
            loops = np.array([r["loops"] for r in sel], float)
            cells += [f"{sum(r['success'] for r in sel)}/{len(sel)}",
                      f"{loops.mean():.1f} ± {loops.std():.1f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--max-loops", type=int, default=300)
    parser.add_argument("--json", type=Path, default=None, help="write config and episodes")
    args = parser.parse_args()
    cfg = Config(seeds=args.seeds, max_loops=args.max_loops)
    phantom = default_phantom()
    rows = [run_episode(phantom, task, seed, method, cfg.max_loops)
            for task in cfg.tasks for method in cfg.methods for seed in range(cfg.seeds)]
    print(f"Kinematic fake world, default phantom, seeds 0..{cfg.seeds - 1}, loops mean ± std "
          f"(population std), max {cfg.max_loops} loops")
    print(table(rows, cfg))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"config": asdict(cfg), "episodes": rows}, indent=1))


if __name__ == "__main__":
    main()

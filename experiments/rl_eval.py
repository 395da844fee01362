"""The RL baseline on the five tasks: success rate and loops per task over held-out seeds.

Each episode goes through the benchmark harness (``vp3d.cli.harness.run_episode``): the wire is
first brought into the task's view by the ground-truth oracle, then the ``rl`` method acts on
frames only, and the harness judges success from ground truth. Seeds ``seed0 .. seed0+n-1``
(default 10000..10019) are never used in training (training seeds are drawn from the run seed
as 31-bit integers by ``vp3d train-rl``). Writes ``OUT/NAME.jsonl`` (one record per episode)
and ``OUT/NAME.md`` (the table and the config).

    .venv/bin/python experiments/rl_eval.py --world kinematic --out results/rl
    .venv/bin/python experiments/rl_eval.py --policy OUT/policy_bc.pt --name eval_bc_only
    .venv/bin/python experiments/rl_eval.py --aggregate A.jsonl B.jsonl --max-loops 100
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class Config:
    policy: str = "shipped"
    world: str = "kinematic"
    tasks: tuple[int, ...] = (1, 2, 3, 4, 5)
    seeds: int = 20
    seed0: int = 10_000
    max_loops: int = 200
    epsilon: float = 0.05
    temperature: float | None = 0.05


def evaluate(cfg: Config, out: Path, name: str) -> list[dict]:
    from vp3d.baselines.rl.method import SHIPPED_POLICY, make_rl
    from vp3d.cli.harness import HarnessConfig, run_episode
    from vp3d.phantoms import default_phantom

    phantom = default_phantom()
    path = SHIPPED_POLICY if cfg.policy == "shipped" else Path(cfg.policy)
    harness = HarnessConfig(world=cfg.world, max_loops=cfg.max_loops)
    rows = []
    with open(out / f"{name}.jsonl", "w") as f:
        for task in cfg.tasks:
            target = phantom.task(task).target
            for seed in range(cfg.seed0, cfg.seed0 + cfg.seeds):
                method = make_rl(seed, path=path, epsilon=cfg.epsilon,
                                 temperature=cfg.temperature)
                t0 = time.perf_counter()
                rec = run_episode(phantom, task, target, method, seed, harness)
                row = {"task": task, "seed": seed, "success": rec.success, "loops": rec.loops,
                       "stop_reason": rec.stop_reason, "final_error_mm": rec.final_error_mm,
                       "setup_commands": rec.setup_commands, "error": rec.error,
                       "wall_s": round(time.perf_counter() - t0, 2)}
                f.write(json.dumps(row) + "\n")
                f.flush()
                rows.append(row)
                print(f"task {task} seed {seed}: success {rec.success} loops {rec.loops}",
                      flush=True)
    return rows


def table(rows: list[dict], cfg: Config, wall_s: float, title: str) -> str:
    lines = [f"# {title}", "",
             f"Config: `{json.dumps(asdict(cfg))}`; wall time {wall_s:.0f} s.", "",
             "| task | success | loops (mean of successes) | loops (median, all) | "
             "stop reasons |", "|---|---|---|---|---|"]
    for task in cfg.tasks:
        r = [x for x in rows if x["task"] == task]
        ok = [x["loops"] for x in r if x["success"]]
        reasons: dict[str, int] = {}
        for x in r:
            reasons[x["stop_reason"]] = reasons.get(x["stop_reason"], 0) + 1
        mean = f"{np.mean(ok):.1f}" if ok else "-"
        lines.append(f"| {task} | {len(ok)}/{len(r)} | {mean} | "
                     f"{np.median([x['loops'] for x in r]):.0f} | "
                     f"{', '.join(f'{k} {v}' for k, v in sorted(reasons.items()))} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--policy", default="shipped", help="policy.pt (default: shipped)")
    parser.add_argument("--world", choices=("sim", "kinematic"), default="kinematic")
    parser.add_argument("--tasks", default="1,2,3,4,5")
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--max-loops", type=int, default=200)
    parser.add_argument("--epsilon", type=float, default=0.05)
    parser.add_argument("--temperature", type=float, default=0.05,
                        help="sample softmax(Q / T) (default 0.05, make_rl's); 0: greedy with "
                        "--epsilon")
    parser.add_argument("--name", default=None, help="output basename (default eval_WORLD)")
    parser.add_argument("--out", default="results/rl")
    parser.add_argument("--aggregate", nargs="+", metavar="JSONL",
                        help="only read these episode files (e.g. a run split by tasks) and "
                        "write OUT/NAME.md for them together")
    args = parser.parse_args()
    if args.aggregate:
        rows = [json.loads(line) for f in args.aggregate for line in open(f) if line.strip()]
        tasks = tuple(sorted({r["task"] for r in rows}))
        cfg = Config(policy=args.policy, world=args.world, tasks=tasks,
                     seeds=max(sum(r["task"] == t for r in rows) for t in tasks),
                     max_loops=args.max_loops, epsilon=args.epsilon,
                     temperature=args.temperature or None)
        text = table(rows, cfg, sum(r["wall_s"] for r in rows),
                     f"RL baseline ({cfg.policy}) in the {cfg.world} world, held-out seeds "
                     f"(from {', '.join(args.aggregate)})")
        name = args.name or f"eval_{cfg.world}"
        Path(args.out, f"{name}.md").write_text(text)
        print(text)
        return
    cfg = Config(policy=args.policy, world=args.world,
                 tasks=tuple(int(t) for t in args.tasks.split(",")), seeds=args.seeds,
                 max_loops=args.max_loops, epsilon=args.epsilon,
                 temperature=args.temperature or None)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    name = args.name or f"eval_{cfg.world}"
    t0 = time.perf_counter()
    rows = evaluate(cfg, out, name)
    text = table(rows, cfg, time.perf_counter() - t0,
                 f"RL baseline ({cfg.policy}) in the {cfg.world} world, {cfg.seeds} held-out "
                 f"seeds")
    (out / f"{name}.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()

"""The five-task benchmark behind the README's Table I in physics: every method, 20 trials per
task, on the default phantom, in the PyBullet simulator.

A thin, typed front end to ``vp3d bench`` (the same code path): the config is saved next to the
episodes, each episode is appended to ``episodes.jsonl`` as it finishes, ``--resume`` continues
an interrupted run, and the tables are aggregated from ``episodes.jsonl`` alone.

    .venv/bin/python experiments/five_tasks.py --out results/bench            # full (Table I)
    .venv/bin/python experiments/five_tasks.py --out results/bench --resume
    .venv/bin/python experiments/five_tasks.py --tables-only --out results/bench
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass, fields
from pathlib import Path

from vp3d.cli.bench_cmd import BenchConfig, run_bench, write_tables


@dataclass(frozen=True)
class Config:
    trials: int = 20
    methods: tuple[str, ...] = ("vp3d", "vp3d-plus", "rl", "operator")
    tasks: tuple[int, ...] = (1, 2, 3, 4, 5)
    seed: int = 0
    world: str = "sim"
    max_loops: int = 200
    workers: int = 2


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    for f in fields(Config):
        if f.type in ("int", int):
            parser.add_argument(f"--{f.name.replace('_', '-')}", type=int, default=f.default)
    parser.add_argument("--methods", default=",".join(Config.methods))
    parser.add_argument("--tasks", default=",".join(map(str, Config.tasks)))
    parser.add_argument("--world", default=Config.world, choices=("sim", "kinematic"))
    parser.add_argument("--out", default="results/bench")
    parser.add_argument("--resume", action="store_true")
    parser.add_argument("--tables-only", action="store_true",
                        help="only re-aggregate OUT/episodes.jsonl")
    args = parser.parse_args()
    out = Path(args.out)
    if not args.tables_only:
        cfg = Config(trials=args.trials, methods=tuple(args.methods.split(",")),
                     tasks=tuple(int(t) for t in args.tasks.split(",")), seed=args.seed,
                     world=args.world, max_loops=args.max_loops, workers=args.workers)
        t0 = time.perf_counter()
        stats = run_bench(BenchConfig(**{f.name: getattr(cfg, f.name) for f in fields(cfg)}),
                          out, resume=args.resume)
        print(f"{stats} in {time.perf_counter() - t0:.0f} s")
    print(f"-> {write_tables(out)}")


if __name__ == "__main__":
    main()

"""Generalization to unseen anatomies: every method on procedurally generated variants of the
default phantom (arch types I, II, III, bovine; radii, tortuosity, take-off angles), none of
them used for training (the RL baseline was trained on the default phantom only;
VascularPilot3D is prior-free).

Each variant ``variant:SEED`` is the phantom ``vp3d phantom generate --seed SEED`` writes. One
``vp3d bench`` run per variant into ``OUT/variant-SEED/``; the summary (success rate and loops
per method and task over all variants) is aggregated from those episodes alone.

    .venv/bin/python experiments/generalization.py --variants 20 --out results/generalization
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from vp3d.cli.bench_cmd import BenchConfig, run_bench
from vp3d.jsonfile import write_text_atomic

FIRST_SEED = 1000   # variant seeds start here: far from any training seed


@dataclass(frozen=True)
class Config:
    variants: int = 20
    trials: int = 1
    methods: tuple[str, ...] = ("vp3d", "vp3d-plus", "rl", "operator")
    tasks: tuple[int, ...] = (1, 2, 3, 4, 5)
    world: str = "sim"
    max_loops: int = 200
    workers: int = 2


def summarize(out: Path) -> str:
    from vp3d import report
    from vp3d.records import read_episodes

    rows = [r for p in sorted(out.glob("variant-*/episodes.jsonl")) for r in read_episodes(p)]
    cells = report.summarize(rows)
    report.save_bar_plot(cells, out / "loops.png",
                         title=f"Unseen anatomies ({len({r['phantom'] for r in rows})} variants): "
                               "loops over successful trials")
    text = "\n\n".join([
        "# Generalization to unseen anatomies",
        f"{len(rows)} episodes on {len({r['phantom'] for r in rows})} procedural variants.",
        report.table_markdown(cells), report.summary_markdown(cells)])
    return str(write_text_atomic(out / "table.md", text + "\n"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variants", type=int, default=Config.variants)
    parser.add_argument("--trials", type=int, default=Config.trials)
    parser.add_argument("--methods", default=",".join(Config.methods))
    parser.add_argument("--tasks", default=",".join(map(str, Config.tasks)))
    parser.add_argument("--world", default=Config.world, choices=("sim", "kinematic"))
    parser.add_argument("--max-loops", type=int, default=Config.max_loops)
    parser.add_argument("--workers", type=int, default=Config.workers)
    parser.add_argument("--out", default="results/generalization")
    parser.add_argument("--resume", action="store_true")
    parser.add_argument("--tables-only", action="store_true")
    args = parser.parse_args()
    out = Path(args.out)
    cfg = Config(args.variants, args.trials, tuple(args.methods.split(",")),
                 tuple(int(t) for t in args.tasks.split(",")), args.world, args.max_loops,
                 args.workers)
    if not args.tables_only:
        out.mkdir(parents=True, exist_ok=True)
        write_text_atomic(out / "config.json", json.dumps(asdict(cfg), indent=1))
        t0 = time.perf_counter()
        for k in range(cfg.variants):
            seed = FIRST_SEED + k
            bench = BenchConfig(tasks=cfg.tasks, trials=cfg.trials, methods=cfg.methods,
                                seed=0, phantom=f"variant:{seed}", world=cfg.world,
                                max_loops=cfg.max_loops, workers=cfg.workers)
            sub = out / f"variant-{seed}"
            run_bench(bench, sub, resume=args.resume or (sub / "episodes.jsonl").exists())
            print(f"variant {seed} done ({time.perf_counter() - t0:.0f} s)", flush=True)
    print(f"-> {summarize(out)}")


if __name__ == "__main__":
    main()

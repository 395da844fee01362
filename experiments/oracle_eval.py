"""Can a wire with an angled tip reach each task at all? The ground-truth oracle on every task.

For each task and seed, the scripted oracle (``vp3d.sim.oracle``; it reads the simulator's true
tip) drives the PyBullet simulator until the tip is within 5 mm of the target or 300 commands
pass; with ``--no-rotate`` it never rolls the wire (the tip-shape ablation); ``--world kinematic``
runs the same oracle in the kinematic fake (the harness brings the wire into view with it in both
worlds). Writes one JSON line per episode and a Markdown summary. Forces: the sustained contact
force (``CommandResult.max_force_n``, a 5-step rolling median) and the raw one-step peak.

    .venv/bin/python experiments/oracle_eval.py --seeds 20 --workers 2 --out results/sim
    .venv/bin/python experiments/oracle_eval.py --seeds 5 --no-rotate --out results/sim
    .venv/bin/python experiments/oracle_eval.py --seeds 20 --world kinematic --out results/sim
"""

from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class Config:
    seeds: int = 20
    tasks: tuple[int, ...] = (1, 2, 3, 4, 5)
    rotate: bool = True
    workers: int = 2
    world: str = "sim"


def _episodes(task: int, seeds: list[int], rotate: bool, world: str) -> list[dict]:
    from vp3d.phantoms import default_phantom
    from vp3d.sim.kinematic import KinematicWorld
    from vp3d.sim.oracle import OracleParams, run_oracle
    from vp3d.sim.simulator import SimulationError, Simulator

    phantom = default_phantom()
    target = phantom.targets[phantom.tasks[task].target]
    out = []
    cls = Simulator if world == "sim" else KinematicWorld
    with cls(phantom, task=task, seed=seeds[0]) as sim:
        for seed in seeds:
            sim.reset(seed)
            t0 = time.perf_counter()
            try:
                r = run_oracle(sim, target, OracleParams(rotate=rotate))
                row = {"success": r.success, "commands": r.commands,
                       "final_error_mm": round(r.final_error_mm, 2),
                       "max_force_n": round(r.max_force_n, 4),
                       "peak_force_n": float(f"{r.peak_force_n:.4g}"), "error": None}
            except SimulationError as exc:
                row = {"success": False, "commands": None, "final_error_mm": None,
                       "max_force_n": None, "peak_force_n": None, "error": str(exc)}
            row.update(task=task, seed=seed, rotate=rotate, sim_time_s=round(sim.sim_time_s, 2),
                       wall_s=round(time.perf_counter() - t0, 2))
            out.append(row)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--no-rotate", action="store_true")
    parser.add_argument("--world", choices=("sim", "kinematic"), default="sim")
    parser.add_argument("--out", default="results/sim")
    args = parser.parse_args()
    cfg = Config(seeds=args.seeds, rotate=not args.no_rotate, workers=args.workers,
                 world=args.world)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tag = ("oracle" if cfg.rotate else "oracle_no_rotate") + (
        "" if cfg.world == "sim" else f"_{cfg.world}")
    t0 = time.perf_counter()
    jobs = [(task, list(range(cfg.seeds)), cfg.rotate, cfg.world) for task in cfg.tasks]
    rows: list[dict] = []
    with ProcessPoolExecutor(cfg.workers) as pool, open(out / f"{tag}.jsonl", "w") as f:
        for result in pool.map(_episodes, *zip(*jobs)):
            for row in result:
                f.write(json.dumps(row) + "\n")
                f.flush()
            rows += result
    wall = time.perf_counter() - t0
    lines = [f"# Oracle on the default phantom ({'with' if cfg.rotate else 'without'} rotation, "
             f"{cfg.world})", "", f"Config: `{json.dumps(asdict(cfg))}`; wall time {wall:.0f} s.",
             "", "| task | reached | commands (mean of successes) | physics errors "
             "| max sustained force (N) | max raw one-step peak (N) |", "|---|---|---|---|---|---|"]
    for task in cfg.tasks:
        mine = [r for r in rows if r["task"] == task]
        ok = [r["commands"] for r in mine if r["success"]]
        errors = sum(r["error"] is not None for r in mine)
        mean = f"{np.mean(ok):.0f}" if ok else "-"
        force = [r["max_force_n"] for r in mine if r["max_force_n"] is not None]
        peak = [r["peak_force_n"] for r in mine if r["peak_force_n"] is not None]
        lines.append(f"| {task} | {len(ok)}/{len(mine)} | {mean} | {errors} | "
                     f"{max(force, default=float('nan')):.3g} | "
                     f"{max(peak, default=float('nan')):.3g} |")
    (out / f"{tag}.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()

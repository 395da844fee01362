"""The 2D operator model (``vp3d.baselines.operator``) on the five tasks: success, loops, and how
often its 2D localization was misled by a false intersection.

Each episode runs through the benchmark harness (``vp3d.cli.harness.run_episode``: the wire is
brought into view first, success is judged from ground truth, ``click_tip`` from the true tip).
``--segmenter truth`` gives the model the renderer's ground-truth wire mask (the SA-UNet weights
may not be trained yet); ``saunet`` uses the shipped network.

Misled by a false intersection (counted here from the model's ``loop_log`` against the world's
true tip; the model never sees it): a loop whose 2D localization put the tip on a vessel other
than the true one, with the believed on-route state wrong and the believed point more than
``misled_gap_mm`` from the true tip in 3D (another vessel that only crosses in the image, not
the ostium of the true one). ``crossing``: the believed vessel is more than ``crossing_mm``
along the tree from the true one (a false intersection proper: two vessels that cross in the
image); ``foreshortened``: it is nearer (a branch that leaves toward the viewer, projected onto
its parent: the overlap the default phantom's task 4 view has). ``false_off``: truly on the
route, believed off; ``false_on``: truly off, believed on; ``misled_retreats``: pull-backs
started while the tip was truly on the route.

    .venv/bin/python experiments/operator_eval.py --seeds 20 --world kinematic --out DIR
    .venv/bin/python experiments/operator_eval.py --seeds 20 --world sim --out DIR
    .venv/bin/python experiments/operator_eval.py --world sim --aggregate DIR/episodes_sim_*.jsonl
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from vp3d.baselines.operator import OperatorModel
from vp3d.cli.harness import HarnessConfig, make_world, run_episode
from vp3d.phantoms import default_phantom


@dataclass(frozen=True)
class Config:
    seeds: int = 20
    first_seed: int = 0
    tasks: tuple[int, ...] = (1, 2, 3, 4, 5)
    world: str = "kinematic"
    segmenter: str = "truth"
    max_loops: int = 200
    r_th_mm: float = 5.0
    misled_gap_mm: float = 10.0
    crossing_mm: float = 30.0


class TruthSegmenter:
    """The renderer's ground-truth wire mask of the world's last frame (experiments only)."""

    def __init__(self, world) -> None:
        self.world = world

    def segment(self, image, roi_center_px=None):
        return self.world.last_rendered.wire_mask


def misled_counts(tree, route: np.ndarray, log: list[dict], truth_tips: list, estimates: list,
                  gap_mm: float, crossing_mm: float) -> dict:
    """Loops (and runs of loops) where the 2D localization was misled (module docstring)."""
    on = set(route.tolist())
    kinds, false_off, false_on, retreats = [], 0, 0, 0
    for k, entry in enumerate(log):
        if entry["on_route"] is None or k >= len(truth_tips) or estimates[k] is None:
            kinds.append(None)
            continue
        tip = np.asarray(truth_tips[k], float)
        true_node = int(tree.containing_node(tip)[0])
        truly_on = true_node in on
        retreats += entry["rule"].startswith("wrong branch noticed") and truly_on
        far = float(np.linalg.norm(np.asarray(estimates[k]) - tip)) > gap_mm
        if not (far and truly_on != entry["on_route"]):
            kinds.append(None)
            continue
        along = tree.path_length_mm(tree.path(true_node, int(entry["node"])))
        kinds.append("crossing" if along > crossing_mm else "foreshortened")
        false_off += truly_on
        false_on += not truly_on
    out = {"false_off": int(false_off), "false_on": int(false_on),
           "misled_retreats": int(retreats)}
    for kind in ("crossing", "foreshortened"):
        flags = [x == kind for x in kinds]
        out[f"{kind}_loops"] = int(sum(flags))
        out[f"{kind}_events"] = int(sum(1 for i, f in enumerate(flags)
                                        if f and (i == 0 or not flags[i - 1])))
    return out


def run(cfg: Config, out: Path | None) -> list[dict]:
    phantom = default_phantom()
    hcfg = HarnessConfig(world=cfg.world, r_th_mm=cfg.r_th_mm, max_loops=cfg.max_loops)
    rows = []
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        stem = _stem(cfg)
        (out / f"config_{stem}.json").write_text(json.dumps(asdict(cfg), indent=1))
        jsonl = (out / f"episodes_{stem}.jsonl").open("w")
    for task in cfg.tasks:
        target = phantom.task(task).target
        route = phantom.route(target)
        world = make_world(phantom, task, 0, cfg.world)
        try:
            for seed in range(cfg.first_seed, cfg.first_seed + cfg.seeds):
                segmenter = TruthSegmenter(world) if cfg.segmenter == "truth" else None
                method = OperatorModel(seed, segmenter=segmenter)
                t0 = time.perf_counter()
                rec = run_episode(phantom, task, target, method, seed, hcfg, world=world)
                row = {"task": task, "seed": seed, "world": cfg.world, "success": rec.success,
                       "stop_reason": rec.stop_reason, "loops": rec.loops,
                       "final_error_mm": rec.final_error_mm, "error": rec.error,
                       "setup_commands": rec.setup_commands,
                       "wall_s": round(time.perf_counter() - t0, 2),
                       "rules": _rules(method.loop_log),
                       **misled_counts(phantom.tree, route, method.loop_log, rec.truth_tip_mm,
                                       rec.estimated_tip_mm, cfg.misled_gap_mm,
                                       cfg.crossing_mm)}
                rows.append(row)
                print(json.dumps(row), flush=True)
                if out is not None:
                    jsonl.write(json.dumps(row) + "\n")
                    jsonl.flush()
        finally:
            world.close()
    if out is not None:
        jsonl.close()
    return rows


def _stem(cfg: Config) -> str:
    return f"{cfg.world}_s{cfg.first_seed}-{cfg.first_seed + cfg.seeds - 1}"


def _rules(log: list[dict]) -> dict[str, int]:
    counts: dict[str, int] = {}
    for entry in log:
        key = entry["rule"].split(":")[0].split(" (")[0]
        counts[key] = counts.get(key, 0) + 1
    return counts


def table(rows: list[dict], cfg: Config) -> str:
    seeds = sorted({r["seed"] for r in rows})
    lines = [f"World: {cfg.world}; segmenter: {cfg.segmenter}; {len(seeds)} seeds "
             f"({seeds[0] if seeds else '-'}..{seeds[-1] if seeds else '-'}); "
             f"max {cfg.max_loops} loops; r_th {cfg.r_th_mm} mm; loops mean ± std (population) "
             "over all episodes and over successes.", "",
             "| task | success | loops (all) | loops (successes) | false-intersection loops "
             "(events, episodes) | foreshortening loops (events, episodes) | false off / on "
             "| misled pull-backs |", "|---|---|---|---|---|---|---|---|"]
    for task in cfg.tasks:
        sel = [r for r in rows if r["task"] == task]
        if not sel:
            continue
        loops = np.array([r["loops"] for r in sel], float)
        ok = np.array([r["loops"] for r in sel if r["success"]], float)
        ok_cell = f"{ok.mean():.1f} ± {ok.std():.1f}" if len(ok) else "-"
        cells = [str(task), f"{sum(r['success'] for r in sel)}/{len(sel)}",
                 f"{loops.mean():.1f} ± {loops.std():.1f}", ok_cell]
        for kind in ("crossing", "foreshortened"):
            cells.append(f"{sum(r[kind + '_loops'] for r in sel)} "
                         f"({sum(r[kind + '_events'] for r in sel)}, "
                         f"{sum(r[kind + '_events'] > 0 for r in sel)}/{len(sel)})")
        cells += [f"{sum(r['false_off'] for r in sel)} / {sum(r['false_on'] for r in sel)}",
                  str(sum(r["misled_retreats"] for r in sel))]
        lines.append("| " + " | ".join(cells) + " |")
    errors = [r for r in rows if r["error"]]
    if errors:
        lines += ["", f"{len(errors)} episode(s) ended with an error: "
                  + "; ".join(f"task {r['task']} seed {r['seed']}: {r['error']}" for r in errors)]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=Config.seeds)
    parser.add_argument("--tasks", default=",".join(map(str, Config.tasks)))
    parser.add_argument("--world", default=Config.world, choices=("kinematic", "sim"))
    parser.add_argument("--segmenter", default=Config.segmenter, choices=("truth", "saunet"))
    parser.add_argument("--max-loops", type=int, default=Config.max_loops)
    parser.add_argument("--first-seed", type=int, default=Config.first_seed)
    parser.add_argument("--out", type=Path, default=None, help="write episodes, config, table")
    parser.add_argument("--aggregate", type=Path, nargs="+", default=None,
                        help="only print the table of these episodes_*.jsonl files")
    args = parser.parse_args()
    cfg = Config(seeds=args.seeds, first_seed=args.first_seed,
                 tasks=tuple(int(t) for t in args.tasks.split(",")),
                 world=args.world, segmenter=args.segmenter, max_loops=args.max_loops)
    if args.aggregate:
        rows = [json.loads(line) for f in args.aggregate for line in f.read_text().splitlines()
                if line.strip()]
        print(table([r for r in rows if r["world"] == cfg.world], cfg))
        return
    t0 = time.perf_counter()
    rows = run(cfg, args.out)
    text = table(rows, cfg)
    print(text)
    print(f"({time.perf_counter() - t0:.0f} s)")
    if args.out is not None:
        (args.out / f"operator_{_stem(cfg)}.md").write_text(text + "\n")


if __name__ == "__main__":
    main()

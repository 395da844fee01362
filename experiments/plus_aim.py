"""vp3d-plus's aim before a fork, variant by variant, on physics seeds away from the benchmark's.

Each variant is vp3d-plus with other aim settings, run through the benchmark's own episode
function (the full pipeline, the physics simulator, the harness's judging) on the tasks and
seeds given; prints mean ± population std of loops per task (and failures). The variants:

* ``none``: the pilot estimates no tip direction (vp3d-plus without aiming);
* ``every``: it estimates one wherever the wire's end shows (``min_across`` 0) and vp3d-plus
  aims at every fork, also where the route's side lies along the viewing ray;
* ``committed``: the shipped settings (``BendParams()``, ``PlusParams()``).

``vp3d`` (Algorithm 1) runs too, as the reference. The table of seeds 100-109 in
``docs/results.md`` came from these settings (its other rows from settings since removed):

    .venv/bin/python experiments/plus_aim.py --seeds 100-109
"""

from __future__ import annotations

import argparse
import dataclasses
from concurrent.futures import ProcessPoolExecutor

import numpy as np

VARIANTS = ("vp3d", "none", "every", "committed")


def _method(variant: str, seed: int):
    from vp3d.cli.registry import make_method
    from vp3d.perception.tip_bend import BendParams
    from vp3d.strategy import PlusParams, VP3DPlus

    if variant == "vp3d":
        return make_method("vp3d", seed)
    pilot = make_method("vp3d-plus", seed)
    if variant == "none":
        pilot.params = dataclasses.replace(pilot.params, tip_bend=None)
    elif variant == "every":
        pilot.params = dataclasses.replace(pilot.params, tip_bend=BendParams(min_across=0.0))
        base = pilot.strategy.plus.base
        pilot.strategy = VP3DPlus(PlusParams(base=base, aim_min_seen=1e-9))
    return pilot


_WORLDS: dict = {}


def _episode(job: tuple[str, int, int]) -> tuple[str, int, int, int, bool]:
    from vp3d.cli.harness import HarnessConfig, make_world, run_episode
    from vp3d.cli.registry import preop_map
    from vp3d.phantoms import default_phantom

    variant, task, seed = job
    if task not in _WORLDS:
        phantom = default_phantom()
        _WORLDS[task] = (phantom, make_world(phantom, task, seed, "sim"))
    phantom, world = _WORLDS[task]
    method = _method(variant, seed)
    record = run_episode(phantom, task, phantom.task(task).target, method, seed,
                         HarnessConfig(), world=world, tree=preop_map(phantom, "vp3d-plus"))
    return variant, task, seed, record.loops, record.success


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="100-109", help="first-last (inclusive)")
    ap.add_argument("--tasks", default="1,2,3,4,5")
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    first, last = (int(x) for x in args.seeds.split("-"))
    tasks = [int(t) for t in args.tasks.split(",")]
    variants = args.variants.split(",")
    unknown = set(variants) - set(VARIANTS)
    if unknown:
        ap.error(f"--variants: unknown {sorted(unknown)}; choose from {', '.join(VARIANTS)}")
    jobs = [(v, t, s) for v in variants for t in tasks for s in range(first, last + 1)]
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        out = list(pool.map(_episode, jobs))
    print("| variant | " + " | ".join(f"task {t}" for t in tasks) + " |")
    print("|---|" + "---:|" * len(tasks))
    for v in variants:
        cells = []
        for t in tasks:
            rows = [(loops, ok) for (vv, tt, _, loops, ok) in out if vv == v and tt == t]
            loops = np.array([r[0] for r in rows], float)
            fails = sum(not r[1] for r in rows)
            cell = f"{loops.mean():.1f} ± {loops.std():.1f}"
            cells.append(cell + (f" ({fails} failed)" if fails else ""))
        print(f"| {v} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()

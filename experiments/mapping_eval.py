"""How well does the CTA mapping recover the true centerline tree? Default phantom and variants.

For the default phantom and a few procedural variants (``generate_phantom`` with
``random_params``), a synthetic CTA is rendered (``synthetic_cta``), mapped back to a tree
(``map_cta``, rooted at the phantom's entry) and scored against the true tree with
``mapping_accuracy`` (definitions in its docstring). Prints the table and writes
``results/mapping/mapping.md`` plus one JSON line per phantom.

    .venv/bin/python experiments/mapping_eval.py
    .venv/bin/python experiments/mapping_eval.py --variants 5 --spacing-mm 0.8 --out results/mapping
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
    variants: int = 4
    spacing_mm: float = 0.8
    seed: int = 0


def _row(name: str, phantom, cfg: Config) -> dict:
    from vp3d.perception.mapping import map_cta
    from vp3d.perception.mapping_bench import mapping_accuracy
    from vp3d.phantoms.cta import CtaParams, synthetic_cta

    volume, affine = synthetic_cta(phantom.tree, CtaParams(spacing_mm=cfg.spacing_mm),
                                   seed=cfg.seed)
    t0, c0 = time.perf_counter(), time.process_time()
    tree = map_cta(volume, affine, phantom.entry.point_mm)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    acc = mapping_accuracy(tree, phantom.tree, phantom.entry.point_mm)
    return {"phantom": name, "source": phantom.source, "voxels": list(volume.shape),
            "mapping_s": round(wall, 2), "mapping_cpu_s": round(cpu, 2),
            "nodes": len(tree), **acc.as_dict()}


def _table(rows: list[dict], spacing_mm: float) -> list[str]:
    head = ("| phantom | voxels | ext→true mm (vox) | true→ext mm (vox) | radius MAE mm (bias) "
            "| branches found | spurious | bifurcations ext/true | root–entry mm | time s (cpu) |")
    lines = [head, "|" + "---|" * 10]
    for r in rows:
        lines.append(
            f"| {r['phantom']} | {'x'.join(map(str, r['voxels']))} "
            f"| {r['mean_extracted_to_true_mm']:.2f} "
            f"({r['mean_extracted_to_true_mm'] / spacing_mm:.2f}) "
            f"| {r['mean_true_to_extracted_mm']:.2f} "
            f"({r['mean_true_to_extracted_mm'] / spacing_mm:.2f}) "
            f"| {r['radius_mean_abs_error_mm']:.2f} ({r['radius_bias_mm']:+.2f}) "
            f"| {r['found_branches']}/{r['true_branches']}"
            + (f" (missed {list(r['missed_branches'])})" if r['missed_branches'] else "")
            + f" | {r['spurious_branches']} "
            f"| {r['extracted_bifurcations']}/{r['true_bifurcations']} "
            f"| {r['root_to_entry_mm']:.2f} | {r['mapping_s']:.1f} ({r['mapping_cpu_s']:.1f}) |")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variants", type=int, default=Config.variants)
    parser.add_argument("--spacing-mm", type=float, default=Config.spacing_mm)
    parser.add_argument("--seed", type=int, default=Config.seed)
    parser.add_argument("--out", default="results/mapping")
    args = parser.parse_args()
    cfg = Config(variants=args.variants, spacing_mm=args.spacing_mm, seed=args.seed)

    from vp3d.phantoms import default_phantom, generate_phantom, random_params

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(cfg.seed)
    phantoms = [("default", default_phantom)]
    for k in range(cfg.variants):
        params, seed = random_params(rng), int(rng.integers(2**31))
        phantoms.append((f"variant {k} ({params.arch_type}, r x{params.radius_scale:.2f}, "
                         f"tort {params.tortuosity:.2f})",
                         lambda p=params, s=seed: generate_phantom(p, s)))
    rows = []
    with open(out / "mapping.jsonl", "w") as f:
        for name, make in phantoms:
            row = _row(name, make(), cfg)
            rows.append(row)
            f.write(json.dumps(row) + "\n")
            f.flush()
            print(json.dumps({k: row[k] for k in ("phantom", "mapping_s", "found_branches",
                                                   "true_branches", "spurious_branches")}))
    lines = [
        "# CTA mapping accuracy (synthetic CTA -> centerline tree)", "",
        f"Config: `{json.dumps(asdict(cfg))}`. Each phantom's CTA is `synthetic_cta` at "
        f"{cfg.spacing_mm} mm (lumen 400 HU, tissue 40 HU, bone 700 HU, noise 15 HU); the tree "
        "is `map_cta` rooted at the phantom's entry; scores are `mapping_accuracy` (distances "
        "between centerlines sampled every 0.5 mm, in mm and in voxels; a true branch counts "
        "when longer than two radii and is found when 80 % of it lies within its radius of "
        "the extracted centerline; an extracted branch is spurious when more than two radii of "
        "it lie outside the true lumen tubes). Time: wall (process CPU) seconds of `map_cta` "
        "on one thread, on a shared 2-core machine.", "",
        *_table(rows, cfg.spacing_mm), "",
        "Reproduce: `.venv/bin/python experiments/mapping_eval.py"
        f" --variants {cfg.variants} --spacing-mm {cfg.spacing_mm} --seed {cfg.seed}`", ""]
    (out / "mapping.md").write_text("\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()

"""From a benchmark's episodes (ground truth included, for the judge): how the true tip moves
per mm of commanded translation (the lifting filter's motion model, ``FilterParams.gain`` and
``motion_sigma``), and the pilot's per-frame 3D tip estimate error per task.

    .venv/bin/python experiments/estimate_eval.py results/bench/episodes.jsonl
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from vp3d.lifting import _from_root_mm
from vp3d.phantoms import default_phantom


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("episodes")
    ap.add_argument("--methods", default="vp3d,vp3d-plus")
    args = ap.parse_args()
    methods = set(args.methods.split(","))
    tree = default_phantom().tree
    depth = _from_root_mm(tree)
    moves, errors = [], {}
    for line in open(args.episodes):
        e = json.loads(line)
        if e["method"] not in methods or e["phantom"] != "vp3d-default":
            continue
        nodes = [int(tree.containing_node(np.array(x))[0]) for x in e["truth_tip_mm"]]
        for k, (c, _) in enumerate(e["commands"][:len(nodes) - 1]):
            if c:
                moves.append((c, depth[nodes[k + 1]] - depth[nodes[k]]))
        if e["method"] == "vp3d":
            errors.setdefault(e["task"], []).extend(
                float(np.linalg.norm(np.subtract(est, tru)))
                for est, tru in zip(e["estimated_tip_mm"], e["truth_tip_mm"]) if est is not None)
    c, s = np.array(moves).T
    ratio = s / c
    big = np.abs(c) >= 8
    print(f"{len(c)} translations of {sorted(methods)}: tip depth change / command, median "
          f"{np.median(ratio):.2f} (25-75 %: {np.percentile(ratio, 25):.2f}-"
          f"{np.percentile(ratio, 75):.2f}); residual spread at 8-12 mm commands "
          f"{np.std(s[big] - np.median(ratio) * c[big]):.1f} mm")
    print("vp3d per-frame estimate error, median mm, tasks "
          + ", ".join(f"{t}: {np.median(v):.1f}" for t, v in sorted(errors.items())))


if __name__ == "__main__":
    main()

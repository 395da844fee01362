"""From a benchmark's episodes (ground truth included, for the judge): how the true tip moves
per mm of commanded translation (the lifting filter's motion model, ``FilterParams.gain`` and
``motion_sigma``), the pilot's per-frame 3D tip estimate error per task, and, on the pilot's
own navigation (missed ostia and wrong turns included, which the oracle-driven sequences of
``experiments/registration.py`` never take), how often its estimate is in the true tip's
branch and within the local radius of it. Both points are named by the judge's rule: the
branch of the phantom tree's tube that holds the point deepest (``containing_node``).

    .venv/bin/python experiments/estimate_eval.py results/bench/episodes.jsonl
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from vp3d.lifting import _from_root_mm
from vp3d.phantoms import default_phantom


def _relation(tree, a: int, b: int) -> str:
    """How branches ``a`` and ``b`` lie: "same", "fork" (they meet at one fork: parent and
    child, or two children of it) or "other"."""
    bp = tree.branch_parent
    if a == b:
        return "same"
    return "fork" if bp[a] == b or bp[b] == a or bp[a] == bp[b] else "other"


def lifting_frames(tree, episode: dict) -> list[tuple[str, bool]]:
    """For each frame with an estimate: the estimate's branch against the true tip's
    (:func:`_relation`) and whether the 3D error is within the local radius (at the true tip's
    node)."""
    out = []
    for est, tru in zip(episode["estimated_tip_mm"], episode["truth_tip_mm"]):
        if est is None:
            continue
        node, est_node = (int(tree.containing_node(np.array(x))[0]) for x in (tru, est))
        out.append((_relation(tree, int(tree.branch_ids[node]), int(tree.branch_ids[est_node])),
                    bool(np.linalg.norm(np.subtract(est, tru)) <= tree.radii_mm[node])))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("episodes")
    ap.add_argument("--methods", default="vp3d,vp3d-plus")
    args = ap.parse_args()
    methods = set(args.methods.split(","))
    tree = default_phantom().tree
    depth = _from_root_mm(tree)
    moves, errors = [], {}
    lifted: dict[tuple[str, int], list[tuple[str, bool]]] = {}
    for line in open(args.episodes):
        e = json.loads(line)
        if e["method"] not in methods or e["phantom"] != "vp3d-default":
            continue
        nodes = [int(tree.containing_node(np.array(x))[0]) for x in e["truth_tip_mm"]]
        for k, (c, _) in enumerate(e["commands"][:len(nodes) - 1]):
            if c:
                moves.append((c, depth[nodes[k + 1]] - depth[nodes[k]]))
        lifted.setdefault((e["method"], e["task"]), []).extend(lifting_frames(tree, e))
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
    for m in sorted({k[0] for k in lifted}):
        keys = sorted(k for k in lifted if k[0] == m)
        rel = np.array([r for k in keys for r, _ in lifted[k]])
        within = np.array([w for k in keys for _, w in lifted[k]])
        fork = rel == "fork"
        print(f"{m}, {len(rel)} frames with an estimate: in the true tip's branch "
              f"{np.mean(rel == 'same'):.1%} (tasks "
              + " / ".join(f"{np.mean([r == 'same' for r, _ in lifted[k]]):.1%}" for k in keys)
              + f"); in a branch that meets it at one fork {fork.mean():.1%} (3D error within "
              f"the local radius in {within[fork].mean():.0%} of those); elsewhere "
              f"{np.mean(rel == 'other'):.2%} ({(rel == 'other').sum()} frames); 3D error "
              f"within the local radius {within.mean():.1%}")


if __name__ == "__main__":
    main()

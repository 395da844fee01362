"""One vp3d episode in physics, loop by loop, against the judge's truth (which the pilot never
sees): where the lifting filter puts the tip along the tree, where the true tip is, and how the
vessel under it projects. Positions are tree distances from the entry relative to the target.

    .venv/bin/python experiments/lift_trace.py --task 3 --seed 7 --last 10
"""

from __future__ import annotations

import argparse

import numpy as np

from vp3d.cli.harness import HarnessConfig, run_episode
from vp3d.cli.registry import make_method, preop_map
from vp3d.lifting import _from_root_mm
from vp3d.phantoms import default_phantom


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", type=int, default=3)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--last", type=int, default=10, help="print the last N loops")
    args = ap.parse_args()
    phantom = default_phantom()
    tree = preop_map(phantom, "vp3d")
    target = phantom.task(args.task).target
    pilot = make_method("vp3d", args.seed)
    depth = _from_root_mm(tree)
    target_node = tree.nearest_node(phantom.target_mm(target))
    loops: list[dict] = []

    def on_loop(k: int, info: dict) -> None:
        belief = pilot._filter.belief
        loops.append({"rule": pilot.loop_log[-1]["rule"],
                      "translate": info["action"].translate_mm, "tracked": pilot.tracker.tip_px,
                      "true_px": info["world"].last_rendered.tip_px,
                      "node": pilot._node, "map": int(np.argmax(belief)),
                      "points": pilot._registered_points(), "camera": info["frame"].camera})

    rec = run_episode(phantom, args.task, target, pilot, args.seed, HarnessConfig(), tree=tree,
                      on_loop=on_loop)
    print(f"task {args.task} seed {args.seed}: success {rec.success}, {rec.stop_reason}, "
          f"{rec.loops} loops, final error {rec.final_error_mm} mm")
    print("loop | rule | cmd mm | track err px | depth - target (mm): reported / MAP / truth | "
          "px per mm along | true tip offset from its node px: along / across")
    for k, row in list(enumerate(loops))[-args.last:]:
        truth = int(tree.nearest_node(np.asarray(rec.truth_tip_mm[k])))
        cam, pts = row["camera"], row["points"]
        a, b = pts[max(int(tree.parents[truth]), 0)], pts[truth]
        uv = cam.project(np.array([a, b]))
        step_px = float(np.linalg.norm(uv[1] - uv[0]))
        u = (uv[1] - uv[0]) / max(step_px, 1e-9)
        off = np.asarray(row["true_px"]) - uv[1]
        err = ("-" if row["tracked"] is None
               else f"{np.linalg.norm(np.asarray(row['tracked']) - row['true_px']):.1f}")
        rel = [depth[n] - depth[target_node] for n in (row["node"], row["map"], truth)]
        print(f"{k} | {row['rule']} | {row['translate']:+.1f} | {err} | "
              f"{rel[0]:+.0f} / {rel[1]:+.0f} / {rel[2]:+.0f} | "
              f"{step_px / max(float(np.linalg.norm(b - a)), 1e-9):.2f} | "
              f"{off @ u:+.1f} / {off @ np.array([-u[1], u[0]]):+.1f}")


if __name__ == "__main__":
    main()

"""The shipped SA-UNet on freshly rendered validation frames of the current simulator.

The shipped weights were trained on frames of an earlier wire model; this renders the validation
split (``vp3d.sim.dataset``, split 1: seeds, variants and views never used in training) with the
simulator as it is now and reports the shipped net's Dice, full frame and in the 64 px region of
interest, as ``vp3d train-seg`` reports it. Writes ``OUT`` (Markdown) and ``OUT`` with ``.json``.

    .venv/bin/python experiments/seg_eval.py                       # 100 frames, seed 0
    .venv/bin/python experiments/seg_eval.py --frames 40 --out /tmp/seg.md
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0, help="dataset seed (train-seg's --seed)")
    ap.add_argument("--out", default=str(ROOT / "results/perception/saunet_current_wire.md"))
    args = ap.parse_args()

    import torch

    from vp3d.perception.guidewire import GuidewireSegmenter
    from vp3d.perception.train_seg import evaluate
    from vp3d.sim.dataset import generate_dataset

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    data = generate_dataset(args.frames, split=1, seed=args.seed)
    render_s = time.perf_counter() - t0
    segmenter = GuidewireSegmenter()
    t0 = time.perf_counter()
    scores = evaluate(segmenter, data, roi_px=segmenter.roi_px, seed=args.seed)
    eval_s = time.perf_counter() - t0
    report = {"frames": args.frames, "seed": args.seed, "render_s": round(render_s, 1),
              "eval_s": round(eval_s, 1), **{k: round(float(v), 4) for k, v in scores.items()}}
    lines = ["# Shipped SA-UNet on the current simulator's validation frames", "",
             f"`python experiments/seg_eval.py --frames {args.frames} --seed {args.seed}`: "
             f"{args.frames} frames rendered in {render_s:.0f} s, evaluated in {eval_s:.0f} s.", "",
             "| quantity | value |", "|---|---|"]
    for key in ("dice_full", "dice_full_mean_frame", "frames_full", "dice_roi",
                "dice_roi_mean_frame", "frames_roi"):
        if key in report:
            lines.append(f"| {key} | {report[key]} |")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines) + "\n")
    out.with_suffix(".json").write_text(json.dumps(report, indent=1) + "\n")
    print("\n".join(lines))
    print(f"-> {out}")


if __name__ == "__main__":
    main()

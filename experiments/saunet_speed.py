"""The SA-UNet's inference copy against the eval-mode model on one core: interleaved medians
per region size, for the plain model, the BatchNorm-folded copy in the default layout, the
folded copy in channels-last layout run module by module, and the shipped copy (the same, run
as one function), with the largest logit difference to the model and between the last two.

    .venv/bin/python experiments/saunet_speed.py            # 64 and 128 px, 8 rounds
"""

from __future__ import annotations

import argparse
import copy
import time

import numpy as np
import torch

from vp3d.perception.guidewire import GuidewireSegmenter


def _median_ms(fn, x: torch.Tensor, n: int) -> float:
    fn(x)
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn(x)
        times.append(time.perf_counter() - t0)
    return float(np.median(times)) * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="64,128")
    ap.add_argument("--rounds", type=int, default=8)
    ap.add_argument("--calls", type=int, default=10, help="timed calls per round")
    args = ap.parse_args()
    torch.set_num_threads(1)
    seg = GuidewireSegmenter(threads=1)
    model = seg.model.eval()
    shipped = seg._net
    layered = shipped.net
    folded = copy.deepcopy(layered).to(memory_format=torch.contiguous_format)
    print("| region | eval model (ms) | folded (ms) | folded, channels-last (ms) "
          "| shipped: the same as one function (ms) | max logit diff | shipped vs layered |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    with torch.inference_mode():
        for size in (int(s) for s in args.sizes.split(",")):
            x = torch.randn(1, 1, size, size, generator=torch.Generator().manual_seed(size))
            xc = x.contiguous(memory_format=torch.channels_last)
            runs: dict[str, list[float]] = {"model": [], "folded": [], "layered": [],
                                            "shipped": []}
            for _ in range(args.rounds):      # interleaved: the machine's load hits all four
                runs["model"].append(_median_ms(model, x, args.calls))
                runs["folded"].append(_median_ms(folded, x, args.calls))
                runs["layered"].append(_median_ms(layered, xc, args.calls))
                runs["shipped"].append(_median_ms(shipped, xc, args.calls))
            diff = float((model(x) - shipped(xc)).abs().max())
            same = float((layered(xc) - shipped(xc)).abs().max())
            m = {k: float(np.median(v)) for k, v in runs.items()}
            print(f"| {size} px | {m['model']:.2f} | {m['folded']:.2f} | {m['layered']:.2f} "
                  f"| {m['shipped']:.2f} | {diff:.1e} | {same:.1e} |")


if __name__ == "__main__":
    main()

"""The per-loop compute over every control loop of a benchmark run, from its episode records.

``vp3d perf`` times one episode per task (about 150 loops), which under-samples the tail: the
loops that segment three or more regions are about 6 % of all. This reads ``compute_ms`` (the
wall time of each ``Method.act``) from a run's ``episodes.jsonl``, drops each episode's first
frame (the whole-frame acquisition, once per procedure) and prints, per method, the p50, p95
and the share of loops over the 33 ms budget. The run's own conditions apply: with
``--workers 2`` on 2 cores each episode has one core, and the two share the memory system.

    vp3d bench --methods vp3d --trials 10 --workers 2 --out /tmp/tail
    python experiments/loop_tail.py /tmp/tail/episodes.jsonl
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from vp3d.errors import InputError
from vp3d.records import read_episodes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("episodes", help="a run's episodes.jsonl")
    ap.add_argument("--budget-ms", type=float, default=33.0)
    args = ap.parse_args()
    try:
        rows = read_episodes(args.episodes)
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    print("| method | episodes | control loops | p50 ms | p95 ms | p99 ms | loops over budget |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for method in sorted({r["method"] for r in rows}):
        mine = [r for r in rows if r["method"] == method]
        ms = np.concatenate([np.asarray(r["compute_ms"][1:], float) for r in mine] or [[]])
        if not len(ms):
            continue
        p50, p95, p99 = np.percentile(ms, [50, 95, 99])
        print(f"| {method} | {len(mine)} | {len(ms)} | {p50:.1f} | {p95:.1f} | {p99:.1f} | "
              f"{100 * np.mean(ms > args.budget_ms):.1f} % |")


if __name__ == "__main__":
    main()

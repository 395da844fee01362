"""``vp3d perf``: per-module latency, medians on one core, baselines measured in the same run."""

from __future__ import annotations

import argparse
import json

from vp3d.errors import InputError
from vp3d.jsonfile import write_text_atomic


def _lazy(module: str, name: str):
    def run():
        import importlib

        return getattr(importlib.import_module(module), name)()
    return run


def _run(args: argparse.Namespace) -> int:
    from vp3d.perf import BENCHMARKS as CORE
    from vp3d.perf import machine_info

    # The core benchmarks, then those that need the simulator (only the composition root may
    # import it).
    benchmarks = {**CORE, "sim": _lazy("vp3d.cli.sim_bench", "bench_sim"),
                  "env": _lazy("vp3d.envs.bench", "bench_env"),
                  "ros": _lazy("vp3d.cli.serve_sim", "bench_ros"),
                  "loop": _lazy("vp3d.cli.loop_bench", "bench_loop"),
                  "operator": _lazy("vp3d.baselines.operator", "bench_operator")}
    names = list(benchmarks) if not args.only else args.only.split(",")
    unknown = [n for n in names if n not in benchmarks]
    if unknown:
        raise InputError(f"unknown benchmark {unknown[0]!r} (known: {', '.join(benchmarks)})",
                         field="--only")
    metrics: dict = {}
    for name in names:
        print(f"[perf] {name} ...", flush=True)
        metrics.update(benchmarks[name]())
    width = max(len(k) for k in metrics)
    for key, m in metrics.items():
        if m.get("error"):
            print(f"  {key:<{width}}  {'error':>12}  {m['error']}")
        else:
            print(f"  {key:<{width}}  {m['value']:>12}  {m['unit']}")
    if args.json:
        out = write_text_atomic(args.json, json.dumps(
            {"metrics": metrics, "machine": machine_info()}, indent=1))
        print(f"-> {out}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("perf", help="per-module latency and simulator speed")
    p.add_argument("--json", help="also write {'metrics': ..., 'machine': ...} to this file")
    p.add_argument("--only", help="comma-separated benchmark names (planning, mapping, seg2d, "
                   "guidewire, registration, strategy, sim, env, ros, loop, operator); the sim "
                   "sizes come from VP3D_PERF_SIM_COMMANDS and VP3D_PERF_SIM_FRAMES")
    p.set_defaults(run=_run)

"""The per-loop compute of the pilot on simulator frames, per module (``vp3d perf``)."""

from __future__ import annotations

import os
import time

import numpy as np

__all__ = ["bench_loop"]

_MODULES = {"seg2d": "seg2d_ms", "guidewire": "guidewire_ms", "tracking": "tracking_ms",
            "registration": "registration_loop_ms", "lifting": "lifting_loop_ms",
            "strategy": "strategy_ms"}


def _episodes(tasks: tuple[int, ...], seed: int, max_loops: int, world: str) -> dict:
    """One run over ``tasks``: per loop, the module times, thread CPU ms, task, whether it is
    an episode's first frame, and the tip search's stage; the wide/full search counts."""
    from vp3d.cli.harness import HarnessConfig, run_episode
    from vp3d.cli.registry import make_method, preop_map
    from vp3d.phantoms import default_phantom

    phantom = default_phantom()
    loops: list[dict] = []
    wide = full = 0
    for task in tasks:
        method = make_method("vp3d", seed)
        act = method.act

        def timed_act(frame, act=act, method=method, task=task):
            # CPU time too: wall time on a shared machine includes waits.
            first = not method.loop_log if hasattr(method, "loop_log") else False
            t0 = time.thread_time()
            action = act(frame)
            loops.append({"cpu_ms": (time.thread_time() - t0) * 1e3, "task": task,
                          "first": first, "ms": dict(action.timings_ms),
                          "stage": method.loop_log[-1].get("search", "")
                          if getattr(method, "loop_log", None) else ""})
            return action

        method.act = timed_act
        run_episode(phantom, task, phantom.task(task).target, method, seed,
                    HarnessConfig(world=world, max_loops=max_loops),
                    tree=preop_map(phantom, "vp3d"))
        wide += int(getattr(method, "wide_frames", 0))
        full += int(getattr(method, "full_frames", 0))
    return {"loops": loops, "wide": wide, "full": full}


def bench_loop(tasks: tuple[int, ...] | None = None, seed: int = 0,
               max_loops: int | None = None, repeats: int | None = None) -> dict:
    """Run the pilot (Algorithm 1, shipped SA-UNet) for one episode per task in the physics
    world (the benchmark's; the frames it renders are what the pilot meets) on one core,
    ``repeats`` times (the episodes are seeded, so every run meets the same frames), and
    report the loop's compute (2D segmentation + guidewire + tracking + registration +
    lifting + strategy; frames are rendered outside the timed part).

    Each loop's time is its median over the runs, so that a moment when another job holds
    the shared machine does not count as the pilot's; ``loop_ms_p95_runs`` is the median of
    the runs' own p95. The control loop is every frame after an episode's first: there the
    whole frame is segmented to find the wire ends the operator picks the tip from (the
    paper's initialization, once per procedure), reported apart (``acquisition_ms``) and in
    ``loop_ms_p95_with_acquisition``. Also: the median of each module, thread CPU time, each
    task's p95, and how often the tip search extended a region past its edge and fell back to
    the wide region or the whole frame. Env: ``VP3D_PERF_LOOP_TASKS`` (default
    ``1,2,3,4,5``), ``VP3D_PERF_LOOP_MAX`` (loops per episode, default 100),
    ``VP3D_PERF_LOOP_REPEATS`` (default 3), ``VP3D_PERF_LOOP_WORLD`` (``sim``, the default,
    or ``kinematic``)."""
    import cv2
    import torch

    env = os.environ.get
    if tasks is None:
        tasks = tuple(int(t) for t in env("VP3D_PERF_LOOP_TASKS", "1,2,3,4,5").split(","))
    max_loops = int(env("VP3D_PERF_LOOP_MAX", 100)) if max_loops is None else max_loops
    repeats = int(env("VP3D_PERF_LOOP_REPEATS", 3)) if repeats is None else repeats
    world = env("VP3D_PERF_LOOP_WORLD", "sim")
    threads = cv2.getNumThreads(), torch.get_num_threads()
    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    try:
        runs = [_episodes(tasks, seed, max_loops, world) for _ in range(max(repeats, 1))]
    finally:
        cv2.setNumThreads(threads[0])
        torch.set_num_threads(threads[1])
    shape = [(loop["task"], loop["stage"]) for loop in runs[0]["loops"]]
    if any([(loop["task"], loop["stage"]) for loop in run["loops"]] != shape for run in runs):
        # Seeded episodes meet the same frames; if they did not, a per-loop median is moot.
        return {"loop_ms_p50": {"value": float("nan"), "unit": "ms",
                                "error": "the runs did not repeat the same loops"}}
    if not shape:
        return {"loop_ms_p50": {"value": float("nan"), "unit": "ms", "error": "no loops ran"}}
    first = runs[0]["loops"]
    # (runs, loops, modules) and the per-loop median over runs.
    times = np.array([[[loop["ms"].get(m, 0.0) for m in _MODULES] for loop in run["loops"]]
                      for run in runs])
    total_runs = times.sum(axis=2)
    total = np.median(total_runs, axis=0)
    cpu = np.median([[loop["cpu_ms"] for loop in run["loops"]] for run in runs], axis=0)
    control = np.array([not loop["first"] for loop in first])

    def ms(value: float, unit: str = "ms") -> dict:
        return {"value": round(float(value), 2), "unit": unit}

    out = {}
    per_loop = np.median(times, axis=0)[control]
    for k, name in enumerate(_MODULES.values()):
        out[f"loop_{name}"] = ms(np.median(per_loop[:, k]))
    out["loop_ms_p50"] = ms(np.percentile(total[control], 50))
    out["loop_ms_p95"] = ms(np.percentile(total[control], 95))
    out["loop_ms_p95_runs"] = ms(np.median([np.percentile(t[control], 95) for t in total_runs]))
    out["loop_ms_p95_with_acquisition"] = ms(np.percentile(total, 95))
    out["loop_cpu_ms_p50"] = ms(np.percentile(cpu[control], 50), "ms (thread CPU time)")
    out["loop_cpu_ms_p95"] = ms(np.percentile(cpu[control], 95), "ms (thread CPU time)")
    out["acquisition_ms"] = ms(np.median(total[~control]), "ms (median, first frames)")
    for task in tasks:
        mine = control & np.array([loop["task"] == task for loop in first])
        if mine.any():
            out[f"loop_task{task}_ms_p95"] = ms(np.percentile(total[mine], 95))
    stages = [loop["stage"] for loop, c in zip(first, control) if c]
    out["loop_count"] = {"value": int(control.sum()), "unit": "loops"}
    out["loop_repeats"] = {"value": len(runs), "unit": "runs"}
    out["loop_extended_searches"] = {"value": sum(s == "extend" for s in stages),
                                     "unit": "frames"}
    out["loop_wide_searches"] = {"value": runs[0]["wide"], "unit": "frames"}
    out["loop_full_frame_segmentations"] = {"value": runs[0]["full"], "unit": "frames"}
    return out

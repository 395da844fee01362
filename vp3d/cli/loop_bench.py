"""The per-loop compute of the pilot on simulator frames, per module (``vp3d perf``)."""

from __future__ import annotations

import os
import time

import numpy as np

__all__ = ["bench_loop"]

_MODULES = {"seg2d": "seg2d_ms", "guidewire": "guidewire_ms", "tracking": "tracking_ms",
            "registration": "registration_loop_ms", "lifting": "lifting_loop_ms",
            "strategy": "strategy_ms"}


def bench_loop(tasks: tuple[int, ...] | None = None, seed: int = 0,
               max_loops: int | None = None) -> dict:
    """Run the pilot (Algorithm 1, shipped SA-UNet) for one episode per task in the physics
    world (the benchmark's; the frames it renders are what the pilot meets) on one core, and
    report over all loops of all episodes: the median time of each
    module, the loop's p50/p95 (2D segmentation + guidewire + tracking + registration +
    lifting + strategy; frames are rendered outside the timed part) in wall and thread CPU
    time, each task's p95, and how often the tip search fell back to the wide region and to
    the whole frame. Env: ``VP3D_PERF_LOOP_TASKS`` (default ``1,2,3,4,5``),
    ``VP3D_PERF_LOOP_MAX`` (loops per episode, default 100), ``VP3D_PERF_LOOP_WORLD``
    (``sim``, the default, or ``kinematic``)."""
    import cv2
    import torch

    from vp3d.cli.harness import HarnessConfig, run_episode
    from vp3d.cli.registry import make_method, preop_map
    from vp3d.phantoms import default_phantom

    if tasks is None:
        tasks = tuple(int(t) for t in os.environ.get("VP3D_PERF_LOOP_TASKS", "1,2,3,4,5")
                      .split(","))
    max_loops = int(os.environ.get("VP3D_PERF_LOOP_MAX", 100)) if max_loops is None else max_loops
    world = os.environ.get("VP3D_PERF_LOOP_WORLD", "sim")
    threads = cv2.getNumThreads(), torch.get_num_threads()
    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    timings: list[dict[str, float]] = []
    cpu_ms: list[float] = []
    per_task: dict[int, list[float]] = {}
    wide = full = 0
    try:
        phantom = default_phantom()
        for task in tasks:
            method = make_method("vp3d", seed)
            act = method.act
            mine: list[float] = per_task.setdefault(task, [])

            def timed_act(frame, act=act, mine=mine):
                # CPU time too: wall time on a shared machine includes waits.
                t0 = time.thread_time()
                action = act(frame)
                cpu_ms.append((time.thread_time() - t0) * 1e3)
                mine.append(sum(action.timings_ms.values()))
                timings.append(action.timings_ms)
                return action

            method.act = timed_act
            run_episode(phantom, task, phantom.task(task).target, method, seed,
                        HarnessConfig(world=world, max_loops=max_loops),
                        tree=preop_map(phantom, "vp3d"))
            wide += int(getattr(method, "wide_frames", 0))
            full += int(getattr(method, "full_frames", 0))
    finally:
        cv2.setNumThreads(threads[0])
        torch.set_num_threads(threads[1])
    if not timings:
        return {"loop_ms_p50": {"value": float("nan"), "unit": "ms", "error": "no loops ran"}}
    out = {}
    for key, name in _MODULES.items():
        vals = [t.get(key, 0.0) for t in timings]
        out[f"loop_{name}"] = {"value": round(float(np.median(vals)), 3), "unit": "ms"}
    total = np.array([sum(t.values()) for t in timings])
    out["loop_ms_p50"] = {"value": round(float(np.percentile(total, 50)), 2), "unit": "ms"}
    out["loop_ms_p95"] = {"value": round(float(np.percentile(total, 95)), 2), "unit": "ms"}
    out["loop_cpu_ms_p50"] = {"value": round(float(np.percentile(cpu_ms, 50)), 2), "unit": "ms"}
    out["loop_cpu_ms_p95"] = {"value": round(float(np.percentile(cpu_ms, 95)), 2), "unit": "ms"}
    for task, vals in per_task.items():
        out[f"loop_task{task}_ms_p95"] = {"value": round(float(np.percentile(vals, 95)), 2),
                                          "unit": "ms"}
    out["loop_count"] = {"value": len(timings), "unit": "loops"}
    out["loop_wide_searches"] = {"value": wide, "unit": "frames"}
    out["loop_full_frame_segmentations"] = {"value": full, "unit": "frames"}
    return out

"""The per-loop compute of the pilot on simulator frames, per module (``vp3d perf``)."""

from __future__ import annotations

import os
import time

import numpy as np

__all__ = ["bench_loop"]


def bench_loop(task: int | None = None, seed: int = 0, max_loops: int | None = None) -> dict:
    """Run the pilot (Algorithm 1, shipped SA-UNet) for one episode in the kinematic world of
    ``task`` (env ``VP3D_PERF_LOOP_TASK``, default 1) on one core and report the median time of
    each module and the loop's p50/p95 (2D segmentation + guidewire + tracking + registration +
    lifting + strategy; frames are rendered outside the timed part)."""
    import cv2
    import torch

    from vp3d.cli.harness import HarnessConfig, run_episode
    from vp3d.cli.registry import make_method
    from vp3d.phantoms import default_phantom

    task = int(os.environ.get("VP3D_PERF_LOOP_TASK", 1)) if task is None else task
    max_loops = int(os.environ.get("VP3D_PERF_LOOP_MAX", 150)) if max_loops is None else max_loops
    threads = cv2.getNumThreads(), torch.get_num_threads()
    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    try:
        phantom = default_phantom()
        method = make_method("vp3d", seed)
        timings: list[dict[str, float]] = []
        cpu_ms: list[float] = []
        act = method.act

        def timed_act(frame):
            # CPU time of the loop's compute too: wall time on a shared machine includes waits.
            t0 = time.thread_time()
            action = act(frame)
            cpu_ms.append((time.thread_time() - t0) * 1e3)
            return action

        method.act = timed_act
        run_episode(phantom, task, phantom.task(task).target, method, seed,
                    HarnessConfig(world="kinematic", max_loops=max_loops),
                    on_loop=lambda k, info: timings.append(info["action"].timings_ms))
    finally:
        cv2.setNumThreads(threads[0])
        torch.set_num_threads(threads[1])
    if not timings:
        return {"loop_ms_p50": {"value": float("nan"), "unit": "ms", "error": "no loops ran"}}
    names = {"seg2d": "seg2d_ms", "guidewire": "guidewire_ms", "tracking": "tracking_ms",
             "registration": "registration_loop_ms", "lifting": "lifting_loop_ms",
             "strategy": "strategy_ms"}
    out = {}
    for key, name in names.items():
        vals = [t[key] for t in timings if key in t]
        out[f"loop_{name}"] = {"value": round(float(np.median(vals)), 3), "unit": "ms"}
    total = np.array([sum(t.values()) for t in timings])
    out["loop_ms_p50"] = {"value": round(float(np.percentile(total, 50)), 2), "unit": "ms"}
    out["loop_ms_p95"] = {"value": round(float(np.percentile(total, 95)), 2), "unit": "ms"}
    out["loop_cpu_ms_p50"] = {"value": round(float(np.percentile(cpu_ms, 50)), 2), "unit": "ms"}
    out["loop_cpu_ms_p95"] = {"value": round(float(np.percentile(cpu_ms, 95)), 2), "unit": "ms"}
    out["loop_count"] = {"value": len(timings), "unit": "loops"}
    out["loop_full_frame_segmentations"] = {"value": int(getattr(method, "full_frames", 0)),
                                            "unit": "frames"}
    return out

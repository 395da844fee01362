"""Benchmark of the classical per-frame perception (for ``vp3d perf``): medians on one core.

* ``seg2d_ms``: :func:`~vp3d.perception.vessels2d.segment_vessels` (mask and centerline) per
  frame, median over frames of the five task views (wall clock); ``seg2d_cpu_ms`` the same
  in thread CPU time, which a shared, loaded machine inflates far less than the wall clock;
* ``endpoint_ms``: :func:`~vp3d.perception.endpoint.wire_endpoints` per wire mask;
* ``tracking_ms``: :meth:`~vp3d.perception.tracking.TipTracker.update` per wire mask
  (skeleton, candidates and gating) over a sequence in which the wire advances.

The frames come from the caller (``frames``: (image, wire mask) pairs; the composition root
passes simulator frames, as ``experiments/perception_eval.py`` does). This core module may not
import the simulator, so without ``frames`` it draws a stand-in of each task view of the
default phantom itself: the tree projected with the task's camera as tubes of their projected
radius, a smooth background, noise and blur, and a 2 px wire along the route. The stand-in is
for timing only (the work per frame does not depend much on content); the Dice scores are
measured on simulator frames by the experiment script.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence

import cv2
import numpy as np
from numpy.typing import NDArray

from vp3d.perception.endpoint import wire_endpoints
from vp3d.perception.tracking import TipTracker
from vp3d.perception.vessels2d import segment_vessels

__all__ = ["bench_classic", "standin_frames"]

Metrics = dict[str, dict[str, float | str]]
FramePair = tuple[NDArray[np.float32], NDArray[np.bool_]]


def _median_ms(fn: Callable[[object], object], items: Sequence[object],
               repeats: int) -> tuple[float, float]:
    """Median wall and thread-CPU milliseconds of ``fn`` per item."""
    fn(items[0])                      # warm caches and lazy imports
    wall, cpu = [], []
    for _ in range(repeats):
        for item in items:
            t0, c0 = time.perf_counter(), time.thread_time()
            fn(item)
            cpu.append(time.thread_time() - c0)
            wall.append(time.perf_counter() - t0)
    return float(np.median(wall) * 1e3), float(np.median(cpu) * 1e3)


def standin_frames(n_wire_steps: int = 8, seed: int = 0) -> list[list[FramePair]]:
    """Per task view of the default phantom, ``n_wire_steps`` stand-in (image, wire mask)
    pairs with the wire advancing along the route (see the module docstring)."""
    from vp3d.phantoms import default_phantom

    phantom = default_phantom()
    rng = np.random.default_rng(seed)
    tree = phantom.tree
    views = []
    for number in sorted(phantom.tasks):
        task = phantom.task(number)
        cam = phantom.camera(task.view)
        w, h = cam.size_px
        uv = cam.project(tree.points_mm)
        depth = cam.to_cam(tree.points_mm)[:, 2]
        r_px = tree.radii_mm * cam.K[0, 0] / np.maximum(depth, 1.0)
        od = np.zeros((h, w), np.float32)
        for a, b in tree.edges:
            pa, pb = np.round(uv[a]).astype(int), np.round(uv[b]).astype(int)
            radius = max(int(round(0.5 * (r_px[a] + r_px[b]))), 1)
            cv2.line(od, tuple(pa.tolist()), tuple(pb.tolist()), 0.012 * radius * 2.0,
                     2 * radius, cv2.LINE_AA)
        background = cv2.resize(rng.random((5, 5)).astype(np.float32), (w, h),
                                interpolation=cv2.INTER_CUBIC)
        route = np.round(cam.project(tree.points_mm[phantom.route(task.target)])).astype(np.int32)
        pairs = []
        for k in range(1, n_wire_steps + 1):
            wire = np.zeros((h, w), np.uint8)
            upto = max(2, int(len(route) * (0.5 + 0.5 * k / n_wire_steps)))
            cv2.polylines(wire, [route[:upto].reshape(-1, 1, 2)], False, 1, 2)
            dens = od + 0.3 * background + 0.6 * wire
            img = np.exp(-dens) + rng.normal(0.0, 0.01, (h, w)).astype(np.float32)
            img = cv2.GaussianBlur(np.clip(img, 0, 1).astype(np.float32), (0, 0), 0.7)
            pairs.append((img, wire > 0))
        views.append(pairs)
    return views


def bench_classic(frames: Sequence[Sequence[FramePair]] | None = None,
                  repeats: int = 3) -> Metrics:
    """``seg2d_ms``, ``endpoint_ms``, ``tracking_ms`` on one core (OpenCV limited to one
    thread for the run). ``frames``: per view, a sequence of (image float32 (H, W), wire mask
    bool (H, W)) in time order; None draws the stand-in (:func:`standin_frames`)."""
    views = [list(v) for v in (frames if frames is not None else standin_frames())]
    images = [img for v in views for img, _ in v]
    masks = [m for v in views for _, m in v]
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        seg, seg_cpu = _median_ms(segment_vessels, images, repeats)
        end, _ = _median_ms(wire_endpoints, masks, repeats)
        track_times = []
        for _ in range(repeats):
            for view in views:
                tracker = TipTracker()
                for _, mask in view:
                    t0 = time.perf_counter()
                    tracker.update(mask)
                    track_times.append(time.perf_counter() - t0)
        track = float(np.median(track_times) * 1e3)
    finally:
        cv2.setNumThreads(threads)
    source = "simulator" if frames is not None else "stand-in"
    return {
        "seg2d_ms": {"value": round(seg, 3), "unit": "ms"},
        "seg2d_cpu_ms": {"value": round(seg_cpu, 3), "unit": "ms (thread CPU time)"},
        "endpoint_ms": {"value": round(end, 3), "unit": "ms"},
        "tracking_ms": {"value": round(track, 3), "unit": "ms"},
        "classic_frames": {"value": len(images), "unit": f"frames ({source})"},
    }

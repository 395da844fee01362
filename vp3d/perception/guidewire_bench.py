"""``guidewire_ms``: SA-UNet guidewire segmentation latency, medians on one core, 512 x 512.

The frame is synthetic (smooth background, a dark curved wire drawn with OpenCV) because the
core may not import the simulator; the network's cost does not depend on the content.
"""

from __future__ import annotations

import time

import cv2
import numpy as np
import torch

from vp3d.perception.guidewire import WEIGHTS_PATH, GuidewireSegmenter
from vp3d.perception.saunet import SAUNet

__all__ = ["bench_guidewire", "synthetic_frame"]

Metrics = dict[str, dict[str, float | str]]


def synthetic_frame(rng: np.random.Generator, size_px: int = 512) -> tuple[np.ndarray, np.ndarray]:
    """A fluoroscopy-like float32 frame with a wire, and the wire's tip (u, v)."""
    bg = cv2.GaussianBlur(rng.uniform(0.5, 0.9, (size_px, size_px)).astype(np.float32),
                          (0, 0), 25.0)
    t = np.linspace(0.0, 1.0, 60)
    u = size_px * (0.2 + 0.5 * t + 0.05 * np.sin(6 * t))
    v = size_px * (0.9 - 0.6 * t)
    pts = np.stack([u, v], 1).round().astype(np.int32)
    cv2.polylines(bg, [pts], False, 0.3, 2, cv2.LINE_AA)
    noisy = bg + rng.normal(0.0, 0.02, bg.shape).astype(np.float32)
    return np.clip(noisy, 0.0, 1.0), pts[-1].astype(float)


def _median_ms(fn, n: int) -> float:
    fn()
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3)


def bench_guidewire(n_roi: int = 100, n_full: int = 5, roi_px: int = 64, seed: int = 0) -> Metrics:
    """Median ms per frame on one thread: ``guidewire_ms`` (ROI of ``roi_px`` around the tip,
    the control loop's per-frame cost), ``guidewire_roi96_ms`` (a 96 px ROI) and
    ``guidewire_full_ms`` (the whole 512 x 512 frame, initialisation only). Uses the shipped
    weights (random ones if none are shipped: the cost is the same)."""
    previous = torch.get_num_threads()
    try:
        model = None if WEIGHTS_PATH.exists() else SAUNet()
        seg = GuidewireSegmenter(model=model, threads=1, roi_px=roi_px)
        seg96 = GuidewireSegmenter(model=seg.model, threads=1, roi_px=96)
        image, tip = synthetic_frame(np.random.default_rng(seed))
        return {
            "guidewire_ms": {"value": round(_median_ms(lambda: seg.segment(image, tip), n_roi),
                                            3), "unit": "ms"},
            "guidewire_roi96_ms": {"value": round(_median_ms(lambda: seg96.segment(image, tip),
                                                             n_roi), 3), "unit": "ms"},
            "guidewire_full_ms": {"value": round(_median_ms(lambda: seg.segment(image), n_full),
                                                 1), "unit": "ms"},
        }
    finally:
        torch.set_num_threads(previous)

"""2D vessel segmentation of one fluoroscopy frame (Otsu on a preprocessed frame) and its 2D
centerline, the input of the 3D-2D registration.

Pipeline (all OpenCV, single pass, no state):

1. Optical density ``-ln(I)`` at half resolution (256 x 256 for a 512 frame; contrast-filled
   vessels and the wire are *positive* bumps, the background is smooth).
2. Preprocessing: a fixed linear filter bank -- Gaussian smoothing, difference-of-Gaussian bands
   (1-2, 4-8, 16-32 px), white top-hats (``od - opening``, 15 and 31 px) and gradient
   magnitudes (sigma 1 and 3), the coarse scales computed on 1/2 and 1/4 pyramid levels --
   combined into one *vesselness* score (logits) with fixed weights (:data:`DEFAULT_WEIGHTS`).
   Why not a plain top-hat: the
   frames hold a spine that is as dark and as wide as the aorta; what tells them apart is edge
   sharpness and profile (the spine is a blurred, lower-contrast cylinder), which no single
   background-flattening scale separates. The weights are a logistic regression fit once on
   simulator frames of *procedural anatomy variants* (never the default phantom), by
   ``experiments/perception_eval.py --fit``.
3. Otsu's threshold (``cv2.THRESH_OTSU``) on the score squashed to uint8 ``255 * sigmoid``, kept
   within ``otsu_band`` of the score's natural zero (a frame whose histogram is not bimodal
   falls back to that zero), then removal of components smaller than ``min_area_px``.
4. Centerline: Zhang-Suen skeleton of the mask at ``skeleton_scale`` resolution; each skeleton
   pixel is a point (col, row) in full-frame pixels with a confidence in [0, 1]: the
   vesselness probability there (relative to the cut) times the local vessel width over
   ``confident_width_px``, capped at 1 (thin, faint vessels are the least certain).

The guidewire is dark too and lies in the lumen: where it is dark enough it is labelled vessel
(it is inside the lumen, so this is right for the projected-lumen mask); it is not removed.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from vp3d.perception.thinning import zhang_suen

__all__ = ["VesselParams", "VesselSegmentation", "segment_vessels", "vessel_features",
           "vessel_score", "FEATURE_NAMES", "DEFAULT_WEIGHTS"]

FEATURE_NAMES = ("od_s1", "dog_1_2", "dog_4_8", "dog_16_32", "tophat_15", "tophat_31",
                 "grad_s1", "grad_s3")

# Logistic-regression weights (one per feature, then the bias), fit on procedural variants by
# `experiments/perception_eval.py --fit` (the score is in logits: > 0 means vessel).
DEFAULT_WEIGHTS: tuple[float, ...] = (
    4.42173, 81.45934, 16.13911, 4.72436, 55.90727, 14.79407, 10.75845, 4.54583, -8.31629)

@dataclass(frozen=True)
class VesselParams:
    """Parameters of :func:`segment_vessels`.

    ``work_scale``: processing resolution relative to the frame (0.5: a 512 frame is processed
    at 256). ``weights``: filter-bank weights and bias (:data:`FEATURE_NAMES` order).
    ``use_otsu``: threshold by Otsu (the paper's method) rather than at score 0;
    ``otsu_band``: Otsu's threshold may move the cut at most this many logits from 0.
    ``min_area_px``: smallest kept component, full-frame px. ``skeleton_scale``: resolution of
    the centerline skeleton relative to the frame (0.5: points on a 2 px grid, the working
    grid itself). Why not coarser: on a 4 px grid (0.25) the two renal stubs of the lateral
    view, each some 10 px wide where they leave the aorta, merge into a ladder of
    horizontal rungs; the registration then turned the tree 3-13 degrees about the aorta's
    axis (the rotation only those stubs observe in that view) to lay the renals on the rungs,
    and the tip in the left renal was lifted into the aorta (task 4 seed 6, traced; at 0.5 the
    rotation there stays within 1 degree).
    ``confident_width_px``: vessel width (full-frame px) at which width stops lowering the
    confidence. ``min_od_range``: a frame whose optical density spans less than this (blank,
    saturated) has no vessels.
    """

    work_scale: float = 0.5
    weights: tuple[float, ...] = DEFAULT_WEIGHTS
    use_otsu: bool = True
    otsu_band: float = 1.5
    min_area_px: int = 400
    skeleton_scale: float = 0.5
    confident_width_px: float = 12.0
    min_od_range: float = 0.02

    def __post_init__(self) -> None:
        if not 0.05 <= self.work_scale <= 1.0:
            raise ValueError(f"VesselParams.work_scale must lie in [0.05, 1], got "
                             f"{self.work_scale}")
        if len(self.weights) != len(FEATURE_NAMES) + 1 or not np.isfinite(self.weights).all():
            raise ValueError(f"VesselParams.weights needs {len(FEATURE_NAMES) + 1} finite numbers")
        if not 0.05 <= self.skeleton_scale <= 1.0:
            raise ValueError("VesselParams.skeleton_scale must lie in [0.05, 1]")
        for name in ("otsu_band", "min_area_px", "confident_width_px", "min_od_range"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"VesselParams.{name} must be >= 0")


class VesselSegmentation:
    """``mask`` bool (H, W) of the projected lumen; ``centerline_px`` (M, 2) float (col, row)
    full-frame pixels; ``confidence`` (M,) in [0, 1], one per centerline point.

    ``mask`` may be given as a callable that makes it: it is then made on first access (the
    control loop needs only the centerline, and the full-frame upsampling costs ~0.3 ms)."""

    def __init__(self, mask: NDArray[np.bool_] | Callable[[], NDArray[np.bool_]],
                 centerline_px: NDArray[np.float64], confidence: NDArray[np.float64]):
        self._mask = mask
        self.centerline_px, self.confidence = centerline_px, confidence

    @property
    def mask(self) -> NDArray[np.bool_]:
        if callable(self._mask):
            self._mask = self._mask()
        return self._mask


def _check_image(image: np.ndarray) -> NDArray[np.float32]:
    """The frame as a float32 array (a view where possible); ValueError if it is not one."""
    arr = np.asarray(image)
    if arr.ndim != 2 or min(arr.shape) < 16 or not np.issubdtype(arr.dtype, np.number):
        raise ValueError(f"image must be a 2D numeric array of at least 16 x 16 px, got "
                         f"{arr.dtype} {arr.shape}")
    if np.issubdtype(arr.dtype, np.integer):          # a detector's counts: full scale = 1
        return (arr.astype(np.float32) / np.float32(np.iinfo(arr.dtype).max)).astype(np.float32)
    return np.ascontiguousarray(arr, dtype=np.float32)


def _od(img: NDArray[np.float32], size: tuple[int, int]) -> NDArray[np.float32]:
    """Optical density -ln(I) of the frame area-resampled to ``size`` (w, h), I clipped to
    [1e-3, 1]; NaN/inf pixels read as 1 (unattenuated: no structure)."""
    small = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
    if not cv2.checkRange(small)[0]:        # checked on the small grid: a NaN spreads there
        clean = np.where(np.isfinite(img), img, np.float32(1.0)).astype(np.float32)
        small = cv2.resize(clean, size, interpolation=cv2.INTER_AREA)
    small = cv2.min(cv2.max(small, 1e-3), 1.0)
    return cv2.multiply(cv2.log(small), -1.0)


def _rect(k: int) -> np.ndarray:
    return cv2.getStructuringElement(cv2.MORPH_RECT, (k, k))


def _grad(a: np.ndarray) -> np.ndarray:
    gx, gy = cv2.Sobel(a, cv2.CV_32F, 1, 0), cv2.Sobel(a, cv2.CV_32F, 0, 1)
    # Not cv2.magnitude: its result differs in the last bit with the alignment of its input
    # buffers (which the heap decides), and so did the whole segmentation, run to run.
    return np.sqrt(gx * gx + gy * gy)


def _up(a: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    return cv2.resize(a, (shape[1], shape[0]), interpolation=cv2.INTER_LINEAR)


def _work_size(shape: tuple[int, int], work_scale: float) -> tuple[int, int]:
    return max(int(round(shape[1] * work_scale)), 8), max(int(round(shape[0] * work_scale)), 8)


def _bank(od: NDArray[np.float32]):
    """The filter bank of the working-grid optical density ``od``: a list of (level, maps) with
    level 0, 1, 2 for the working grid and grids 2x and 4x coarser, in :data:`FEATURE_NAMES`
    order when concatenated, and the working-grid shape."""
    h, w = od.shape
    g1 = cv2.GaussianBlur(od, (0, 0), 1.0)
    g2 = cv2.GaussianBlur(g1, (0, 0), np.sqrt(3.0))          # sigma 2 in all
    half = cv2.resize(g1, (max(w // 2, 2), max(h // 2, 2)), interpolation=cv2.INTER_AREA)
    c = cv2.resize(half, (max(w // 4, 2), max(h // 4, 2)), interpolation=cv2.INTER_AREA)
    c4 = cv2.GaussianBlur(c, (0, 0), 1.0)                    # ~ sigma 4 on the working grid
    c8 = cv2.GaussianBlur(c4, (0, 0), np.sqrt(3.0))          # ~ 8
    c16 = cv2.GaussianBlur(c8, (0, 0), np.sqrt(12.0))        # ~ 16
    c32 = cv2.GaussianBlur(c16, (0, 0), np.sqrt(48.0))       # ~ 32
    h3 = cv2.GaussianBlur(half, (0, 0), 1.2)                 # ~ sigma 3 on the working grid
    tops = [half - cv2.morphologyEx(half, cv2.MORPH_OPEN, _rect(k)) for k in (7, 15)]
    # Order: FEATURE_NAMES.
    levels = [(0, [g1, g1 - g2]), (2, [c4 - c8, c16 - c32]), (1, tops), (0, [_grad(g1)]),
              (1, [_grad(h3)])]
    return levels, (h, w)


def vessel_features(image: np.ndarray, work_scale: float = 0.5) -> NDArray[np.float32]:
    """The filter bank of step 2, (h, w, len(FEATURE_NAMES)) float32 on the working grid
    (``work_scale`` times the frame size), the coarse maps upsampled (for fitting weights)."""
    img = _check_image(image)
    levels, shape = _bank(_od(img, _work_size(img.shape, work_scale)))
    maps = [m if lvl == 0 else _up(m, shape) for lvl, group in levels for m in group]
    return np.stack(maps, axis=-1)


def vessel_score(image: np.ndarray, params: VesselParams = VesselParams()) -> NDArray[np.float32]:
    """Vesselness logits on the working grid (> 0: vessel), the preprocessed frame of step 2.
    Equal to ``vessel_features(image) @ weights[:-1] + weights[-1]``, but each pyramid level
    is combined on its own grid and upsampled once (upsampling is linear)."""
    img = _check_image(image)
    return _score(_od(img, _work_size(img.shape, params.work_scale)), params)


def _score(od: NDArray[np.float32], params: VesselParams) -> NDArray[np.float32]:
    levels, shape = _bank(od)
    acc: dict[int, np.ndarray] = {}
    k = 0
    for lvl, group in levels:
        for m in group:
            wt = np.float32(params.weights[k])
            if lvl in acc:
                acc[lvl] += wt * m
            else:
                acc[lvl] = wt * m
            k += 1
    score = acc[0]
    score += np.float32(params.weights[-1])
    for lvl in (1, 2):
        if lvl in acc:
            score += _up(acc[lvl], shape)
    return score


def _empty(shape: tuple[int, int]) -> VesselSegmentation:
    return VesselSegmentation(np.zeros(shape, bool), np.zeros((0, 2)), np.zeros(0))


def segment_vessels(image: np.ndarray, params: VesselParams = VesselParams()) -> VesselSegmentation:
    """Segment the contrast-filled vessels of a frame (float (H, W) in [0, 1], brighter = less
    attenuation, as :class:`vp3d.interfaces.Frame` holds it; integer images are scaled by
    their dtype's maximum) and extract their centerline.

    NaN/inf pixels are treated as unattenuated; a blank or saturated frame gives an empty
    result. Raises ValueError only for a non-2D, non-numeric or tiny (< 16 px) array.
    """
    img = _check_image(image)
    H, W = img.shape
    od = _od(img, _work_size(img.shape, params.work_scale))
    lo, hi = cv2.minMaxLoc(od)[:2]
    if hi - lo < params.min_od_range:
        return _empty((H, W))
    score = _score(od, params)
    cut = 0.0
    if params.use_otsu:
        # Otsu on the probability histogram of the working grid (a logit histogram has long
        # tails that drag the cut); kept near the score's own zero.
        prob = cv2.exp(np.clip(-score, -30.0, 30.0))
        u8 = (255.0 / (1.0 + prob)).astype(np.uint8)
        t, _ = cv2.threshold(u8, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
        q = float(np.clip((t + 0.5) / 255.0, 1e-6, 1 - 1e-6))
        logit = float(np.log(q / (1.0 - q)))
        cut = logit if abs(logit) <= params.otsu_band else 0.0
    h, w = score.shape
    small = (score > cut).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(small, connectivity=8)
    area_small = params.min_area_px * (h * w) / (H * W)
    drop = np.flatnonzero(stats[1:, cv2.CC_STAT_AREA] < area_small) + 1
    for i in drop:            # small components: cleared within their bounding boxes
        x, y, bw, bh = stats[i, :4]
        box = labels[y:y + bh, x:x + bw] == i
        small[y:y + bh, x:x + bw][box] = 0
        view = score[y:y + bh, x:x + bw]
        view[box] = np.minimum(view[box], cut - 1.0)
    if not small.any():
        return _empty((H, W))
    pts, conf = _centerline(small, score, cut, (H, W), params)
    return VesselSegmentation(
        lambda: cv2.resize(score, (W, H), interpolation=cv2.INTER_LINEAR) > cut, pts, conf)


def _centerline(small: np.ndarray, score: np.ndarray, cut: float, full: tuple[int, int],
                params: VesselParams) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Skeleton points of the working-grid mask ``small`` at ``skeleton_scale``, in full-frame
    pixels, and their confidence."""
    H, W = full
    h0, w0 = small.shape
    s = params.skeleton_scale
    h, w = max(int(round(H * s)), 4), max(int(round(W * s)), 4)
    coarse = cv2.resize(small, (w, h), interpolation=cv2.INTER_NEAREST) if (h, w) != (h0, w0) \
        else small
    # Zhang-Suen on the mask's bounding box only: each pass looks at a pixel's 8 neighbours,
    # and it takes outside the image for background as it takes the box's zero margin, so the
    # skeleton is the same at a fraction of the cost (the vessels fill a strip of the frame).
    x0, y0, bw, bh = cv2.boundingRect(coarse)
    x0, y0 = max(x0 - 1, 0), max(y0 - 1, 0)
    x1, y1 = min(x0 + bw + 2, w), min(y0 + bh + 2, h)
    rows, cols = np.nonzero(zhang_suen(coarse[y0:y1, x0:x1]))
    rows, cols = rows + y0, cols + x0
    if len(rows) == 0:
        return np.zeros((0, 2)), np.zeros(0)
    sx, sy = W / w, H / h
    # Pixel centres of the coarse grid in full-frame pixels (centres at integers).
    pts = np.stack([(cols + 0.5) * sx - 0.5, (rows + 0.5) * sy - 0.5], axis=1)
    dist = cv2.distanceTransform(coarse, cv2.DIST_L2, 3)[rows, cols] * sx
    r0 = np.clip(((rows + 0.5) * h0 / h).astype(int), 0, h0 - 1)
    c0 = np.clip(((cols + 0.5) * w0 / w).astype(int), 0, w0 - 1)
    prob = 1.0 / (1.0 + np.exp(-(score[r0, c0].astype(np.float64) - cut)))
    width = np.clip(2.0 * dist / max(params.confident_width_px, 1e-9), 0.0, 1.0)
    return pts, prob * width

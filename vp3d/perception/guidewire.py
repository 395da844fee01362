"""Guidewire segmentation for the control loop: the shipped SA-UNet, full frame or an ROI.

The full frame (~0.22 s on one core at 512 x 512) is only for initialisation; each later
frame runs on a ``roi_px`` square around the last tip (the default 64 px aims at the 10 ms
one-core budget, ~4.8 ms measured; 96 or 128 give more room for fast tip motion at 2-3x the
cost). The segmenter runs an :func:`~vp3d.perception.saunet.inference_copy` of the model
(BatchNorm folded, channels-last), whose masks equal the eval-mode model's. The network is
fully convolutional, so inside the ROI the result matches the full-frame one except within a
few pixels of the ROI's border.

Input images are detector intensities in [0, 1] (bright = unattenuated), as
:class:`vp3d.interfaces.Frame` carries them; a fixed normalisation keeps the ROI and the full
frame consistent.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from numpy.typing import ArrayLike, NDArray

from vp3d.perception.saunet import SAUNet, SAUNetConfig, inference_copy

__all__ = ["GuidewireSegmenter", "WEIGHTS_PATH", "normalise", "roi_box"]

WEIGHTS_PATH = Path(__file__).with_name("weights") / "saunet.pt"

_MEAN, _STD = 0.5, 0.25
_MIN_STD = 1e-4      # an image flatter than this (all zero, saturated) has no wire to find


def normalise(image: NDArray[np.float32]) -> NDArray[np.float32]:
    """The network's input scaling of a [0, 1] intensity image (fixed, not per image)."""
    return ((np.asarray(image, np.float32) - _MEAN) / _STD).astype(np.float32, copy=False)


def roi_box(center_px: ArrayLike, size_px: int, shape_hw: tuple[int, int]
            ) -> tuple[int, int, int, int]:
    """(y0, x0, y1, x1) of a ``size_px`` square centred at ``center_px`` (u, v), shifted to lie
    inside an image of ``shape_hw`` (clipped where the image is smaller than the square)."""
    h, w = shape_hw
    u, v = (float(c) for c in np.asarray(center_px, float)[:2])
    sy, sx = min(size_px, h), min(size_px, w)
    y0 = int(np.clip(round(v) - sy // 2, 0, h - sy))
    x0 = int(np.clip(round(u) - sx // 2, 0, w - sx))
    return y0, x0, y0 + sy, x0 + sx


class GuidewireSegmenter:
    """Segments the guidewire in fluoroscopy frames.

    ``weights``: a state_dict file (default: the shipped ``weights/saunet.pt``, read offline), or
    pass a ready ``model`` (kept as ``model``; the segmenter runs an :func:`inference_copy` of
    it taken here, so later training of ``model`` needs a new segmenter). ``threads``: sets
    ``torch.set_num_threads`` at construction (None leaves torch's setting alone). ``roi_px``:
    side of the region of interest (a multiple of 8). ``threshold``: on the wire probability.
    """

    def __init__(self, weights: str | Path | None = None, *, model: SAUNet | None = None,
                 threads: int | None = 1, roi_px: int = 64, threshold: float = 0.5):
        if roi_px % 8 or roi_px < 16:
            raise ValueError(f"roi_px must be a multiple of 8 and >= 16, got {roi_px}")
        if threads is not None:
            torch.set_num_threads(int(threads))
        if model is None:
            path = Path(weights) if weights is not None else WEIGHTS_PATH
            model = SAUNet(SAUNetConfig())
            state = torch.load(path, map_location="cpu", weights_only=True)
            model.load_state_dict({k: v.float() for k, v in state.items()})
        self.model = model
        self._net = inference_copy(model)
        self.roi_px, self.threshold = int(roi_px), float(threshold)
        self._logit = float(np.log(threshold / (1 - threshold)))

    def probability(self, image: NDArray[np.float32]) -> NDArray[np.float32]:
        """Wire probability (H, W) of a whole finite 2-D image (padded to multiples of 8)."""
        h, w = image.shape
        ph, pw = -h % 8, -w % 8
        x = normalise(image)
        if ph or pw:
            x = np.pad(x, ((0, ph), (0, pw)), mode="reflect" if min(h, w) > 8 else "edge")
        with torch.inference_mode():
            x_t = torch.from_numpy(np.ascontiguousarray(x))[None, None]
            logits = self._net(x_t.contiguous(memory_format=torch.channels_last))
        return torch.sigmoid(logits[0, 0, :h, :w]).numpy()

    def segment(self, image: ArrayLike, roi_center_px: ArrayLike | None = None
                ) -> NDArray[np.bool_]:
        """The wire mask (H, W) bool of ``image``: the whole frame when ``roi_center_px`` is
        None, else only inside the ``roi_px`` square around it (u, v; shifted into the image),
        False elsewhere. Never raises on bad data: a non-finite, flat (all zero, saturated) or
        too small image gives an all-False mask of its shape, and an image that is not 2-D an
        all-False (512, 512) mask; a non-finite ROI centre falls back to the full frame."""
        arr = np.asarray(image)
        if arr.ndim != 2 or not np.issubdtype(arr.dtype, np.number):
            return np.zeros((512, 512), bool)
        h, w = arr.shape
        empty = np.zeros((h, w), bool)
        if h < 8 or w < 8:
            return empty
        img = arr.astype(np.float32, copy=False)
        if roi_center_px is not None:
            centre = np.asarray(roi_center_px, float).ravel()
            if centre.size >= 2 and np.isfinite(centre[:2]).all():
                y0, x0, y1, x1 = roi_box(centre, self.roi_px, (h, w))
                crop = img[y0:y1, x0:x1]
                if self._usable(crop):
                    empty[y0:y1, x0:x1] = self.probability(crop) > self.threshold
                return empty
        if not self._usable(img):
            return empty
        return self.probability(img) > self.threshold

    @staticmethod
    def _usable(img: NDArray[np.float32]) -> bool:
        return bool(np.isfinite(img).all() and img.std() > _MIN_STD)

"""Frame-to-frame tracking of the guidewire tip among the endpoint candidates of each wire mask.

Contract of :meth:`TipTracker.update` (the loop calls it once per frame; it never raises):

* ``"acquired"`` -- the tip was (re)initialised this frame: on the first frame the operator
  callback ``choose(candidates, image_shape) -> index`` picks among several candidates (one
  candidate is taken as is; without a callback the candidate farthest along the wire from the
  image border is taken); after ``reacquire_after`` frames without a match the farthest-along
  candidate is taken (re-acquisition without the operator).
* ``"tracked"`` -- the candidate nearest the predicted tip (last tip + ``velocity_gain`` x last
  displacement) within the gate, unless a candidate of the same wire lies more than
  ``distal_margin_px`` farther along it (the tip is the wire's distal end). The gate is
  ``gate_px`` and widens by ``gate_growth`` per missed frame up to ``max_gate_px``.
* ``"lost"`` -- candidates exist but none lies in the gate (``tip_px`` is None); a far
  spurious endpoint is rejected rather than jumped to.
* ``"not_found"`` -- no usable wire this frame: the mask is not a 2D array, has the wrong shape
  (against the first frame), holds NaN only, is empty or all-set (saturated), or yields no
  candidate. Counts as a missed frame.

The tracker never sees ground truth: the operator is an injected callback.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from vp3d.perception.endpoint import EndpointParams, WireSkeleton, analyze_wire, as_mask

__all__ = ["TrackerParams", "TipEstimate", "TipTracker", "Chooser", "Status"]

Status = Literal["tracked", "acquired", "lost", "not_found"]
Chooser = Callable[[NDArray[np.float64], tuple[int, int]], int]


@dataclass(frozen=True)
class TrackerParams:
    """``gate_px``: largest distance (px) from the predicted tip to accept a candidate;
    ``gate_growth``: factor per missed frame; ``max_gate_px``: cap of the widened gate;
    ``velocity_gain``: fraction of the last displacement added to predict (0: last position,
    1: constant velocity); ``reacquire_after``: missed frames before the farthest-along
    candidate is taken (never one at its wire's proximal side);
    ``distal_margin_px``: a gated candidate loses to one of the same wire that lies this much
    farther along it (and within ``max_gate_px``); ``max_fill``: a mask with more than this
    fraction of pixels set is saturated (no wire); ``endpoint``: skeleton/pruning parameters.
    The gate suits frames taken during motion (a few px of tip motion per frame); for one
    frame per 10 mm command widen it (10 mm is ~35 px at the default C-arm geometry)."""

    gate_px: float = 15.0
    gate_growth: float = 1.5
    max_gate_px: float = 80.0
    velocity_gain: float = 0.5
    reacquire_after: int = 3
    distal_margin_px: float = 5.0
    max_fill: float = 0.2
    endpoint: EndpointParams = field(default_factory=EndpointParams)

    def __post_init__(self) -> None:
        if not (self.gate_px > 0 and self.max_gate_px >= self.gate_px and self.gate_growth >= 1):
            raise ValueError("TrackerParams: need gate_px > 0, max_gate_px >= gate_px and "
                             "gate_growth >= 1")
        if not 0.0 <= self.velocity_gain <= 1.0:
            raise ValueError("TrackerParams.velocity_gain must lie in [0, 1]")
        if not (isinstance(self.reacquire_after, int) and self.reacquire_after >= 1):
            raise ValueError("TrackerParams.reacquire_after must be an int >= 1")
        if not 0.0 < self.max_fill <= 1.0:
            raise ValueError("TrackerParams.max_fill must lie in (0, 1]")


@dataclass(frozen=True, eq=False)
class TipEstimate:
    """``tip_px`` (2,) (col, row) or None; ``status`` (see the module); ``candidates`` (K, 2)
    (col, row) endpoint candidates of this frame."""

    tip_px: NDArray[np.float64] | None
    status: Status
    candidates: NDArray[np.float64]


_NONE = np.zeros((0, 2))


class TipTracker:
    """Tracks the tip through a sequence of wire masks (see the module docstring).
    ``choose`` is the operator's pick on the first frame (None: farthest along the wire)."""

    def __init__(self, params: TrackerParams = TrackerParams(), choose: Chooser | None = None):
        self.params, self.choose = params, choose
        self.reset()

    def reset(self) -> None:
        """Forget the track (the next frame acquires again, with the operator)."""
        self.tip_px: NDArray[np.float64] | None = None
        self._velocity = np.zeros(2)
        self._missed = 0
        self._shape: tuple[int, int] | None = None

    def _wire(self, mask: object, region: object) -> WireSkeleton | None:
        try:
            m = as_mask(mask)
            r = None if region is None else as_mask(region)
        except ValueError:
            return None
        if self._shape is not None and m.shape != self._shape:
            return None
        if r is not None and r.shape != m.shape:
            return None
        inside = m.size if r is None else np.count_nonzero(r)
        fill = np.count_nonzero(m if r is None else m & r) / inside if inside else 0.0
        if fill == 0.0 or fill > self.params.max_fill:
            return None
        wire = analyze_wire(m, self.params.endpoint, region=r)
        self._shape = m.shape
        return wire if len(wire.endpoints_px) else None

    def _miss(self, status: Status, candidates: NDArray[np.float64]) -> TipEstimate:
        self._missed += 1
        return TipEstimate(None, status, candidates)

    def _take(self, tip: NDArray[np.float64], status: Status,
              candidates: NDArray[np.float64]) -> TipEstimate:
        if self.tip_px is not None and status == "tracked":
            self._velocity = tip - self.tip_px
        else:
            self._velocity = np.zeros(2)
        self.tip_px, self._missed = tip.copy(), 0
        return TipEstimate(tip.copy(), status, candidates)

    def update(self, mask: object, region: object = None,
               predicted_px: object = None) -> TipEstimate:
        """One frame's wire mask (bool or numeric (H, W)) -> the tip estimate. ``region``: bool
        (H, W), where the mask was segmented when that was not the whole frame (regions of
        interest): the wire's cut ends on its boundary are proximal sides, not tips, and the
        saturation test counts only inside it. ``predicted_px``: (K, 2) where the caller
        expects the tip (e.g. from the command it sent, one per branch the tip may take); the
        gate is then around the nearest of them instead of the constant-velocity prediction.
        Never raises (what the operator callback raises excepted); a region of the wrong shape
        gives ``not_found``."""
        wire = self._wire(mask, region)
        if wire is None:
            return self._miss("not_found", _NONE)
        cands = wire.endpoints_px
        p = self.params
        if self.tip_px is None:
            index = self._first_pick(wire)
            if index is None:
                return self._miss("not_found", cands)
            return self._take(cands[index], "acquired", cands)
        predicted = (self.tip_px + p.velocity_gain * self._velocity)[None]
        if predicted_px is not None:
            given = np.asarray(predicted_px, float).reshape(-1, 2)
            given = given[np.isfinite(given).all(axis=1)]
            if len(given):
                predicted = given
        gate = min(p.gate_px * p.gate_growth ** self._missed, p.max_gate_px)
        d = np.linalg.norm(cands[:, None] - predicted[None], axis=2).min(axis=1)
        best = int(np.argmin(d))
        distal = self._distal(wire)
        if d[best] <= gate:
            # The tip is the distal end of its wire: the farthest-along end of the same wire
            # wins over a nearer mid-wire end (a crossing's spur, a gap end, a lock kept while
            # the tip was hidden) if it lies much farther along and near the prediction; while
            # recovering from a miss it wins whenever it is inside the widened gate.
            if distal is not None and distal != best and wire.wire_id[distal] == wire.wire_id[best]:
                farther = wire.along_px[distal] > wire.along_px[best] + p.distal_margin_px
                if (farther and d[distal] <= p.max_gate_px) or (self._missed and d[distal] <= gate):
                    best = distal
            return self._take(cands[best], "tracked", cands)
        if self._missed + 1 >= p.reacquire_after and distal is not None:
            return self._take(cands[distal], "acquired", cands)
        return self._miss("lost", cands)

    def _distal(self, wire: WireSkeleton) -> int | None:
        """The candidate farthest along a wire that reaches the image border (any wire if
        none does), unless it is itself a proximal end (less than a wire piece along)."""
        pool = np.flatnonzero(wire.anchored)
        if len(pool) == 0:
            pool = np.arange(len(wire.along_px))
        index = int(pool[np.argmax(wire.along_px[pool])])
        return index if wire.along_px[index] >= self.params.endpoint.min_length_px else None

    def _first_pick(self, wire: WireSkeleton) -> int | None:
        cands = wire.endpoints_px
        if len(cands) == 1:
            return 0
        if self.choose is None:
            return self._distal(wire)
        index = self.choose(cands.copy(), self._shape or (0, 0))
        if isinstance(index, (int, np.integer)) and 0 <= int(index) < len(cands):
            return int(index)
        return None       # the operator declined or answered out of range: ask again next frame

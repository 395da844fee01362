"""Where the pilot looks for the guidewire tip in each frame, cheapest search first.

The SA-UNet costs ~5 ms on a 64 px region of interest but ~0.2 s on a whole 512 x 512 frame on
one core, so the loop segments small regions where the tip should be: the map predicts where
the last command took it (:func:`predict_tip_px`: that far along the tree from the lifted node,
one prediction per branch it may have taken at a fork, keeping the last tracked tip's offset
from the centerline: the wire rides on the vessel wall), and the last tracked tip is the
fallback. A region's boundary counts as the image border for the endpoint analysis (a wire cut
there is a proximal side, not a tip), and a tip found on it means the search was too narrow:
the wire goes on past that edge, and the tip is usually just beyond (the command moved it a
little more or less than predicted), so a region is added there (``extend_rois``; of a piece
that crosses the region, the side away from the entry, :func:`entry_direction_px`). Only when
the tip is in none of these does :class:`TipSearch` widen the search, to a wide region around
the last tip and then the whole frame.

A tip found in a region is trusted only if its piece of wire leaves the region at one place
(the shaft). A piece that leaves at two or more continues beyond the region on both sides: the
found end is mid-wire, typically the apex of a J tip that has folded back so that its end lies
across the shaft in projection. The search then follows the wire: a region is added at each
place it leaves (``follow_rois`` at most), and the tracker, which prefers the end farthest along
the wire, decides again on the larger mask.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np
from numpy.typing import NDArray

from vp3d.geometry import Camera
from vp3d.perception.guidewire import roi_box
from vp3d.perception.tracking import TipEstimate, TipTracker
from vp3d.tree import VesselTree

__all__ = ["SearchParams", "TipSearch", "entry_direction_px", "predict_tip_px", "wire_exits"]

Box = tuple[int, int, int, int]
# How far the lifted node may lie past a fork the tip has not reached (mm): forward
# predictions start this far behind it.
_SLACK_MM = 5.0


class _Laps(Protocol):
    def lap(self, name: str) -> None: ...


@dataclass(frozen=True)
class SearchParams:
    """``wide_roi_px``: the region searched around the last tip when the tip is in none of the
    small ones (0: go to the whole frame); ``full_frame_every``: after a whole-frame search
    found no tip, the wide and whole-frame searches run only every k-th loop while it stays
    lost (the small regions every loop); ``max_predictions``: at most this many predicted tip
    positions (one per branch the tip may take) get a region; ``follow_rois``: at most this many
    regions added to follow a wire that leaves the region of its found end at two or more
    places (see the module docstring; 0: off); ``extend_rois``: at most this many regions
    added past an edge that cuts the wire short of its tip (see the module docstring; 0:
    off), each ``extend_roi_px`` square (0: the segmenter's ROI; smaller is cheaper, and the
    tip is usually just past the edge)."""

    wide_roi_px: int = 128
    full_frame_every: int = 4
    max_predictions: int = 3
    follow_rois: int = 3
    extend_rois: int = 2
    extend_roi_px: int = 48

    def __post_init__(self) -> None:
        if self.wide_roi_px % 8 or self.wide_roi_px < 0:
            raise ValueError("SearchParams.wide_roi_px must be a multiple of 8 (0: off)")
        if self.extend_roi_px % 8 or 0 < self.extend_roi_px < 16 or self.extend_roi_px < 0:
            raise ValueError("SearchParams.extend_roi_px must be 0 or a multiple of 8, >= 16")
        if (self.full_frame_every < 1 or self.max_predictions < 1 or self.follow_rois < 0
                or self.extend_rois < 0):
            raise ValueError("SearchParams: need full_frame_every >= 1, max_predictions >= 1, "
                             "follow_rois >= 0, extend_rois >= 0")


def _on_box_edge(uv, boxes: list[Box], shape: tuple[int, int], margin_px: float = 3.0) -> bool:
    """``uv`` lies within ``margin_px`` of an edge of every box that holds it, and that edge is
    not the image border (where the wire really may end)."""
    h, w = shape
    u, v = float(uv[0]), float(uv[1])
    for y0, x0, y1, x1 in boxes:
        if not (x0 <= u < x1 and y0 <= v < y1):
            continue
        near = [(u - x0 < margin_px and x0 > 0), (x1 - 1 - u < margin_px and x1 < w),
                (v - y0 < margin_px and y0 > 0), (y1 - 1 - v < margin_px and y1 < h)]
        if not any(near):
            return False
    return True


def _beyond_edge(uv, boxes: list[Box], roi_px: int, shape: tuple[int, int]
                 ) -> NDArray[np.float64]:
    """The centre of a ``roi_px`` region past the box edges (not the image border) that ``uv``
    lies on, overlapping them by a quarter of the region."""
    h, w = shape
    u, v = float(uv[0]), float(uv[1])
    du = dv = 0.0
    for y0, x0, y1, x1 in boxes:
        if not (x0 <= u < x1 and y0 <= v < y1):
            continue
        gaps = {(-1, 0): (u - x0, x0 > 0), (1, 0): (x1 - 1 - u, x1 < w),
                (0, -1): (v - y0, y0 > 0), (0, 1): (y1 - 1 - v, y1 < h)}
        (du, dv), _ = min(((d, g) for d, (g, inner) in gaps.items() if inner),
                          key=lambda item: item[1], default=((0, 0), 0.0))
        break
    return np.array([u + du * roi_px / 4, v + dv * roi_px / 4])


def _distal_exit(mask, region, tip_px, toward_entry, shape: tuple[int, int]
                 ) -> NDArray[np.float64]:
    """Where to extend past a cut end ``tip_px``: of the places its piece leaves ``region``
    inside the image, the one least far along the unit (u, v) ``toward_entry`` when the piece
    leaves at two or more (the farthest is the shaft); ``tip_px`` itself otherwise."""
    if toward_entry is None:
        return np.asarray(tip_px, float)
    h, w = shape
    exits = [e for e in wire_exits(mask, region, tip_px)
             if 3.0 <= e[0] <= w - 4.0 and 3.0 <= e[1] <= h - 4.0]
    if len(exits) < 2:
        return np.asarray(tip_px, float)
    return min(exits, key=lambda e: float(np.dot(e, toward_entry)))


def entry_direction_px(tree: VesselTree, points_mm: NDArray[np.float64], node: int,
                       camera: Camera, back_mm: float = 8.0) -> NDArray[np.float64] | None:
    """The unit image direction (u, v) from ``node`` toward the entry, over ``back_mm`` of
    the registered tree ``points_mm`` (the way the wire's shaft leaves the tip); None where it
    projects to a point."""
    pts = points_mm[tree.path(node, tree.root)]
    uv = camera.project(np.stack([pts[0], _along(pts, back_mm)]))
    d = uv[1] - uv[0]
    n = float(np.linalg.norm(d))
    return d / n if np.isfinite(n) and n > 1.0 else None


def _found(estimate: TipEstimate, boxes: list[Box], shape: tuple[int, int]) -> bool:
    return estimate.tip_px is not None and not _on_box_edge(estimate.tip_px, boxes, shape)


_RING = np.ones((3, 3), np.uint8)
_MERGE = np.ones((7, 7), np.uint8)


def wire_exits(mask: NDArray[np.bool_], region: NDArray[np.bool_], tip_px
               ) -> list[NDArray[np.float64]]:
    """The places (u, v), farthest from ``tip_px`` first, where the piece of ``mask`` that
    holds ``tip_px`` leaves ``region`` (its boundary, or the image border); exits closer than
    a few px are one. Empty when no mask pixel lies within 3 px of ``tip_px``."""
    # The region's bounding box (np.nonzero of a whole frame costs about 1 ms).
    region = np.ascontiguousarray(region, dtype=bool)
    x0, y0, bw, bh = cv2.boundingRect(region.view(np.uint8))
    if bw == 0 or bh == 0:
        return []
    y1, x1 = y0 + bh, x0 + bw
    reg = region[y0:y1, x0:x1].astype(np.uint8)
    sub = (mask[y0:y1, x0:x1] & region[y0:y1, x0:x1]).astype(np.uint8)
    _, labels = cv2.connectedComponents(sub, connectivity=8)
    u, v = int(round(float(tip_px[0]))) - x0, int(round(float(tip_px[1]))) - y0
    window = labels[max(v - 3, 0):v + 4, max(u - 3, 0):u + 4]
    if not (window > 0).any():
        return []
    piece = np.bincount(window[window > 0]).argmax()
    # Outside the crop is outside the region (or the image): erode with a zero border.
    inner = cv2.erode(reg, _RING, borderType=cv2.BORDER_CONSTANT, borderValue=0)
    on_ring = ((labels == piece) & (reg > inner)).astype(np.uint8)
    n, groups, _, centres = cv2.connectedComponentsWithStats(cv2.dilate(on_ring, _MERGE), 8)
    out = [np.array([c[0] + x0, c[1] + y0], float) for c in centres[1:n]]
    tip = np.asarray(tip_px, float)
    return sorted(out, key=lambda e: -float(np.linalg.norm(e - tip)))


class TipSearch:
    """The tip search of one episode over ``tracker`` (its state is the track), segmenting
    with ``segmenter`` (``segment(image, roi_center_px)``, and ``probability(image)`` plus
    ``threshold`` for the wide region; ``roi_px`` None: whole frames only). Counts the wide
    and whole-frame searches; ``stage`` names the last search that ran; ``mask`` is the wire
    mask the last estimate came from (None when no search ran)."""

    def __init__(self, segmenter, tracker: TipTracker, params: SearchParams = SearchParams()):
        self.segmenter, self.tracker, self.params = segmenter, tracker, params
        self.full_frames = self.wide_frames = self.followed_frames = 0
        self.extended_regions = 0
        self.stage = ""
        self.mask: NDArray[np.bool_] | None = None
        self._blind_loops = 0

    def find(self, image: NDArray[np.float32], centres: list[NDArray[np.float64]],
             timer: _Laps, toward_entry=None, also_gate=()) -> TipEstimate:
        """The tip in ``image``, searched around ``centres`` (predictions, most likely first,
        then the last tip) one region at a time, then wider (see the module docstring);
        ``toward_entry``: the unit image direction of the wire's shaft at the tip, which a
        region's extension does not follow (None: extend at the tracked end); ``also_gate``:
        more places where the tip may be, searched no region of their own but gating the
        tracker as ``centres`` do (a tip near any of them is accepted)."""
        roi_px = getattr(self.segmenter, "roi_px", None)
        if not centres or roi_px is None:
            self.stage = "full"
            mask = self.segmenter.segment(image, roi_center_px=None)
            timer.lap("guidewire")
            estimate = self.tracker.update(mask)
            timer.lap("tracking")
            self.mask = mask
            return estimate
        before = copy.deepcopy(self.tracker)
        gate = [*centres, *also_gate]
        mask = np.zeros(image.shape, bool)
        region = np.zeros(image.shape, bool)
        boxes: list[Box] = []
        for c in centres:
            box = roi_box(c, roi_px, image.shape)
            if box in boxes:
                continue
            if boxes:
                self.tracker = copy.deepcopy(before)
            self.stage = f"roi{len(boxes)}"
            mask |= self.segmenter.segment(image, roi_center_px=c)
            timer.lap("guidewire")
            boxes.append(box)
            region[box[0]:box[2], box[1]:box[3]] = True
            estimate = self.tracker.update(mask, region, predicted_px=gate)
            timer.lap("tracking")
            estimate = self._extend(image, mask, region, boxes, gate, before, estimate,
                                    timer, toward_entry)
            if _found(estimate, boxes, image.shape):
                self.mask = mask   # _extend and _follow add to it in place
                return self._follow(image, mask, region, boxes, gate, before, estimate,
                                    timer)
        if self._blind_loops > 0:
            # The whole frame showed no tip a moment ago (it has left the view): a miss,
            # without the slow searches, until the small regions find it again.
            self.stage = "none"
            self._blind_loops -= 1
            self.tracker = before
            estimate = self.tracker.update(np.zeros(image.shape, bool))
            timer.lap("tracking")
            self.mask = None
            return estimate
        wide = self.params.wide_roi_px
        if wide and hasattr(self.segmenter, "probability"):
            # The tip went elsewhere than predicted (a jump): a wide region around the last
            # tip, a fraction of the whole frame's cost.
            self.stage = "wide"
            mask, box = self._segment_box(image, centres[-1], wide)
            y0, x0, y1, x1 = box
            timer.lap("guidewire")
            region = np.zeros(image.shape, bool)
            region[y0:y1, x0:x1] = True
            self.tracker = copy.deepcopy(before)
            estimate = self.tracker.update(mask, region, predicted_px=gate)
            timer.lap("tracking")
            self.wide_frames += 1
            if _found(estimate, [box], image.shape):
                self.mask = mask
                return estimate
        self.stage = "full"
        self.tracker = before
        mask = self.segmenter.segment(image, roi_center_px=None)
        timer.lap("guidewire")
        estimate = self.tracker.update(mask, predicted_px=gate)
        timer.lap("tracking")
        self.full_frames += 1
        self._blind_loops = 0 if estimate.tip_px is not None else self.params.full_frame_every - 1
        self.mask = mask
        return estimate

    def _extend(self, image, mask, region, boxes: list[Box], centres, before: TipTracker,
                estimate: TipEstimate, timer: _Laps, toward_entry) -> TipEstimate:
        """Extend the search past the region edge where the wire of a cut tracked end leaves:
        the tip is usually just beyond (it moved a little more or less than predicted). Of a
        piece that leaves at two or more places, the place farthest along ``toward_entry``
        (the shaft, toward the entry) is not followed. Each added region overlaps the edge's
        region by a quarter; at most ``extend_rois`` of them. Returns the estimate on the larger
        mask, or the given one if no region was added."""
        size = self.params.extend_roi_px
        if not size or not hasattr(self.segmenter, "probability"):
            size = self.segmenter.roi_px
        for _ in range(self.params.extend_rois):
            if estimate.tip_px is None or _found(estimate, boxes, image.shape):
                break
            exit_px = _distal_exit(mask, region, estimate.tip_px, toward_entry, image.shape)
            centre = _beyond_edge(exit_px, boxes, size, image.shape)
            if roi_box(centre, size, image.shape) in boxes:
                break
            added, box = self._segment_box(image, centre, size)
            mask |= added
            boxes.append(box)
            region[box[0]:box[2], box[1]:box[3]] = True
            timer.lap("guidewire")
            self.extended_regions += 1
            self.stage = "extend"
            self.tracker = copy.deepcopy(before)
            estimate = self.tracker.update(mask, region, predicted_px=centres)
            timer.lap("tracking")
        return estimate

    def _segment_box(self, image, centre, size_px: int) -> tuple[NDArray[np.bool_], Box]:
        """The wire mask of the ``size_px`` square about ``centre`` (the segmenter's own
        ``segment`` at its ROI size, else its ``probability`` on the crop), and the box."""
        if size_px == self.segmenter.roi_px:
            return (self.segmenter.segment(image, roi_center_px=centre),
                    roi_box(centre, size_px, image.shape))
        box = y0, x0, y1, x1 = roi_box(centre, size_px, image.shape)
        mask = np.zeros(image.shape, bool)
        mask[y0:y1, x0:x1] = (self.segmenter.probability(image[y0:y1, x0:x1])
                              > self.segmenter.threshold)
        return mask, box

    def _follow(self, image, mask, region, boxes: list[Box], centres, before: TipTracker,
                estimate: TipEstimate, timer: _Laps) -> TipEstimate:
        """Follow the wire of a found end that leaves its regions at two or more places (see
        the module docstring); the last estimate found, the given one if none is."""
        roi_px = self.segmenter.roi_px
        added = 0
        while added < self.params.follow_rois:
            exits = wire_exits(mask, region, estimate.tip_px)
            if len(exits) < 2:
                break
            fresh = [e for e in exits if roi_box(e, roi_px, image.shape) not in boxes]
            if not fresh:
                break
            if added == 0:
                self.followed_frames += 1
            for e in fresh[:self.params.follow_rois - added]:
                box = roi_box(e, roi_px, image.shape)
                mask |= self.segmenter.segment(image, roi_center_px=e)
                boxes.append(box)
                region[box[0]:box[2], box[1]:box[3]] = True
                added += 1
            timer.lap("guidewire")
            self.stage = "follow"
            kept = self.tracker
            self.tracker = copy.deepcopy(before)
            again = self.tracker.update(mask, region, predicted_px=centres)
            timer.lap("tracking")
            if not _found(again, boxes, image.shape):
                self.tracker = kept
                break
            estimate = again
        return estimate


def predict_tip_px(tree: VesselTree, points_mm: NDArray[np.float64], node: int,
                   target_node: int, translate_mm: float, camera: Camera,
                   max_predictions: int = 3) -> list[NDArray[np.float64]]:
    """Where the tip is expected after ``translate_mm`` from the lifted ``node``, most likely
    first: that far along the tree, on ``points_mm`` (the registered centerline), projected.
    Backward there is one way (toward the entry); forward, past a fork, the tip may take any
    child, so every branch gets a prediction, the way to ``target_node`` first, unless that
    way climbs toward the entry for more than ``_SLACK_MM`` (the tip lies past the fork to the
    target: a push moves it away from the entry, never back to the fork). Predictions closer
    than 16 px to an earlier one are dropped. Empty for ``translate_mm`` 0 (the caller looks
    where the tip was)."""
    if translate_mm == 0:
        return []
    s = abs(float(translate_mm))
    if translate_mm < 0:
        ends = [_along(points_mm[tree.path(node, tree.root)], s)]
    else:
        route = tree.path(node, target_node)
        ends = ([_along(points_mm[route], s)]
                if len(route) > 1 and _climb_mm(tree, route) <= _SLACK_MM else [])
        branches, back = _forward_paths(tree, node, s)
        ends += [_along(points_mm[branch], s + back) for branch in branches]
    out: list[NDArray[np.float64]] = []
    for point in ends:   # the route's own branch comes again among the branches: dropped here
        uv = camera.project(point[None])[0]
        if np.isfinite(uv).all() and all(np.linalg.norm(uv - o) > 16.0 for o in out):
            out.append(uv)
    return out[:max_predictions]


def _along(pts: NDArray[np.float64], s_mm: float) -> NDArray[np.float64]:
    """The point ``s_mm`` along the polyline ``pts`` (its end if shorter)."""
    if len(pts) < 2:
        return pts[0]
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    s = min(s_mm, arc[-1])
    return np.array([np.interp(s, arc, pts[:, k]) for k in range(3)])


def _climb_mm(tree: VesselTree, path: NDArray[np.int64]) -> float:
    """Tree length (mm) of the steps of ``path`` that go toward the root."""
    pts, parents = tree.points_mm, tree.parents
    a, b = path[:-1], path[1:]
    up = parents[a] == b
    return float(np.linalg.norm(pts[a[up]] - pts[b[up]], axis=1).sum())


def _forward_paths(tree: VesselTree, node: int, s_mm: float, slack_mm: float = _SLACK_MM
                   ) -> tuple[list[NDArray[np.int64]], float]:
    """Node paths away from the entry, one per branch reached within ``s_mm`` of tree length
    from ``node`` (a leaf nearer ends its path), all starting about ``slack_mm`` behind it (the
    lifted node may lie past a fork the tip has not reached), and how far behind they start
    (mm)."""
    pts, parents = tree.points_mm, tree.parents
    start, back = int(node), 0.0
    while back < slack_mm and parents[start] >= 0:
        back += float(np.linalg.norm(pts[start] - pts[parents[start]]))
        start = int(parents[start])
    paths, stack = [], [([start], -back)]
    while stack:
        path, length = stack.pop()
        children = tree.children(path[-1])
        if length >= s_mm or len(children) == 0:
            paths.append(np.asarray(path, np.int64))
            continue
        for c in children:
            c = int(c)
            stack.append((path + [c], length + float(np.linalg.norm(pts[c] - pts[path[-1]]))))
    return paths, back

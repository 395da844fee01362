"""The tip search follows a wire whose found end is mid-wire (a J tip folded over its shaft)."""

import cv2
import numpy as np

from vp3d.perception.guidewire import roi_box
from vp3d.perception.tracking import TipTracker, TrackerParams
from vp3d.tip_search import SearchParams, TipSearch, wire_exits


class _Laps:
    def lap(self, name):
        pass


class _BoxSegmenter:
    """Segments a fixed wire mask, only inside the region of interest asked for."""

    roi_px = 64

    def __init__(self, wire):
        self.wire, self.calls = wire, 0

    def segment(self, image, roi_center_px=None):
        self.calls += 1
        if roi_center_px is None:
            return self.wire.copy()
        y0, x0, y1, x1 = roi_box(roi_center_px, self.roi_px, self.wire.shape)
        out = np.zeros_like(self.wire)
        out[y0:y1, x0:x1] = self.wire[y0:y1, x0:x1]
        return out


def _folded_wire():
    """A shaft up from the bottom border to an apex at row 200 (with a spur up to row 184, as
    the blob of a tight bend skeletonizes), then the J coming back down beside the shaft to its
    end at (262, 290): 90 px below the apex, outside a 64 px region there."""
    img = np.zeros((512, 512), np.uint8)
    cv2.line(img, (250, 511), (250, 210), 1, 3)
    cv2.ellipse(img, (256, 210), (6, 10), 0, 180, 360, 1, 3)
    cv2.line(img, (262, 210), (262, 290), 1, 3)
    cv2.line(img, (256, 200), (256, 184), 1, 3)     # the bend's blob skeletonizes to a spur
    return img.astype(bool)


def test_wire_exits_counts_where_the_tips_piece_leaves_the_region():
    wire = _folded_wire()
    region = np.zeros_like(wire)
    y0, x0, y1, x1 = roi_box((256, 205), 64, wire.shape)
    region[y0:y1, x0:x1] = True
    exits = wire_exits(wire & region, region, (256, 200))
    assert len(exits) == 2 and all(abs(e[1] - (y1 - 1)) < 4 for e in exits)
    region[:] = True                      # the whole frame: the shaft leaves at the border only
    assert len(wire_exits(wire, region, (262, 290))) == 1


def test_the_search_follows_a_folded_wire_to_its_end():
    wire = _folded_wire()
    image = np.zeros(wire.shape, np.float32)
    for follow, expected in ((0, (256, 184)), (3, (262, 290))):
        seg = _BoxSegmenter(wire)
        tracker = TipTracker(TrackerParams(gate_px=60.0, max_gate_px=150.0))
        tracker.update(wire)              # acquire on the whole frame first ...
        tracker.tip_px = np.array([256.0, 203.0])    # ... then the track sits at the apex
        search = TipSearch(seg, tracker, SearchParams(follow_rois=follow))
        estimate = search.find(image, [np.array([256.0, 205.0])], _Laps())
        assert estimate.tip_px is not None
        assert np.linalg.norm(estimate.tip_px - expected) < 6, (follow, estimate.tip_px)
        assert search.followed_frames == (1 if follow else 0)
        assert search.stage == ("follow" if follow else "roi0")

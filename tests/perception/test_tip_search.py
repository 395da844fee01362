"""The tip search follows a wire whose found end is mid-wire (a J tip folded over its shaft), and
extends a region whose edge cuts the wire short of its tip."""

import cv2
import numpy as np
import pytest

from vp3d.perception.guidewire import roi_box
from vp3d.perception.tracking import TipTracker, TrackerParams
from vp3d.tip_search import SearchParams, TipSearch, _beyond_edge, _distal_exit, wire_exits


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


def _straight_wire(tip_v: int = 150):
    """A wire up from the bottom border at u = 256 to its end at row ``tip_v``."""
    img = np.zeros((512, 512), np.uint8)
    cv2.line(img, (256, 511), (256, tip_v), 1, 3)
    return img.astype(bool)


def test_a_tip_just_past_the_predicted_region_is_found_by_extending_it():
    """The tip went 18 px farther than predicted: the region's top edge cuts the wire, and one
    region beyond that edge (away from the entry, below) finds the end, without the wide or
    whole-frame search."""
    wire = _straight_wire(150)
    image = np.zeros(wire.shape, np.float32)
    for extend, stage in ((2, "extend"), (0, "full")):
        seg = _BoxSegmenter(wire)
        tracker = TipTracker(TrackerParams(gate_px=60.0, max_gate_px=150.0))
        tracker.update(wire)
        tracker.tip_px = np.array([256.0, 230.0])
        search = TipSearch(seg, tracker, SearchParams(extend_rois=extend))
        estimate = search.find(image, [np.array([256.0, 200.0])], _Laps(),
                               toward_entry=np.array([0.0, 1.0]))
        assert search.stage == stage
        assert estimate.tip_px is not None and np.linalg.norm(estimate.tip_px - (256, 150)) < 4
        if extend:
            assert seg.calls == 2 and search.extended_regions == 1 and search.full_frames == 0


def test_the_extension_leaves_the_shaft_alone():
    """A region the wire crosses (cut at its top and bottom edges): of the two places it
    leaves, the one away from the entry is extended, whichever end the tracker holds."""
    wire = _straight_wire(100)
    region = np.zeros_like(wire)
    y0, x0, y1, x1 = roi_box((256, 200), 64, wire.shape)
    region[y0:y1, x0:x1] = True
    for held in ((256.0, y0), (256.0, y1 - 1)):
        out = _distal_exit(wire & region, region, held, np.array([0.0, 1.0]), wire.shape)
        assert abs(out[1] - y0) < 3, (held, out)
        up = _beyond_edge(out, [(y0, x0, y1, x1)], 64, wire.shape)
        assert up[1] == pytest.approx(y0 - 16, abs=3) and up[0] == pytest.approx(256, abs=1)
    assert np.allclose(_distal_exit(wire & region, region, (256.0, y0), None, wire.shape),
                       (256.0, y0))


def test_places_that_only_gate_let_the_tracker_accept_a_tip_there():
    """A tip 110 px from every searched centre is outside the tracker's gate; a gating-only
    place near it (the centerline prediction) lets the search accept it."""
    wire = _straight_wire(150)
    image = np.zeros(wire.shape, np.float32)
    for also, found in (((), False), ((np.array([256.0, 170.0]),), True)):
        tracker = TipTracker(TrackerParams(gate_px=60.0, max_gate_px=150.0))
        tracker.update(wire)
        tracker.tip_px = np.array([256.0, 260.0])
        search = TipSearch(_BoxSegmenter(wire), tracker, SearchParams(extend_rois=0))
        estimate = search.find(image, [np.array([256.0, 262.0])], _Laps(), also_gate=also)
        assert search.stage == "full" and (estimate.tip_px is not None) == found
        if found:
            assert np.linalg.norm(estimate.tip_px - (256, 150)) < 4


class _CropSegmenter(_BoxSegmenter):
    """Also segments a crop by its intensity (the image is the wire), recording crop sizes."""

    threshold = 0.5

    def __init__(self, wire):
        super().__init__(wire)
        self.crops = []

    def probability(self, crop):
        self.crops.append(crop.shape)
        return crop.astype(np.float32)


def test_the_extension_region_is_the_smaller_extend_roi_px():
    """With a segmenter that segments any crop, each extension is an ``extend_roi_px`` square
    (cheaper than the ROI), and still finds the tip 18 px past the predicted region."""
    wire = _straight_wire(150)
    seg = _CropSegmenter(wire)
    tracker = TipTracker(TrackerParams(gate_px=60.0, max_gate_px=150.0))
    tracker.update(wire)
    tracker.tip_px = np.array([256.0, 230.0])
    search = TipSearch(seg, tracker, SearchParams(extend_roi_px=48))
    estimate = search.find(wire.astype(np.float32), [np.array([256.0, 200.0])], _Laps(),
                           toward_entry=np.array([0.0, 1.0]))
    assert search.stage == "extend" and seg.crops == [(48, 48)]
    assert estimate.tip_px is not None and np.linalg.norm(estimate.tip_px - (256, 150)) < 4
    with pytest.raises(ValueError):
        SearchParams(extend_roi_px=20)

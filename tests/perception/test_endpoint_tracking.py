"""Skeleton endpoints of wire masks and the tip tracker (synthetic masks, milliseconds)."""

import copy

import cv2
import numpy as np
import pytest

from vp3d.perception.endpoint import EndpointParams, analyze_wire, wire_endpoints
from vp3d.perception.tracking import TipTracker, TrackerParams

SHAPE = (256, 256)


def _wire(points, shape=SHAPE, width=2, extra=()):
    """A polyline wire mask (points (col, row)), optional extra blobs ((col, row, radius))."""
    m = np.zeros(shape, np.uint8)
    cv2.polylines(m, [np.round(points).astype(np.int32).reshape(-1, 1, 2)], False, 1, width)
    for c, r, rad in extra:
        cv2.circle(m, (int(c), int(r)), int(rad), 1, -1)
    return m > 0


def _from_bottom(tip, shape=SHAPE):
    """A wire entering at the bottom border and ending at ``tip`` (col, row), gently curved."""
    t = np.linspace(0, 1, 60)[:, None]
    start = np.array([tip[0] - 30.0, shape[0] - 1.0])
    mid = np.array([tip[0] - 5.0, (tip[1] + shape[0]) / 2])
    return (1 - t) ** 2 * start + 2 * t * (1 - t) * mid + t**2 * np.asarray(tip, float)


def _nearest(points, target):
    return np.min(np.linalg.norm(points - np.asarray(target, float), axis=1))


def test_straight_line_gives_its_two_ends():
    ends = wire_endpoints(_wire([(20, 100), (200, 100)]))
    assert len(ends) == 2
    assert _nearest(ends, (20, 100)) <= 2 and _nearest(ends, (200, 100)) <= 2


def test_j_tip_gives_two_endpoints():
    shaft = [(100, 255), (100, 80)]
    hook = [(100 + 15 - 15 * np.cos(a), 80 - 15 * np.sin(a)) for a in np.linspace(0, np.pi, 30)]
    ends = wire_endpoints(_wire(shaft + hook, width=3))
    assert len(ends) == 2
    assert _nearest(ends, hook[-1]) <= 2 and _nearest(ends, (100, 255)) <= 2


def test_short_spurs_are_pruned():
    m = _wire([(20, 100), (200, 100)], width=3)
    m |= _wire([(110, 100), (114, 93)], width=1)      # a 7 px spur off the wire
    assert len(wire_endpoints(m)) == 2
    assert len(wire_endpoints(m, EndpointParams(prune_px=0))) == 3


def test_gap_is_bridged_and_tip_is_farthest_along():
    m = _wire(_from_bottom((150, 60)))
    m[150:156, :] = False                              # a 6 px gap across the wire
    w = analyze_wire(m)
    assert len(np.unique(w.wire_id)) == 1 and w.anchored.all()
    tip = int(np.argmax(w.along_px))
    assert _nearest(w.endpoints_px[[tip]], (150, 60)) <= 2


def test_specks_and_empty_masks():
    assert wire_endpoints(np.zeros(SHAPE, bool)).shape == (0, 2)
    speck = np.zeros(SHAPE, bool)
    speck[10:12, 10:12] = True
    assert wire_endpoints(speck).shape == (0, 2)
    with pytest.raises(ValueError):
        wire_endpoints(np.zeros(5))


def _operator_nearest(target):
    calls = []

    def choose(cands, shape):
        calls.append((cands.copy(), shape))
        return int(np.argmin(np.linalg.norm(cands - np.asarray(target, float), axis=1)))
    return choose, calls


def test_first_frame_uses_the_operators_choice():
    # Two wires: the operator's pick (the left one) is taken although the right one lies
    # farther along its wire.
    m = _wire(_from_bottom((80, 120))) | _wire(_from_bottom((200, 40)))
    choose, calls = _operator_nearest((80, 120))
    est = TipTracker(choose=choose).update(m)
    assert est.status == "acquired" and len(calls) == 1 and calls[0][1] == SHAPE
    assert np.linalg.norm(est.tip_px - (80, 120)) <= 2


def test_operator_declining_gives_not_found_then_asks_again():
    m = _wire(_from_bottom((120, 80)))
    answers = iter([None, 99, 0])
    tracker = TipTracker(choose=lambda c, s: next(answers))
    assert tracker.update(m).status == "not_found"
    assert tracker.update(m).status == "not_found"
    assert tracker.update(m).status == "acquired"


def test_follows_a_moving_tip():
    choose, _ = _operator_nearest((120, 150))
    tracker = TipTracker(choose=choose)
    for k in range(25):
        tip = (120 + 1.5 * k, 150 - 4.0 * k)
        est = tracker.update(_wire(_from_bottom(tip)))
        assert est.status == ("acquired" if k == 0 else "tracked")
        assert np.linalg.norm(est.tip_px - tip) <= 2.5


def test_gate_rejects_a_far_spurious_endpoint():
    choose, _ = _operator_nearest((120, 100))
    tracker = TipTracker(TrackerParams(reacquire_after=5), choose=choose)
    tracker.update(_wire(_from_bottom((120, 100))))
    # The tip vanishes; only the proximal end at the border and a far stroke remain.
    stroke = _wire([(30, 30), (60, 40)])
    est = tracker.update(stroke | _wire([(90, 255), (95, 230)]))
    assert est.status == "lost" and est.tip_px is None and len(est.candidates) >= 2
    # The tip comes back near where it was: tracked again, the stroke still ignored.
    est = tracker.update(_wire(_from_bottom((122, 96))) | stroke)
    assert est.status == "tracked" and np.linalg.norm(est.tip_px - (122, 96)) <= 2


def test_reacquires_after_lost_frames():
    choose, _ = _operator_nearest((120, 100))
    tracker = TipTracker(TrackerParams(reacquire_after=2), choose=choose)
    tracker.update(_wire(_from_bottom((120, 100))))
    assert tracker.update(np.zeros(SHAPE, bool)).status == "not_found"
    # The wire reappears far from the gate: after the miss it is re-acquired at its distal
    # end (farthest along from the border), not at its proximal end.
    est = tracker.update(_wire(_from_bottom((200, 40))))
    assert est.status == "acquired" and np.linalg.norm(est.tip_px - (200, 40)) <= 2
    est = tracker.update(_wire(_from_bottom((202, 36))))
    assert est.status == "tracked"


@pytest.mark.parametrize("bad", [
    np.zeros(SHAPE, bool),                              # empty
    np.zeros(SHAPE, np.float32),                        # all zero
    np.ones(SHAPE, bool),                               # saturated
    np.full(SHAPE, np.nan),                             # NaN
    np.zeros((128, 64), bool),                          # wrong shape (after a first frame)
    np.zeros(7),                                        # not 2D
    "not a mask",
    None,
])
def test_bad_input_returns_not_found_and_never_raises(bad):
    choose, _ = _operator_nearest((120, 100))
    tracker = TipTracker(choose=choose)
    tracker.update(_wire(_from_bottom((120, 100))))
    est = tracker.update(bad)
    assert est.status == "not_found" and est.tip_px is None and est.candidates.shape == (0, 2)
    # The loop goes on: the next good frame is tracked.
    assert tracker.update(_wire(_from_bottom((121, 98)))).status == "tracked"


def test_frame_without_wire_on_first_frame_is_not_found():
    est = TipTracker().update(np.full(SHAPE, np.nan))
    assert est.status == "not_found"


def test_params_are_validated():
    with pytest.raises(ValueError):
        TrackerParams(gate_px=0.0)
    with pytest.raises(ValueError):
        EndpointParams(prune_px=-1)


def test_a_wire_cut_by_the_region_is_anchored_there():
    """Segmented only in a region of interest, the wire's cut end is its proximal side."""
    m = _wire([(100, 40), (100, 200)])                  # tip at row 40, running down
    region = np.zeros(SHAPE, bool)
    region[20:90, 60:140] = True                        # the ROI cuts the wire at row 89
    w = analyze_wire(m, region=region)
    assert len(w.endpoints_px) == 2 and w.anchored.all()
    tip = w.endpoints_px[int(np.argmax(w.along_px))]
    assert _nearest(tip[None], (100, 40)) <= 2
    without = analyze_wire(m & region)                  # no region: the guess is the end
    assert not without.anchored.any()                   # nearest the image border


def test_a_short_piece_cut_by_the_region_is_kept():
    m = _wire([(100, 80), (100, 200)])
    region = np.zeros(SHAPE, bool)
    region[20:90, 60:140] = True                        # only ~9 px of wire inside
    assert len(analyze_wire(m & region).endpoints_px) == 0     # too short for a wire
    assert len(analyze_wire(m, region=region).endpoints_px) == 2
    with pytest.raises(ValueError):
        analyze_wire(m, region=np.ones((10, 10), bool))


def test_given_predictions_centre_the_gate():
    tracker = TipTracker(TrackerParams(gate_px=15.0, max_gate_px=15.0))
    tracker.update(_wire(_from_bottom((120, 100))))
    tracker.update(_wire(_from_bottom((120, 80))))       # moving up: velocity predicts ~70
    back = _wire(_from_bottom((120, 120)))               # the command pulled the wire back
    assert copy.deepcopy(tracker).update(back).tip_px is None
    est = tracker.update(back, predicted_px=[(200, 20), (121, 118)])
    assert est.status == "tracked" and _nearest(est.tip_px[None], (120, 120)) <= 2

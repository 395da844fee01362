"""The 2D operator model: fooled by a false intersection where 3D lifting is not, notices a
wrong branch 3-5 loops late, one seed replays exactly, and it reaches a target in the
kinematic world through the benchmark harness."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from vp3d.baselines.operator import OperatorModel, OperatorParams, make_operator, tip_direction_px
from vp3d.cli.harness import HarnessConfig, run_episode
from vp3d.geometry import Camera
from vp3d.interfaces import Frame
from vp3d.lifting import lift_tip
from vp3d.methods import Briefing, Method
from vp3d.perception.endpoint import analyze_wire
from vp3d.sim import KinematicWorld
from vp3d.tree import VesselTree

SIZE = 512


def _polyline(points: list, spacing_mm: float = 1.0) -> np.ndarray:
    out = [np.asarray(points[0], float)]
    for a, b in zip(points[:-1], points[1:]):
        a, b = np.asarray(a, float), np.asarray(b, float)
        n = max(int(np.ceil(np.linalg.norm(b - a) / spacing_mm)), 1)
        out += [a + (b - a) * k / n for k in range(1, n + 1)]
    return np.array(out)


@pytest.fixture(scope="module")
def crossing():
    """Trunk A along z (the route, target at z = 95); branch B leaves it at z = 10, runs 40 mm
    behind it (-y) and crosses it in the AP image at z = 60: a false intersection (3D gap 40 mm)."""
    trunk = _polyline([(0, 0, 0), (0, 0, 100)])
    branch = _polyline([(0, 0, 10), (20, -40, 20), (20, -40, 60), (-30, -40, 60)])[1:]
    points = np.vstack([trunk, branch])
    n_a = len(trunk)
    parents = np.r_[-1, np.arange(n_a - 1), 10, n_a + np.arange(len(branch) - 1)]
    radii = np.r_[np.full(n_a, 3.0), np.full(len(branch), 2.0)]
    tree = VesselTree.from_arrays(points, parents, radii)
    camera = Camera.from_carm(1100.0, 800.0, 0.3, SIZE, 0.0, 0.0, isocenter_mm=(0, 0, 50))
    return tree, camera, n_a, branch


class _Masks:
    """A segmenter fake that returns the next prepared wire mask."""

    def __init__(self, masks: list[np.ndarray]):
        self.masks, self.k = masks, 0

    def segment(self, image, roi_center_px=None):
        return self.masks[min(self.k, len(self.masks) - 1)]

    def advance(self) -> None:
        self.k += 1


def _mask(pixels: np.ndarray) -> np.ndarray:
    img = np.zeros((SIZE, SIZE), np.uint8)
    cv2.polylines(img, [np.round(pixels).astype(np.int32).reshape(-1, 1, 2)], False, 1, 3)
    return img.astype(bool)


def _briefing(tree, camera, tip_px) -> Briefing:
    def click(cands, shape):
        return int(np.argmin(np.linalg.norm(cands - np.asarray(tip_px), axis=1)))
    return Briefing(tree, camera, tree.points_mm[95].copy(), "a95", 5.0, 50, click_tip=click)


def _frame(camera) -> Frame:
    return Frame(np.full((SIZE, SIZE), 0.5, np.float32), camera, 0.0)


def test_2d_localization_is_fooled_at_a_false_intersection(crossing):
    tree, camera, n_a, _ = crossing
    trunk_branch = int(tree.branch_ids[50])
    cross_px = camera.project(np.array([[0.0, -40.0, 60.0]]))[0]
    # The true tip is in A's lumen (3 mm radius ~ 13 px), a little beside its centerline and on
    # B's projection; the wire runs up A.
    a_uv = camera.project(tree.points_mm[:n_a])
    below = a_uv[a_uv[:, 1] > cross_px[1] + 4]
    tip_px = cross_px + np.array([5.0, 0.0])
    wire = np.vstack([below, tip_px])
    assert camera.in_image(wire).all()
    operator = OperatorModel(0, segmenter=_Masks([_mask(wire)]))
    operator.reset(_briefing(tree, camera, tip_px))
    operator.act(_frame(camera))
    entry = operator.loop_log[-1]
    assert np.linalg.norm(np.array(entry["tip_px"]) - tip_px) < 3.0
    node = entry["node"]
    assert tree.branch_ids[node] != trunk_branch and node >= n_a     # it believes: vessel B
    assert entry["on_route"] is False
    gap_mm = np.linalg.norm(tree.points_mm[node] - np.array([0.0, 0.0, 60.0]))
    assert gap_mm > 30.0                      # ... which is 40 mm away from the tip in 3D
    # The pilot's topology-constrained 3D lifting from the last tip on A is not fooled.
    lifted = lift_tip(entry["tip_px"], tree, camera, None, previous_node=52, max_travel_mm=25.0)
    assert lifted.branch_id == trunk_branch


def _wrong_branch_run(tree, camera, n_a, branch, seed: int) -> tuple[list[dict], list]:
    """Frames: the tip up A to just below the fork, then into B (off the route) and on; the
    world does not follow the commands (only the model's reaction is under test)."""
    a = tree.points_mm[:11]
    tips = [a[:7], a[:9], a[:11]] + [np.vstack([a, branch[:k]]) for k in range(4, 40, 4)]
    masks = [_mask(camera.project(w)) for w in tips]
    segmenter = _Masks(masks)
    operator = OperatorModel(seed, segmenter=segmenter)
    operator.reset(_briefing(tree, camera, camera.project(a[6:7])[0]))
    actions = []
    for _ in masks:
        actions.append(operator.act(_frame(camera)))
        segmenter.advance()
    return operator.loop_log, actions


def test_wrong_branch_is_noticed_three_to_five_loops_late(crossing):
    tree, camera, n_a, branch = crossing
    delays = []
    for seed in range(16):
        log, actions = _wrong_branch_run(tree, camera, n_a, branch, seed)
        assert all(e["status"] in ("acquired", "tracked") for e in log)
        first_off = next(k for k, e in enumerate(log) if e["on_route"] is False)
        noticed = next(k for k, e in enumerate(log) if e["rule"].startswith("wrong branch noticed"))
        assert all(log[k]["on_route"] is False for k in range(first_off, noticed + 1))
        assert all(actions[k].translate_mm >= 8.0 for k in range(first_off, noticed))  # unaware
        assert actions[noticed].translate_mm < 0 and actions[noticed + 1].translate_mm < 0
        delays.append(noticed - first_off)
    assert set(delays) == {3, 4, 5}


def test_params_are_validated_and_the_factory_is_a_method():
    with pytest.raises(ValueError):
        OperatorParams(notice_min_loops=4, notice_max_loops=3)
    with pytest.raises(ValueError):
        OperatorParams(advance_min_mm=12.0, advance_max_mm=8.0)
    method = make_operator(3)     # no weights needed until the first frame
    assert isinstance(method, Method) and method.name == "operator"


def test_tip_direction_follows_the_distal_wire():
    mask = _mask(np.array([[100.0, 400.0], [100.0, 200.0], [160.0, 140.0]]))
    wire = analyze_wire(mask)
    tip = wire.endpoints_px[np.argmin(wire.endpoints_px[:, 1])]
    d = tip_direction_px(wire.skeleton, tip, 12)
    assert d is not None and np.degrees(np.arccos(d @ np.array([1, -1]) / np.sqrt(2))) < 15
    assert tip_direction_px(np.zeros_like(mask), tip, 12) is None


class _TruthMask:
    def __init__(self, world):
        self.world = world

    def segment(self, image, roi_center_px=None):
        return self.world.last_rendered.wire_mask


@pytest.fixture(scope="module")
def world5(phantom):
    """One kinematic world for task 5, reused (its renderer takes seconds to build)."""
    with KinematicWorld(phantom, task=5, seed=0) as world:
        yield world


def _episode(phantom, world, seed: int, max_loops: int):
    method = OperatorModel(seed, segmenter=_TruthMask(world))
    record = run_episode(phantom, 5, phantom.task(5).target, method, seed,
                         HarnessConfig(world="kinematic", max_loops=max_loops), world=world)
    return record, method


def test_reaches_the_target_in_the_kinematic_world_and_one_seed_replays(phantom, world5):
    record, method = _episode(phantom, world5, 0, 60)
    assert record.success and record.stop_reason == "reached"
    assert record.method == "operator" and 0 < record.loops <= 60
    assert len(method.loop_log) == record.loops
    again, _ = _episode(phantom, world5, 0, 60)
    assert again.commands == record.commands and again.truth_tip_mm == record.truth_tip_mm
    other, _ = _episode(phantom, world5, 1, 5)
    assert other.commands != record.commands[:5]   # the pushes come from the seed
    pushes = [t for t, r in record.commands if t > 0 and r == 0]
    assert all(2.0 <= t <= 12.0 for t in pushes)

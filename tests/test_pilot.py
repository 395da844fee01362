"""The VascularPilot3D loop: composition, safe reactions, and one navigation in the kinematic
fake world (with the renderer's wire mask standing in for the SA-UNet, so the test does not
depend on the trained weights)."""

import dataclasses

import numpy as np
import pytest

from vp3d.cli.harness import HarnessConfig, advance_into_view, make_world, run_episode
from vp3d.cli.registry import pilot_strategy
from vp3d.interfaces import Frame
from vp3d.methods import Briefing
from vp3d.pilot import Pilot, PilotParams
from vp3d.strategy import BackwardForward
from vp3d.tip_filter import FilterParams
from vp3d.tip_search import entry_direction_px, predict_tip_px


class TruthMask:
    """Test stand-in for the guidewire segmenter: the renderer's own wire mask."""

    def __init__(self, world):
        self.world = world

    def segment(self, image, roi_center_px=None):
        return self.world.last_rendered.wire_mask


class NoWire:
    def segment(self, image, roi_center_px=None):
        return np.zeros(image.shape, bool)


def _briefing(phantom, task, camera):
    return Briefing(tree=phantom.tree, camera=camera,
                    target_mm=phantom.target_mm(phantom.task(task).target),
                    target_name=phantom.task(task).target, r_th_mm=5.0, max_loops=50)


@pytest.mark.parametrize("tip_filter", [FilterParams(), None], ids=["filter", "frame-by-frame"])
def test_pilot_reaches_task_1_in_the_kinematic_world(phantom, tip_filter):
    world = make_world(phantom, 1, 0, "kinematic")
    pilot = Pilot(pilot_strategy("vp3d"), seed=0, segmenter=TruthMask(world),
                  params=PilotParams(tip_filter=tip_filter))
    rec = run_episode(phantom, 1, phantom.task(1).target, pilot, 0,
                      HarnessConfig(world="kinematic", max_loops=80), world=world)
    assert rec.success and rec.stop_reason == "reached"
    est = [(np.array(e), np.array(t)) for e, t in zip(rec.estimated_tip_mm, rec.truth_tip_mm)
           if e is not None]
    errors = [np.linalg.norm(e - t) for e, t in est]
    assert np.median(errors) < 3.0           # the lifted tip follows the true one
    assert set(pilot.loop_log[0]) >= {"status", "registration_ok", "node", "rule"}


def test_lost_tip_holds_then_pulls_back(phantom):
    world = make_world(phantom, 1, 0, "kinematic")
    pilot = Pilot(BackwardForward(), seed=0, segmenter=NoWire(),
                  params=PilotParams(lost_hold=1, lost_retreat_mm=4.0))
    pilot.reset(_briefing(phantom, 1, world.camera))
    first, second = pilot.act(world.frame()), pilot.act(world.frame())
    assert (first.translate_mm, first.rotate_deg) == (0.0, 0.0)
    assert second.translate_mm == pytest.approx(-4.0) and second.estimated_tip_mm is None
    assert set(first.timings_ms) == {"seg2d", "guidewire", "tracking", "registration",
                                     "lifting", "strategy"}


def test_registration_divergence_holds_once(phantom):
    world = make_world(phantom, 1, 0, "kinematic")
    advance_into_view(world, phantom, phantom.task(1).target, HarnessConfig(world="kinematic"))
    world.frame()
    blank = Frame(np.full((512, 512), 0.8, np.float32), world.camera, 0.0)
    pilot = Pilot(BackwardForward(), seed=0, segmenter=TruthMask(world),
                  params=PilotParams(diverged_hold=1))
    pilot.reset(_briefing(phantom, 1, world.camera))
    a = pilot.act(blank)     # no vessels, but the wire mask of the world is there
    b = pilot.act(blank)
    assert not pilot.loop_log[0]["registration_ok"] and a.translate_mm == 0.0
    assert "registration" in pilot.loop_log[0]["rule"]
    assert pilot.loop_log[1]["rule"] != pilot.loop_log[0]["rule"] or b.translate_mm != 0.0


def test_forward_prediction_covers_every_branch_at_a_fork(phantom):
    """Past a fork the tip may take any child: one predicted pixel per branch, the planned
    route's first; backward there is one way."""
    world = make_world(phantom, 1, 0, "kinematic")
    tree, cam = phantom.tree, world.camera
    target = int(tree.nearest_node(phantom.target_mm("left_renal")))
    fork = int(tree.bifurcations[np.argmin(np.linalg.norm(
        tree.points_mm[tree.bifurcations] - tree.points_mm[target], axis=1))])
    before = int(tree.parents[tree.parents[fork]])
    ahead = predict_tip_px(tree, tree.points_mm, before, target, 10.0, cam)
    assert len(ahead) >= 2
    route = tree.path(before, target)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(
        tree.points_mm[route], axis=0), axis=1))])
    first = np.array([np.interp(10.0, arc, tree.points_mm[route][:, k]) for k in range(3)])
    assert np.linalg.norm(ahead[0] - cam.project(first[None])[0]) < 1.0
    assert len(predict_tip_px(tree, tree.points_mm, before, target, -10.0, cam)) == 1
    assert predict_tip_px(tree, tree.points_mm, before, target, 0.0, cam) == []


def test_a_push_past_the_fork_is_never_predicted_back_to_it(phantom):
    """Lifted 15 mm up the aorta past the left renal fork, the route to the renal climbs back
    down to the fork; a push moves the tip away from the entry, so no forward prediction lies
    behind the tip (toward the fork), and the one up the aorta is there."""
    world = make_world(phantom, 1, 0, "kinematic")
    tree, cam = phantom.tree, world.camera
    target = int(tree.nearest_node(phantom.target_mm("left_renal")))
    route = tree.path(tree.root, target)
    fork = int([n for n in route if n in set(tree.bifurcations.tolist())][-1])
    up = [int(c) for c in tree.children(fork) if int(c) not in set(route.tolist())][0]
    node, walked = up, 0.0
    while walked < 15.0 and len(tree.children(node)):
        child = int(tree.children(node)[0])
        walked += float(np.linalg.norm(tree.points_mm[child] - tree.points_mm[node]))
        node = child
    here = cam.project(tree.points_mm[node][None])[0]
    back = cam.project(tree.points_mm[fork][None])[0] - here
    ahead = predict_tip_px(tree, tree.points_mm, node, target, 10.0, cam)
    assert ahead and all(float(np.dot(a - here, back)) < 0 for a in ahead)


def test_predictions_are_anchored_at_the_tracked_tip(phantom):
    """The wire rides off the centerline (on the vessel wall): the searched predictions keep
    the last tip's offset from its node's projection; the centerline ones come beside them."""
    world = make_world(phantom, 1, 0, "kinematic")
    tree, cam = phantom.tree, world.camera
    pilot = Pilot(BackwardForward(), seed=0, segmenter=NoWire())
    pilot.reset(_briefing(phantom, 1, cam))
    target = int(tree.nearest_node(phantom.target_mm("left_renal")))
    node = int(tree.path(tree.root, target)[20])
    pilot._node = node
    pilot.tracker.tip_px = cam.project(tree.points_mm[node][None])[0] + (7.0, -3.0)
    searched, centerline = pilot._predict(10.0, world.frame())
    plain = predict_tip_px(tree, tree.points_mm, node, target, 10.0, cam)
    assert len(plain) >= 1 and len(searched) == len(centerline) == len(plain)
    assert all(np.allclose(c, p) for c, p in zip(centerline, plain))
    assert all(np.allclose(s - p, (7.0, -3.0)) for s, p in zip(searched, plain))


def test_the_entry_direction_points_down_the_aorta_in_the_ap_view(phantom):
    """From the renal level the way to the femoral entry is down the image (v grows)."""
    world = make_world(phantom, 1, 0, "kinematic")
    tree, cam = phantom.tree, world.camera
    target = int(tree.nearest_node(phantom.target_mm("left_renal")))
    route = tree.path(tree.root, target)
    fork = int([n for n in route if n in set(tree.bifurcations.tolist())][-1])
    node = int(tree.parents[tree.parents[fork]])      # in the aorta, just below the renal ostium
    d = entry_direction_px(tree, tree.points_mm, node, cam)
    behind = tree.path(node, tree.root)
    expect = cam.project(tree.points_mm[behind[min(len(behind) - 1, 8)]][None])[0] - \
        cam.project(tree.points_mm[node][None])[0]
    assert d is not None and np.linalg.norm(d) == pytest.approx(1.0) and d[1] > 0
    assert float(np.dot(d, expect / np.linalg.norm(expect))) > 0.9


def test_the_pilot_reads_the_tip_direction_from_physics_frames(phantom):
    """vp3d-plus's pilot estimates where the angled tip points (across the viewing ray) from
    the rendered wire; against the simulator's true direction, seen the same way."""
    from vp3d.cli.harness import operator_click
    from vp3d.strategy import VP3DPlus

    seen: list = []

    class Spy(VP3DPlus):
        def step(self, obs):
            seen.append((obs.tip_direction, obs.view_direction, world.tip_direction.copy()))
            return super().step(obs)

    world = make_world(phantom, 1, 0, "sim")
    try:
        advance_into_view(world, phantom, phantom.task(1).target, HarnessConfig())
        pilot = Pilot(Spy(), seed=0, segmenter=TruthMask(world))
        briefing = _briefing(phantom, 1, world.camera)
        pilot.reset(dataclasses.replace(briefing, click_tip=operator_click(world)))
        for _ in range(12):
            action = pilot.act(world.frame())
            world.command(action.translate_mm, action.rotate_deg)
    finally:
        world.close()
    errors = []
    for estimate, ray, truth in seen:
        assert ray is not None and np.linalg.norm(ray) == pytest.approx(1.0)
        if estimate is None:
            continue
        assert abs(float(estimate @ ray)) < 1e-6          # only what the image shows
        across = truth - (truth @ ray) * ray
        errors.append(np.degrees(np.arccos(np.clip(estimate @ across / np.linalg.norm(across),
                                                   -1, 1))))
    assert len(errors) >= 6 and np.median(errors) < 20.0


def test_only_the_vp3d_plus_pilot_estimates_the_tip_direction():
    from vp3d.cli.registry import make_method

    assert make_method("vp3d", 0).params.tip_bend is None     # Algorithm 1 never reads it
    assert make_method("vp3d-plus", 0).params.tip_bend is not None

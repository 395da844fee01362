"""Topology-constrained tip lifting versus the naive nearest projected point."""

import numpy as np
import pytest

from vp3d.errors import InputError
from vp3d.geometry import Camera
from vp3d.lifting import LiftingParams, lift_tip, lift_tip_naive, reachable_nodes
from vp3d.tree import VesselTree


def _polyline(points, spacing=1.0):
    out = []
    for a, b in zip(points[:-1], points[1:]):
        a, b = np.asarray(a, float), np.asarray(b, float)
        n = int(np.ceil(np.linalg.norm(b - a) / spacing))
        out.extend(a + (b - a) * k / n for k in range(1, n + 1))
    return np.array(out)


@pytest.fixture(scope="module")
def crossing():
    """A trunk with branch A (horizontal, at depth y=0) and branch B (vertical, 30 mm nearer
    the source) whose projections cross in an AP view although the vessels are apart."""
    trunk = np.array([[0.0, 0.0, z] for z in range(0, 51)])
    a = _polyline([(0, 0, 50), (40, 0, 50)])
    b = _polyline([(0, 0, 10), (0, 30, 10), (20, 30, 10), (20, 30, 70)])
    pts = np.concatenate([trunk, a, b])
    par = np.concatenate([[-1], np.arange(50), [50], 51 + np.arange(len(a) - 1),
                          [10], 51 + len(a) + np.arange(len(b) - 1)])
    tree = VesselTree.from_arrays(pts, par, np.full(len(pts), 3.0))
    cam = Camera.from_carm(1100.0, 800.0, 0.4, 512, 0.0, 0.0, isocenter_mm=(10.0, 0.0, 40.0))
    a_nodes = np.arange(51, 51 + len(a))
    b_nodes = np.arange(51 + len(a), len(pts))
    return tree, cam, a_nodes, b_nodes


def _tip_at_crossing(tree, cam, a_nodes, b_nodes):
    """A tip on B's projected line near where it crosses A, 1.5 px off A's centerline (a wire
    against A's wall), so that the nearest projected centerline is B's."""
    uv_b = cam.project(tree.points_mm[b_nodes])
    uv_a20 = cam.project(tree.points_mm[int(a_nodes[19])])
    near = uv_b[np.argmin(np.abs(uv_b[:, 1] - uv_a20[1]) + 50 * (uv_b[:, 1] < 0))]
    return np.array([near[0], uv_a20[1] + 1.5])


def test_constrained_lifting_keeps_the_reachable_branch_at_a_false_intersection(crossing):
    tree, cam, a_nodes, b_nodes = crossing
    a20 = int(a_nodes[19])            # (20, 0, 50)
    prev = int(a_nodes[14])           # (15, 0, 50): the wire came along branch A
    tip = _tip_at_crossing(tree, cam, a_nodes, b_nodes)
    naive = lift_tip_naive(tip, tree, cam, None)
    lifted = lift_tip(tip, tree, cam, None, previous_node=prev, max_travel_mm=20.0)
    branch_a = tree.branch_ids[a20]
    assert naive.branch_id != branch_a and naive.node in set(b_nodes.tolist())
    assert lifted.branch_id == branch_a and lifted.node in set(a_nodes.tolist())
    # The crossing is false: the two candidates are far apart in 3D.
    assert np.linalg.norm(naive.point_mm - lifted.point_mm) > 20.0
    assert lifted.distance_px == pytest.approx(1.5, abs=0.5)


def test_first_frame_lift_equals_naive_away_from_crossings(crossing):
    tree, cam, a_nodes, _ = crossing
    tip = cam.project(tree.points_mm[a_nodes[5]]) + np.array([0.2, 0.3])
    a = lift_tip(tip, tree, cam, None)
    b = lift_tip_naive(tip, tree, cam, None)
    assert a.node == b.node and np.allclose(a.point_mm, b.point_mm)
    assert np.linalg.norm(a.point_mm - tree.points_mm[a_nodes[5]]) < 1.0


def test_first_frame_lift_takes_the_shorter_way_in_at_a_false_intersection(crossing):
    """Without an earlier frame, the tip on the crossing of A and B (whose projections cross)
    goes to the vessel nearer the entry along the tree, not to the nearer centerline."""
    tree, cam, a_nodes, b_nodes = crossing
    tip = _tip_at_crossing(tree, cam, a_nodes, b_nodes)
    naive = lift_tip_naive(tip, tree, cam, None)
    first = lift_tip(tip, tree, cam, None)
    assert naive.branch_id != first.branch_id

    def from_entry_mm(node):
        pts = tree.points_mm[tree.path(tree.root, node)]
        return float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())

    assert from_entry_mm(first.node) < from_entry_mm(naive.node) - 10.0


def test_lifting_follows_the_registration(crossing):
    tree, cam, a_nodes, _ = crossing

    class Reg:
        transform = np.eye(4)
        displacements_mm = np.zeros((len(tree), 3))

    Reg.transform = np.array(Reg.transform)
    Reg.transform[:3, 3] = (5.0, 0.0, 0.0)        # the vessels moved 5 mm along x
    node = int(a_nodes[10])
    tip = cam.project(tree.points_mm[node] + (5.0, 0.0, 0.0))
    lifted = lift_tip(tip, tree, cam, Reg, previous_node=int(a_nodes[8]))
    assert abs(lifted.node - node) <= 1
    assert np.allclose(lifted.registered_mm, lifted.point_mm + (5.0, 0.0, 0.0), atol=1e-9)


def test_tip_estimate_lies_on_the_viewing_ray_inside_the_lumen(crossing):
    tree, cam, a_nodes, _ = crossing
    node = int(a_nodes[20])
    # A tip 2 mm off the centerline (radius 3 mm), across the viewing direction.
    true_tip = tree.points_mm[node] + np.array([0.0, 0.0, 2.0])
    tip_px = cam.project(true_tip)
    lifted = lift_tip(tip_px, tree, cam, None, previous_node=int(a_nodes[18]))
    assert np.allclose(cam.project(lifted.tip_mm), tip_px, atol=1e-6)
    assert np.linalg.norm(lifted.tip_mm - lifted.point_mm) <= 3.0 + 1e-9
    assert np.linalg.norm(lifted.tip_mm - true_tip) < np.linalg.norm(lifted.point_mm - true_tip)
    # Far outside the lumen in the image, the estimate moves by at most the radius.
    far = lift_tip(tip_px + np.array([0.0, 60.0]), tree, cam, None,
                   previous_node=int(a_nodes[18]), params=LiftingParams(relocate=1e9))
    assert np.linalg.norm(far.tip_mm - far.point_mm) == pytest.approx(3.0)


def test_the_tip_enters_a_child_branch_at_a_junction(crossing):
    tree, cam, _, _ = crossing
    # The wire came up the trunk (node 5); its tip is now 4 mm past the fork at node 10
    # (branch B leaves there along the viewing ray, so it projects onto the fork).
    tip_px = cam.project(tree.points_mm[14])
    lifted = lift_tip(tip_px, tree, cam, None, previous_node=5, max_travel_mm=12.0)
    assert tree.branch_ids[14] != tree.branch_ids[5]
    assert lifted.branch_id == tree.branch_ids[14]
    assert abs(lifted.node - 14) <= 1


def test_reachable_nodes_match_path_lengths(crossing):
    tree = crossing[0]
    start = 30
    got = set(reachable_nodes(tree, start, 25.0).tolist())
    want = {n for n in range(len(tree)) if tree.path_length_mm(tree.path(start, n)) <= 25.0}
    assert got == want


def test_bad_inputs_raise(crossing):
    tree, cam, _, _ = crossing
    with pytest.raises(InputError):
        lift_tip([np.nan, 1.0], tree, cam, None)
    with pytest.raises(InputError):
        lift_tip([1.0, 1.0], tree, cam, None, previous_node=len(tree) + 3)
    with pytest.raises(InputError):
        LiftingParams(tie=-1.0)


def test_a_tip_outside_every_reachable_tube_is_relocated(crossing):
    """A wrong previous node (on A) cannot explain a tip far up B: the lifting starts over as on
    a first frame instead of pinning the estimate to A; with relocation off it stays on A."""
    tree, cam, a_nodes, b_nodes = crossing
    far_b = int(b_nodes[-5])                     # high on B's last leg, far from A
    tip = cam.project(tree.points_mm[far_b])
    prev = int(a_nodes[30])
    pinned = lift_tip(tip, tree, cam, None, previous_node=prev,
                      params=LiftingParams(relocate=1e9))
    assert pinned.branch_id == tree.branch_ids[prev] and not pinned.relocated
    assert pinned.score > 1.0
    lifted = lift_tip(tip, tree, cam, None, previous_node=prev)
    assert lifted.relocated and lifted.branch_id == tree.branch_ids[far_b]
    assert lifted.score < 0 and abs(lifted.node - far_b) <= 2


def test_after_an_advance_the_tip_is_not_lifted_far_behind_the_previous_node():
    """An arch seen end-on: a wide trunk up +z, a short arch segment X towards the source
    (foreshortened), then Y back down, overlapping the trunk in the image. After a push from
    the end of X, a tip on Y's image (1 mm off its centerline) is lifted onto Y; without the
    advance it goes to the trunk behind, which holds it deeper in the image."""
    trunk = _polyline([(0, 0, 0), (0, 0, 60)])
    x = _polyline([(0, 0, 60), (0, 12, 60)])[1:]
    w = _polyline([(0, 0, 60), (15, 0, 60)])[1:]        # a side branch: X is a branch of its own
    y = _polyline([(0, 12, 60), (0, 12, 10)])[1:]
    s = _polyline([(0, 12, 60), (15, 12, 60)])[1:]
    pts = np.vstack([[0.0, 0.0, 0.0], trunk, x, w, y, s])
    n0, nx, nw, ny = 1 + len(trunk), len(x), len(w), len(y)
    top, x_end = n0 - 1, n0 + nx - 1
    par = np.concatenate([[-1], np.arange(n0 - 1), [top], n0 + np.arange(nx - 1),
                          [top], n0 + nx + np.arange(nw - 1),
                          [x_end], n0 + nx + nw + np.arange(ny - 1),
                          [x_end], n0 + nx + nw + ny + np.arange(len(s) - 1)])
    radii = np.full(len(pts), 8.0)
    radii[n0 + nx:] = 3.0
    tree = VesselTree.from_arrays(pts, par, radii)
    cam = Camera.from_carm(1100.0, 800.0, 0.4, 512, 0.0, 0.0, isocenter_mm=(0.0, 0.0, 40.0))
    prev = x_end - 2                                   # (0, 10, 60)
    y_nodes = np.arange(n0 + nx + nw, n0 + nx + nw + ny)
    tip = cam.project(np.array([[1.0, 12.0, 50.0]]))[0]
    kw = dict(previous_node=prev, max_travel_mm=25.0)
    held = lift_tip(tip, tree, cam, None, **kw)
    pushed = lift_tip(tip, tree, cam, None, advancing=True, **kw)
    assert held.branch_id == tree.branch_ids[10]               # the trunk, 20 mm behind
    assert pushed.node in set(y_nodes.tolist())
    assert np.linalg.norm(pushed.point_mm - (0.0, 12.0, 50.0)) < 1.5


def test_along_ambiguity_is_radius_times_tan_inclination(phantom):
    from vp3d.lifting import along_ambiguity_mm

    camera = phantom.camera(phantom.task(1).view)
    point = np.zeros(3)
    ray = point - camera.source_mm
    ray /= np.linalg.norm(ray)
    across = np.cross(ray, [1.0, 0.0, 0.0])
    across /= np.linalg.norm(across)
    assert along_ambiguity_mm(camera, point, across, 3.0) == pytest.approx(0.0, abs=1e-9)
    assert along_ambiguity_mm(camera, point, across + ray, 3.0) == pytest.approx(3.0)
    assert along_ambiguity_mm(camera, point, -ray, 3.0) == np.inf


def test_pilot_claims_arrival_only_where_the_task_view_shows_it(phantom):
    # Of the five task views only LAO 60 foreshortens the vessel at the target (the right
    # subclavian runs nearly along the ray: ~10 mm of ambiguity in a 4.6 mm vessel).
    from vp3d.cli.registry import pilot_strategy
    from vp3d.interfaces import Frame
    from vp3d.methods import Briefing
    from vp3d.pilot import Pilot

    visible = {}
    for number in range(1, 6):
        task = phantom.task(number)
        camera = phantom.camera(task.view)
        pilot = Pilot(pilot_strategy("vp3d"), seed=0, segmenter=object())
        pilot.reset(Briefing(tree=phantom.tree, camera=camera,
                             target_mm=phantom.target_mm(task.target), target_name=task.target,
                             r_th_mm=5.0, max_loops=10))
        frame = Frame(image=np.zeros((512, 512), np.float32), camera=camera, t_s=0.0)
        visible[number] = pilot._reach_visible(frame)
    assert visible == {1: True, 2: True, 3: False, 4: True, 5: True}


def test_the_tip_estimate_lies_on_the_ray_when_the_ct_is_not_the_world(crossing):
    """A C-arm calibration registers the CT into its world (``ct_to_world``): the estimate
    moves onto the viewing ray in the CT frame all the same."""
    import dataclasses

    from vp3d.geometry import se3

    tree, cam0, a_nodes, _ = crossing
    ct_to_world = se3.from_rt(se3.exp(np.array([0.0, 0.0, 0.0, 0.05, -0.1, 0.08]))[:3, :3],
                              np.array([6.0, -4.0, 9.0]))
    cam = dataclasses.replace(cam0, ct_to_world=ct_to_world)
    node = int(a_nodes[20])
    true_tip = tree.points_mm[node] + np.array([0.0, 0.0, 2.0])
    tip_px = cam.project(true_tip)
    lifted = lift_tip(tip_px, tree, cam, None, previous_node=int(a_nodes[18]))
    assert lifted.node in set(a_nodes.tolist())
    assert np.allclose(cam.project(lifted.tip_mm), tip_px, atol=1e-6)
    assert np.linalg.norm(lifted.tip_mm - lifted.point_mm) <= 3.0 + 1e-9

"""The Bayes filter over the tree: motion model, appearance, and the overlap it resolves."""

import numpy as np
import pytest

from vp3d.errors import InputError
from vp3d.geometry import Camera
from vp3d.lifting import _from_root_mm, lift_tip
from vp3d.ostium import entry_stretch
from vp3d.tip_filter import FilterParams, TipFilter
from vp3d.tree import VesselTree


def _line(a, b, spacing=1.0):
    a, b = np.asarray(a, float), np.asarray(b, float)
    n = int(np.ceil(np.linalg.norm(b - a) / spacing))
    return np.array([a + (b - a) * k / n for k in range(1, n + 1)])


@pytest.fixture(scope="module")
def end_on():
    """A trunk up to a fork at (0, 0, 50): branch A goes on up in the image plane (wide),
    branch B runs along the viewing direction (y), so in the AP view all of B projects
    onto the fork's pixel, inside A's first millimetres."""
    trunk = np.array([[0.0, 0.0, z] for z in range(0, 51)])
    a = _line((0, 0, 50), (0, 0, 100))
    b = _line((0, 0, 50), (0, 40, 50))
    pts = np.concatenate([trunk, a, b])
    par = np.concatenate([[-1], np.arange(50), [50], 51 + np.arange(len(a) - 1),
                          [50], 51 + len(a) + np.arange(len(b) - 1)])
    radii = np.concatenate([np.full(51, 5.0), np.full(len(a), 5.0), np.full(len(b), 2.0)])
    tree = VesselTree.from_arrays(pts, par, radii)
    cam = Camera.from_carm(1100.0, 800.0, 0.4, 512, 0.0, 0.0, isocenter_mm=(0.0, 0.0, 50.0))
    return tree, cam, np.arange(51, 51 + len(a)), np.arange(51 + len(a), len(pts))


def test_transition_rows_are_distributions_and_move_with_the_command(end_on):
    tree, _, a_nodes, b_nodes = end_on
    f = TipFilter(tree)
    depth = _from_root_mm(tree)
    start = np.zeros(len(tree))
    start[30] = 1.0                                          # on the trunk, 20 mm below the fork
    for c in (10.0, -10.0, 0.0):
        T = f.transition(c)
        assert np.allclose(np.asarray(T.sum(axis=1)).ravel(), 1.0)
        moved = float((start @ T) @ depth - depth[30])
        assert moved == pytest.approx(f.params.gain * c, abs=1.5)
        spread = np.random.default_rng(0).random(len(tree)) ** 8
        assert np.allclose(f.predict(spread, c), spread @ T)


def test_retraction_retraces_and_advance_does_not_go_far_back(end_on):
    tree, _, a_nodes, b_nodes = end_on
    f = TipFilter(tree)
    in_b = np.zeros(len(tree))
    in_b[b_nodes[5]] = 1.0                                   # 6 mm into B
    back = in_b @ f.transition(-10.0)
    assert back[a_nodes[f.params.retract_slack_mm.__ceil__() + 1:]].sum() == 0.0
    in_a = np.zeros(len(tree))
    in_a[a_nodes[20]] = 1.0                                  # 21 mm up A
    ahead = in_a @ f.transition(10.0)
    depth = _from_root_mm(tree)
    assert depth[ahead > 0].min() >= depth[a_nodes[20]] - f.params.back_slack_mm - 1e-9


def _oblique():
    """A trunk of radius 8 up z to a fork at (0, 0, 50), going on up (A); a side branch B of
    radius 2 leaving at 15 degrees in the image plane: its centerline runs inside A's lumen
    for its first ~23 mm (deeper there than in its own tube) before it leaves A's wall."""
    trunk = np.array([[0.0, 0.0, z] for z in range(0, 51)])
    a = _line((0, 0, 50), (0, 0, 120))
    s = np.arange(1.0, 71.0)
    b = np.stack([s * np.sin(np.radians(15)), 0 * s, 50 + s * np.cos(np.radians(15))], 1)
    pts = np.concatenate([trunk, a, b])
    par = np.concatenate([[-1], np.arange(50), [50], 51 + np.arange(len(a) - 1),
                          [50], 51 + len(a) + np.arange(len(b) - 1)])
    radii = np.concatenate([np.full(51 + len(a), 8.0), np.full(len(b), 2.0)])
    return VesselTree.from_arrays(pts, par, radii), np.arange(51 + len(a), len(pts)), s


def test_the_entry_stretch_spreads_a_push_into_a_side_branch_over_its_stretch():
    """Pushed 10 mm from the fork, a wire that takes B has travelled 10 mm, of which anywhere
    between none and all went across B's entry stretch inside A's lumen: without the stretch
    model the belief in B is centred 10 mm along B's centerline, with it between 10 mm and
    10 mm past the stretch; B keeps about the same share of the belief as without."""
    tree, b_nodes, s = _oblique()
    stretch_mm = float(s[entry_stretch(tree, 0.7)[b_nodes]].max())
    start = np.zeros(len(tree))
    start[50] = 1.0
    share, mean_s = {}, {}
    for ratio in (0.0, 0.7):
        moved = start @ TipFilter(tree, FilterParams(entry_ratio=ratio)).transition(10.0)
        in_b = moved[b_nodes]
        share[ratio], mean_s[ratio] = float(in_b.sum()), float(in_b @ s / in_b.sum())
    assert mean_s[0.0] == pytest.approx(10.0, abs=1.0)
    assert 10.0 + 0.25 * stretch_mm < mean_s[0.7] < 10.0 + 0.75 * stretch_mm
    assert 0.7 < share[0.7] / share[0.0] < 1.4


def test_a_retraction_does_not_enter_a_side_branch_across_its_stretch():
    """The slack tests read centerline length: a pull-back from A, just past the fork, goes no
    farther into B's stretch than ``retract_slack_mm`` of its centerline, although crossing
    the stretch costs no travel."""
    tree, b_nodes, _ = _oblique()
    f = TipFilter(tree)
    assert entry_stretch(tree, f.params.entry_ratio)[b_nodes[:10]].all()
    in_a = np.zeros(len(tree))
    in_a[55] = 1.0                                           # 5 mm up A past the fork
    back = in_a @ f.transition(-8.0)
    depth = _from_root_mm(tree)
    assert back[b_nodes[int(f.params.retract_slack_mm):]].sum() == 0.0
    assert float(back @ depth) == pytest.approx(depth[55] - 8.0, abs=1.5)


def test_the_branch_of_a_lifted_ostium_node_is_the_lumen_it_lies_in():
    """An estimate on B's first nodes, inside A's lumen, is reported in A's branch (the branch
    the tree names for that point, as it names the true tip's)."""
    tree, b_nodes, _ = _oblique()
    cam = Camera.from_carm(1100.0, 800.0, 0.4, 512, 0.0, 0.0, isocenter_mm=(0.0, 0.0, 60.0))
    f = TipFilter(tree)
    out = f.update(cam.project(tree.points_mm[b_nodes[6]][None])[0], cam, None)
    ostium = tree.lumen_branch_ids[out.node] != tree.branch_ids[out.node]
    assert ostium and out.branch_id == tree.lumen_branch_ids[out.node] \
        != tree.branch_ids[b_nodes[0]]
    deep = f.update(cam.project(tree.points_mm[b_nodes[45]][None])[0], cam, None, 12.0)
    assert deep.node in set(b_nodes.tolist()) and deep.branch_id == tree.branch_ids[b_nodes[0]]


def test_pushing_with_a_still_tip_means_the_end_on_branch(end_on):
    """The wire is pushed 3 x 10 mm while the 2D tip stays on the fork's pixel: only the branch
    seen end-on can hold it (A's nodes that far up project well above it). The frame-by-frame
    lifting stays below B (on the fork or A); the filter, which knows the wire moved, finds B,
    and then comes back along B when the wire is pulled."""
    tree, cam, a_nodes, b_nodes = end_on
    fork_px = cam.project(tree.points_mm[50][None])[0]
    tip = fork_px + np.array([1.0, 0.0])
    f = TipFilter(tree)
    first = f.update(tip + np.array([0.0, 12.0]), cam, None)        # on the trunk, below
    assert tree.branch_ids[first.node] == tree.branch_ids[10]
    lifted = [f.update(tip, cam, None, 10.0) for _ in range(3)]
    assert lifted[-1].branch_id == tree.branch_ids[b_nodes[0]]
    assert lifted[-1].node in set(b_nodes[8:].tolist())
    frame = lift_tip(tip, tree, cam, None, previous_node=int(a_nodes[2]), advancing=True)
    assert frame.branch_id != tree.branch_ids[b_nodes[0]]            # what the filter avoids
    # Pulled back in two loops (one move stays within window_mm): still in B, end-on, after
    # the first; on the trunk below after the second.
    assert f.update(tip, cam, None, -17.5).branch_id == tree.branch_ids[b_nodes[0]]
    back = f.update(tip + np.array([0.0, 12.0]), cam, None, -17.5)
    assert tree.branch_ids[back.node] == tree.branch_ids[10]


def test_a_tip_where_the_belief_did_not_expect_it_is_relocated(end_on):
    tree, cam, a_nodes, _ = end_on
    f = TipFilter(tree)
    trunk_px = cam.project(tree.points_mm[20][None])[0]
    f.update(trunk_px, cam, None)
    far = cam.project(tree.points_mm[a_nodes[45]][None])[0]          # 55 mm away along the tree
    out = f.update(far, cam, None, 0.0)
    assert out.relocated and abs(int(out.node) - int(a_nodes[45])) <= 2
    assert np.isclose(f.belief.sum(), 1.0)


def test_along_the_vessel_the_image_wins_over_the_motion_model(end_on):
    """A push of 10 mm that moved the tip only 3 mm (caught on the wall): the estimate is where
    the tip projects, not where the command would have taken it, though the tube covers both."""
    tree, cam, a_nodes, _ = end_on
    f = TipFilter(tree)
    f.update(cam.project(tree.points_mm[a_nodes[10]][None])[0], cam, None)
    out = f.update(cam.project(tree.points_mm[a_nodes[13]][None])[0], cam, None, 10.0)
    assert abs(int(out.node) - int(a_nodes[13])) <= 1
    assert np.linalg.norm(out.tip_mm - tree.points_mm[a_nodes[13]]) < 1.5


def _inclined(theta_deg: float):
    """One straight vessel (radius 4 mm, 1 mm nodes) through the isocenter, inclined
    ``theta_deg`` out of the AP view's image plane (toward the source along y), and its
    axis, and the unit vector across it that projects onto the projected axis."""
    t = np.radians(theta_deg)
    axis = np.array([0.0, np.sin(t), np.cos(t)])
    pts = np.array([(s - 40.0) * axis for s in range(81)])
    tree = VesselTree.from_arrays(pts, np.arange(-1, 80), np.full(81, 4.0))
    cam = Camera.from_carm(1100.0, 800.0, 0.4, 512, 0.0, 0.0, isocenter_mm=(0.0, 0.0, 0.0))
    return tree, cam, axis, np.array([0.0, -np.cos(t), np.sin(t)])


def test_along_a_foreshortened_vessel_the_lumen_is_uniform():
    """Seen 70 degrees out of the image plane, a tip anywhere on the lumen's cross-section
    projects up to r_px * sin(70) along the projected axis: every node whose cross-section
    covers the tip fits it fully, and the fit falls off only beyond."""
    tree, cam, axis, across = _inclined(70.0)
    f = TipFilter(tree)
    tip = cam.project((tree.points_mm[40] + 3.0 * across)[None])[0]
    fit, r_px = f.tube_fit(tip, cam, None)
    reach = np.flatnonzero(fit > 0.999)
    assert 40 in set(reach.tolist()) and len(reach) >= 5
    assert fit[[0, 80]].max() < 0.01


def test_a_wire_on_the_wall_of_a_foreshortened_vessel_is_tracked_by_the_commands():
    """A wire pushed 2 mm a frame along a vessel seen 70 degrees out of the image plane, held
    3 mm off the centerline on the wall whose offset projects along the vessel (in every frame:
    the same offset, not fresh evidence). The reported node follows the pushes, within 2 mm
    of the true depth, and is the node of largest belief."""
    tree, cam, axis, across = _inclined(70.0)
    f = TipFilter(tree)
    for k in range(15):
        s = 20 + 2 * k
        tip = cam.project((tree.points_mm[s] + 3.0 * across)[None])[0]
        out = f.update(tip, cam, None, 0.0 if k == 0 else 2.0)
        assert out.node == int(np.argmax(f.belief))
        if k >= 3:
            assert abs(int(out.node) - s) <= 2, (k, out.node, s)


def test_the_filter_is_deterministic_and_rejects_bad_input(end_on):
    tree, cam, _, _ = end_on
    px = cam.project(tree.points_mm[[20, 30, 40]])
    runs = []
    for _ in range(2):
        f = TipFilter(tree)
        runs.append([f.update(p, cam, None, 8.0).node for p in px])
        assert len(f.belief) == len(tree)
    assert runs[0] == runs[1]
    with pytest.raises(InputError, match="tip_px"):
        f.update([np.nan, 1.0], cam, None)
    with pytest.raises(InputError, match="translate_mm"):
        f.update(px[0], cam, None, float("inf"))
    with pytest.raises(InputError, match="sigma_px"):
        FilterParams(sigma_px=0.0)
    with pytest.raises(InputError, match="relocate"):
        FilterParams(relocate=1.0)
    with pytest.raises(InputError, match="entry_ratio"):
        FilterParams(entry_ratio=-0.5)


def test_an_overlap_held_for_many_frames_does_not_pull_the_belief_into_a_far_vessel():
    """Wide vessel A and, 30 mm nearer the source and some 200 mm away along the tree, narrow
    vessel C whose projection runs down A's. A tip held inside both projected tubes explains C
    a little better every frame (its tube is narrower), but the belief on A explains it too:
    nothing says the tip jumped, so the estimate stays on A however long the overlap lasts."""
    trunk = np.array([[0.0, 0.0, z] for z in range(0, 51)])
    a = _line((0, 0, 50), (0, 0, 100))
    c = np.concatenate([_line((0, 0, 10), (40, 30, 10)), _line((40, 30, 10), (40, 30, 60)),
                        _line((40, 30, 60), (0, 30, 60)), _line((0, 30, 60), (0, 30, 100))])
    pts = np.concatenate([trunk, a, c])
    par = np.concatenate([[-1], np.arange(50), [50], 51 + np.arange(len(a) - 1),
                          [10], 51 + len(a) + np.arange(len(c) - 1)])
    radii = np.concatenate([np.full(51 + len(a), 5.0), np.full(len(c), 1.5)])
    tree = VesselTree.from_arrays(pts, par, radii)
    cam = Camera.from_carm(1100.0, 800.0, 0.4, 512, 0.0, 0.0, isocenter_mm=(0.0, 0.0, 50.0))
    a_branch = tree.branch_ids[51 + 20]
    f = TipFilter(tree)
    f.update(cam.project(pts[30][None])[0], cam, None)                 # on the trunk
    for z in (40, 50, 60, 70):                                          # pushed up into A
        out = f.update(cam.project(np.array([[0.0, 0.0, z]]))[0], cam, None, 10.0)
    assert out.branch_id == a_branch
    held = cam.project(np.array([[0.0, 0.0, 70.0]]))[0]
    fit, r_px = f.tube_fit(held, cam, None)
    c_nodes = np.arange(51 + len(a), len(pts))
    assert fit[c_nodes].max() > 0.9 and r_px[c_nodes].min() < r_px[51 + 20] / 3   # C holds it
    for k in range(40):
        out = f.update(held, cam, None, (2.0, -2.0)[k % 2])
        assert out.branch_id == a_branch and not out.relocated

"""The default five-task phantom and the procedural variants."""

import numpy as np
import pytest

from vp3d.phantoms import (
    AnatomyParams,
    false_intersections,
    generate_phantom,
    random_params,
)
from vp3d.phantoms.anatomy import RADIUS_RANGES_MM, build_anatomy, clearance_violations

ROUTE_NEAR_MM = 15.0


def test_five_tasks_of_distinct_targets_and_views(phantom):
    assert sorted(phantom.tasks) == [1, 2, 3, 4, 5]
    assert len({t.target for t in phantom.tasks.values()}) == 5
    assert len({t.view for t in phantom.tasks.values()}) == 5


@pytest.mark.parametrize("number", [1, 2, 3, 4, 5])
def test_every_task_route_exists_from_the_entry(phantom, number):
    tree = phantom.tree
    task = phantom.tasks[number]
    route = phantom.route(task.target)
    assert route[0] == tree.root
    target = phantom.targets[task.target]
    assert np.linalg.norm(tree.points_mm[route[-1]] - target) < 1e-9
    # consecutive nodes are parent and child: the route is a real path through the tree
    pairs = zip(route[:-1].tolist(), route[1:].tolist())
    assert all(tree.parents[b] == a or tree.parents[a] == b for a, b in pairs)
    # and it passes at least one bifurcation where the wire has to choose
    assert np.isin(route, tree.bifurcations).any()


@pytest.mark.parametrize("number", [1, 2, 3, 4, 5])
def test_every_task_view_has_a_false_intersection_near_the_route(phantom, number):
    tree = phantom.tree
    task = phantom.tasks[number]
    cam = phantom.camera(task.view)
    route = phantom.route(task.target)
    near = np.flatnonzero(tree.on_path(tree.points_mm, route, ROUTE_NEAR_MM))
    found = false_intersections(tree, cam, nodes=near)
    assert found, f"task {number}: no false intersection in view {task.view}"
    for fi in found:
        # overlapping in the image, apart in 3D by more than the sum of the radii
        d3 = np.linalg.norm(tree.points_mm[fi.a] - tree.points_mm[fi.b])
        assert d3 > tree.radii_mm[fi.a] + tree.radii_mm[fi.b]
        uv = cam.project(tree.points_mm[[fi.a, fi.b]])
        ends = [fi.a, fi.b]
        r_px = tree.radii_mm[ends] * cam.K[0, 0] / cam.depth_mm(tree.points_mm[ends])
        assert np.linalg.norm(uv[0] - uv[1]) < r_px.sum()


@pytest.mark.parametrize("number", [1, 2, 3, 4, 5])
def test_task_view_shows_the_end_of_the_route(phantom, number):
    task = phantom.tasks[number]
    cam = phantom.camera(task.view)
    route = phantom.route(task.target)
    assert cam.in_image(cam.project(phantom.tree.points_mm[route[-60:]])).all()


def test_radii_in_reference_ranges(phantom):
    anatomy = build_anatomy(AnatomyParams(), seed=0)
    assert np.array_equal(anatomy.tree.points_mm, phantom.tree.points_mm)
    for vessel, (lo, hi) in RADIUS_RANGES_MM.items():
        nodes = anatomy.vessel_nodes[vessel][1:]  # [0] is the parent's node
        r = anatomy.tree.radii_mm[nodes]
        assert lo <= r.min() and r.max() <= hi, vessel
    ascending = anatomy.tree.radii_mm[anatomy.vessel_nodes["aorta"][-40:]]
    assert 15.0 <= ascending.mean() <= 19.0  # 34 +- 4 mm diameter


def test_default_is_smooth(phantom):
    """No kinks: the direction changes by less than 12 degrees per 1 mm step along vessels."""
    tree = phantom.tree
    child = np.flatnonzero(tree.parents >= 0)
    grand = child[tree.parents[tree.parents[child]] >= 0]
    single = tree.n_children[tree.parents[grand]] == 1
    g = grand[single]
    p = tree.parents[g]
    d1 = tree.points_mm[g] - tree.points_mm[p]
    d0 = tree.points_mm[p] - tree.points_mm[tree.parents[p]]
    cos = (d1 * d0).sum(1) / np.linalg.norm(d1, axis=1) / np.linalg.norm(d0, axis=1)
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))).max() < 12.0


def test_default_is_deterministic():
    a = build_anatomy(AnatomyParams(), seed=0).tree
    b = build_anatomy(AnatomyParams(), seed=0).tree
    assert np.array_equal(a.points_mm, b.points_mm) and np.array_equal(a.parents, b.parents)


@pytest.mark.parametrize("arch", ["I", "II", "III", "bovine"])
def test_arch_types_are_valid_and_differ(arch):
    anatomy = build_anatomy(AnatomyParams(arch_type=arch, tortuosity=0.5), seed=3)
    assert clearance_violations(anatomy) == []
    tree = anatomy.tree
    lcca_origin = anatomy.vessel_nodes["left_common_carotid"][0]
    parent_vessel = anatomy.vessel_of_node[lcca_origin]
    assert parent_vessel == ("brachiocephalic" if arch == "bovine" else "aorta")
    # arch elongation: the BCT leaves further below the arch top for II and III
    aorta = anatomy.vessel_nodes["aorta"]
    top = tree.points_mm[aorta, 2].max()
    drop = top - tree.points_mm[anatomy.vessel_nodes["brachiocephalic"][0], 2]
    expected = {"I": (0, 12), "II": (12, 25), "III": (25, 60), "bovine": (0, 12)}[arch]
    assert expected[0] <= drop < expected[1], drop


def test_random_variants_are_valid_and_distinct():
    trees = []
    for seed in range(20):
        params = random_params(np.random.default_rng(seed))
        phantom = generate_phantom(params, seed=seed)
        assert sorted(phantom.tasks) == [1, 2, 3, 4, 5]
        assert clearance_violations(build_anatomy(params, seed=seed)) == []
        trees.append(phantom.tree.points_mm)
    assert all(not np.array_equal(trees[0], t) for t in trees[1:] if t.shape == trees[0].shape)


def test_radius_scale_scales_radii():
    small = build_anatomy(AnatomyParams(radius_scale=0.8, tortuosity=0.0), seed=0).tree
    big = build_anatomy(AnatomyParams(radius_scale=1.2, tortuosity=0.0), seed=0).tree
    assert np.allclose(big.radii_mm / small.radii_mm, 1.5)


def test_bad_params_raise_clear_errors():
    from vp3d.errors import InputError

    with pytest.raises(InputError, match="arch_type"):
        AnatomyParams(arch_type="IV")
    with pytest.raises(InputError, match="radius_scale"):
        AnatomyParams(radius_scale=2.0)

"""Importing a lumen mesh alone: voxelize -> CTA mapping's centerline extraction -> phantom."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from vp3d.errors import InputError
from vp3d.perception.mapping_bench import mapping_accuracy
from vp3d.phantoms import load_phantom, save_phantom
from vp3d.phantoms.importer import import_phantom, voxelize_mesh
from vp3d.phantoms.lumen import lumen_mesh

PESCIO = Path("/work/shared/data/pescio-aorta")
VOXEL_MM = 0.6


@pytest.fixture(scope="module")
def y_mesh(tmp_path_factory, y_tree):
    """The Y tree's lumen surface, written in metres (as many STL exports are)."""
    tree = y_tree
    mesh = lumen_mesh(tree, spacing_mm=0.8)
    mesh.apply_scale(0.001)
    path = tmp_path_factory.mktemp("y") / "y.stl"
    mesh.export(path)
    return tree, path


def test_lumen_mesh_alone_recovers_the_tree(y_mesh):
    truth, path = y_mesh
    report = import_phantom(path, [], voxel_mm=VOXEL_MM)
    tree = report.phantom.tree
    acc = mapping_accuracy(tree, truth, truth.points_mm[truth.root])
    assert acc.mean_extracted_to_true_mm <= VOXEL_MM and acc.mean_true_to_extracted_mm <= VOXEL_MM
    assert acc.found_branches == acc.true_branches == 3 and acc.spurious_branches == 0
    assert acc.radius_mean_abs_error_mm <= VOXEL_MM
    # by default the root is the lowest-z end: the trunk's inferior end (the skeleton stops
    # short of the rounded cap, within the vessel's radius of the true end)
    gap = np.linalg.norm(tree.points_mm[tree.root] - truth.points_mm[truth.root])
    assert gap <= truth.radii_mm[truth.root]
    assert sorted(report.phantom.targets) == ["end_1", "end_2"]
    notes = " ".join(report.notes)
    assert "metres" in notes and "lumen surface" in notes


def test_entry_point_chooses_the_root(y_mesh):
    truth, path = y_mesh
    end = truth.points_mm[truth.leaves[0]]
    tree = import_phantom(path, [], entry=end.tolist(), voxel_mm=VOXEL_MM).phantom.tree
    assert np.linalg.norm(tree.points_mm[tree.root] - end) <= truth.radii_mm[truth.leaves[0]]
    assert len(tree.children(tree.root)) == 1


def test_saved_phantom_loads_back(y_mesh, tmp_path):
    _, path = y_mesh
    phantom = import_phantom(path, [], voxel_mm=VOXEL_MM).phantom
    loaded = load_phantom(save_phantom(phantom, tmp_path / "p"))
    assert np.allclose(loaded.tree.points_mm, phantom.tree.points_mm, atol=1e-6)
    assert np.array_equal(loaded.tree.parents, phantom.tree.parents)


@pytest.fixture(scope="module")
def pescio_aorta():
    return import_phantom(PESCIO / "AbdominalAorta.stl", [])


def test_pescio_aorta_imports_as_a_tree(pescio_aorta):
    phantom, notes = pescio_aorta.phantom, " ".join(pescio_aorta.notes)
    tree = phantom.tree
    assert "metres" in notes and "dropped 9 small" in notes and "vessel wall" in notes
    assert len(tree.bifurcations) >= 1 and len(tree.leaves) >= 3
    assert not tree.has_loops
    # lumen radii of an abdominal aorta and its branches (not the 1-2 mm of the wall)
    assert 8.0 <= tree.radii_mm.max() <= 20.0
    assert np.median(tree.radii_mm) >= 1.5
    # the root is the lowest-z end
    ends = np.concatenate([[tree.root], tree.leaves])
    assert tree.points_mm[tree.root, 2] == tree.points_mm[ends, 2].min()
    # the centerline runs inside the mesh's bounding box and every node is on the tree
    lo, hi = phantom.lumen.bounds
    assert (tree.points_mm >= lo).all() and (tree.points_mm <= hi).all()
    assert set(phantom.targets) == {f"end_{k + 1}" for k in range(len(tree.leaves))}


def test_pescio_aorta_iliac_entry(pescio_aorta):
    # the aorta's two longest end branches are the iliacs (at the mesh's +y end); enter one
    tree = pescio_aorta.phantom.tree
    iliac_end = tree.points_mm[tree.leaves[np.argmax(tree.points_mm[tree.leaves, 1])]]
    entered = import_phantom(PESCIO / "AbdominalAorta.stl", [], entry=iliac_end.tolist(),
                             voxel_mm=1.0).phantom.tree
    # at a coarser pitch the skeleton stops at another place in the iliac's open end
    assert np.linalg.norm(entered.points_mm[entered.root] - iliac_end) < 12.0
    assert len(entered.children(entered.root)) == 1
    # from the iliac, the way to the lowest end crosses a bifurcation
    low = int(entered.leaves[np.argmin(entered.points_mm[entered.leaves, 2])])
    path = entered.path(entered.root, low)
    assert np.isin(path, entered.bifurcations).any()


@pytest.mark.slow
def test_pescio_aneurysm_imports():
    report = import_phantom(PESCIO / "AbdominalAorticAneurysm.stl", [])
    tree = report.phantom.tree
    assert len(tree.bifurcations) >= 1 and len(tree.leaves) >= 2
    # the sac is the widest part of the lumen
    assert tree.radii_mm.max() >= 2 * np.median(tree.radii_mm)


def test_wall_mesh_reads_as_the_enclosed_lumen():
    # a tube wall (outer r 6, inner r 4, open ends): the lumen is the space inside
    # (two closed sheets; the inner one is longer, so the lumen runs out past the wall's ends)
    outer = trimesh.creation.cylinder(radius=6.0, height=40.0, sections=48)
    inner = trimesh.creation.cylinder(radius=4.0, height=44.0, sections=48)
    wall = trimesh.util.concatenate([outer, inner])
    grid = voxelize_mesh(wall, 0.5)
    assert grid.is_wall
    centre = np.linalg.solve(grid.voxel_to_mm, [0.0, 0.0, 0.0, 1.0])[:3].round().astype(int)
    assert grid.lumen[tuple(centre)]


@pytest.mark.parametrize("kind", ["sphere", "sheet"])
def test_meshes_without_a_usable_tree_are_input_errors(kind, tmp_path):
    if kind == "sphere":  # a blob: its skeleton is a point
        mesh = trimesh.creation.icosphere(subdivisions=3, radius=10.0)
    else:  # an open flat sheet: no volume to voxelize
        mesh = trimesh.Trimesh([[0, 0, 0], [30, 0, 0], [0, 30, 0], [30, 30, 0]],
                               [[0, 1, 2], [1, 3, 2]])
    path = tmp_path / f"{kind}.stl"
    mesh.export(path)
    with pytest.raises(InputError) as info:
        import_phantom(path, [], voxel_mm=1.0)
    assert str(path) in str(info.value) and "tree" in str(info.value)


def test_named_entry_needs_centerlines(y_mesh):
    with pytest.raises(InputError, match="x,y,z"):
        import_phantom(y_mesh[1], [], entry="Centerline:start")

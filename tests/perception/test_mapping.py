"""CTA mapping: synthetic CTA -> centerline tree, scored against the true tree."""

from __future__ import annotations

import gzip

import nibabel as nib
import numpy as np
import pytest

from vp3d.errors import InputError
from vp3d.perception.mapping import MappingParams, map_cta, map_cta_file, map_mask
from vp3d.perception.mapping_bench import bench_mapping, mapping_accuracy
from vp3d.perception.skeleton3d import SkeletonParams
from vp3d.phantoms.cta import CtaParams, synthetic_cta, write_cta

COARSE_MM = 1.6  # the default phantom at 2x the default spacing keeps this file fast


@pytest.fixture(scope="module")
def coarse(phantom):
    volume, affine = synthetic_cta(phantom.tree, CtaParams(spacing_mm=COARSE_MM))
    tree = map_cta(volume, affine, phantom.entry.point_mm)
    return volume, affine, tree, mapping_accuracy(tree, phantom.tree, phantom.entry.point_mm)


@pytest.fixture(scope="module")
def y_cta(y_tree):
    tree = y_tree
    volume, affine = synthetic_cta(tree, CtaParams(spacing_mm=1.0, margin_mm=10.0))
    return tree, volume, affine


def test_default_phantom_centerline_within_a_voxel(coarse):
    acc = coarse[3]
    assert acc.mean_extracted_to_true_mm <= COARSE_MM
    assert acc.mean_true_to_extracted_mm <= COARSE_MM


def test_every_true_branch_found_and_none_spurious(coarse, phantom):
    acc = coarse[3]
    assert acc.true_branches >= 20
    assert acc.found_branches == acc.true_branches, acc.missed_branches
    assert acc.spurious_branches == 0
    assert acc.extracted_bifurcations == len(phantom.tree.bifurcations)


def test_root_is_at_the_entry(coarse, phantom):
    tree = coarse[2]
    entry = phantom.entry.point_mm
    assert tree.parents[tree.root] == -1
    assert np.linalg.norm(tree.points_mm[tree.root] - entry) <= 2 * COARSE_MM
    assert tree.nearest_node(entry) == tree.root
    # the tree hangs from the entry: a target's route starts there and ends near the target
    target = phantom.targets[phantom.tasks[5].target]
    route = tree.path(tree.root, tree.nearest_node(target))
    assert route[0] == tree.root
    assert np.linalg.norm(tree.points_mm[route[-1]] - target) < 2.0


def test_radii_plausible(coarse):
    acc = coarse[3]
    assert acc.radius_mean_abs_error_mm <= COARSE_MM
    assert abs(acc.radius_bias_mm) <= COARSE_MM / 2


def test_tree_is_resampled_and_in_lps(coarse, phantom):
    tree = coarse[2]
    e = tree.edges
    step = np.linalg.norm(tree.points_mm[e[:, 0]] - tree.points_mm[e[:, 1]], axis=1)
    assert step.max() <= SkeletonParams().step_mm + 1e-9
    assert not tree.has_loops
    # LPS, not RAS: the extracted tree overlaps the true one, its mirror in x and y does not
    mirrored = tree.points_mm * [-1, -1, 1]
    assert np.median(phantom.tree.lumen_clearance_mm(tree.points_mm[::20])) < 0
    assert np.median(phantom.tree.lumen_clearance_mm(mirrored[::20])) > 0


def test_voxel_order_and_axis_flips_follow_the_affine(y_cta):
    truth, volume, affine = y_cta
    base = map_cta(volume, affine, truth.points_mm[truth.root])
    # the same image stored (k, j, i) with the first stored axis reversed
    flipped = np.ascontiguousarray(volume.transpose(2, 1, 0)[::-1])
    perm = affine[:, [2, 1, 0, 3]].copy()
    n = volume.shape[2]
    perm[:, 3] = perm[:, 3] + perm[:, 0] * (n - 1)
    perm[:, 0] = -perm[:, 0]
    other = map_cta(flipped, perm, truth.points_mm[truth.root])
    for tree in (base, other):
        acc = mapping_accuracy(tree, truth, truth.points_mm[truth.root])
        assert acc.mean_extracted_to_true_mm < 1.0 and acc.found_branches == 3
    assert abs(len(base) - len(other)) <= 3


def test_deterministic(y_cta):
    truth, volume, affine = y_cta
    a = map_cta(volume, affine, truth.points_mm[truth.root])
    b = map_cta(volume, affine, truth.points_mm[truth.root])
    assert np.array_equal(a.points_mm, b.points_mm) and np.array_equal(a.parents, b.parents)


def test_otsu_threshold(y_cta):
    truth, volume, affine = y_cta
    tree = map_cta(volume, affine, truth.points_mm[truth.root], MappingParams(threshold_hu=None))
    acc = mapping_accuracy(tree, truth, truth.points_mm[truth.root])
    assert acc.found_branches == acc.true_branches == 3
    assert acc.mean_extracted_to_true_mm < 1.0


def test_bone_and_other_components_are_not_mapped(y_cta):
    truth, volume, affine = y_cta
    volume = volume.copy()
    volume[:3] = 900  # a bright slab (bone, a table) that does not touch the lumen
    tree = map_cta(volume, affine, truth.points_mm[truth.root])
    assert len(tree.leaves) == 2 and np.median(truth.lumen_clearance_mm(tree.points_mm)) < 0


def test_a_loop_in_the_lumen_is_cut_into_a_tree():
    # two parallel tubes joined at both ends: a ring the skeleton follows all the way round
    shape = (60, 30, 90)
    i, j, k = np.meshgrid(*map(np.arange, shape), indexing="ij")
    mask = np.zeros(shape, bool)
    for x in (15, 45):
        mask |= ((i - x) ** 2 + (j - 15) ** 2 <= 16) & (k >= 15) & (k <= 75)
    for z in (15, 75):
        mask |= ((k - z) ** 2 + (j - 15) ** 2 <= 16) & (i >= 15) & (i <= 45)
    mask |= ((i - 15) ** 2 + (j - 15) ** 2 <= 16) & (k < 15) & (k >= 2)  # the access tube
    tree = map_mask(mask, np.eye(4), entry_mm=[15, 15, 2])
    assert not tree.has_loops
    assert np.linalg.norm(tree.points_mm[tree.root] - [15, 15, 2]) < 3
    # every part of the ring is still on the tree
    for point in ([15, 15, 45], [45, 15, 45], [30, 15, 15], [30, 15, 75]):
        assert np.linalg.norm(tree.points_mm - point, axis=1).min() < 1.5


def test_even_thickness_column_keeps_its_centerline():
    # scikit-image#3757: Lee's thinning erases a straight 4 x 4 column; the retry must not
    mask = np.zeros((12, 12, 70), bool)
    mask[4:8, 4:8, 5:65] = True
    tree = map_mask(mask, np.diag([0.5, 0.5, 0.5, 1.0]), entry_mm=[3.0, 3.0, 2.5])
    length = tree.path_length_mm(tree.path(tree.root, int(tree.leaves[0])))
    assert length > 25.0  # the column is 30 mm long
    assert np.allclose(tree.points_mm[:, :2], 2.75, atol=0.3)  # on the column's axis


def test_file_round_trip(y_cta, tmp_path):
    truth, volume, affine = y_cta
    path = tmp_path / "y.nii.gz"
    write_cta(path, volume, affine)
    from_file = map_cta_file(path, truth.points_mm[truth.root])
    direct = map_cta(volume, affine, truth.points_mm[truth.root])
    assert np.allclose(from_file.points_mm, direct.points_mm, atol=1e-4)


@pytest.mark.parametrize("kind", ["missing", "garbage", "2d", "4d"])
def test_bad_files_are_input_errors_naming_the_file(kind, tmp_path):
    path = tmp_path / f"{kind}.nii.gz"
    if kind == "garbage":
        path.write_bytes(gzip.compress(b"not a nifti file at all" * 20))
    elif kind == "2d":
        nib.save(nib.Nifti1Image(np.zeros((8, 8), np.int16), np.eye(4)), path)
    elif kind == "4d":
        nib.save(nib.Nifti1Image(np.zeros((8, 8, 8, 2), np.int16), np.eye(4)), path)
    with pytest.raises(InputError) as info:
        map_cta_file(path, [0.0, 0.0, 0.0])
    assert str(path) in str(info.value)


def test_entry_away_from_every_vessel_is_an_input_error(y_cta, tmp_path):
    truth, volume, affine = y_cta
    with pytest.raises(InputError, match="entry_mm"):
        map_cta(volume, affine, [200.0, 200.0, 200.0])
    path = tmp_path / "y.nii"
    write_cta(path, volume, affine)
    with pytest.raises(InputError, match="no lumen voxel") as info:
        map_cta_file(path, [200.0, 200.0, 200.0])
    assert str(path) in str(info.value)


def test_bad_arguments_are_input_errors(y_cta):
    truth, volume, affine = y_cta
    with pytest.raises(InputError, match="threshold_hu"):
        MappingParams(threshold_hu=float("nan"))
    with pytest.raises(InputError, match="prune_radii"):
        SkeletonParams(prune_radii=-1.0)
    with pytest.raises(InputError, match="affine"):
        map_cta(volume, np.zeros((4, 4)), truth.points_mm[0])
    with pytest.raises(InputError, match="volume"):
        map_cta(volume[0], affine, truth.points_mm[0])
    with pytest.raises(InputError, match="lumen"):  # nothing reaches the threshold
        map_cta(np.zeros((20, 20, 20), np.int16), np.eye(4), [5.0, 5.0, 5.0])


@pytest.mark.slow
def test_default_phantom_full_resolution(phantom):
    volume, affine = synthetic_cta(phantom.tree)  # 0.8 mm
    tree = map_cta(volume, affine, phantom.entry.point_mm)
    acc = mapping_accuracy(tree, phantom.tree, phantom.entry.point_mm)
    assert acc.mean_extracted_to_true_mm <= 0.8 and acc.mean_true_to_extracted_mm <= 0.8
    assert acc.found_branches == acc.true_branches and acc.spurious_branches == 0
    assert acc.radius_mean_abs_error_mm <= 0.8
    assert np.linalg.norm(tree.points_mm[tree.root] - phantom.entry.point_mm) <= 1.6


@pytest.mark.slow
def test_bench_mapping_metrics():
    metrics = bench_mapping(n_runs=1)
    assert metrics["mapping_s"]["unit"] == "s" and metrics["mapping_s"]["value"] > 0
    assert metrics["mapping_branches_found"]["value"] == metrics["mapping_branches_true"]["value"]

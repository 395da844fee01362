"""The lumen field and mesh (vp3d.phantoms.lumen) and the synthetic CTA (vp3d.phantoms.cta)."""

from __future__ import annotations

import time
import tracemalloc

import nibabel as nib
import numpy as np
import pytest
from scipy.interpolate import make_interp_spline

from vp3d.errors import InputError
from vp3d.phantoms import cta as cta_module
from vp3d.phantoms.cta import BONE_CLEARANCE_MM, CtaParams, synthetic_cta, write_cta
from vp3d.phantoms.lumen import lumen_mesh, lumen_sdf_mm
from vp3d.tree import VesselTree

SPACING = 0.8
BLEND = 2.0


# ---------------------------------------------------------------- trees
def _chains(chains: list[tuple[int, np.ndarray, np.ndarray]]) -> VesselTree:
    """Chains of (parent node index or -1, points (n, 3), radii (n,)), parents before children."""
    points, radii, parents = [], [], []
    for attach, pts, r in chains:
        first = len(parents)
        parents += [attach] + list(range(first, first + len(pts) - 1))
        points.append(pts)
        radii.append(r)
    return VesselTree.from_arrays(np.concatenate(points), parents, np.concatenate(radii))


def _line(a, b, step: float = 1.0, skip_first: bool = False) -> np.ndarray:
    a, b = np.asarray(a, float), np.asarray(b, float)
    n = max(int(np.ceil(np.linalg.norm(b - a) / step)), 1)
    t = np.arange(1 if skip_first else 0, n + 1) / n
    return a + t[:, None] * (b - a)


def straight_tube(length=40.0, radius=3.0) -> VesselTree:
    pts = _line((5, -7, 0), (5, -7, length))
    return _chains([(-1, pts, np.full(len(pts), radius))])


def y_tree() -> VesselTree:
    trunk = _line((0, 0, -30), (0, 0, 0))
    left = _line((0, 0, 0), (20, 0, 25), skip_first=True)
    right = _line((0, 0, 0), (-20, 0, 25), skip_first=True)
    end = len(trunk) - 1
    return _chains([(-1, trunk, np.full(len(trunk), 4.0)),
                    (end, left, np.full(len(left), 3.0)),
                    (end, right, np.full(len(right), 3.0))])


def t_tree() -> VesselTree:
    main = _line((-30, 0, 0), (30, 0, 0))
    side = _line((0, 0, 0), (0, 25, 0), skip_first=True)
    return _chains([(-1, main, np.full(len(main), 4.0)),
                    (int(np.argmin(np.abs(main[:, 0]))), side, np.full(len(side), 2.5))])


def _vessel(control, step=0.85):
    control = np.asarray(control, float)
    u = np.r_[0, np.cumsum(np.linalg.norm(np.diff(control[:, :3], axis=0), axis=1))]
    spline = make_interp_spline(u, control, k=min(3, len(control) - 1))
    return spline(np.linspace(0, u[-1], int(u[-1] / step) + 1))


def aortic_tree() -> VesselTree:
    """About 3,000 nodes spanning about 250 x 150 x 650 mm, radii 1.5 to 17 mm (LPS)."""
    aorta = [(0, 0, 0, 9), (2, 10, 100, 10), (3, 22, 200, 11), (3, 30, 300, 12),
             (5, 22, 400, 13), (5, 0, 465, 14), (-5, -30, 478, 15), (-15, -50, 450, 16),
             (-20, -55, 400, 17)]
    spec = {  # name: (parent, control points x, y, z, r); a child starts on its parent
        "right_iliac": (None, [(-118, -20, -40, 4.0), (-80, -5, -20, 4.3), (-40, 5, -8, 4.6),
                               (0, 0, 0, 5.0)]),
        "aorta": ("right_iliac", aorta),
        "left_iliac": ("right_iliac", [(0, 0, 0, 5), (40, 5, -8, 4.6), (80, -5, -20, 4.3),
                                       (118, -20, -40, 4.0)]),
        "r_int_iliac": ("right_iliac", [(-40, 5, -8, 2.5), (-45, 40, -30, 2.2), (-35, 62, -50, 2)]),
        "l_int_iliac": ("left_iliac", [(40, 5, -8, 2.5), (45, 40, -30, 2.2), (35, 62, -50, 2)]),
        "r_renal": ("aorta", [(3, 13, 130, 3), (-40, 30, 125, 2.8), (-70, 45, 115, 2.5)]),
        "l_renal": ("aorta", [(3, 13, 135, 3), (40, 30, 130, 2.8), (70, 45, 120, 2.5)]),
        "sma": ("aorta", [(3, 15, 150, 3.5), (3, -20, 145, 3.3), (0, -60, 110, 3),
                          (-5, -70, 60, 2.5)]),
        "celiac": ("aorta", [(3, 18, 172, 3.5), (3, -15, 174, 3.3), (3, -30, 176, 3)]),
        "splenic": ("celiac", [(3, -30, 176, 2.5), (40, -10, 180, 2.3), (80, 20, 185, 2)]),
        "hepatic": ("celiac", [(3, -30, 176, 2.5), (-40, -25, 175, 2.3), (-75, -10, 170, 2)]),
        "l_subclavian": ("aorta", [(5, 0, 465, 5), (30, 5, 500, 4.8), (70, 10, 515, 4.5),
                                   (120, 20, 505, 4)]),
        "l_carotid": ("aorta", [(0, -15, 474, 4.5), (10, -20, 530, 4.3), (25, -25, 610, 4)]),
        "brachiocephalic": ("aorta", [(-5, -30, 478, 6.5), (-20, -35, 510, 6.2)]),
        "r_subclavian": ("brachiocephalic", [(-20, -35, 510, 5), (-60, -25, 525, 4.6),
                                             (-120, -10, 510, 4)]),
        "r_carotid": ("brachiocephalic", [(-20, -35, 510, 4.5), (-30, -35, 610, 4)]),
        "vertebral": ("l_subclavian", [(50, 8, 510, 2), (45, 30, 560, 1.8), (40, 45, 600, 1.5)]),
    }
    for i, z in enumerate(range(220, 420, 40)):  # intercostal arteries, posterior
        side = 1 if i % 2 else -1
        spec[f"intercostal_{i}"] = ("aorta", [(3, 28, z, 1.8), (side * 30, 55, z - 10, 1.6),
                                              (side * 60, 50, z - 25, 1.5)])
    chains, nodes = [], {}
    offset = 0
    for name, (parent, control) in spec.items():
        pts = _vessel(control)
        attach = -1
        if parent is not None:
            pnodes = nodes[parent]
            near = np.argmin(np.linalg.norm(pnodes[1][:, :3] - pts[0, :3], axis=1))
            attach, pts = pnodes[0] + int(near), pts[1:]
        chains.append((attach, pts[:, :3], pts[:, 3]))
        nodes[name] = (offset, pts)
        offset += len(pts)
    return _chains(chains)


def _union_of_edge_tubes(tree: VesselTree, q: np.ndarray) -> np.ndarray:
    """Brute force: the least distance to any edge's tapered tube (the hard union)."""
    e = tree.edges
    a, ab = tree.points_mm[e[:, 0]], tree.points_mm[e[:, 1]] - tree.points_mm[e[:, 0]]
    ra, rb = tree.radii_mm[e[:, 0]], tree.radii_mm[e[:, 1]]
    out = []
    for chunk in np.array_split(q, max(1, len(q) // 2000)):
        w = chunk[:, None] - a[None]
        t = np.clip((w * ab).sum(-1) / (ab * ab).sum(-1), 0, 1)
        d = np.linalg.norm(w - t[..., None] * ab, axis=-1) - (ra + t * (rb - ra))
        out.append(d.min(1))
    return np.concatenate(out)


@pytest.fixture(scope="module")
def y_mesh():
    return lumen_mesh(y_tree(), spacing_mm=SPACING, blend_mm=BLEND)


# ---------------------------------------------------------------- lumen mesh
def test_straight_tube_is_a_closed_capsule_of_the_right_volume():
    length, radius = 40.0, 3.0
    mesh = lumen_mesh(straight_tube(length, radius), spacing_mm=SPACING)
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.body_count == 1 and mesh.euler_number == 2
    # The field closes each end with a hemisphere: a capsule.
    expected = np.pi * radius ** 2 * length + 4 / 3 * np.pi * radius ** 3
    assert mesh.volume == pytest.approx(expected, rel=0.05)
    assert mesh.volume > 0  # outward faces give a positive volume
    centroid = mesh.triangles_center - np.array([5, -7, 20])
    radial = centroid * np.array([1, 1, 0])
    mid = np.abs(centroid[:, 2]) < 15
    assert (np.einsum("ij,ij->i", mesh.face_normals[mid], radial[mid]) > 0).all()


def test_tube_vertices_lie_on_the_wall():
    mesh = lumen_mesh(straight_tube(40.0, 3.0), spacing_mm=SPACING)
    local = mesh.vertices - [5, -7, 0]
    axis = np.c_[np.zeros((len(local), 2)), np.clip(local[:, 2], 0, 40)]
    dist = np.linalg.norm(local - axis, axis=1)  # to the centerline segment
    assert np.abs(dist - 3.0).max() < 0.1 * SPACING
    assert (local[:, 2] < -2.9).any() and (local[:, 2] > 42.9).any()  # both caps are there


@pytest.mark.parametrize("make", [y_tree, t_tree], ids=["Y", "T"])
def test_junction_gives_one_closed_surface_without_internal_faces(make):
    tree = make()
    mesh = lumen_mesh(tree, spacing_mm=SPACING, blend_mm=BLEND)
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.body_count == 1
    assert mesh.euler_number == 2  # a sphere's topology: no handles, no inner shells
    # No vertex lies inside any tube: the surface is the outer hull of the union, and the
    # smooth union adds at most blend/4 at a junction.
    clearance = _union_of_edge_tubes(tree, mesh.vertices)
    assert clearance.min() > -0.1
    assert clearance.max() < BLEND / 4 + 0.15


def test_blend_fills_the_crotch(y_mesh):
    hard = lumen_mesh(y_tree(), spacing_mm=SPACING, blend_mm=0.0)
    assert hard.is_watertight
    assert 1.0 < y_mesh.volume - hard.volume < 0.05 * hard.volume


def test_a_lone_node_is_a_sphere():
    tree = VesselTree.from_arrays([[1.0, 2.0, 3.0]], [-1], [2.5])
    mesh = lumen_mesh(tree, spacing_mm=0.5)
    assert mesh.is_watertight and mesh.euler_number == 2
    assert mesh.volume == pytest.approx(4 / 3 * np.pi * 2.5 ** 3, rel=0.08)
    assert np.allclose(lumen_sdf_mm(tree, [[1, 2, 3], [1, 2, 7]]), [-2.5, 1.5])


def test_mesh_arguments_are_checked():
    tree = straight_tube()
    for kwargs, field in [({"spacing_mm": 0}, "spacing_mm"), ({"spacing_mm": -1}, "spacing_mm"),
                          ({"spacing_mm": float("nan")}, "spacing_mm"),
                          ({"blend_mm": -0.5}, "blend_mm"), ({"spacing_mm": 1e-3}, "spacing_mm")]:
        with pytest.raises(InputError) as info:
            lumen_mesh(tree, **kwargs)
        assert info.value.field == field
    with pytest.raises(InputError, match="VesselTree"):
        lumen_mesh(np.zeros((3, 3)))


# ---------------------------------------------------------------- lumen field
def test_sdf_of_a_tube_is_the_distance_to_its_wall():
    tree = straight_tube(40.0, 3.0)
    rng = np.random.default_rng(1)
    q = np.c_[rng.uniform(-10, 10, (4000, 2)), rng.uniform(-10, 50, 4000)] + [5, -7, 0]
    local = q - [5, -7, 0]
    axial = np.clip(local[:, 2], 0, 40)
    exact = np.linalg.norm(local - np.c_[np.zeros((len(q), 2)), axial], axis=1) - 3.0
    got = lumen_sdf_mm(tree, q, far_mm=6.0)
    assert np.abs(got - np.minimum(exact, 6.0)).max() < 1e-3
    assert (got < 0).sum() > 100 and (got == 6.0).sum() > 100  # both regimes were exercised


def test_sdf_blends_only_near_junctions():
    tree = y_tree()
    rng = np.random.default_rng(2)
    q = rng.uniform([-30, -10, -35], [30, 10, 30], (5000, 3))
    hard = lumen_sdf_mm(tree, q, blend_mm=0.0, far_mm=50)
    smooth = lumen_sdf_mm(tree, q, blend_mm=BLEND, far_mm=50)
    assert np.abs(hard - _union_of_edge_tubes(tree, q)).max() < 0.06  # simplified within 0.05
    assert (smooth <= hard + 1e-4).all()
    assert (smooth >= hard - BLEND / 4 - 1e-4).all()
    wall_away = (np.linalg.norm(q, axis=1) > 15) & (np.abs(hard) < 1)  # the surface is kept
    assert wall_away.sum() > 100 and np.abs(smooth - hard)[wall_away].max() < 1e-4
    assert np.abs(smooth - hard).max() > 0.2


def test_sdf_arguments_are_checked():
    tree = straight_tube()
    with pytest.raises(InputError) as info:
        lumen_sdf_mm(tree, np.zeros((4, 2)))
    assert info.value.field == "query_xyz_mm"
    with pytest.raises(InputError):
        lumen_sdf_mm(tree, [[0, 0, np.nan]])
    assert lumen_sdf_mm(tree, np.zeros((0, 3))).shape == (0,)


# ---------------------------------------------------------------- CTA
@pytest.fixture(scope="module")
def y_cta():
    return synthetic_cta(y_tree(), CtaParams(), seed=3)


@pytest.fixture(scope="module")
def y_cta_clean():
    return synthetic_cta(y_tree(), CtaParams(noise_hu=0.0))


def _voxel_lps(affine, shape):
    """LPS mm of every voxel, via the affine (RAS) and the LPS <- RAS flip."""
    ijk = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1).reshape(-1, 3)
    ras = ijk @ affine[:3, :3].T + affine[:3, 3]
    return ijk, ras * [-1, -1, 1]


def _lumen_voxel(affine, lps):
    ras = np.asarray(lps, float) * [-1, -1, 1]
    return tuple(np.rint(np.linalg.solve(affine[:3, :3], ras - affine[:3, 3])).astype(int))


def test_affine_maps_voxels_to_ras_of_the_lps_world():
    tree = straight_tube()  # off the z axis, at LPS x = 5, y = -7
    volume, affine = synthetic_cta(tree, CtaParams(noise_hu=0.0))
    assert nib.aff2axcodes(affine) == ("L", "P", "S")
    assert np.allclose(np.diag(affine)[:3], [-SPACING, -SPACING, SPACING])
    for p in ([5, -7, 20], [5, -5, 1], [7, -7, 39]):
        assert volume[_lumen_voxel(affine, p)] == 400
        # Reading the LPS point as RAS lands on its mirror image (-x, -y), off the lumen.
        wrong = np.rint(np.linalg.solve(affine[:3, :3], np.asarray(p, float) - affine[:3, 3]))
        assert volume[tuple(wrong.astype(int))] != 400


def test_cta_intensities(y_cta, y_cta_clean):
    volume, affine = y_cta
    tree = y_tree()
    ijk, lps = _voxel_lps(affine, volume.shape)
    d_lumen = lumen_sdf_mm(tree, lps, far_mm=12.0)
    clean = y_cta_clean[0].reshape(-1)
    values = volume.reshape(-1).astype(float)
    core = d_lumen < -1.5
    assert core.sum() > 1000
    assert np.mean(values[core]) == pytest.approx(400, abs=2)
    assert np.std(values[core]) == pytest.approx(15, rel=0.1)
    tissue = (d_lumen > 10) & (clean > 0) & (clean < 100)
    assert tissue.sum() > 10000
    assert np.mean(values[tissue]) == pytest.approx(40, abs=1)
    air = clean < -900
    assert air.sum() > 1000 and np.mean(values[air]) == pytest.approx(-1000, abs=1)
    # Partial volume: the wall voxels blend tissue and lumen by the field over one voxel.
    wall = (np.abs(d_lumen) < SPACING) & (clean < 500)
    expected = 40 + 360 * np.clip(0.5 - d_lumen[wall] / SPACING, 0, 1)
    assert np.abs(clean[wall] - expected).max() <= 1.0
    assert ((clean[wall] > 100) & (clean[wall] < 350)).sum() > 100


def test_bone_exists_and_keeps_clear_of_the_lumen(y_cta_clean):
    volume, affine = y_cta_clean
    ijk, lps = _voxel_lps(affine, volume.shape)
    bone = volume.reshape(-1) > 500  # only bone exceeds the lumen's 400 HU without noise
    assert bone.sum() > 5000
    d = lumen_sdf_mm(y_tree(), lps[bone], far_mm=20.0)
    assert d.min() >= BONE_CLEARANCE_MM
    assert d.min() < BONE_CLEARANCE_MM + 5  # the column sits right behind the vessels
    assert lps[bone][:, 1].mean() > 4 + 5  # posterior (+y) of the trunk (radius 4)


def test_bone_is_cleared_where_a_vessel_passes_close():
    # One long straight edge runs back from the trunk: its two nodes leave the column's usual
    # place free, so the column stands across the edge and must be cleared around it.
    trunk = _line((0, 0, -30), (0, 0, 30))
    tree = _chains([(-1, trunk, np.full(len(trunk), 6.0)),
                    (30, np.array([[0.0, 80.0, 0.0]]), np.array([2.0]))])
    volume, affine = synthetic_cta(tree, CtaParams(noise_hu=0.0, spacing_mm=1.0))
    ijk, lps = _voxel_lps(affine, volume.shape)
    bone = volume.reshape(-1) > 500
    assert bone.sum() > 1000
    assert 10 < np.median(lps[bone][:, 1]) < 70  # the column stands where the edge passes
    assert lumen_sdf_mm(tree, lps[bone], far_mm=20.0).min() >= BONE_CLEARANCE_MM


def test_noise_follows_the_seed(y_cta):
    same = synthetic_cta(y_tree(), CtaParams(), seed=3)[0]
    other = synthetic_cta(y_tree(), CtaParams(), seed=4)[0]
    assert np.array_equal(same, y_cta[0])
    diff = other.astype(float) - y_cta[0]
    assert np.std(diff) == pytest.approx(15 * np.sqrt(2), rel=0.05)
    state = np.random.get_state()
    synthetic_cta(straight_tube(), CtaParams(spacing_mm=1.5), seed=0)
    assert np.array_equal(np.random.get_state()[1], state[1])  # no global random state


def test_cta_params_are_checked():
    for field, value in [("spacing_mm", 0.0), ("noise_hu", -1.0), ("margin_mm", -2.0),
                         ("lumen_hu", float("inf")), ("bone_hu", 1e6)]:
        with pytest.raises(InputError) as info:
            CtaParams(**{field: value})
        assert info.value.field == field
    with pytest.raises(InputError):
        synthetic_cta(y_tree(), seed=1.5)


def test_write_cta_round_trips(tmp_path, y_cta):
    volume, affine = y_cta
    for name in ("cta.nii.gz", "cta.nii"):
        path = tmp_path / name
        write_cta(path, volume, affine)
        image = nib.load(path)
        assert image.get_data_dtype() == np.int16
        assert np.array_equal(np.asanyarray(image.dataobj), volume)
        assert np.allclose(image.affine, affine)
        assert int(image.header["sform_code"]) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cta.nii", "cta.nii.gz"]


def test_write_cta_rejects_bad_paths(tmp_path, y_cta):
    volume, affine = y_cta
    for name in ("cta.nrrd", "cta.gz", "cta", ".nii.gz"):
        with pytest.raises(InputError, match=name.replace(".", r"\.")):
            write_cta(tmp_path / name, volume, affine)
    with pytest.raises(InputError, match="missing"):
        write_cta(tmp_path / "missing" / "cta.nii.gz", volume, affine)
    with pytest.raises(InputError):
        write_cta(tmp_path / "cta.nii.gz", volume[0], affine)
    assert list(tmp_path.iterdir()) == []


def test_write_cta_leaves_nothing_behind_on_failure(tmp_path, y_cta, monkeypatch):
    def broken_save(image, filename):
        with open(filename, "wb") as f:
            f.write(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(cta_module.nib, "save", broken_save)
    with pytest.raises(OSError, match="disk full"):
        write_cta(tmp_path / "cta.nii.gz", *y_cta)
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------- full size (slow)
@pytest.mark.slow
def test_full_size_tree_is_fast_and_lean():
    tree = aortic_tree()
    assert 2500 < len(tree) < 3500
    tracemalloc.start()
    start = time.perf_counter()
    mesh = lumen_mesh(tree)
    seconds = time.perf_counter() - start
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    print(f"lumen_mesh: {len(tree)} nodes, {seconds:.1f} s, {len(mesh.faces)} faces, "
          f"peak {peak / 2**30:.2f} GiB")
    assert seconds < 15 and peak < 2 * 2**30
    assert mesh.is_watertight and mesh.body_count == 1

    tracemalloc.start()
    start = time.perf_counter()
    volume, _ = synthetic_cta(tree)
    seconds = time.perf_counter() - start
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    print(f"synthetic_cta: {volume.shape} = {volume.size / 1e6:.0f} M voxels, {seconds:.1f} s, "
          f"peak {peak / 2**30:.2f} GiB")
    assert peak < 3 * 2**30

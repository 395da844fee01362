"""Synthetic fluoroscopy: path lengths, the wire, noise, vessel motion, bad input."""

import numpy as np
import pytest

from vp3d.geometry import CarmView
from vp3d.sim.fluoro import FluoroParams, FluoroRenderer, path_length_image
from vp3d.tree import VesselTree

SIZE = 256
CAM = CarmView(size_px=SIZE).camera()            # AP, isocentre at the world origin, depth 800 mm
F_PX = CAM.K[0, 0]
PX_PER_MM = F_PX / 800.0                          # magnification at the isocentre
NOISY = FluoroParams(size_px=SIZE)
CLEAN = FluoroParams(size_px=SIZE, photons_per_px=np.inf, read_noise=0.0, scatter_fraction=0.0,
                     blur_sigma_px=0.0, background_strength=0.0)
FAR_WIRE = np.array([[400.0, 0.0, 0.0], [401.0, 0.0, 0.0]])   # outside the field of view


def line(start, stop, radius, step=1.0):
    start, stop = np.asarray(start, float), np.asarray(stop, float)
    n = int(np.ceil(np.linalg.norm(stop - start) / step))
    return start + np.linspace(0, 1, n + 1)[:, None] * (stop - start), np.full(n + 1, radius)


def tube(radius=4.0, half_length=20.0, axis=0):
    a, b = np.zeros(3), np.zeros(3)
    a[axis], b[axis] = -half_length, half_length
    pts, rad = line(a, b, radius)
    return VesselTree.from_arrays(pts, np.arange(-1, len(pts) - 1), rad)


def y_tree():
    trunk, r0 = line([0, 0, -30], [0, 0, 0], 5.0)
    left, r1 = line([0, 0, 0], [-20, 10, 20], 3.0)
    right, r2 = line([0, 0, 0], [18, -8, 22], 2.5)
    pts = np.concatenate([trunk, left[1:], right[1:]])
    n0, n1 = len(trunk), len(left) - 1
    parents = np.concatenate([np.arange(-1, n0 - 1), [n0 - 1], np.arange(n0, n0 + n1 - 1),
                              [n0 - 1], np.arange(n0 + n1, len(pts) - 1)])
    return VesselTree.from_arrays(pts, parents, np.concatenate([r0, r1[1:], r2[1:]]))


def path_length(tree, T=None, radius_scale=1.0):
    T = np.eye(4) if T is None else T
    pts = tree.points_mm @ T[:3, :3].T + T[:3, 3]
    return path_length_image(CAM.to_cam(pts), tree.parents, tree.radii_mm * radius_scale,
                             CAM.K, CAM.size_px)[0]


@pytest.fixture(scope="module")
def tube_renderer():
    return FluoroRenderer(tube(), CAM, NOISY)


def test_path_length_profile_across_a_tube_is_the_chord():
    r = 4.0
    L = path_length(tube(r))
    cy = CAM.K[1, 2]
    v = np.arange(SIZE)
    d_mm = (v - cy) / PX_PER_MM
    inner = np.abs(d_mm) < 0.9 * r
    expected = 2 * np.sqrt(r**2 - d_mm[inner] ** 2)
    np.testing.assert_allclose(L[inner, 128], expected, rtol=0.05)
    assert (L[~inner & (np.abs(d_mm) > 1.05 * r), 128] == 0).all()
    area_px = (40 * 2 * r + np.pi * r**2) * PX_PER_MM**2     # a cylinder with round caps
    assert abs((L > 0).sum() / area_px - 1) < 0.03


def test_junctions_are_not_counted_twice_and_crossings_add():
    # A side branch in the image plane starts inside its parent: no extra path there.
    trunk, r0 = line([0, 0, -30], [0, 0, 30], 6.0)
    side, r1 = line([0, 0, 0], [30, 0, 0], 3.0)
    pts = np.concatenate([trunk, side[1:]])
    n0 = len(trunk)
    parents = np.concatenate([np.arange(-1, n0 - 1), [30], np.arange(n0, len(pts) - 1)])
    L = path_length(VesselTree.from_arrays(pts, parents, np.concatenate([r0, r1[1:]])))
    trunk_only = path_length(VesselTree.from_arrays(trunk, np.arange(-1, n0 - 1), r0))
    # Rays at |x| < sqrt(6^2 - 3^2) mm cross the side branch only inside the trunk.
    u = np.round(CAM.project(np.stack([np.linspace(-5, 5, 30), np.zeros(30), np.zeros(30)],
                                      1))).astype(int)
    np.testing.assert_allclose(L[u[:, 1], u[:, 0]], trunk_only[u[:, 1], u[:, 0]], rtol=1e-3)
    assert trunk_only.max() == pytest.approx(12.0, rel=0.01)
    u, v = np.round(CAM.project([[20.0, 0, 0]])[0]).astype(int)
    assert L[v, u] == pytest.approx(6.0, rel=0.02)
    # Two tubes crossing in the image at different depths: their chords add.
    a, ra = line([-30, -20, 0], [30, -20, 0], 3.0)
    b, rb = line([0, 20, -30], [0, 20, 30], 2.0)
    forest = np.concatenate([np.arange(-1, len(a) - 1), np.arange(len(a) - 1, len(a) + len(b) - 1)])
    forest[len(a)] = -1                                  # two roots: the tubes are not joined
    L = path_length_image(CAM.to_cam(np.concatenate([a, b])), forest, np.concatenate([ra, rb]),
                          CAM.K, CAM.size_px)[0]
    u, v = np.round(CAM.project([[0, 20, 0]])[0]).astype(int)
    assert L[v, u] == pytest.approx(6.0 + 4.0, rel=0.03)


def test_noise_free_centre_matches_beer_lambert():
    mu = CLEAN.contrast_mu_per_mm
    for params in (CLEAN, FluoroParams(**{**CLEAN.__dict__, "photons_per_px": 1e9})):
        renderer = FluoroRenderer(tube(), CAM, params)
        img = renderer.render(FAR_WIRE, np.random.default_rng(0)).image
        v = int(round(CAM.K[1, 2]))
        assert img[v, 128] == pytest.approx(np.exp(-mu * 8.0), rel=0.02)
        assert img[10, 10] == pytest.approx(1.0, abs=1e-3)
    a = renderer.render(FAR_WIRE, np.random.default_rng(1)).image
    b = FluoroRenderer(tube(), CAM, CLEAN).render(FAR_WIRE, np.random.default_rng(2)).image
    np.testing.assert_array_equal(FluoroRenderer(tube(), CAM, CLEAN).render(
        FAR_WIRE, np.random.default_rng(3)).image, b)
    assert np.abs(a - b).max() < 1e-3


def test_same_seed_same_image_other_seed_other_image(tube_renderer):
    wire, _ = line([-15, 1, 0], [15, 1, 0], 0)
    a = tube_renderer.render(wire, np.random.default_rng(7)).image
    b = tube_renderer.render(wire, np.random.default_rng(7)).image
    c = tube_renderer.render(wire, np.random.default_rng(8)).image
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).mean() > 1e-3
    assert a.dtype == np.float32 and a.shape == (SIZE, SIZE) and 0 <= a.min() <= a.max() <= 1


def test_wire_mask_is_where_the_wire_projects_and_darker(tube_renderer):
    x = np.linspace(-15, 12, 200)
    wire = np.stack([x, np.full(200, 1.0), 2 * np.sin(x / 9)], 1)
    out = tube_renderer.render(wire, np.random.default_rng(0))
    np.testing.assert_allclose(out.tip_px, CAM.project(wire[-1:])[0])
    uv = CAM.project(wire)
    on = np.round(uv).astype(int)
    assert out.wire_mask[on[:, 1], on[:, 0]].all()
    # Every mask pixel lies within the projected radius of the projected polyline.
    radius_px = 0.89 / 2 * PX_PER_MM
    v, u = np.nonzero(out.wire_mask)
    gap = np.linalg.norm(np.stack([u, v], 1)[:, None] - uv[None], axis=2).min(1)
    assert gap.max() <= radius_px + 0.2
    assert 0.8 < out.wire_mask.sum() / (27 * PX_PER_MM * 2 * radius_px) < 1.5
    near = np.linalg.norm(np.indices((SIZE, SIZE))[::-1].reshape(2, -1).T[:, None]
                          - uv[::4][None], axis=2).min(1).reshape(SIZE, SIZE)
    ring = (near > 3) & (near < 6) & out.vessel_mask
    assert ring.sum() > 500
    assert out.image[out.wire_mask].mean() < out.image[ring].mean() - 0.1


def test_wire_outside_the_view_or_behind_the_source(tube_renderer):
    out = tube_renderer.render(FAR_WIRE, np.random.default_rng(0))
    assert not out.wire_mask.any() and np.isfinite(out.image).all()
    behind = np.array([[0.0, 900.0, 0.0], [0.0, 850.0, 0.0]])   # the source is at y = +800
    out = tube_renderer.render(behind, np.random.default_rng(0))
    assert not out.wire_mask.any() and np.isfinite(out.image).all()
    assert np.isnan(out.tip_px).all()
    crossing = np.array([[0.0, 0.0, 0.0], [0.0, 850.0, 0.0]])
    assert np.isfinite(tube_renderer.render(crossing, np.random.default_rng(0)).image).all()


def centroid(weights):
    v, u = np.indices(weights.shape)
    return np.array([(u * weights).sum(), (v * weights).sum()]) / weights.sum()


@pytest.mark.parametrize("shift", [[5.0, 0, 0], [0, 0, 5.0], [3.0, 0, 4.0]])
def test_translation_shifts_the_vessel_image(shift):
    renderer = FluoroRenderer(tube(axis=2, half_length=12), CAM, CLEAN)
    T = np.eye(4)
    T[:3, 3] = shift
    before = renderer.render(FAR_WIRE, np.random.default_rng(0))
    after = renderer.render(FAR_WIRE, np.random.default_rng(0), vessel_transform=T)
    moved = centroid(1 - after.image) - centroid(1 - before.image)
    expected = CAM.project([shift])[0] - CAM.project([[0, 0, 0]])[0]
    assert np.linalg.norm(expected) == pytest.approx(F_PX * 5 / 800, rel=1e-3)
    np.testing.assert_allclose(moved, expected, atol=1.0)
    np.testing.assert_allclose(centroid(after.vessel_mask.astype(float))
                               - centroid(before.vessel_mask.astype(float)), expected, atol=1.0)


def test_motion_approximation_against_an_exact_re_render():
    tree = y_tree()
    renderer = FluoroRenderer(tree, CAM, CLEAN)
    c, s = np.cos(np.radians(3)), np.sin(np.radians(3))
    T = np.array([[c, -s, 0, 2.0], [s, c, 0, 3.0], [0, 0, 1, -4.0], [0, 0, 0, 1]])
    scale = 1.05
    approx = renderer.render(FAR_WIRE, np.random.default_rng(0), vessel_transform=T,
                             radius_scale=scale)
    exact = path_length(tree, T, scale)
    L = -np.log(approx.image) / CLEAN.contrast_mu_per_mm
    assert np.abs(L - exact).sum() / exact.sum() < 0.10
    assert abs(L.sum() / exact.sum() - 1) < 0.07     # misses the widening: ~(scale - 1)
    np.testing.assert_allclose(centroid(L), centroid(exact), atol=0.5)
    iou = (approx.vessel_mask & (exact > 0)).sum() / (approx.vessel_mask | (exact > 0)).sum()
    assert iou > 0.9


@pytest.mark.parametrize("wire", [
    np.array([[0.0, 0.0, np.nan], [1.0, 0.0, 0.0]]),
    np.zeros((5, 2)), np.zeros(3), np.zeros((1, 3)), [[0, 0, np.inf], [1, 1, 1]], "wire",
])
def test_bad_wire_raises(tube_renderer, wire):
    with pytest.raises(ValueError, match="wire_mm"):
        tube_renderer.render(wire, np.random.default_rng(0))


def test_bad_params_and_motion_raise(tube_renderer):
    with pytest.raises(ValueError, match="photons_per_px"):
        FluoroParams(photons_per_px=-1)
    with pytest.raises(ValueError, match="size_px"):
        FluoroRenderer(tube(), CAM, FluoroParams(size_px=512))
    with pytest.raises(ValueError, match="vessel_transform"):
        tube_renderer.render(FAR_WIRE, np.random.default_rng(0), vessel_transform=np.eye(3))
    with pytest.raises(ValueError, match="radius_scale"):
        tube_renderer.render(FAR_WIRE, np.random.default_rng(0), radius_scale=np.nan)

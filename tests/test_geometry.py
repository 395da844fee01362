"""SE(3) exp/log/compose/inverse and the C-arm pinhole camera."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.linalg import expm

from vp3d.errors import InputError
from vp3d.geometry import Camera, CarmView, carm_rotation, se3

# ---------------------------------------------------------------------------- helpers


def _unit(rng: np.random.Generator) -> np.ndarray:
    k = rng.normal(size=3)
    return k / np.linalg.norm(k)


def _twist(rng: np.random.Generator, angle: float, scale: float = 50.0) -> np.ndarray:
    return np.concatenate([rng.uniform(-scale, scale, 3), angle * _unit(rng)])


def _twist_matrix(xi: np.ndarray) -> np.ndarray:
    out = np.zeros((4, 4))
    out[:3, :3] = se3.hat(xi[3:])
    out[:3, 3] = xi[:3]
    return out


def _assert_rigid(T: np.ndarray) -> None:
    R = T[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_array_equal(T[3], [0.0, 0.0, 0.0, 1.0])


# ---------------------------------------------------------------------------- se3
def test_hat_is_the_cross_product() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        w, x = rng.normal(size=3), rng.normal(size=3)
        np.testing.assert_allclose(se3.hat(w) @ x, np.cross(w, x), atol=1e-14)
        np.testing.assert_array_equal(se3.hat(w), -se3.hat(w).T)


def test_rotations_are_right_handed() -> None:
    ex, ey, ez = np.eye(3)
    q = np.pi / 2
    np.testing.assert_allclose(se3.rotation_x(q) @ ey, ez, atol=1e-15)
    np.testing.assert_allclose(se3.rotation_y(q) @ ez, ex, atol=1e-15)
    np.testing.assert_allclose(se3.rotation_z(q) @ ex, ey, atol=1e-15)
    np.testing.assert_allclose(se3.rotation_z(0.3) @ se3.rotation_z(0.4), se3.rotation_z(0.7),
                               atol=1e-15)


def test_exp_matches_the_matrix_exponential() -> None:
    rng = np.random.default_rng(1)
    for angle in [0.0, 1e-9, 1e-5, 1e-3, 0.5, 1.0, 2.0, 3.0, np.pi - 1e-6, np.pi]:
        for _ in range(5):
            xi = _twist(rng, angle)
            T = se3.exp(xi)
            _assert_rigid(T)
            np.testing.assert_allclose(T, expm(_twist_matrix(xi)), atol=1e-11)


def test_exp_special_cases() -> None:
    np.testing.assert_array_equal(se3.exp(np.zeros(6)), np.eye(4))
    T = se3.exp([1.0, -2.0, 3.0, 0.0, 0.0, 0.0])
    np.testing.assert_array_equal(T[:3, :3], np.eye(3))
    np.testing.assert_array_equal(T[:3, 3], [1.0, -2.0, 3.0])
    # A rotation about z through a twist with v along the axis is a screw: the translation is v.
    T = se3.exp([0.0, 0.0, 5.0, 0.0, 0.0, np.pi / 2])
    np.testing.assert_allclose(T[:3, :3], se3.rotation_z(np.pi / 2), atol=1e-15)
    np.testing.assert_allclose(T[:3, 3], [0.0, 0.0, 5.0], atol=1e-14)
    np.testing.assert_array_equal(se3.log(np.eye(4)), np.zeros(6))


@pytest.mark.parametrize("angle", [
    1e-12, 1e-9, 1e-7, 1e-5, 9.9e-5, 1e-4, 1.01e-4, 1e-3, 0.01, 0.1, 0.5, 1.0, 1.5, 2.0, 2.09,
    2.1, 2.5, 3.0, np.pi - 1e-2, np.pi - 1e-3, np.pi - 1.01e-4, np.pi - 1e-4, np.pi - 9.9e-5,
    np.pi - 1e-5, np.pi - 1e-6, np.pi - 1e-7,
])
def test_log_inverts_exp(angle: float) -> None:
    """log(exp(xi)) == xi for rotation angles in (0, pi), tiny and near pi included."""
    rng = np.random.default_rng(int(angle * 1e6) % 2**32)
    for _ in range(40):
        xi = _twist(rng, angle)
        T = se3.exp(xi)
        back = se3.log(T)
        np.testing.assert_allclose(back, xi, rtol=0, atol=1e-10)
        np.testing.assert_allclose(se3.exp(back), T, rtol=0, atol=1e-12)


def test_log_inverts_exp_on_random_twists() -> None:
    rng = np.random.default_rng(2)
    for _ in range(500):
        xi = _twist(rng, rng.uniform(0, np.pi), scale=rng.uniform(0.01, 200))
        np.testing.assert_allclose(se3.log(se3.exp(xi)), xi, rtol=0, atol=1e-10)


def test_exp_inverts_log_on_random_transforms() -> None:
    rng = np.random.default_rng(3)
    for _ in range(200):
        # A random rotation from a QR decomposition, det +1.
        Q, Rq = np.linalg.qr(rng.normal(size=(3, 3)))
        Q = Q * np.sign(np.diag(Rq))
        if np.linalg.det(Q) < 0:
            Q[:, 0] = -Q[:, 0]
        T = se3.from_rt(Q, rng.uniform(-100, 100, 3))
        xi = se3.log(T)
        assert np.linalg.norm(xi[3:]) <= np.pi + 1e-12
        np.testing.assert_allclose(se3.exp(xi), T, rtol=0, atol=1e-11)


@pytest.mark.parametrize("axis", [
    [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 1.0, 0.0], [1.0, -1.0, 1.0],
    [-0.3, 0.5, -0.8], [0.0, -2.0, 1.0],
])
def test_log_at_exactly_pi_returns_a_valid_twist(axis) -> None:
    k = np.asarray(axis) / np.linalg.norm(axis)
    R = 2.0 * np.outer(k, k) - np.eye(3)          # rotation by exactly pi about k
    rng = np.random.default_rng(4)
    for t in [np.zeros(3), rng.uniform(-50, 50, 3), 30.0 * k]:
        T = se3.from_rt(R, t)
        xi = se3.log(T)
        assert np.isfinite(xi).all()
        w = xi[3:]
        assert np.linalg.norm(w) == pytest.approx(np.pi, abs=1e-12)
        assert abs(abs(w @ k) - np.pi) < 1e-9      # about the axis, either sign
        np.testing.assert_allclose(se3.exp(xi), T, rtol=0, atol=1e-12)
    # The same through exp at pi, and the rotation helpers.
    T = se3.exp(np.concatenate([[1.0, 2.0, 3.0], np.pi * k]))
    np.testing.assert_allclose(se3.exp(se3.log(T)), T, rtol=0, atol=1e-12)
    for rot in (se3.rotation_x, se3.rotation_y, se3.rotation_z):
        T = se3.from_rt(rot(np.pi), [4.0, -5.0, 6.0])
        np.testing.assert_allclose(se3.exp(se3.log(T)), T, rtol=0, atol=1e-12)


def test_log_angle_stays_in_zero_to_pi() -> None:
    """A rotation by more than pi comes back as the shorter rotation the other way."""
    k = np.array([0.0, 0.6, 0.8])
    T = se3.exp(np.concatenate([np.zeros(3), 1.5 * np.pi * k]))
    xi = se3.log(T)
    np.testing.assert_allclose(xi[3:], -0.5 * np.pi * k, atol=1e-12)
    np.testing.assert_allclose(se3.exp(xi), T, atol=1e-12)


def test_compose_and_inverse() -> None:
    rng = np.random.default_rng(5)
    for _ in range(50):
        A = se3.exp(_twist(rng, rng.uniform(0, np.pi)))
        B = se3.exp(_twist(rng, rng.uniform(0, np.pi)))
        C = se3.exp(_twist(rng, rng.uniform(0, np.pi)))
        p = rng.normal(scale=30, size=(7, 3))
        np.testing.assert_allclose(se3.compose(A, se3.inverse(A)), np.eye(4), atol=1e-12)
        np.testing.assert_allclose(se3.compose(se3.inverse(A), A), np.eye(4), atol=1e-12)
        np.testing.assert_allclose(se3.inverse(A), np.linalg.inv(A), atol=1e-12)
        np.testing.assert_allclose(se3.inverse(se3.inverse(A)), A, atol=1e-12)
        # The rightmost transform applies first.
        np.testing.assert_allclose(se3.transform_points(se3.compose(A, B), p),
                                   se3.transform_points(A, se3.transform_points(B, p)),
                                   atol=1e-10)
        np.testing.assert_allclose(se3.compose(A, B, C), A @ B @ C, atol=1e-10)
        np.testing.assert_allclose(se3.compose(se3.compose(A, B), C),
                                   se3.compose(A, se3.compose(B, C)), atol=1e-10)
        np.testing.assert_allclose(se3.inverse(se3.compose(A, B)),
                                   se3.compose(se3.inverse(B), se3.inverse(A)), atol=1e-12)
        _assert_rigid(se3.compose(A, B, C))
    np.testing.assert_array_equal(se3.compose(), np.eye(4))
    A = se3.exp([1.0, 2.0, 3.0, 0.1, -0.2, 0.3])
    assert not np.shares_memory(se3.compose(A), A)


def test_one_parameter_subgroup_and_log_of_inverse() -> None:
    rng = np.random.default_rng(6)
    for _ in range(50):
        xi = _twist(rng, rng.uniform(0.01, 1.5))
        s, t = rng.uniform(-1, 1, 2)
        np.testing.assert_allclose(se3.compose(se3.exp(s * xi), se3.exp(t * xi)),
                                   se3.exp((s + t) * xi), atol=1e-10)
        np.testing.assert_allclose(se3.log(se3.inverse(se3.exp(xi))), -xi, atol=1e-10)


def test_transform_points_shapes() -> None:
    T = se3.from_rt(se3.rotation_z(np.pi / 2), [1.0, 2.0, 3.0])
    np.testing.assert_allclose(se3.transform_points(T, [1.0, 0.0, 0.0]), [1.0, 3.0, 3.0],
                               atol=1e-15)
    out = se3.transform_points(T, [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(out, [[1.0, 3.0, 3.0], [1.0, 2.0, 4.0]], atol=1e-15)


def test_bad_shapes_raise() -> None:
    with pytest.raises(ValueError, match="twist"):
        se3.exp(np.zeros(5))
    with pytest.raises(ValueError, match="transform"):
        se3.log(np.eye(3))


# ---------------------------------------------------------------------------- camera
SID, SOD, PIX = 1100.0, 800.0, 0.4


def _view(**kw) -> CarmView:
    base = dict(primary_deg=0.0, secondary_deg=0.0, sid_mm=SID, sod_mm=SOD, pixel_mm=PIX,
                size_px=512)
    base.update(kw)
    return CarmView(**base)


def _central_ray(cam: Camera) -> np.ndarray:
    """World direction from the source through the detector centre."""
    w, h = cam.size_px
    return cam.rays([[(w - 1) / 2, (h - 1) / 2]])[0]


def test_ap_view_puts_the_source_posterior() -> None:
    for iso in [(0.0, 0.0, 0.0), (12.0, -30.0, 250.0)]:
        cam = _view(isocenter_mm=iso).camera()
        np.testing.assert_allclose(cam.source_mm, np.add(iso, [0.0, SOD, 0.0]), atol=1e-9)
        np.testing.assert_allclose(_central_ray(cam), [0.0, -1.0, 0.0], atol=1e-12)
        assert cam.depth_mm([iso])[0] == pytest.approx(SOD, abs=1e-9)
    np.testing.assert_allclose(carm_rotation(0, 0), [[-1, 0, 0], [0, 0, -1], [0, -1, 0]],
                               atol=1e-15)


def test_ap_image_orientation() -> None:
    """AP, as seen from the source: the patient's right to the image right, feet down."""
    cam = _view().camera()
    c = (512 - 1) / 2
    u, v = cam.project([[-10.0, 0.0, 0.0]])[0]        # patient's right
    assert u > c and v == pytest.approx(c, abs=1e-9)
    u, v = cam.project([[0.0, 0.0, -10.0]])[0]        # towards the feet
    assert v > c and u == pytest.approx(c, abs=1e-9)


@pytest.mark.parametrize("primary, source_dir", [
    (90.0, [-1.0, 0.0, 0.0]),     # LAO 90: source at the patient's right, detector left
    (-90.0, [1.0, 0.0, 0.0]),     # RAO 90: source at the patient's left
    (180.0, [0.0, -1.0, 0.0]),    # PA: source anterior
    (-180.0, [0.0, -1.0, 0.0]),
    (45.0, [-np.sqrt(0.5), np.sqrt(0.5), 0.0]),
    (-30.0, [0.5, np.sqrt(0.75), 0.0]),
])
def test_lao_rao_positions_the_source(primary: float, source_dir) -> None:
    iso = np.array([5.0, -7.0, 100.0])
    cam = _view(primary_deg=primary, isocenter_mm=tuple(iso)).camera()
    np.testing.assert_allclose(cam.source_mm, iso + SOD * np.asarray(source_dir), atol=1e-9)
    np.testing.assert_allclose(_central_ray(cam), -np.asarray(source_dir), atol=1e-12)


@pytest.mark.parametrize("secondary", [10.0, 30.0, 45.0, -20.0, -45.0])
def test_cran_tilts_the_detector_towards_the_head(secondary: float) -> None:
    iso = np.array([0.0, 0.0, 50.0])
    for primary in (0.0, 30.0, -60.0):
        cam = _view(primary_deg=primary, secondary_deg=secondary,
                    isocenter_mm=tuple(iso)).camera()
        d = _central_ray(cam)
        detector = cam.source_mm + SID * d
        s = np.radians(secondary)
        # CRAN (> 0) raises the detector towards the head (+z), CAUD lowers it.
        assert d[2] == pytest.approx(np.sin(s), abs=1e-12)
        assert np.sign(detector[2] - iso[2]) == np.sign(secondary)
        assert np.sign(cam.source_mm[2] - iso[2]) == -np.sign(secondary)
        # The source stays sod_mm from the isocentre and the tilt leaves the primary plane.
        assert np.linalg.norm(cam.source_mm - iso) == pytest.approx(SOD, abs=1e-9)
        p = np.radians(primary)
        np.testing.assert_allclose(d[:2] / np.cos(s), [np.sin(p), -np.cos(p)], atol=1e-12)


def test_lao_cran_example() -> None:
    cam = _view(primary_deg=30.0, secondary_deg=20.0).camera()
    p, s = np.radians(30.0), np.radians(20.0)
    expected_detector_dir = np.array([np.sin(p) * np.cos(s), -np.cos(p) * np.cos(s), np.sin(s)])
    np.testing.assert_allclose(_central_ray(cam), expected_detector_dir, atol=1e-12)
    np.testing.assert_allclose(cam.source_mm, -SOD * expected_detector_dir, atol=1e-9)


@pytest.mark.parametrize("size", [512, (640, 480), (301, 1024), (1, 1)])
def test_isocenter_projects_to_the_image_centre(size) -> None:
    w, h = (size, size) if isinstance(size, int) else size
    for primary, secondary, iso in [(0, 0, (0, 0, 0)), (37, -12, (10, 20, -30)),
                                    (-120, 40, (-5, 0, 300))]:
        cam = _view(primary_deg=primary, secondary_deg=secondary, size_px=size,
                    isocenter_mm=iso).camera()
        assert cam.size_px == (w, h)
        np.testing.assert_allclose(cam.project([iso])[0], [(w - 1) / 2, (h - 1) / 2],
                                   atol=1e-9)
        assert cam.in_image(cam.project([iso]))[0]


def test_non_square_image() -> None:
    view = _view(size_px=(640, 480))
    assert view.width_height_px == (640, 480)
    cam = view.camera()
    assert cam.size_px == (640, 480)
    np.testing.assert_allclose(cam.K, [[SID / PIX, 0, 319.5], [0, SID / PIX, 239.5], [0, 0, 1]])
    # Image corners: inside up to half a pixel beyond the outermost pixel centres.
    px = [[-0.5, -0.5], [639.5, 479.5], [639.6, 100], [100, 479.6], [-0.6, 0], [320, 240]]
    assert cam.in_image(px).tolist() == [True, True, False, False, False, True]
    assert cam.in_image([[10.0, 10.0]], margin_px=20).tolist() == [False]
    assert cam.in_image([[np.nan, 10.0]]).tolist() == [False]
    # A 100 mm offset at the isocentre along x (AP: image columns) lands at the same pixel
    # distance as along z (rows): square pixels.
    du = cam.project([[-100.0, 0, 0]])[0] - cam.project([[0.0, 0, 0]])[0]
    dv = cam.project([[0.0, 0, -100.0]])[0] - cam.project([[0.0, 0, 0]])[0]
    assert du[0] == pytest.approx(dv[1], rel=1e-12) and du[1] == dv[0] == 0


@pytest.mark.parametrize("primary, secondary", [(0, 0), (90, 0), (-35, 25), (150, -40)])
def test_magnification_at_the_isocenter(primary, secondary) -> None:
    iso = np.array([3.0, -4.0, 20.0])
    view = _view(primary_deg=primary, secondary_deg=secondary, isocenter_mm=tuple(iso))
    cam = view.camera()
    R = carm_rotation(primary, secondary)
    expected = 10.0 * SID / SOD / PIX
    assert expected == pytest.approx(10.0 / view.pixel_mm_at_isocenter, rel=1e-12)
    rng = np.random.default_rng(7)
    # Along the image axes and along a random in-plane direction.
    dirs = [R[:, 0], R[:, 1]]
    a = rng.uniform(0, 2 * np.pi)
    dirs.append(np.cos(a) * R[:, 0] + np.sin(a) * R[:, 1])
    for e in dirs:
        uv = cam.project([iso - 5.0 * e, iso + 5.0 * e])
        assert np.linalg.norm(uv[1] - uv[0]) == pytest.approx(expected, rel=1e-9)
    # Farther from the source the same segment looks smaller.
    uv = cam.project([iso - 5.0 * R[:, 0] + 100 * R[:, 2], iso + 5.0 * R[:, 0] + 100 * R[:, 2]])
    assert np.linalg.norm(uv[1] - uv[0]) == pytest.approx(10.0 * SID / (SOD + 100) / PIX,
                                                          rel=1e-9)


def test_rays_pass_through_projected_points() -> None:
    rng = np.random.default_rng(8)
    for primary, secondary in [(0, 0), (45, 20), (-100, -30)]:
        cam = _view(primary_deg=primary, secondary_deg=secondary, size_px=(700, 500),
                    isocenter_mm=(1.0, 2.0, 3.0)).camera()
        pts = rng.normal(scale=80.0, size=(50, 3))
        uv = cam.project(pts)
        assert np.isfinite(uv).all()
        d = cam.rays(uv)
        assert d.shape == (50, 3)
        np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
        to_pts = pts - cam.source_mm
        dist = np.linalg.norm(to_pts, axis=1)
        # The point lies on the ray: source + |p - s| * d == p.
        np.testing.assert_allclose(cam.source_mm + dist[:, None] * d, pts, atol=1e-8)


def test_points_behind_the_source_give_nan() -> None:
    cam = _view(primary_deg=20.0, secondary_deg=10.0).camera()
    s = cam.source_mm
    d = _central_ray(cam)
    side = np.cross(d, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side)
    pts = np.array([s - 100.0 * d, s - 1.0 * d + 50.0 * side, s, s + 100.0 * d])
    uv = cam.project(pts)
    assert np.isnan(uv[:3]).all()
    assert np.isfinite(uv[3]).all()
    assert cam.in_image(uv).tolist() == [False, False, False, True]
    # One point (3,) gives one pixel (2,).
    assert cam.project(s - 10 * d).shape == (2,)
    assert np.isnan(cam.project(s - 10 * d)).all()


def test_from_carm_matches_carm_view() -> None:
    a = Camera.from_carm(SID, SOD, PIX, (320, 240), 25.0, -15.0, isocenter_mm=[1.0, 2.0, 3.0])
    b = _view(primary_deg=25.0, secondary_deg=-15.0, size_px=(320, 240),
              isocenter_mm=(1.0, 2.0, 3.0)).camera()
    np.testing.assert_array_equal(a.K, b.K)
    np.testing.assert_array_equal(a.world_to_cam, b.world_to_cam)
    assert a.size_px == b.size_px == (320, 240)


def test_ct_to_world_is_applied_first() -> None:
    rng = np.random.default_rng(9)
    ct_to_world = se3.exp(_twist(rng, 0.3, scale=20))
    view = _view(primary_deg=15.0)
    plain, cam = view.camera(), view.camera(ct_to_world)
    ct_pts = rng.normal(scale=50.0, size=(10, 3))
    np.testing.assert_allclose(cam.project(ct_pts),
                               plain.project(se3.transform_points(ct_to_world, ct_pts)),
                               atol=1e-9)
    # The source in CT coordinates maps to the source in the world, which the CT leaves.
    np.testing.assert_allclose(se3.transform_points(ct_to_world, cam.source_ct_mm),
                               plain.source_mm, atol=1e-9)
    np.testing.assert_allclose(cam.source_mm, plain.source_mm, atol=1e-9)


def test_camera_does_not_freeze_the_callers_arrays() -> None:
    K = np.array([[1000.0, 0, 10], [0, 1000.0, 10], [0, 0, 1]])
    T = np.eye(4)
    cam = Camera(K=K, world_to_cam=T, size_px=(21, 21), ct_to_world=T)
    assert not cam.K.flags.writeable
    K[0, 0] = 5.0            # the caller may still use its arrays
    T[0, 3] = 1.0
    assert cam.K[0, 0] == 1000.0 and cam.world_to_cam[0, 3] == 0.0


@pytest.mark.parametrize("kw, field", [
    (dict(sod_mm=1100.0), "sod_mm"),                   # sod == sid
    (dict(sod_mm=1200.0), "sod_mm"),                   # sod > sid
    (dict(sod_mm=0.0), "sod_mm"),
    (dict(sod_mm=-10.0), "sod_mm"),
    (dict(pixel_mm=-0.4), "pixel_mm"),
    (dict(pixel_mm=0.0), "pixel_mm"),
    (dict(pixel_mm=float("nan")), "pixel_mm"),
    (dict(primary_deg=float("nan")), "primary_deg"),
    (dict(secondary_deg=float("nan")), "secondary_deg"),
    (dict(primary_deg=float("inf")), "primary_deg"),
    (dict(primary_deg="30"), "primary_deg"),
    (dict(primary_deg=181.0), "primary_deg"),
    (dict(secondary_deg=90.0), "secondary_deg"),
    (dict(secondary_deg=-95.0), "secondary_deg"),
    (dict(sid_mm=float("nan")), "sid_mm"),
    (dict(size_px=0), "size_px"),
    (dict(size_px=(512,)), "size_px"),
    (dict(size_px=(640, -480)), "size_px"),
    (dict(size_px=(640.5, 480)), "size_px"),
    (dict(size_px=12.0), "size_px"),
    (dict(isocenter_mm=(0.0, 0.0)), "isocenter_mm"),
    (dict(isocenter_mm=(0.0, float("nan"), 0.0)), "isocenter_mm"),
])
def test_carm_view_validation(kw, field) -> None:
    with pytest.raises(InputError) as info:
        _view(**kw)
    assert info.value.field == field
    assert field in str(info.value)
    assert "\n" not in str(info.value)


def test_camera_validation() -> None:
    good = dict(K=np.eye(3), world_to_cam=np.eye(4), size_px=(10, 10))
    for field, bad in [("K", np.eye(4)), ("K", np.full((3, 3), np.nan)),
                       ("world_to_cam", np.eye(3)), ("ct_to_world", np.zeros((4, 3))),
                       ("size_px", (0, 10)), ("size_px", (10, -1))]:
        with pytest.raises(InputError) as info:
            Camera(**{**good, field: bad})
        assert info.value.field == field and field in str(info.value)


def test_carm_view_json_round_trip() -> None:
    for view in [_view(primary_deg=-12.5, secondary_deg=7.0, isocenter_mm=(1.0, 2.0, 3.0)),
                 _view(size_px=(640, 480))]:
        data = view.to_json()
        again = CarmView(**data)
        assert again == view
        assert again.width_height_px == view.width_height_px
        np.testing.assert_array_equal(again.camera().world_to_cam, view.camera().world_to_cam)
    assert _view(size_px=(640, 480)).to_json()["size_px"] == [640, 480]
    assert _view().to_json()["size_px"] == 512


def test_the_source_in_ct_coordinates_maps_to_the_world_source():
    ct_to_world = np.eye(4)
    ct_to_world[:3, :3] = carm_rotation(20.0, -10.0)
    ct_to_world[:3, 3] = [5.0, -7.0, 30.0]
    camera = dataclasses.replace(Camera.from_carm(1100.0, 800.0, 0.4, 64, 30.0, 0.0),
                                 ct_to_world=ct_to_world)
    back = ct_to_world[:3, :3] @ camera.source_ct_mm + ct_to_world[:3, 3]
    assert back == pytest.approx(camera.source_mm)


def test_source_and_rays_with_a_ct_to_world_transform():
    """With a CT that is not the world (a real C-arm's registration), ``source_mm`` and
    ``rays`` are in world coordinates and ``source_ct_mm`` in CT coordinates."""
    cam0 = Camera.from_carm(sid_mm=1000.0, sod_mm=700.0, pixel_mm=0.3, size_px=(512, 512),
                            primary_deg=30.0, secondary_deg=10.0)
    ct_to_world = se3.from_rt(se3.exp(np.array([0.0, 0.0, 0.0, 0.1, 0.2, 0.3]))[:3, :3],
                              np.array([10.0, -20.0, 30.0]))
    cam = dataclasses.replace(cam0, ct_to_world=ct_to_world)
    assert np.allclose(se3.transform_points(cam.world_to_cam, cam.source_mm[None]), 0.0,
                       atol=1e-9)
    assert np.allclose(cam.to_cam(cam.source_ct_mm[None]), 0.0, atol=1e-9)
    p_ct = np.array([[5.0, 12.0, -8.0], [-30.0, 4.0, 20.0]])
    p_world = se3.transform_points(ct_to_world, p_ct)
    d = cam.rays(cam.project(p_ct))
    want = (p_world - cam.source_mm) / np.linalg.norm(p_world - cam.source_mm, axis=1,
                                                     keepdims=True)
    assert np.allclose(d, want, atol=1e-9)

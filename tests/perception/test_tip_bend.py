"""Reading where the angled tip points from one frame: the image direction of the wire's last
millimetres, its lift into 3D, and the tests that keep only what the image shows."""

import cv2
import numpy as np
import pytest

from vp3d.geometry import Camera
from vp3d.perception.tip_bend import (
    BendParams,
    distal_direction_px,
    lift_direction,
    viewing_ray,
    visible_tip_direction,
)

CAMERA = Camera.from_carm(1100.0, 800.0, 0.4, 256, 30.0, -10.0, isocenter_mm=(5.0, -3.0, 40.0))


def hooked_wire(angle_deg: float, shape=(128, 128)) -> tuple[np.ndarray, np.ndarray]:
    """A 3 px wire along +u from the left edge to (64, 64), then 20 px toward ``angle_deg``
    (image angle, v down); returns the mask and the tip."""
    mask = np.zeros(shape, np.uint8)
    corner = np.array([64.0, 64.0])
    a = np.radians(angle_deg)
    tip = corner + 20.0 * np.array([np.cos(a), np.sin(a)])
    cv2.line(mask, (0, 64), (64, 64), 1, 3)
    cv2.line(mask, (64, 64), tuple(int(round(x)) for x in tip), 1, 3)
    return mask.astype(bool), tip


@pytest.mark.parametrize("angle_deg", [-90.0, -45.0, 0.0, 60.0, 135.0])
def test_distal_direction_follows_the_wire_end(angle_deg):
    mask, tip = hooked_wire(angle_deg)
    d = distal_direction_px(mask, tip)
    want = np.array([np.cos(np.radians(angle_deg)), np.sin(np.radians(angle_deg))])
    assert d is not None and np.linalg.norm(d) == pytest.approx(1.0)
    assert np.degrees(np.arccos(np.clip(d @ want, -1, 1))) < 6.0


def test_distal_direction_ignores_another_wire_piece_nearby():
    mask, tip = hooked_wire(-90.0)
    # A separate piece 8 px beside the end, inside the ring: another wire crossing the view.
    mask[int(tip[1]) - 2:int(tip[1]) + 12, int(tip[0]) + 8:int(tip[0]) + 11] = True
    d = distal_direction_px(mask, tip)
    assert d is not None and d @ np.array([0.0, -1.0]) > np.cos(np.radians(6.0))


def test_distal_direction_is_none_off_the_wire_or_without_a_ring():
    mask, tip = hooked_wire(0.0)
    assert distal_direction_px(mask, tip + [0.0, 30.0]) is None          # not on the mask
    dot = np.zeros((64, 64), bool)
    dot[30:33, 30:33] = True
    assert distal_direction_px(dot, np.array([31.0, 31.0])) is None      # no pixels 4-12 px back


def test_lift_direction_inverts_the_projection_across_the_ray():
    rng = np.random.default_rng(3)
    for _ in range(20):
        point = np.array([5.0, -3.0, 40.0]) + rng.uniform(-20, 20, 3)
        ray = point - CAMERA.source_mm
        ray /= np.linalg.norm(ray)
        d3 = np.cross(ray, rng.normal(size=3))
        d3 /= np.linalg.norm(d3)                          # perpendicular to the viewing ray
        uv = CAMERA.project(np.stack([point, point + 0.5 * d3]))
        d2 = (uv[1] - uv[0]) / np.linalg.norm(uv[1] - uv[0])
        lifted = lift_direction(CAMERA, uv[0], d2, point)
        assert lifted is not None and abs(float(lifted @ ray)) < 1e-6
        assert lifted @ d3 > np.cos(np.radians(1.0))
        assert viewing_ray(CAMERA, point) == pytest.approx(ray)
    rotation = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    plain = lift_direction(CAMERA, uv[0], d2, point)
    assert lift_direction(CAMERA, uv[0], d2, point, rotation) == pytest.approx(rotation.T @ plain)
    assert viewing_ray(CAMERA, point, rotation) == pytest.approx(rotation.T @ ray)


def _scene(tip_angle_deg: float):
    """A vessel along world +x through the isocentre, seen by an AP camera; the tip 9 mm off
    its centerline, its wire end drawn toward ``tip_angle_deg`` in the image."""
    camera = Camera.from_carm(1100.0, 800.0, 0.4, 128, 0.0, 0.0, isocenter_mm=(0.0, 0.0, 0.0))
    tip_mm = np.array([0.0, 0.0, -9.0])
    tip_px = camera.project(tip_mm[None])[0]
    mask = np.zeros((128, 128), np.uint8)
    a = np.radians(tip_angle_deg)
    back = tip_px - 14.0 * np.array([np.cos(a), np.sin(a)])
    cv2.line(mask, tuple(int(round(x)) for x in back), tuple(int(round(x)) for x in tip_px), 1, 3)
    return mask.astype(bool), tip_px, camera, tip_mm


def test_visible_tip_direction_answers_only_where_the_end_runs_across_the_vessel():
    axis = np.array([2.0, 0.0, 0.0])     # any length
    # The end runs across the vessel (image v): answered, and it shows where the wire ends.
    mask, tip_px, camera, tip_mm = _scene(90.0)
    d = visible_tip_direction(mask, tip_px, camera, tip_mm, axis)
    assert d is not None and abs(float(d @ axis)) < 0.2
    uv = camera.project(np.stack([tip_mm, tip_mm + d]))
    step = (uv[1] - uv[0]) / np.linalg.norm(uv[1] - uv[0])
    assert step @ [0.0, 1.0] > np.cos(np.radians(5.0))
    # 35 degrees off the axis: across about 0.57, kept by default, not when asking for 0.7.
    mask, tip_px, camera, tip_mm = _scene(35.0)
    assert visible_tip_direction(mask, tip_px, camera, tip_mm, axis) is not None
    strict = BendParams(min_across=0.7)
    assert visible_tip_direction(mask, tip_px, camera, tip_mm, axis, params=strict) is None
    # Along the vessel: no side to read.
    mask, tip_px, camera, tip_mm = _scene(0.0)
    assert visible_tip_direction(mask, tip_px, camera, tip_mm, axis) is None


def test_bend_params_are_checked():
    with pytest.raises(ValueError, match="BendParams"):
        BendParams(near_px=12.0, far_px=4.0)
    with pytest.raises(ValueError, match="BendParams"):
        BendParams(min_across=1.5)

"""Zhang-Suen thinning: pixel for pixel scikit-image's skeleton (the reference), bad input."""

import cv2
import numpy as np
import pytest
from skimage.morphology import skeletonize

from vp3d.perception.thinning import zhang_suen
from vp3d.perception.vessels2d import VesselParams, vessel_score
from vp3d.sim.fluoro import FluoroRenderer


def _reference(mask):
    return skeletonize(np.asarray(mask) != 0, method="zhang")


@pytest.mark.parametrize("seed", range(6))
def test_random_masks_thin_to_scikit_images_skeleton(seed):
    """Noise, blobs and thick strokes of every size down to one pixel, and masks touching
    the image border (outside counts as background for both)."""
    rng = np.random.default_rng(seed)
    for _ in range(40):
        h, w = (int(v) for v in rng.integers(1, 70, 2))
        mask = rng.random((h, w)) < rng.uniform(0.1, 0.9)
        if rng.random() < 0.6:
            k = int(rng.integers(2, 6))
            mask = cv2.dilate(mask.astype(np.uint8), np.ones((k, k), np.uint8)) > 0
        got = zhang_suen(mask)
        assert got.dtype == bool and got.shape == mask.shape
        np.testing.assert_array_equal(got, _reference(mask))


def test_thick_shapes_and_integer_input():
    """A 40 px bar, a filled disc with a hole, a diagonal band; uint8 0/255 input."""
    img = np.zeros((120, 160), np.uint8)
    img[10:50, 10:150] = 255
    cv2.circle(img, (60, 85), 30, 255, -1)
    cv2.circle(img, (60, 85), 8, 0, -1)
    cv2.line(img, (90, 115), (155, 60), 255, 9)
    got = zhang_suen(img)
    np.testing.assert_array_equal(got, _reference(img))
    assert 0 < got.sum() < 0.05 * (img > 0).sum()


def test_vessel_masks_of_rendered_frames_thin_to_scikit_images_skeleton(phantom):
    """The masks the pilot thins: Otsu vessel masks of the task views (a 40 mm aorta is
    some 20 sub-iterations of thinning)."""
    rng = np.random.default_rng(5)
    for number in (1, 3, 4):
        task = phantom.task(number)
        frame = FluoroRenderer(phantom.tree, phantom.camera(task.view), seed=number).render(
            phantom.tree.points_mm[phantom.route(task.target)][-40:], rng)
        mask = vessel_score(frame.image, VesselParams()) > 0
        np.testing.assert_array_equal(zhang_suen(mask), _reference(mask))


def test_empty_full_and_tiny_masks():
    for mask in (np.zeros((5, 7), bool), np.ones((5, 7), bool), np.ones((1, 1), bool),
                 np.zeros((0, 4), bool)):
        np.testing.assert_array_equal(zhang_suen(mask), _reference(mask) if mask.size
                                      else np.zeros(mask.shape, bool))


def test_not_2d_is_a_value_error():
    with pytest.raises(ValueError, match="2D"):
        zhang_suen(np.zeros((3, 3, 3), bool))

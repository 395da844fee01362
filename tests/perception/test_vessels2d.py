"""2D vessel segmentation: Dice on rendered frames, centerline inside the mask, bad input."""

import numpy as np
import pytest

from vp3d.perception.vessels2d import (
    FEATURE_NAMES,
    VesselParams,
    segment_vessels,
    vessel_features,
    vessel_score,
)
from vp3d.sim.fluoro import FluoroRenderer


def _dice(a, b):
    return 2.0 * (a & b).sum() / (a.sum() + b.sum())


@pytest.fixture(scope="module")
def frames(phantom):
    """One rendered frame per task view (a short wire along the first route nodes)."""
    rng = np.random.default_rng(3)
    out = {}
    for number in (1, 2, 5):
        task = phantom.task(number)
        renderer = FluoroRenderer(phantom.tree, phantom.camera(task.view), seed=number)
        route = phantom.tree.points_mm[phantom.route(task.target)]
        out[number] = renderer.render(route[-40:], rng)
    return out


@pytest.mark.parametrize("number", [1, 2, 5])
def test_otsu_mask_matches_rendered_lumen(frames, number):
    r = frames[number]
    seg = segment_vessels(r.image)
    assert seg.mask.shape == r.image.shape and seg.mask.dtype == bool
    assert _dice(seg.mask, np.asarray(r.vessel_mask)) >= 0.85


def test_plain_threshold_at_zero_is_close_to_otsu(frames):
    r = frames[1]
    a = segment_vessels(r.image).mask
    b = segment_vessels(r.image, VesselParams(use_otsu=False)).mask
    assert _dice(a, b) > 0.95


def test_centerline_points_lie_inside_the_mask(frames):
    for r in frames.values():
        seg = segment_vessels(r.image)
        assert len(seg.centerline_px) > 50
        assert seg.centerline_px.shape[1] == 2 and len(seg.confidence) == len(seg.centerline_px)
        c = np.round(seg.centerline_px).astype(int)
        inside = seg.mask[c[:, 1], c[:, 0]]
        assert inside.mean() > 0.97
        assert np.all((seg.confidence >= 0) & (seg.confidence <= 1))
        # Points on true lumen, too (the centerline is what registration consumes, weighted
        # by the confidence: spurs at the mask's rim are thin, so low-confidence).
        on_lumen = np.asarray(r.vessel_mask)[c[:, 1], c[:, 0]]
        assert on_lumen.mean() > 0.93
        assert (on_lumen * seg.confidence).sum() / seg.confidence.sum() > 0.95


def test_score_equals_feature_bank_times_weights(frames):
    img = frames[2].image
    p = VesselParams()
    f = vessel_features(img)
    assert f.shape[-1] == len(FEATURE_NAMES)
    direct = f @ np.asarray(p.weights[:-1], np.float32) + p.weights[-1]
    np.testing.assert_allclose(vessel_score(img, p), direct, rtol=1e-3, atol=1e-3)


@pytest.mark.parametrize("image", [np.ones((512, 512), np.float32),
                                   np.zeros((512, 512), np.float32),
                                   np.full((512, 512), np.nan, np.float32),
                                   np.full((64, 64), 0.5)])
def test_blank_saturated_or_nan_frames_give_empty_result(image):
    seg = segment_vessels(image)
    assert not seg.mask.any() and seg.mask.shape == image.shape
    assert seg.centerline_px.shape == (0, 2) and seg.confidence.shape == (0,)


def test_nan_pixels_do_not_spread(frames):
    img = frames[1].image.copy()
    img[100:110, 100:110] = np.nan
    seg = segment_vessels(img)
    assert _dice(seg.mask, np.asarray(frames[1].vessel_mask)) >= 0.85


@pytest.mark.parametrize("bad", [np.zeros(10), np.zeros((4, 4)), np.zeros((3, 32, 32)),
                                 np.array([["a"] * 32] * 32)])
def test_wrong_shape_or_dtype_raises_value_error(bad):
    with pytest.raises(ValueError):
        segment_vessels(bad)


def test_params_are_validated():
    with pytest.raises(ValueError):
        VesselParams(weights=(1.0, 2.0))
    with pytest.raises(ValueError):
        VesselParams(work_scale=2.0)


def test_gradient_does_not_depend_on_memory_alignment(frames, monkeypatch):
    # cv2.magnitude rounded differently with the alignment of its input buffers, which the
    # heap decides, so the segmentation used to differ in the last bit from run to run. Here
    # the Sobel outputs are placed at chosen offsets from a 64-byte boundary.
    import cv2

    from vp3d.perception import vessels2d

    image = np.ascontiguousarray(frames[1].image[::2, ::2], np.float32)
    sobel = cv2.Sobel
    results = []
    for offset in range(16):
        def placed(*args, offset=offset, **kwargs):
            out = sobel(*args, **kwargs)
            buf = np.empty(out.size + 32, np.float32)
            start = (-(buf.ctypes.data // 4) + offset) % 16
            moved = buf[start:start + out.size].reshape(out.shape)
            moved[:] = out
            return moved

        monkeypatch.setattr(vessels2d.cv2, "Sobel", placed)
        results.append(vessels2d._grad(image))
    assert all(np.array_equal(r, results[0]) for r in results[1:])


def test_centerline_skeleton_on_the_bounding_box_is_the_whole_frames_skeleton():
    """Zhang-Suen runs on the mask's bounding box only: the same skeleton as on the whole
    grid, for masks that touch the border and masks that do not."""
    import cv2
    from skimage.morphology import skeletonize

    from vp3d.perception.vessels2d import _centerline

    rng = np.random.default_rng(0)
    p = VesselParams()
    for _ in range(40):
        small = np.zeros((256, 256), np.uint8)
        for _ in range(int(rng.integers(1, 5))):
            a, b = rng.integers(-20, 276, 2), rng.integers(-20, 276, 2)
            cv2.line(small, (int(a[0]), int(a[1])), (int(b[0]), int(b[1])), 1,
                     int(rng.integers(2, 14)))
        if not small.any():
            continue
        pts, _ = _centerline(small, np.ones((256, 256), np.float32), 0.0, (512, 512), p)
        rows, cols = np.nonzero(skeletonize(small > 0, method="zhang"))
        want = np.stack([(cols + 0.5) * 2 - 0.5, (rows + 0.5) * 2 - 0.5], axis=1)
        assert np.array_equal(pts, want)

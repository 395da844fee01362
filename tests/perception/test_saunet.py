"""SA-UNet model, the shipped weights and the loop-facing GuidewireSegmenter."""

import numpy as np
import pytest
import torch

from vp3d.perception.guidewire import WEIGHTS_PATH, GuidewireSegmenter, roi_box
from vp3d.perception.guidewire_bench import bench_guidewire
from vp3d.perception.saunet import (
    DropBlock2d,
    SAUNet,
    SpatialAttention,
    count_parameters,
    inference_copy,
)
from vp3d.perception.train_seg import dice


def test_output_shape_and_parameter_count():
    model = SAUNet().eval()
    with torch.inference_mode():
        out = model(torch.rand(2, 1, 64, 96))
    assert out.shape == (2, 1, 64, 96)
    assert 450_000 < count_parameters(model) < 600_000  # the paper: 0.54 M


def test_rejects_sizes_the_poolings_cannot_halve():
    with pytest.raises(ValueError, match="multiples of 8"):
        SAUNet()(torch.rand(1, 1, 60, 64))


def test_spatial_attention_is_one_map_shared_by_all_channels():
    sa = SpatialAttention()
    x = torch.rand(2, 8, 12, 10) + 0.1
    att = sa.attention(x)
    assert att.shape == (2, 1, 12, 10)
    assert torch.all((att > 0) & (att < 1))
    ratio = sa(x) / x
    assert torch.allclose(ratio, ratio[:, :1].expand_as(ratio), atol=1e-6)
    # A map that follows the channel maximum: brighter where one channel peaks.
    with torch.no_grad():
        sa.conv.weight.zero_()
        sa.conv.weight[0, 0, 3, 3] = 5.0
    x = torch.zeros(1, 4, 9, 9)
    x[0, 2, 4, 4] = 1.0
    att = sa.attention(x)[0, 0].detach()
    assert att[4, 4].item() > 0.99 and att[0, 0].item() == pytest.approx(0.5)


def test_dropblock_drops_blocks_in_training_only():
    drop = DropBlock2d(0.2, 5)
    x = torch.ones(4, 3, 40, 40)
    drop.eval()
    assert torch.equal(drop(x), x)
    drop.train()
    torch.manual_seed(0)
    y = drop(x)
    dropped = (y == 0).float().mean().item()
    assert 0.1 < dropped < 0.3
    # The kept activations are rescaled so that the expected sum is unchanged.
    assert y.sum().item() == pytest.approx(x.sum().item(), rel=1e-4)


def test_inference_copy_gives_the_eval_logits_and_leaves_the_model_alone():
    torch.manual_seed(0)
    model = SAUNet()
    with torch.no_grad():      # BatchNorm statistics that are not the identity
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.2, 0.2)
    model.train()
    net = inference_copy(model)
    kinds = {type(m) for m in net.modules()}
    assert torch.nn.BatchNorm2d not in kinds and DropBlock2d not in kinds
    assert model.training and any(isinstance(m, DropBlock2d) for m in model.modules())
    x = torch.rand(2, 1, 64, 96)
    with torch.inference_mode():
        want = model.eval()(x)
        got = net(x.contiguous(memory_format=torch.channels_last))
    assert got.shape == want.shape
    assert torch.allclose(got, want, atol=1e-4)


def test_segmenter_masks_equal_the_eval_model_masks(rendered, segmenter):
    x = torch.from_numpy(((rendered.image - 0.5) / 0.25).astype(np.float32))[None, None]
    with torch.inference_mode():
        want = torch.sigmoid(segmenter.model.eval()(x))[0, 0].numpy() > 0.5
    assert np.array_equal(segmenter.segment(rendered.image), want)


@pytest.fixture(scope="module")
def rendered(phantom):
    """A frame of the default phantom's task-1 view with the wire along the route to the left
    renal artery (rendered by the simulator's fluoroscopy)."""
    from vp3d.sim.fluoro import FluoroRenderer

    task = phantom.task(1)
    route = phantom.route(task.target)
    wire = phantom.tree.points_mm[route]
    renderer = FluoroRenderer(phantom.tree, phantom.camera(task.view), seed=1)
    return renderer.render(wire, np.random.default_rng(2))


@pytest.fixture(scope="module")
def segmenter():
    return GuidewireSegmenter(threads=1)


def test_shipped_weights_load_and_segment_a_rendered_frame(rendered, segmenter):
    assert WEIGHTS_PATH.stat().st_size < 3_000_000
    assert rendered.wire_mask.sum() > 200
    u, v = rendered.tip_px
    roi = segmenter.segment(rendered.image, rendered.tip_px)
    y0, x0, y1, x1 = roi_box(rendered.tip_px, segmenter.roi_px, rendered.image.shape)
    assert not roi[:y0].any() and not roi[y1:].any()
    assert dice(roi[y0:y1, x0:x1], rendered.wire_mask[y0:y1, x0:x1]) > 0.6
    full = segmenter.segment(rendered.image)
    assert full.shape == rendered.image.shape and full.dtype == bool
    assert dice(full, rendered.wire_mask) > 0.6
    assert 0 <= u < 512 and 0 <= v < 512


def test_roi_matches_full_frame_inside_the_roi(rendered, segmenter):
    full = segmenter.segment(rendered.image)
    centre = rendered.tip_px + np.array([10.0, -7.0])
    roi = segmenter.segment(rendered.image, centre)
    y0, x0, y1, x1 = roi_box(centre, segmenter.roi_px, rendered.image.shape)
    m = 8  # the border of the ROI sees zero padding instead of the image
    inner_full, inner_roi = full[y0 + m:y1 - m, x0 + m:x1 - m], roi[y0 + m:y1 - m, x0 + m:x1 - m]
    assert inner_full.sum() > 10
    assert dice(inner_roi, inner_full) > 0.9


@pytest.mark.parametrize("image", [
    np.zeros((512, 512), np.float32), np.ones((512, 512), np.float32),
    np.full((512, 512), np.nan, np.float32), np.zeros((4, 4), np.float32)])
def test_bad_images_give_an_empty_mask(image, segmenter):
    for centre in (None, (256.0, 256.0)):
        mask = segmenter.segment(image, centre)
        assert mask.shape == image.shape and mask.dtype == bool and not mask.any()


def test_wrong_shapes_and_centres_never_raise(rendered, segmenter):
    assert segmenter.segment(np.zeros((3, 64, 64))).shape == (512, 512)
    assert not segmenter.segment(np.array(["a", "b"])).any()
    nan_in_frame = rendered.image.copy()
    nan_in_frame[10, 10] = np.nan
    assert not segmenter.segment(nan_in_frame).any()
    # A non-finite centre falls back to the full frame; one outside is shifted into the image.
    assert segmenter.segment(rendered.image, (np.nan, 3.0)).sum() > 100
    assert segmenter.segment(rendered.image, (-500.0, 9000.0)).shape == (512, 512)


def test_bench_guidewire_metrics():
    metrics = bench_guidewire(n_roi=3, n_full=1)
    assert set(metrics) == {"guidewire_ms", "guidewire_roi96_ms", "guidewire_full_ms"}
    for m in metrics.values():
        assert m["unit"] == "ms" and m["value"] > 0
    assert metrics["guidewire_full_ms"]["value"] > metrics["guidewire_ms"]["value"]

"""The labelled-frame generator: deterministic per seed, masks agree with the tip, disjoint
splits, save/load round trip."""

import numpy as np
import pytest

from vp3d.sim.dataset import DatasetParams, generate_dataset, load_dataset, save_dataset

SMALL = DatasetParams(episodes_per_phantom=1, approach_commands=40, record_commands=8,
                      record_every=2, frames_per_view=2, views_per_episode=1, min_wire_px=10)


@pytest.fixture(scope="module")
def frames():
    return generate_dataset(2, 1, seed=3, params=SMALL)


@pytest.mark.slow   # renders simulator episodes (about a minute of CPU)
def test_deterministic_for_a_seed(frames):
    again = generate_dataset(2, 1, seed=3, params=SMALL)
    assert np.array_equal(frames.images, again.images)
    assert np.array_equal(frames.wire_masks, again.wire_masks)
    assert np.array_equal(frames.tip_px, again.tip_px)
    assert frames.info == again.info


@pytest.mark.slow   # renders simulator episodes (about a minute of CPU)
def test_frames_are_labelled(frames):
    assert frames.images.shape == (2, 512, 512) and frames.wire_masks.shape == (2, 512, 512)
    assert frames.images.dtype == np.float16 and frames.wire_masks.dtype == bool
    assert np.isfinite(frames.images).all() and frames.images.min() >= 0
    assert frames.images.max() <= 1
    for image, mask, tip in zip(frames.images, frames.wire_masks, frames.tip_px):
        assert mask.sum() >= SMALL.min_wire_px
        if 0 <= tip[0] < 512 and 0 <= tip[1] < 512:
            v, u = np.nonzero(mask)
            assert np.hypot(u - tip[0], v - tip[1]).min() <= 2.0
        # The wire is dark: masked pixels are darker than the rest of the frame on average.
        assert image[mask].astype(float).mean() < image[~mask].astype(float).mean()


@pytest.mark.slow   # renders simulator episodes (about a minute of CPU)
def test_validation_seeds_are_odd_and_views_jittered(frames):
    for episode in frames.info:
        assert episode["sim_seed"] % 2 == 1
        assert episode["views"][0]["carm"]["isocenter_mm"] != [0.0, 0.0, 0.0]


@pytest.mark.slow   # renders simulator episodes (about a minute of CPU)
def test_save_load_round_trip(frames, tmp_path):
    path = save_dataset(tmp_path / "d.npz", frames)
    back = load_dataset(path)
    assert np.array_equal(back.images, frames.images)
    assert np.array_equal(back.wire_masks, frames.wire_masks)
    assert np.array_equal(back.tip_px, frames.tip_px) and back.info == frames.info


def test_bad_arguments():
    with pytest.raises(ValueError):
        generate_dataset(0, 0, seed=0)
    with pytest.raises(ValueError):
        generate_dataset(1, 2, seed=0)
    with pytest.raises(ValueError):
        DatasetParams(frames_per_view=0)

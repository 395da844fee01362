"""``vp3d train-seg``: a tiny end-to-end run (render, train, checkpoint, report, resume) and
user errors."""

import json
from functools import partial

import pytest

from vp3d.cli.main import main
from vp3d.sim import dataset
from vp3d.sim.dataset import DatasetParams

TINY = DatasetParams(episodes_per_phantom=1, approach_commands=30, record_commands=6,
                     record_every=2, frames_per_view=2, views_per_episode=1, min_wire_px=10)


@pytest.mark.slow   # renders, trains and resumes: about a minute of CPU
def test_tiny_run_end_to_end(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(dataset, "generate_dataset",
                        partial(dataset.generate_dataset, params=TINY))
    out = tmp_path / "run"
    args = ["train-seg", "--out", str(out), "--train", "2", "--val", "1", "--epochs", "1",
            "--threads", "1"]
    assert main(args) == 0
    for name in ("saunet.pt", "saunet.json", "report.json", "report.md",
                 "checkpoints/epoch_001.pt", "data/train_seed0_n2.npz", "data/val_seed0_n1.npz"):
        assert (out / name).is_file(), name
    report = json.loads((out / "report.json").read_text())
    assert report["train_frames"] == 2 and report["val_frames"] == 1
    assert 450_000 < report["parameters"] < 600_000
    assert 0.0 <= report["validation"]["dice_full"] <= 1.0
    assert "dice_roi" in report["validation"] and len(report["history"]) == 1
    assert "Dice" in capsys.readouterr().out

    from vp3d.perception.guidewire import GuidewireSegmenter

    GuidewireSegmenter(out / "saunet.pt")  # the weights load into the shipped model

    # Resuming reuses the cached data and the finished epochs.
    assert main(args + ["--resume"]) == 0
    assert "reusing" in capsys.readouterr().out
    assert len(json.loads((out / "report.json").read_text())["history"]) == 1


@pytest.mark.parametrize("bad", [["--train", "0"], ["--epochs", "x"], ["--seed", "-1"], []])
def test_bad_arguments_exit_2(tmp_path, capsys, bad):
    argv = ["train-seg"] + bad if not bad else ["train-seg", "--out", str(tmp_path)] + bad
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("vp3d: error:") and "\n" not in err
    assert not (tmp_path / "data").exists()

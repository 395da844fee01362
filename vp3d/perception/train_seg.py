"""Training the SA-UNet guidewire segmenter on labelled frames (arrays; no simulator here).

Training samples crops (``crop_px`` square) from the training frames: around the wire tip (as
the control loop's region of interest, off-centre by up to a quarter crop), around random wire
pixels, and anywhere (mostly negatives); random flips, 90-degree turns and intensity changes.
Loss: binary cross-entropy + soft Dice. Adam with a cosine learning rate.

Every epoch writes ``checkpoints/epoch_NNN.pt`` (model, optimiser, scheduler) under the output
folder; ``resume`` continues from the newest. Every random draw of epoch ``e`` comes from
``SeedSequence([seed, e])`` (numpy) and ``torch.manual_seed`` of the same, so a resumed run
equals an uninterrupted one. The end writes ``saunet.pt`` (the final state_dict),
``saunet.json`` (config, data sizes, wall time, validation Dice) and ``report.json`` /
``report.md``.

Validation Dice (threshold 0.5; Dice = 2|P & G| / (|P| + |G|) summed over all pixels of the
split, so frames with more wire weigh more; the mean per frame is reported too):

* full frame: the model on the whole frame vs the whole ground-truth mask;
* ROI: :meth:`GuidewireSegmenter.segment` with an ROI of ``roi_px`` centred at the true tip
  plus a seeded offset of up to ``roi_px / 4`` per axis (the last tip is not the current one),
  against the ground truth inside that ROI; frames whose tip is outside the image are skipped.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import NDArray

from vp3d.jsonfile import write_text_atomic
from vp3d.perception.guidewire import GuidewireSegmenter, normalise, roi_box
from vp3d.perception.saunet import SAUNet, SAUNetConfig, count_parameters

__all__ = ["TrainConfig", "Frames", "train_saunet", "evaluate", "dice"]


class Frames(Protocol):
    """Labelled frames: ``images`` (N, H, W) in [0, 1], ``wire_masks`` bool (N, H, W),
    ``tip_px`` (N, 2) (u, v)."""

    images: NDArray
    wire_masks: NDArray
    tip_px: NDArray


@dataclass(frozen=True)
class TrainConfig:
    """Training settings. ``crops_per_frame`` crops per training frame per epoch, of which one
    at the tip, ``negative_fraction`` of the rest anywhere and the others on the wire."""

    seed: int = 0
    epochs: int = 8
    crop_px: int = 64
    crops_per_frame: int = 2
    negative_fraction: float = 0.25
    batch_size: int = 16
    lr: float = 2e-3
    threads: int = 2
    roi_px: int = 64
    threshold: float = 0.5
    model: SAUNetConfig = SAUNetConfig()

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.crop_px % 8 or self.crop_px < 16 or self.batch_size < 1:
            raise ValueError(f"invalid TrainConfig {self}")


def dice(pred: NDArray[np.bool_], truth: NDArray[np.bool_]) -> float:
    """2|P & G| / (|P| + |G|); 1.0 when both are empty."""
    total = int(pred.sum()) + int(truth.sum())
    return 1.0 if total == 0 else 2.0 * int((pred & truth).sum()) / total


def _crop_centres(masks: NDArray, tips: NDArray, cfg: TrainConfig,
                  rng: np.random.Generator) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    n, h, w = masks.shape
    frames, centres = [], []
    quarter = cfg.crop_px // 4
    for i in range(n):
        ys, xs = np.nonzero(masks[i])
        for k in range(cfg.crops_per_frame):
            tip = tips[i]
            if k == 0 and np.isfinite(tip).all() and 0 <= tip[0] < w and 0 <= tip[1] < h:
                c = tip[::-1] + rng.integers(-quarter, quarter + 1, 2)
            elif len(ys) and rng.random() >= cfg.negative_fraction:
                j = int(rng.integers(len(ys)))
                c = np.array([ys[j], xs[j]]) + rng.integers(-quarter, quarter + 1, 2)
            else:
                c = np.array([rng.integers(h), rng.integers(w)])
            frames.append(i)
            centres.append(c)
    return np.array(frames), np.round(np.array(centres)).astype(np.int64)


def _batch(data: Frames, frames: NDArray, centres: NDArray, cfg: TrainConfig,
           rng: np.random.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    s = cfg.crop_px
    h, w = data.images.shape[1:]
    xs, ys = [], []
    for i, (cy, cx) in zip(frames.tolist(), centres.tolist()):
        y0, x0, _, _ = roi_box((cx, cy), s, (h, w))
        img = data.images[i, y0:y0 + s, x0:x0 + s].astype(np.float32)
        msk = data.wire_masks[i, y0:y0 + s, x0:x0 + s].astype(np.float32)
        # Dose and contrast vary between systems: random gain, offset and gamma.
        img = np.clip(img * rng.uniform(0.85, 1.15) + rng.uniform(-0.08, 0.08), 1e-3, 1.0)
        img = img ** rng.uniform(0.8, 1.25)
        turns, flip = int(rng.integers(4)), bool(rng.integers(2))
        img, msk = np.rot90(img, turns), np.rot90(msk, turns)
        if flip:
            img, msk = img[:, ::-1], msk[:, ::-1]
        xs.append(normalise(img))
        ys.append(msk.copy())
    return (torch.from_numpy(np.stack(xs)[:, None]), torch.from_numpy(np.stack(ys)[:, None]))


def _loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    bce = F.binary_cross_entropy_with_logits(logits, target)
    p = torch.sigmoid(logits)
    soft_dice = (2 * (p * target).sum() + 1.0) / (p.sum() + target.sum() + 1.0)
    return bce + (1.0 - soft_dice)


def evaluate(segmenter: GuidewireSegmenter, data: Frames, *, roi_px: int, seed: int,
             full_frame: bool = True) -> dict[str, float]:
    """Validation Dice (see the module docstring): ``dice_full``/``dice_full_mean_frame`` and
    ``dice_roi``/``dice_roi_mean_frame``, plus the frame counts."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 7]))
    n, h, w = data.wire_masks.shape
    sums = {"full": [0, 0], "roi": [0, 0]}
    per = {"full": [], "roi": []}
    for i in range(n):
        image = np.asarray(data.images[i], np.float32)
        truth = np.asarray(data.wire_masks[i], bool)
        if full_frame:
            pred = segmenter.segment(image)
            sums["full"][0] += 2 * int((pred & truth).sum())
            sums["full"][1] += int(pred.sum() + truth.sum())
            per["full"].append(dice(pred, truth))
        tip = np.asarray(data.tip_px[i], float)
        if not (np.isfinite(tip).all() and 0 <= tip[0] < w and 0 <= tip[1] < h):
            continue
        centre = tip + rng.uniform(-roi_px / 4, roi_px / 4, 2)
        pred = segmenter.segment(image, centre)
        y0, x0, y1, x1 = roi_box(centre, roi_px, (h, w))
        p, g = pred[y0:y1, x0:x1], truth[y0:y1, x0:x1]
        sums["roi"][0] += 2 * int((p & g).sum())
        sums["roi"][1] += int(p.sum() + g.sum())
        per["roi"].append(dice(p, g))
    out: dict[str, float] = {}
    for key in ("full", "roi"):
        if per[key]:
            out[f"dice_{key}"] = sums[key][0] / max(sums[key][1], 1)
            out[f"dice_{key}_mean_frame"] = float(np.mean(per[key]))
            out[f"frames_{key}"] = len(per[key])
    return out


def _latest(ckpt_dir: Path) -> Path | None:
    found = sorted(ckpt_dir.glob("epoch_*.pt"))
    return found[-1] if found else None


def train_saunet(train: Frames, val: Frames, config: TrainConfig, out_dir: str | Path, *,
                 resume: bool = False, progress: bool = True,
                 extra_info: dict | None = None) -> dict:
    """Train, checkpoint every epoch, validate; returns the report (also written as
    ``report.json`` / ``report.md`` and, with the weights, ``saunet.pt`` / ``saunet.json``)."""
    from rich.progress import Progress

    out = Path(out_dir)
    ckpt_dir = out / "checkpoints"
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(config.threads)
    model = SAUNet(config.model)
    opt = torch.optim.Adam(model.parameters(), lr=config.lr)
    n_crops = len(train.images) * config.crops_per_frame
    steps = config.epochs * math.ceil(n_crops / config.batch_size)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=config.lr, total_steps=steps,
                                                pct_start=0.1)
    start, history, wall_before = 0, [], 0.0
    latest = _latest(ckpt_dir) if resume else None
    if latest is not None:
        state = torch.load(latest, map_location="cpu", weights_only=False)
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        start, history, wall_before = state["epoch"], state["history"], state["wall_s"]
    t0 = time.perf_counter()
    with Progress(disable=not progress, transient=False) as bar:
        task = bar.add_task("train-seg", total=steps, completed=start * steps // config.epochs)
        for epoch in range(start, config.epochs):
            rng = np.random.default_rng(np.random.SeedSequence([config.seed, epoch]))
            torch.manual_seed(config.seed * 10_007 + epoch)  # DropBlock's draws
            frames, centres = _crop_centres(train.wire_masks, train.tip_px, config, rng)
            order = rng.permutation(len(frames))
            model.train()
            losses = []
            for b in range(0, len(order), config.batch_size):
                idx = order[b:b + config.batch_size]
                x, y = _batch(train, frames[idx], centres[idx], config, rng)
                loss = _loss(model(x), y)
                opt.zero_grad()
                loss.backward()
                opt.step()
                sched.step()
                losses.append(loss.item())
                bar.update(task, advance=1, description=f"epoch {epoch + 1} loss {losses[-1]:.3f}")
            seg = GuidewireSegmenter(model=model, threads=None, roi_px=config.roi_px,
                                     threshold=config.threshold)
            scores = evaluate(seg, val, roi_px=config.roi_px, seed=config.seed, full_frame=False)
            history.append({"epoch": epoch + 1, "loss": float(np.mean(losses)), **scores})
            bar.console.print(f"epoch {epoch + 1}: loss {np.mean(losses):.4f} "
                              f"val ROI Dice {scores.get('dice_roi', float('nan')):.3f}")
            torch.save({"model": model.state_dict(), "optimizer": opt.state_dict(),
                        "scheduler": sched.state_dict(), "epoch": epoch + 1, "history": history,
                        "wall_s": wall_before + time.perf_counter() - t0},
                       ckpt_dir / f"epoch_{epoch + 1:03d}.pt")
    train_wall = wall_before + time.perf_counter() - t0
    seg = GuidewireSegmenter(model=model, threads=None, roi_px=config.roi_px,
                             threshold=config.threshold)
    final = evaluate(seg, val, roi_px=config.roi_px, seed=config.seed, full_frame=True)
    report = {"config": asdict(config), "parameters": count_parameters(model),
              "train_frames": len(train.images), "val_frames": len(val.images),
              "train_wall_s": round(train_wall, 1), "validation": final, "history": history,
              **(extra_info or {})}
    torch.save({k: v.detach().clone() for k, v in model.state_dict().items()}, out / "saunet.pt")
    write_text_atomic(out / "saunet.json", json.dumps(report, indent=1))
    write_text_atomic(out / "report.json", json.dumps(report, indent=1))
    write_text_atomic(out / "report.md", _markdown(report))
    return report


def _markdown(report: dict) -> str:
    v = report["validation"]
    lines = ["# SA-UNet guidewire segmentation: validation", "",
             f"- parameters: {report['parameters']:,}",
             f"- frames: {report['train_frames']} train, {report['val_frames']} validation",
             f"- training wall time: {report['train_wall_s']} s", "",
             "| metric | value |", "|---|---|"]
    lines += [f"| {k} | {val:.4f} |" if isinstance(val, float) else f"| {k} | {val} |"
              for k, val in v.items()]
    lines += ["", "| epoch | loss | val ROI Dice |", "|---|---|---|"]
    lines += [f"| {h['epoch']} | {h['loss']:.4f} | {h.get('dice_roi', float('nan')):.4f} |"
              for h in report["history"]]
    return "\n".join(lines) + "\n"

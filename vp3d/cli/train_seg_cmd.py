"""``vp3d train-seg``: render a labelled dataset from the simulator, train the SA-UNet on it.

The datasets are cached under ``DIR/data/`` (keyed by split, seed and size), so a rerun or
``--resume`` reuses them; checkpoints go to ``DIR/checkpoints/``, the weights to
``DIR/saunet.pt`` + ``DIR/saunet.json`` and the validation report to ``DIR/report.{json,md}``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from vp3d.errors import InputError

DEFAULT_EPOCHS = 8  # kept here, not read from TrainConfig, so `vp3d --help` imports no torch


def _dataset(out: Path, split: int, seed: int, n: int):
    from rich.progress import Progress

    from vp3d.sim.dataset import generate_dataset, load_dataset, save_dataset

    name = ("train", "val")[split]
    path = out / "data" / f"{name}_seed{seed}_n{n}.npz"
    if path.exists():
        print(f"[train-seg] reusing {path}", flush=True)
        return load_dataset(path), 0.0
    path.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with Progress() as bar:
        task = bar.add_task(f"rendering {name} frames", total=n)
        data = generate_dataset(n, split, seed, progress=lambda k: bar.update(task, completed=k))
    save_dataset(path, data)
    return data, time.perf_counter() - t0


def _run(args: argparse.Namespace) -> int:
    from vp3d.perception.train_seg import TrainConfig, train_saunet

    for name in ("train", "val", "epochs", "threads"):
        if getattr(args, name) < 1:
            raise InputError(f"must be at least 1, got {getattr(args, name)}", field=f"--{name}")
    if args.seed < 0:
        raise InputError(f"must be non-negative, got {args.seed}", field="--seed")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise InputError("exists and is not a folder", file=out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    train, train_s = _dataset(out, 0, args.seed, args.train)
    val, val_s = _dataset(out, 1, args.seed, args.val)
    config = TrainConfig(seed=args.seed, epochs=args.epochs, threads=args.threads)
    report = train_saunet(train, val, config, out, resume=args.resume, extra_info={
        "data_generation_s": {"train": round(train_s, 1), "val": round(val_s, 1)},
        "command": f"vp3d train-seg --out {args.out} --seed {args.seed} --train {args.train} "
                   f"--val {args.val} --epochs {args.epochs} --threads {args.threads}"})
    v = report["validation"]
    print(f"[train-seg] validation Dice full frame {v.get('dice_full', float('nan')):.3f}, ROI "
          f"{v.get('dice_roi', float('nan')):.3f}; {time.perf_counter() - t0:.0f} s; "
          f"-> {out / 'saunet.pt'}, {out / 'report.md'}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train-seg", help="train the SA-UNet guidewire segmenter on simulator "
                       "frames")
    p.add_argument("--out", required=True, help="output folder (data cache, checkpoints, "
                   "weights, report)")
    p.add_argument("--seed", type=int, default=0, help="run seed (data and training)")
    p.add_argument("--train", type=int, default=480, help="training frames (default 480)")
    p.add_argument("--val", type=int, default=100, help="validation frames (default 100)")
    p.add_argument("--epochs", type=int, default=DEFAULT_EPOCHS,
                   help=f"epochs (default {DEFAULT_EPOCHS})")
    p.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    p.add_argument("--resume", action="store_true", help="continue from the newest checkpoint")
    p.set_defaults(run=_run)

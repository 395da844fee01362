"""Classical per-frame perception on simulator frames: 2D vessel Dice, seg2d_ms, and guidewire tip
tracking on recorded navigation sequences; writes ``results/perception/classic.md``.

Vessels: Dice of :func:`vp3d.perception.vessels2d.segment_vessels` against the renderer's
``vessel_mask`` on the five task views of the default phantom (several noise seeds, a stand-in
wire on the route) and of held-out procedural variants (seeds disjoint from the fit's).

Tracking: the ground-truth oracle drives the PyBullet :class:`~vp3d.sim.Simulator` toward
each task's target; each oracle command is split into sub-commands of at most ``step_mm`` /
``step_deg`` and a frame is rendered after each (frames during a command, as a pulsed C-arm
gives). The tracker gets only wire masks from the pluggable ``segment(image) -> bool mask``;
the default segmenter returns the renderer's ground-truth wire mask of that image, optionally
degraded (random gaps, dilation, spurious blobs). The first-frame operator picks the candidate
nearest the true tip (as a surgeon clicks). Error: distance to ``Rendered.tip_px`` over frames
whose true tip lies in the image; frames without an estimate count as lost.

    .venv/bin/python experiments/perception_eval.py                  # all, writes classic.md
    .venv/bin/python experiments/perception_eval.py --quick          # fewer seeds
    .venv/bin/python experiments/perception_eval.py --fit            # refit the vessel weights

To rerun with another wire segmenter, call ``tracking_eval(sequences, segment=my_segmenter)``
(``my_segmenter(image float32 (H, W)) -> bool (H, W)``), e.g. the SA-UNet.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from render_frames import route_wire  # noqa: E402

from vp3d.perception import vessels2d as V  # noqa: E402
from vp3d.perception.classic_bench import bench_classic  # noqa: E402
from vp3d.perception.tracking import TipTracker, TrackerParams  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
Segmenter = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class EvalConfig:
    """Sizes and seeds of one run (saved in the report)."""

    noise_seeds: tuple[int, ...] = (0, 1, 2, 3)
    variant_seeds: tuple[int, ...] = tuple(range(2000, 2010))
    fit_seeds: tuple[int, ...] = tuple(range(1000, 1008))
    track_tasks: tuple[int, ...] = (1, 2, 3, 4, 5)
    track_seeds: tuple[int, ...] = (0, 1)
    approach_commands: int = 150
    oracle_commands: int = 60
    step_mm: float = 2.0
    step_deg: float = 10.0
    degrade_seed: int = 7
    hidden_px: float = 3.0
    behind_mm: float = 6.0
    tracker: TrackerParams = field(default_factory=TrackerParams)


# ---------------------------------------------------------------- vessel frames and fitting
def vessel_frames(phantom, seeds, rng):
    """(task, image, vessel_mask) for every task view of ``phantom`` and each background seed."""
    from vp3d.sim.fluoro import FluoroRenderer

    out = []
    for number in sorted(phantom.tasks):
        task = phantom.task(number)
        wire, _ = route_wire(phantom, task)
        for seed in seeds:
            renderer = FluoroRenderer(phantom.tree, phantom.camera(task.view), seed=seed)
            r = renderer.render(wire, rng)
            out.append((number, r.image, np.asarray(r.vessel_mask)))
    return out


def variants(seeds):
    from vp3d.phantoms.anatomy import random_params
    from vp3d.phantoms.default import generate_phantom

    return [generate_phantom(random_params(np.random.default_rng(s)), seed=s) for s in seeds]


def fit_weights(cfg: EvalConfig, samples: int = 300_000) -> tuple[float, ...]:
    """Logistic regression (Newton's method) of vessel / not vessel on the filter bank, on the
    task views of the fit variants; weights in raw feature units, bias last."""
    rng = np.random.default_rng(0)
    X, y = [], []
    for ph in variants(cfg.fit_seeds):
        for _, img, ves in vessel_frames(ph, [int(rng.integers(1 << 30))], rng):
            f = V.vessel_features(img)
            h, w = f.shape[:2]
            lab = cv2.resize(ves.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA) > 0.5
            X.append(f.reshape(-1, f.shape[-1])), y.append(lab.ravel())
    A, b = np.concatenate(X).astype(np.float64), np.concatenate(y).astype(np.float64)
    pick = rng.choice(len(A), min(samples, len(A)), replace=False)
    A, b = A[pick], b[pick]
    mu, sd = A.mean(0), A.std(0) + 1e-12
    A = np.c_[(A - mu) / sd, np.ones(len(A))]
    wts = np.zeros(A.shape[1])
    for _ in range(30):
        p = 1.0 / (1.0 + np.exp(-A @ wts))
        hess = (A * (p * (1 - p))[:, None]).T @ A + 1e-2 * np.eye(len(wts))
        wts -= np.linalg.solve(hess, A.T @ (p - b))
    raw = np.r_[wts[:-1] / sd, wts[-1] - float((wts[:-1] * mu / sd).sum())]
    return tuple(float(x) for x in np.round(raw, 5))


def dice(a: np.ndarray, b: np.ndarray) -> float:
    return float(2.0 * (a & b).sum() / max(a.sum() + b.sum(), 1))


def vessel_eval(cfg: EvalConfig):
    """Dice rows (set, task, dice, fraction of centerline points inside the mask)."""
    from vp3d.phantoms import default_phantom

    rng = np.random.default_rng(1)
    rows = []
    sets = [("default", default_phantom(), cfg.noise_seeds)]
    sets += [(f"variant {p.name.split('-')[-1]}", p, (0,)) for p in variants(cfg.variant_seeds)]
    for name, ph, seeds in sets:
        for number, img, ves in vessel_frames(ph, seeds, rng):
            seg = V.segment_vessels(img)
            c = np.round(seg.centerline_px).astype(int)
            inside = float(seg.mask[c[:, 1], c[:, 0]].mean()) if len(c) else float("nan")
            rows.append((name, number, dice(seg.mask, ves), inside))
    return rows


# ---------------------------------------------------------------- tracking sequences
@dataclass
class Sequence:
    task: int
    seed: int
    frames: list            # Rendered per frame
    error: str | None
    tip_visible: list = field(default_factory=list)   # per frame, see tip_visible()


def tip_visible(camera, wire_mm: np.ndarray, hidden_px: float, behind_mm: float) -> bool:
    """False when the tip's projection lies within ``hidden_px`` of the projection of a wire
    point more than ``behind_mm`` (arc length) behind the tip: the tip overlaps the shaft in
    the image (a J tip folded back, or the wire running along the ray), so no mask endpoint
    can be at the tip."""
    seg = np.linalg.norm(np.diff(wire_mm, axis=0), axis=1)
    back = np.concatenate([np.cumsum(seg[::-1])[::-1], [0.0]])     # arc length to the tip
    uv = camera.project(wire_mm)
    far = back > behind_mm
    if not far.any():
        return True
    # Dense enough: resample the far part at 0.5 mm so gaps between nodes do not hide overlap.
    pts = wire_mm[far]
    if len(pts) > 1:
        n = np.maximum(np.ceil(np.linalg.norm(np.diff(pts, axis=0), axis=1) / 0.5), 1).astype(int)
        t = np.concatenate([np.linspace(0, 1, k, endpoint=False) for k in n])
        i = np.repeat(np.arange(len(n)), n)
        pts = pts[i] + t[:, None] * (pts[i + 1] - pts[i])
        uv_far = camera.project(pts)
    else:
        uv_far = uv[far]
    return bool(np.min(np.linalg.norm(uv_far - uv[-1], axis=1)) > hidden_px)


def _in_view(camera, point_mm: np.ndarray, margin_px: float = 10.0) -> bool:
    u, v = camera.project(point_mm[None])[0]
    w, h = camera.size_px
    return bool(margin_px <= u <= w - 1 - margin_px and margin_px <= v <= h - 1 - margin_px)


def record_sequence(phantom, task: int, seed: int, cfg: EvalConfig) -> Sequence:
    """Oracle-driven Simulator run: whole oracle commands (no frames) until the tip is in the
    view, then ``oracle_commands`` commands with a frame after every sub-command."""
    from vp3d.sim.oracle import Oracle
    from vp3d.sim.simulator import SimulationError, Simulator

    frames, visible, error = [], [], None

    def shoot(sim) -> None:
        frames.append(sim.render())
        visible.append(tip_visible(sim.camera, sim.wire_mm, cfg.hidden_px, cfg.behind_mm))

    with Simulator(phantom, task=task, seed=seed) as sim:
        oracle = Oracle(phantom.tree, phantom.targets[phantom.task(task).target])
        try:
            for _ in range(cfg.approach_commands):
                if _in_view(sim.camera, sim.tip_mm):
                    break
                sim.command(*oracle.act(sim.tip_mm, sim.tip_direction))
            shoot(sim)
            for _ in range(cfg.oracle_commands):
                translate, rotate = oracle.act(sim.tip_mm, sim.tip_direction)
                n = max(1, int(np.ceil(max(abs(translate) / cfg.step_mm,
                                           abs(rotate) / cfg.step_deg))))
                for _ in range(n):
                    sim.command(translate / n, rotate / n)
                    shoot(sim)
        except SimulationError as exc:
            error = str(exc)
    return Sequence(task, seed, frames, error, visible)


def degrade(mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A plausible segmenter's mistakes: dilation (half the frames), 0-3 gaps of 2-4 px radius
    on the wire, 0-2 spurious blobs or short strokes anywhere."""
    m = mask.astype(np.uint8)
    if rng.random() < 0.5:
        m = cv2.dilate(m, np.ones((3, 3), np.uint8))
    on = np.argwhere(m > 0)
    for _ in range(int(rng.integers(0, 4))):
        if len(on):
            r, c = on[int(rng.integers(len(on)))]
            cv2.circle(m, (int(c), int(r)), int(rng.integers(2, 5)), 0, -1)
    h, w = m.shape
    for _ in range(int(rng.integers(0, 3))):
        p = rng.integers([0, 0], [w, h])
        if rng.random() < 0.5:
            cv2.ellipse(m, (int(p[0]), int(p[1])), (int(rng.integers(2, 6)),
                        int(rng.integers(2, 6))), float(rng.uniform(0, 180)), 0, 360, 1, -1)
        else:
            q = p + rng.integers(-12, 13, size=2)
            cv2.line(m, (int(p[0]), int(p[1])), (int(q[0]), int(q[1])), 1, 2)
    return m > 0


class TruthSegmenter:
    """``segment(image)``: the renderer's wire mask of that frame (looked up by the image
    object), degraded by :func:`degrade` when ``rng`` is given."""

    def __init__(self, sequences: list[Sequence], rng: np.random.Generator | None = None):
        self._masks = {id(r.image): r.wire_mask for s in sequences for r in s.frames}
        self.rng = rng

    def __call__(self, image: np.ndarray) -> np.ndarray:
        mask = self._masks[id(image)]
        return mask if self.rng is None else degrade(mask, self.rng)


def tracking_eval(sequences: list[Sequence], segment: Segmenter,
                  params: TrackerParams | None = None) -> dict[str, dict]:
    """Tip error statistics over frames whose true tip is in the image ("all") and over those
    where it is also visible, not overlapping the shaft ("visible", see :func:`tip_visible`).
    lost = no estimate; wrong = estimate farther than 10 px from the truth."""
    params = params or TrackerParams()
    rows, per_ms = [], []       # (visible, error or None)
    for seq in sequences:
        now: dict[str, np.ndarray] = {}

        def operator(cands, shape, now=now):
            # The scripted surgeon clicks the candidate nearest the true tip of this frame.
            return int(np.argmin(np.linalg.norm(cands - now["tip"], axis=1)))

        tracker = TipTracker(params, choose=operator)
        for k, r in enumerate(seq.frames):
            now["tip"] = r.tip_px
            mask = segment(r.image)
            t0 = time.perf_counter()
            est = tracker.update(mask)
            per_ms.append((time.perf_counter() - t0) * 1e3)
            tip = r.tip_px
            h, w = r.image.shape
            if not (np.isfinite(tip).all() and 0 <= tip[0] <= w - 1 and 0 <= tip[1] <= h - 1):
                continue
            err = None if est.tip_px is None else float(np.linalg.norm(est.tip_px - tip))
            rows.append((seq.tip_visible[k] if seq.tip_visible else True, err))
    out = {}
    for name, pick in (("all", rows), ("visible", [r for r in rows if r[0]])):
        e = np.array([x for _, x in pick if x is not None] or [np.nan])
        n = max(len(pick), 1)
        out[name] = {"frames": len(pick), "median_px": float(np.median(e)),
                     "p95_px": float(np.percentile(e, 95)), "max_px": float(np.max(e)),
                     "lost_rate": sum(x is None for _, x in pick) / n,
                     "wrong_rate": float(np.sum(e > 10.0)) / n,
                     "update_ms": float(np.median(per_ms)) if per_ms else float("nan")}
    return out


# ---------------------------------------------------------------- report
def _vessel_table(rows) -> list[str]:
    out = ["| set | frames | Dice mean | Dice min | centerline inside mask |",
           "|---|---|---|---|---|"]
    for name in ("default", "variants"):
        pick = [r for r in rows if (r[0] == "default") == (name == "default")]
        for task in sorted({r[1] for r in pick}):
            d = [r[2] for r in pick if r[1] == task]
            ins = [r[3] for r in pick if r[1] == task]
            out.append(f"| {name}, task {task} | {len(d)} | {np.mean(d):.3f} | {np.min(d):.3f} | "
                       f"{np.nanmin(ins):.3f} (min) |")
        d = [r[2] for r in pick]
        out.append(f"| **{name}, all** | {len(d)} | **{np.mean(d):.3f}** | **{np.min(d):.3f}** | |")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(ROOT / "results/perception/classic.md"))
    ap.add_argument("--quick", action="store_true", help="one noise seed, 3 variants, 1 seed")
    ap.add_argument("--fit", action="store_true", help="fit and print the vessel weights only")
    ap.add_argument("--saunet", action="store_true",
                    help="also track on the shipped SA-UNet's whole-frame masks (~0.4 s a frame)")
    args = ap.parse_args()
    cfg = EvalConfig()
    if args.quick:
        cfg = EvalConfig(noise_seeds=(0,), variant_seeds=(2000, 2001, 2002), track_seeds=(0,),
                         oracle_commands=30)
    cv2.setNumThreads(1)
    if args.fit:
        print("DEFAULT_WEIGHTS =", fit_weights(cfg))
        return
    from vp3d.phantoms import default_phantom

    t0 = time.time()
    rows = vessel_eval(cfg)
    print(f"[vessels] {len(rows)} frames in {time.time() - t0:.0f} s")
    phantom = default_phantom()
    sequences = [record_sequence(phantom, t, s, cfg) for t in cfg.track_tasks
                 for s in cfg.track_seeds]
    print(f"[record] {sum(len(s.frames) for s in sequences)} frames, {time.time() - t0:.0f} s")
    truth = tracking_eval(sequences, TruthSegmenter(sequences), cfg.tracker)
    noisy = tracking_eval(sequences, TruthSegmenter(sequences,
                                                    np.random.default_rng(cfg.degrade_seed)),
                          cfg.tracker)
    net = None
    if args.saunet:
        import torch

        from vp3d.perception.guidewire import GuidewireSegmenter

        torch.set_num_threads(1)
        segmenter = GuidewireSegmenter()
        net = tracking_eval(sequences, lambda image: segmenter.segment(image), cfg.tracker)
        print(f"[saunet] {time.time() - t0:.0f} s")
    per_task = {t: tracking_eval([s for s in sequences if s.task == t],
                                 TruthSegmenter(sequences), cfg.tracker) for t in cfg.track_tasks}
    # The five task views' frames (every 5th of each sequence), in time order.
    bench = bench_classic([[(r.image, r.wire_mask) for r in s.frames[::5]] for s in sequences])
    lines = ["# Classical perception on simulator frames", "",
             "Written by `experiments/perception_eval.py`"
             + (" --quick" if args.quick else "") + (" --saunet" if args.saunet else "")
             + ". Config:", "",
             f"```\n{asdict(cfg)}\n```", "",
             "## 2D vessel segmentation (Dice vs `vessel_mask`)", ""]
    lines += _vessel_table(rows)
    lines += ["", "## Timing (one core, `cv2.setNumThreads(1)`, median per frame, 512 x 512)", "",
              "| metric | value |", "|---|---|"]
    lines += [f"| {k} | {v['value']} {v['unit']} |" for k, v in bench.items()]
    lines += ["", "## Tip tracking on oracle-driven Simulator sequences", "",
              "Frames whose true tip lies in the image; *visible*: the tip does not overlap the "
              f"shaft in the image (no wire point more than {cfg.behind_mm} mm behind the tip "
              f"projects within {cfg.hidden_px} px of it). Where the tip overlaps the shaft no "
              "mask endpoint is at the tip, so the tracker follows the visible distal end.", "",
              "| wire mask | frames | median px | p95 px | max px | lost rate | wrong (>10 px) |",
              "|---|---|---|---|---|---|---|"]
    table = [("ground truth", truth), ("degraded", noisy)]
    if net is not None:
        table.append(("SA-UNet (shipped), whole frame", net))
    table += [(f"ground truth, task {t}", r) for t, r in per_task.items()]
    for name, res in table:
        for subset in ("all", "visible"):
            r = res[subset]
            lines.append(f"| {name}, {subset} | {r['frames']} | {r['median_px']:.2f} | "
                         f"{r['p95_px']:.2f} | {r['max_px']:.1f} | {r['lost_rate']:.3f} | "
                         f"{r['wrong_rate']:.3f} |")
    errs = [f"task {s.task} seed {s.seed}: {s.error}" for s in sequences if s.error]
    lines += ["", f"Sequences: {len(sequences)} ({', '.join(str(len(s.frames)) for s in sequences)}"
              " frames); simulator errors (sequence ends there): " + ("; ".join(errs) or "none")]
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    print(f"-> {out}  ({time.time() - t0:.0f} s)")


if __name__ == "__main__":
    main()

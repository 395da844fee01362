"""Render one synthetic fluoroscopy frame beside its ground-truth wire mask, for task 1 (AP) and
task 2 (RAO 30) of the default phantom, and write ``results/sim/frames.png``.

The wire is the PyBullet simulator's true wire after the ground-truth oracle drove it toward the
target (``--route-wire``: a stand-in on the planned route's centerline instead). Any
``wire_source`` (phantom, task) -> (wire polyline (N, 3) mm, description) can be plotted.

    .venv/bin/python experiments/render_frames.py [--out results/sim/frames.png] [--seed 0]
    .venv/bin/python experiments/render_frames.py --bench    # ms per frame, one thread
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from vp3d.phantoms import Phantom, Task, default_phantom
from vp3d.sim.fluoro import FluoroParams, FluoroRenderer

WireSource = Callable[[Phantom, Task], tuple[np.ndarray, str]]
ROOT = Path(__file__).resolve().parents[1]
DEFAULT_PARAMS = FluoroParams()


def route_wire(phantom: Phantom, task: Task) -> tuple[np.ndarray, str]:
    """The stand-in wire: the route's last 80 %, resampled at 1 mm, off the centerline by up to
    40 % of the local radius (a smooth sideways wander)."""
    tree = phantom.tree
    nodes = phantom.route(task.target)
    pts, rad = tree.points_mm[nodes], tree.radii_mm[nodes]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    keep = s >= 0.2 * s[-1]
    grid = np.arange(s[keep][0], s[-1], 1.0)
    pts = np.stack([np.interp(grid, s, pts[:, k]) for k in range(3)], 1)
    rad = np.interp(grid, s, rad)
    tangent = np.gradient(pts, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    side = np.cross(tangent, [0.3, 0.5, 0.8])
    side /= np.linalg.norm(side, axis=1, keepdims=True)
    offset = 0.4 * rad * np.sin(grid / 35.0 + 0.7)
    return pts + offset[:, None] * side, "planned route's centerline, offset (stand-in)"


def simulated_wire(phantom: Phantom, task: Task, commands: int = 120) -> tuple[np.ndarray, str]:
    """The PyBullet simulator's true wire after the ground-truth oracle drove it toward the
    task's target for up to ``commands`` commands (seed 0)."""
    from vp3d.sim.oracle import OracleParams, run_oracle
    from vp3d.sim.simulator import Simulator

    number = next(k for k, t in phantom.tasks.items() if t == task)
    with Simulator(phantom, task=number, seed=0) as sim:
        result = run_oracle(sim, phantom.targets[task.target],
                            OracleParams(max_commands=commands))
        return sim.wire_mm, (f"simulated wire (PyBullet) after {result.commands} oracle "
                             "commands")


def frames_figure(phantom: Phantom, tasks: tuple[int, ...] = (1, 2), *,
                  wire_source: WireSource = route_wire, params: FluoroParams = DEFAULT_PARAMS,
                  seed: int = 0) -> Figure:
    """Frame and wire mask of each task, one row per task."""
    fig = Figure(figsize=(10.0, 5.1 * len(tasks)), dpi=120)
    FigureCanvasAgg(fig)
    rng = np.random.default_rng(seed)
    sources = set()
    for row, number in enumerate(tasks):
        task = phantom.task(number)
        camera = phantom.camera(task.view)
        t0 = time.perf_counter()
        renderer = FluoroRenderer(phantom.tree, camera, params, seed=seed)
        setup_s = time.perf_counter() - t0
        wire, source = wire_source(phantom, task)
        sources.add(source)
        out = renderer.render(wire, rng)
        ax_img = fig.add_subplot(len(tasks), 2, 2 * row + 1)
        ax_img.imshow(out.image, cmap="gray", vmin=0, vmax=1, interpolation="nearest")
        ax_img.set_title(f"Task {number} ({task.view}): {task.target.replace('_', ' ')}\n"
                         f"synthetic frame (setup {setup_s:.2f} s)", fontsize=8)
        ax_mask = fig.add_subplot(len(tasks), 2, 2 * row + 2)
        overlay = np.zeros(out.image.shape + (3,))
        overlay[out.vessel_mask] = (0.25, 0.25, 0.3)
        overlay[out.wire_mask] = (1.0, 0.85, 0.2)
        ax_mask.imshow(overlay, interpolation="nearest")
        ax_mask.scatter(*out.tip_px, s=60, facecolors="none", edgecolors="red", lw=1.2,
                        label="tip")
        ax_mask.set_title(f"ground truth: wire mask ({int(out.wire_mask.sum())} px), lumen",
                          fontsize=8)
        ax_mask.legend(fontsize=7, loc="lower right")
        for ax in (ax_img, ax_mask):
            ax.set_xticks([])
            ax.set_yticks([])
    fig.text(0.5, 0.005, f"wire: {'; '.join(sorted(sources))}.  Camera frame (unmirrored); "
             f"{params.photons_per_px:g} photons/px, contrast {params.contrast_mu_per_mm:g}/mm.",
             ha="center", va="bottom", fontsize=7)
    fig.tight_layout(rect=(0, 0.02, 1, 1))
    return fig


def bench(phantom: Phantom, n: int = 200, n_points: int = 700) -> dict[str, float]:
    """Median ms per render (after warm-up) of each task-1/2 view, with a ``n_points`` wire, static
    and with vessel motion; OpenCV limited to one thread (pin the process to a core too)."""
    import cv2

    cv2.setNumThreads(1)
    rng = np.random.default_rng(0)
    motion = np.eye(4)
    motion[:3, 3] = (1.0, 2.0, 4.0)
    result = {}
    for number in (1, 2):
        task = phantom.task(number)
        renderer = FluoroRenderer(phantom.tree, phantom.camera(task.view))
        wire, _ = route_wire(phantom, task)
        s = np.linspace(0, len(wire) - 1, n_points)
        wire = np.stack([np.interp(s, np.arange(len(wire)), wire[:, k]) for k in range(3)], 1)
        for label, kwargs in (("static", {}),
                              ("moving", {"vessel_transform": motion, "radius_scale": 1.04})):
            times = []
            for _ in range(n + 20):
                t0 = time.perf_counter()
                renderer.render(wire, rng, **kwargs)
                times.append(time.perf_counter() - t0)
            result[f"task {number} {task.view} {label}"] = 1e3 * float(np.median(times[20:]))
    return result


def main(argv: list[str] | None = None) -> Path:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "results" / "sim" / "frames.png")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--bench", action="store_true", help="print ms per frame and exit")
    parser.add_argument("--route-wire", action="store_true",
                        help="draw a stand-in wire on the route instead of the simulator's")
    args = parser.parse_args(argv)
    if args.bench:
        for name, ms in bench(default_phantom()).items():
            print(f"{name}: {ms:.2f} ms/frame (median of 200)")
        return args.out
    args.out.parent.mkdir(parents=True, exist_ok=True)
    parser_wire = route_wire if args.route_wire else simulated_wire
    frames_figure(default_phantom(), seed=args.seed, wire_source=parser_wire).savefig(
        args.out, format="png")
    print(f"wrote {args.out}")
    return args.out


if __name__ == "__main__":
    main()

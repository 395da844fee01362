"""The picture behind ``vp3d phantom show``: the tree in 3D and its projection in each task view.

Uses matplotlib's object API with the Agg canvas (no pyplot, no global backend switch), so it is
safe in libraries, tests and headless machines.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure

from vp3d.phantoms.overlap import false_intersections
from vp3d.phantoms.phantom import Phantom

__all__ = ["phantom_figure", "save_phantom_figure"]

_ROUTE_NEAR_MM = 15.0


def _segments(phantom: Phantom) -> tuple[np.ndarray, np.ndarray]:
    tree = phantom.tree
    child = np.flatnonzero(tree.parents >= 0)
    return np.stack([tree.parents[child], child], axis=1), tree.radii_mm[child]


def phantom_figure(phantom: Phantom) -> Figure:
    """A figure: the 3D tree (entry, targets) and one panel per task view with the route, the
    target, and the false intersections near the route circled."""
    tree = phantom.tree
    pts = tree.points_mm
    edges, radii = _segments(phantom)
    n_tasks = max(len(phantom.tasks), 1)
    cols = min(n_tasks, 3)
    rows = int(np.ceil(n_tasks / cols))
    fig = Figure(figsize=(4.2 * cols + 5.0, 4.4 * rows), dpi=110)
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(rows, cols + 1, width_ratios=[1.25] + [1.0] * cols)

    ax3d = fig.add_subplot(grid[:, 0], projection="3d")
    for (a, b), r in zip(edges, radii):
        ax3d.plot(*pts[[a, b]].T, color="firebrick", lw=0.4 + 0.35 * r, solid_capstyle="round")
    ax3d.scatter(*phantom.entry.point_mm, color="green", s=40, label="entry")
    for name, point in phantom.targets.items():
        ax3d.scatter(*point, color="navy", s=14)
        ax3d.text(*point, " " + name.replace("_", " "), fontsize=6)
    span = np.ptp(pts, axis=0)
    ax3d.set_box_aspect(np.maximum(span / span.max(), 0.35))
    ax3d.view_init(elev=10, azim=-70)
    ax3d.set_xlabel("x (L, mm)", fontsize=7)
    ax3d.set_ylabel("y (P, mm)", fontsize=7)
    ax3d.set_zlabel("z (S, mm)", fontsize=7)
    ax3d.tick_params(labelsize=6)
    ax3d.set_title(f"{phantom.name}: {len(tree)} nodes, {tree.n_branches} branches", fontsize=9)
    ax3d.legend(fontsize=7, loc="upper left")

    for k, (number, task) in enumerate(sorted(phantom.tasks.items())):
        ax = fig.add_subplot(grid[k // cols, 1 + k % cols])
        view = phantom.views[task.view]
        cam = view.camera()
        uv = cam.project(pts)
        depth = cam.depth_mm(pts)
        f = cam.K[0, 0]
        widths = 2 * radii * f / depth[edges[:, 1]] * 72 / fig.dpi * 0.55
        ax.add_collection(LineCollection(uv[edges], linewidths=widths, colors="0.35",
                                         capstyle="round", alpha=0.75))
        route = phantom.route(task.target)
        ax.plot(*uv[route].T, color="orange", lw=1.2, label="route")
        target_uv = cam.project(phantom.targets[task.target][None])[0]
        ax.scatter(*target_uv, marker="*", s=90, color="navy", zorder=5, label="target")
        near = np.flatnonzero(tree.on_path(pts, route, _ROUTE_NEAR_MM))
        crossings = false_intersections(tree, cam, nodes=near)
        for fi in crossings:
            ax.scatter(*fi.pixel, s=160, facecolors="none", edgecolors="red", lw=1.4, zorder=6)
        ax.scatter([], [], s=60, facecolors="none", edgecolors="red",
                   label=f"false intersection ({len(crossings)})")
        w, h = cam.size_px
        ax.set_xlim(-0.5, w - 0.5)
        ax.set_ylim(h - 0.5, -0.5)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
        lao = f"{'LAO' if view.primary_deg >= 0 else 'RAO'} {abs(view.primary_deg):g}"
        cran = f"{'CRAN' if view.secondary_deg >= 0 else 'CAUD'} {abs(view.secondary_deg):g}"
        ax.set_title(f"Task {number}: {task.target.replace('_', ' ')}\n{lao}, {cran}", fontsize=8)
        ax.legend(fontsize=6, loc="lower right")
    fig.tight_layout()
    return fig


def save_phantom_figure(phantom: Phantom, out: str | Path) -> Path:
    """Write the phantom figure as a PNG (written to a temporary name, then renamed)."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp.png")
    try:
        phantom_figure(phantom).savefig(tmp, format="png")
        tmp.replace(out)
    finally:
        tmp.unlink(missing_ok=True)
    return out

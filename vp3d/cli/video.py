"""Episode videos like the paper's Figure 5: the X-ray frame with the tracked tip (red) and the
planned route, beside a 3D view of the tree with the route, the estimated tip and (in
simulation) the true tip. GIF through imageio, MP4 through OpenCV's FFmpeg writer."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from vp3d.errors import InputError

__all__ = ["VideoWriter", "check_video_path"]

SUFFIXES = (".gif", ".mp4")


def check_video_path(path: str | os.PathLike) -> Path:
    """InputError naming ``--video`` unless the suffix is .gif or .mp4 and the folder exists."""
    p = Path(path)
    if p.suffix.lower() not in SUFFIXES:
        raise InputError("must end in .gif or .mp4", field="--video")
    if not p.parent.exists():
        raise InputError(f"folder {p.parent} does not exist", field="--video")
    return p


class VideoWriter:
    """Collects one panel image per loop; :meth:`save` writes the file atomically."""

    def __init__(self, path: str | os.PathLike, tree, camera, route_nodes, target_mm,
                 *, fps: float = 6.0, every: int = 1):
        import matplotlib

        matplotlib.use("Agg")
        self.path, self.fps, self.every = check_video_path(path), fps, max(1, every)
        self.tree, self.camera = tree, camera
        self.route = np.asarray(route_nodes, int)
        self.target_mm = np.asarray(target_mm, float)
        self.images: list[np.ndarray] = []
        self._route_px = camera.project(tree.points_mm[self.route])
        self._truth: list[np.ndarray] = []
        self._est: list[np.ndarray] = []

    def add(self, k: int, image: np.ndarray, tip_px, estimated_mm, truth_mm) -> None:
        if estimated_mm is not None:
            self._est.append(np.asarray(estimated_mm, float))
        if truth_mm is not None:
            self._truth.append(np.asarray(truth_mm, float))
        if k % self.every:
            return
        self.images.append(self._panel(k, image, tip_px))

    def _panel(self, k: int, image: np.ndarray, tip_px) -> np.ndarray:
        import matplotlib.pyplot as plt

        fig = plt.figure(figsize=(8.0, 4.0), dpi=80)
        ax = fig.add_subplot(1, 2, 1)
        ax.imshow(image, cmap="gray")
        ax.plot(self._route_px[:, 0], self._route_px[:, 1], "-", color="orange", lw=1,
                alpha=0.8, label="route")
        if tip_px is not None:
            ax.plot(tip_px[0], tip_px[1], "o", ms=6, mfc="none", mec="red", mew=2,
                    label="tracked tip")
        h, w = image.shape
        ax.set_xlim(-0.5, w - 0.5)
        ax.set_ylim(h - 0.5, -0.5)
        ax.set_axis_off()
        ax.set_title(f"loop {k}: X-ray frame", fontsize=9)
        ax.legend(loc="lower left", fontsize=6, frameon=False, labelcolor="white")
        ax3 = fig.add_subplot(1, 2, 2, projection="3d")
        pts = self.tree.points_mm
        ax3.scatter(pts[:, 0], pts[:, 1], pts[:, 2], s=0.3, c="0.7")
        r = pts[self.route]
        ax3.plot(r[:, 0], r[:, 1], r[:, 2], "-", color="orange", lw=1.5)
        ax3.scatter(*self.target_mm, marker="*", s=60, c="gold", edgecolors="k")
        if self._truth:
            t = np.array(self._truth)
            ax3.plot(t[:, 0], t[:, 1], t[:, 2], "-", color="tab:green", lw=0.8)
            ax3.scatter(*t[-1], s=20, c="tab:green", label="true tip")
        if self._est:
            e = np.array(self._est)
            ax3.scatter(*e[-1], s=20, c="red", label="estimated tip")
        centre = self.target_mm
        half = 90.0
        ax3.set_xlim(centre[0] - half, centre[0] + half)
        ax3.set_ylim(centre[1] - half, centre[1] + half)
        ax3.set_zlim(centre[2] - half, centre[2] + half)
        ax3.view_init(elev=10, azim=-90)
        ax3.set_axis_off()
        ax3.set_title("3D: route, estimated (red) and true (green) tip", fontsize=9)
        fig.tight_layout()
        fig.canvas.draw()
        rgb = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
        plt.close(fig)
        return rgb

    def save(self) -> Path:
        if not self.images:
            raise ValueError("no frames to write")
        tmp = self.path.with_name(f".{self.path.stem}.{os.getpid()}.tmp{self.path.suffix}")
        if self.path.suffix.lower() == ".gif":
            import imageio.v2 as imageio

            imageio.mimsave(tmp, self.images, duration=1.0 / self.fps, loop=0)
        else:
            import cv2

            h, w = self.images[0].shape[:2]
            writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), self.fps, (w, h))
            if not writer.isOpened():
                raise InputError("OpenCV cannot write MP4 here; use a .gif", field="--video")
            for img in self.images:
                writer.write(img[..., ::-1])
            writer.release()
        tmp.replace(self.path)
        return self.path

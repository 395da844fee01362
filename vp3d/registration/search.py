"""Coarse global start of a cold registration: rotation hypotheses x FFT translation search.

The kernel objective as a function of an image shift is the cross-correlation of the blurred 2D
points with the projected 3D points, so every shift within ``search_px`` is scored at once by
one FFT per hypothesis. The hypotheses are rotations about the camera axes through the centroid
of the points in view (out-of-plane rotations are where a local search gets stuck: they change
the projection little at first order and put the wrong vessels side by side).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.ndimage import gaussian_filter

from vp3d.geometry import se3

__all__ = ["ShiftSearch", "rotation_hypotheses"]

Arr = NDArray[np.float64]


class ShiftSearch:
    """The blurred 2D points on a ``cell_px`` grid padded by ``search_px``, ready to score
    projected point sets over all shifts (``best``)."""

    def __init__(self, q: Arr, w: Arr, size_px: tuple[int, int], search_px: float,
                 sigma_px: float, cell_px: float):
        g = float(cell_px)
        W, H = size_px
        self.g = g
        self.pad = int(np.ceil(search_px / g))
        self.nu = int(np.ceil(W / g)) + 2 * self.pad
        self.nv = int(np.ceil(H / g)) + 2 * self.pad
        A = np.zeros((self.nv, self.nu))
        qc = np.floor(q / g).astype(np.int64) + self.pad
        ok = (qc[:, 0] >= 0) & (qc[:, 0] < self.nu) & (qc[:, 1] >= 0) & (qc[:, 1] < self.nv)
        np.add.at(A, (qc[ok, 1], qc[ok, 0]), w[ok])
        A = gaussian_filter(A, sigma_px / g, mode="constant")
        self.FA = np.fft.rfft2(A)
        su = np.fft.fftfreq(self.nu, 1.0 / self.nu)
        sv = np.fft.fftfreq(self.nv, 1.0 / self.nv)
        self.su, self.sv = su, sv
        self.allowed = (np.abs(sv)[:, None] <= self.pad) & (np.abs(su)[None, :] <= self.pad)

    def best(self, uv: Arr) -> tuple[Arr, float]:
        """The image shift (2,) px that maximises the correlation of the projected points
        ``uv`` (n, 2) with the blurred 2D points, and that maximum."""
        cells = np.floor(uv / self.g).astype(np.int64) + self.pad
        ok = (cells[:, 0] >= 0) & (cells[:, 0] < self.nu) & (cells[:, 1] >= 0) \
            & (cells[:, 1] < self.nv)
        B = np.zeros((self.nv, self.nu))
        np.add.at(B, (cells[ok, 1], cells[ok, 0]), 1.0)
        C = np.fft.irfft2(self.FA * np.conj(np.fft.rfft2(B)), s=B.shape)
        C = np.where(self.allowed, C, -np.inf)
        iv, iu = np.unravel_index(int(np.argmax(C)), C.shape)
        return np.array([self.su[iu], self.sv[iv]]) * self.g, float(C[iv, iu])


def rotation_hypotheses(RA: Arr, centre_mm: Arr, step_deg: float, in_plane_deg: float
                        ) -> list[Arr]:
    """Rotations (4, 4, CT frame) about ``centre_mm``: out-of-plane about the camera x and y
    axes in {-step, 0, step} deg, times in-plane about the camera z axis in {-in_plane, 0,
    in_plane} deg (the identity first). ``RA``: the CT-to-camera rotation."""
    out = [np.eye(4)]
    C = se3.from_rt(np.eye(3), centre_mm)
    Ci = se3.from_rt(np.eye(3), -centre_mm)
    steps = (0.0, -step_deg, step_deg)
    planes = (0.0, -in_plane_deg, in_plane_deg) if in_plane_deg > 0 else (0.0,)
    for ax in steps:
        for ay in steps:
            for az in planes:
                if ax == ay == az == 0.0:
                    continue
                w_cam = np.radians([ax, ay, az])
                R = se3.exp(np.concatenate([np.zeros(3), RA.T @ w_cam]))
                out.append(C @ R @ Ci)
    return out

"""Synthetic registration cases with known answers (for tests, benchmarks and experiments).

A case: the tree moved by a known rigid ``T_true`` (about the centroid of the part in view) and
deformed by known displacements, projected and densified to ~1 px spacing, with pixel noise,
clutter points, and a collimated view (a sub-window of the detector) that shows only part of
the tree. Pure functions of their inputs and a ``numpy`` Generator.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from vp3d.geometry import Camera, se3

__all__ = ["Case", "crop_camera", "densified_projection", "make_case", "random_rigid",
           "curve_distance_px", "image_disagreement_px", "reprojection_error_px",
           "smooth_field"]

Arr = NDArray[np.float64]


def crop_camera(camera: Camera, u0: int, v0: int, width_px: int, height_px: int) -> Camera:
    """The camera of the detector window with top-left pixel ``(u0, v0)`` (collimation)."""
    K = np.array(camera.K)
    K[0, 2] -= u0
    K[1, 2] -= v0
    return Camera(K=K, world_to_cam=camera.world_to_cam, size_px=(width_px, height_px),
                  ct_to_world=camera.ct_to_world)


def densified_projection(points_mm: Arr, parents: NDArray[np.int64], camera: Camera,
                         spacing_px: float = 1.0) -> Arr:
    """Pixels along every projected centerline edge, about ``spacing_px`` apart, inside the
    image (the ideal 2D centerline)."""
    uv = camera.project(points_mm)
    child = np.flatnonzero(parents >= 0)
    a, b = uv[parents[child]], uv[child]
    good = np.isfinite(a).all(1) & np.isfinite(b).all(1)
    a, b = a[good], b[good]
    n = np.maximum(np.ceil(np.linalg.norm(b - a, axis=1) / spacing_px).astype(int), 1)
    t = np.concatenate([np.arange(k) / k for k in n]) if len(n) else np.zeros(0)
    rep = np.repeat(np.arange(len(a)), n)
    out = a[rep] + t[:, None] * (b - a)[rep]
    return out[camera.in_image(out)]


def random_rigid(rng: np.random.Generator, max_mm: float, max_deg: float, centre_mm: Arr) -> Arr:
    """A rigid transform: each translation component uniform in ±``max_mm``, each rotation
    vector component uniform in ±``max_deg``, rotating about ``centre_mm``."""
    t = rng.uniform(-max_mm, max_mm, 3)
    w = np.radians(rng.uniform(-max_deg, max_deg, 3))
    R = se3.exp(np.concatenate([np.zeros(3), w]))[:3, :3]
    return se3.from_rt(R, centre_mm - R @ centre_mm + t)


def smooth_field(points_mm: Arr, rng: np.random.Generator, amplitude_mm: float,
                 length_mm: float = 40.0, n_centres: int = 8,
                 within: NDArray[np.bool_] | None = None) -> Arr:
    """A smooth random displacement field (N, 3): Gaussian bumps of width ``length_mm`` at
    random centres near the points, scaled so the largest displacement is ``amplitude_mm``.
    ``within`` (N,) bool: draw the centres among those points only and take the largest
    displacement over them (the field still covers every point)."""
    sel = within if within is not None and within.any() else slice(None)
    pool = points_mm[sel]
    centres = pool[rng.integers(0, len(pool), n_centres)]
    vec = rng.normal(size=(n_centres, 3))
    d2 = ((points_mm[:, None, :] - centres[None]) ** 2).sum(-1)
    field = np.exp(-d2 / (2 * length_mm**2)) @ vec
    peak = float(np.linalg.norm(field[sel], axis=1).max())
    return field * (amplitude_mm / max(peak, 1e-12))


@dataclass(frozen=True, eq=False)
class Case:
    """One registration problem: feed ``points_px`` and ``camera`` to ``register``; the answer
    is ``T_true`` and ``displacements_true_mm`` (registered = T_true (p + r_true))."""

    camera: Camera
    points_px: Arr
    T_true: Arr
    displacements_true_mm: Arr
    visible_fraction: float


def _shown_fraction(camera: Camera, window: Camera, moved: Arr) -> float:
    """The share of the nodes ``moved`` has on ``camera``'s detector that ``window`` shows."""
    n_full = int(camera.in_image(camera.project(moved)).sum())
    return float(window.in_image(window.project(moved)).sum() / max(n_full, 1))


def _window(camera: Camera, moved: Arr, rng: np.random.Generator,
            max_visible_fraction: float) -> tuple[Camera, float]:
    """A square detector window (at least 128 px) that shows 30 % to ``max_visible_fraction``
    of the nodes ``moved`` has in the full view (the full detector when none is found in 200
    draws, or when ``max_visible_fraction`` is 1), and the fraction it shows."""
    uv = camera.project(moved)
    vis = camera.in_image(uv)
    W, H = camera.size_px
    if max_visible_fraction < 1.0 and vis.any():
        for _ in range(200):
            size = int(rng.integers(128, max(W, H) // 4 * 3))
            pick = uv[vis][rng.integers(vis.sum())]
            u0 = int(np.clip(pick[0] - size / 2, 0, W - size))
            v0 = int(np.clip(pick[1] - size / 2, 0, H - size))
            cam_try = crop_camera(camera, u0, v0, size, size)
            f = _shown_fraction(camera, cam_try, moved)
            if 0.3 <= f <= max_visible_fraction:
                return cam_try, f
    return camera, 1.0


def make_case(points_mm: Arr, parents: NDArray[np.int64], camera: Camera,
              rng: np.random.Generator, *, max_mm: float = 10.0, max_deg: float = 10.0,
              noise_px: float = 0.5, outlier_fraction: float = 0.3,
              max_visible_fraction: float = 0.6, deform_mm: float = 0.0,
              deform_length_mm: float = 40.0, deform_in_view: bool = False) -> Case:
    """A case in ``camera``'s view: a random rigid motion (``max_mm``, ``max_deg``), an optional
    smooth deformation of peak ``deform_mm``, noise, ``outlier_fraction`` of the 2D points as
    clutter (half scattered points, half short random curves), and a window of the detector
    (at least 128 px wide) that holds at most ``max_visible_fraction`` of the tree nodes in
    the full view at the true pose. ``deform_in_view``: the window is chosen first (on the
    rigidly moved tree) and the deformation's bumps are centred on the nodes it shows, its
    peak ``deform_mm`` reached among them (window and deformation drawn again, up to 20
    times, until the deformed tree still shows 30 % to ``max_visible_fraction`` in it);
    otherwise the bumps lie anywhere on the tree and the window (chosen on the deformed tree)
    may show little of the deformation."""
    uv0 = camera.project(points_mm)
    full = camera.in_image(uv0)
    centre = points_mm[full].mean(axis=0) if full.any() else points_mm.mean(axis=0)
    T = random_rigid(rng, max_mm, max_deg, centre)
    late = deform_mm > 0 and deform_in_view
    r = smooth_field(points_mm, rng, deform_mm, deform_length_mm) \
        if deform_mm > 0 and not late else np.zeros_like(points_mm)
    moved = se3.transform_points(T, points_mm + r)
    cam, frac = _window(camera, moved, rng, max_visible_fraction)
    if late:
        rigid = moved
        for attempt in range(20):
            shown = cam.in_image(cam.project(rigid))
            r = smooth_field(points_mm, rng, deform_mm, deform_length_mm, within=shown)
            moved = se3.transform_points(T, points_mm + r)
            frac = _shown_fraction(camera, cam, moved)
            # The deformation moves nodes across the window's edge: another window until the
            # deformed tree still shows 30 % to max_visible_fraction (the last try stands).
            if 0.3 <= frac <= max_visible_fraction or max_visible_fraction >= 1.0 \
                    or attempt == 19:
                break
            cam, frac = _window(camera, rigid, rng, max_visible_fraction)
    q = densified_projection(moved, parents, cam)
    q = q + rng.normal(0.0, noise_px, q.shape)
    n_out = int(round(len(q) * outlier_fraction / max(1.0 - outlier_fraction, 1e-9)))
    w, h = cam.size_px
    scattered = rng.uniform([0, 0], [w - 1, h - 1], (n_out // 2, 2))
    curves = []
    remaining = n_out - len(scattered)
    while remaining > 0:
        n = min(remaining, int(rng.integers(20, 60)))
        start = rng.uniform([0, 0], [w - 1, h - 1])
        heading = rng.uniform(0, 2 * np.pi) + np.cumsum(rng.normal(0, 0.08, n))
        curves.append(start + np.cumsum(np.stack([np.cos(heading), np.sin(heading)], 1), 0))
        remaining -= n
    clutter = np.concatenate([scattered] + curves) if curves else scattered
    clutter = clutter[cam.in_image(clutter)]
    pts = np.concatenate([q, clutter])
    pts = pts[rng.permutation(len(pts))]
    return Case(camera=cam, points_px=pts, T_true=T, displacements_true_mm=r,
                visible_fraction=frac)


def reprojection_error_px(camera: Camera, points_mm: Arr, transform: Arr, displacements_mm: Arr,
                          case: Case) -> float:
    """Mean image distance between the estimated and the true registered centerline, over the
    nodes in ``camera``'s view at the true pose."""
    true_uv = camera.project(se3.transform_points(case.T_true,
                                                  points_mm + case.displacements_true_mm))
    est_uv = camera.project(se3.transform_points(transform, points_mm + displacements_mm))
    m = camera.in_image(true_uv)
    if not m.any():
        return float("nan")
    return float(np.linalg.norm(est_uv[m] - true_uv[m], axis=1).mean())


def curve_distance_px(camera: Camera, points_mm: Arr, parents: NDArray[np.int64],
                      transform: Arr, displacements_mm: Arr, case: Case) -> float:
    """Mean distance from each estimated projected node (in view at the true pose) to the true
    projected centerline (densified to 0.2 px): the correspondence-free reprojection error,
    blind to sliding along a vessel, which a single view of a curve cannot observe."""
    true_mm = se3.transform_points(case.T_true, points_mm + case.displacements_true_mm)
    true_uv = camera.project(true_mm)
    m = camera.in_image(true_uv)
    if not m.any():
        return float("nan")
    from scipy.spatial import cKDTree

    curve = densified_projection(true_mm, parents, camera, spacing_px=0.2)
    est_uv = camera.project(se3.transform_points(transform, points_mm + displacements_mm))[m]
    d, _ = cKDTree(curve).query(np.where(np.isfinite(est_uv), est_uv, 1e9))
    return float(np.mean(np.minimum(d, 1e3)))


def image_disagreement_px(camera: Camera, points_mm: Arr, parents: NDArray[np.int64],
                          transform: Arr, displacements_mm: Arr, case: Case,
                          percentile: float = 99.0) -> float:
    """How far the estimated and the true projected centerlines (densified to 0.2 px, inside
    ``camera``'s image) lie from each other: the ``percentile`` of the distances from each to
    the other, both ways. Where this is within the 2D noise while
    :func:`reprojection_error_px` is not, the two poses draw the same picture: the error is a
    motion along the vessels seen (a rotation or slide that maps the visible curves onto
    themselves) that no method can observe in this view."""
    from scipy.spatial import cKDTree

    w, h = camera.size_px

    def curve(T: Arr, r: Arr) -> Arr:
        q = densified_projection(se3.transform_points(T, points_mm + r), parents, camera,
                                 spacing_px=0.2)
        return q[(q[:, 0] >= 0) & (q[:, 1] >= 0) & (q[:, 0] < w) & (q[:, 1] < h)]

    est = curve(transform, displacements_mm)
    true = curve(case.T_true, case.displacements_true_mm)
    if len(est) == 0 or len(true) == 0:
        return float("inf")
    d = np.concatenate([cKDTree(true).query(est)[0], cKDTree(est).query(true)[0]])
    return float(np.percentile(d, percentile))

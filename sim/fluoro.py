"""Synthetic fluoroscopy: an X-ray frame of contrast-filled vessels and a radiopaque guidewire.

The static anatomy is precomputed once per camera: the *contrast path length* (mm of lumen along
each pixel's ray, the exact union of the tree's tubes) and a smooth, seeded background (soft
tissue and a spine-like column). A frame then adds the wire (Beer-Lambert over its chord, drawn
only near the wire) and runs the detector chain: ``I = exp(-(mu_c L + mu_w L_w + B))``, scatter,
photon and read noise, blur, gamma, clip. All randomness of a frame comes from the ``rng`` passed
to :meth:`FluoroRenderer.render`.

Approximations (the rest is exact ray geometry at pixel centres):

* Tubes: each edge is a cylinder of the mean radius of its two nodes, cut by planes that bisect
  the bends at its nodes (so a curved vessel is tiled without gaps or overlaps); vessel ends,
  bifurcations and bends over 30 degrees add a sphere (round caps, no gaps). Overlaps (junctions,
  crossings, a vessel folding onto itself in the image) are resolved by the union of the ray
  intervals, so nothing is counted twice and vessels at different depths add up.
* Vessel motion: a moved frame warps the precomputed path-length image by the homography that the
  rigid motion induces on the fronto-parallel plane at the vessels' mean depth, and scales it by
  ``radius_scale``. Parallax is ignored (a 5 mm shift is off by ~1 px for vessels 50 mm from the
  mean depth), and so is the widening of the outline by ``(scale - 1) r`` (at 5 %, 0.17 px per mm
  of radius; the total contrast comes out ~(scale - 1) low); the vessel mask is warped, not
  widened. Against an exact re-render (3 mm, 3 degrees, +5 %) the L1 error is ~7 %.
* Wire: its chord across the projected width is averaged over each pixel (anti-aliased), grows
  with the wire's inclination to the ray (capped at 4x), and is the max, not the sum, where the
  wire crosses itself; parts nearer than 100 mm to the source are not drawn.
* Photon noise is Gaussian with variance ``I / photons_per_px`` (the normal limit of Poisson;
  exact Poisson where fewer than 30 photons are expected), drawn with the read noise in one
  normal draw (the sum of two independent normals). Scatter is blurred on a downsampled image (it
  is very low frequency).
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, fields

import cv2
import numpy as np

from vp3d.geometry import Camera
from vp3d.tree import VesselTree

__all__ = ["FluoroParams", "Rendered", "FluoroRenderer", "path_length_image"]

_CHUNK = 1 << 21          # pixel-primitive pairs evaluated per numpy pass (memory bound)
_BEND_SPHERE_COS = np.cos(np.radians(30.0))
_POISSON_BELOW = 30.0     # expected photons below which the noise is drawn exactly
_NEAR_MM = 100.0          # wire parts nearer the source are not drawn (no patient is there)
_MAY_BE_ZERO = ("contrast_mu_per_mm", "wire_mu_per_mm", "background_strength", "read_noise",
                "scatter_fraction", "blur_sigma_px")


@dataclass(frozen=True)
class FluoroParams:
    """Imaging parameters (attenuations per mm of path; image quantities in normalised units)."""

    contrast_mu_per_mm: float = 0.03   # /mm, contrast-filled lumen (a 32 mm aorta passes ~38 %)
    wire_mu_per_mm: float = 0.8        # /mm, nitinol guidewire (a platinum marker is ~5 /mm)
    wire_diameter_mm: float = 0.89     # mm, a 0.035 inch wire
    background_strength: float = 0.9   # optical density (-ln I) of the densest background
    photons_per_px: float = 2000.0     # photons per pixel when unattenuated; inf = no photon noise
    read_noise: float = 0.004          # std of the detector read noise, normalised intensity
    scatter_sigma_px: float = 40.0     # px, width of the scatter kernel
    scatter_fraction: float = 0.25     # scatter-to-primary ratio of a flat field
    blur_sigma_px: float = 0.7         # px, detector blur (applied after the noise)
    gamma: float = 1.0                 # output = signal ** gamma (1 = linear)
    size_px: int = 512                 # image width and height, px (must match the camera)

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, (int, float)) and (v > 0 or (v == 0 and f.name in _MAY_BE_ZERO))
                    and (np.isfinite(v) or f.name == "photons_per_px")
                    and (f.name != "size_px" or isinstance(v, int))):
                raise ValueError(f"FluoroParams.{f.name} must be a positive finite number (zero "
                                 f"allowed for {', '.join(_MAY_BE_ZERO)}), got {v!r}")


@dataclass(frozen=True, eq=False)
class Rendered:
    """One rendered frame and its ground truth (all arrays (H, W) unless noted)."""

    image: np.ndarray         # float32 in [0, 1], bright = unattenuated, as a detector reads
    wire_mask: np.ndarray     # bool, pixels the wire covers (projected width, at least 1 px)
    tip_px: np.ndarray        # (2,) (u, v) of the wire's last point; NaN behind the source
    vessel_mask: np.ndarray   # bool, the projected lumen (read-only)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def _boxes(lo: np.ndarray, hi: np.ndarray, K: np.ndarray, w: int, h: int) -> np.ndarray:
    """Integer pixel boxes (n, 4) = u0, v0, u1, v1 (exclusive) covering the projected 3D AABBs."""
    corners = np.stack([np.where(np.array(m, bool), hi, lo) for m in np.ndindex(2, 2, 2)], 1)
    z = np.maximum(corners[..., 2], 1e-6)
    u = corners[..., 0] / z * K[0, 0] + K[0, 2]
    v = corners[..., 1] / z * K[1, 1] + K[1, 2]
    box = np.stack([np.floor(u.min(1)), np.floor(v.min(1)), np.ceil(u.max(1)) + 1,
                    np.ceil(v.max(1)) + 1], 1)
    box = np.clip(box, 0, [w, h, w, h]).astype(np.int64)
    box[lo[:, 2] <= 1.0] = 0          # reaches behind the source: not imaged
    return box


def _pairs(box: np.ndarray, K: np.ndarray, w: int):
    """Chunks of (primitive index, flat pixel index, unit ray (M, 3)) over the boxes' pixels."""
    bw, bh = box[:, 2] - box[:, 0], box[:, 3] - box[:, 1]
    size = np.where((bw > 0) & (bh > 0), bw * bh, 0)
    ends = np.cumsum(size)
    start = 0
    while start < len(box):
        stop = max(int(np.searchsorted(ends, ends[start] - size[start] + _CHUNK, "right")),
                   start + 1)
        sizes = size[start:stop]
        prim = np.repeat(np.arange(start, stop), sizes)
        local = np.arange(len(prim)) - np.repeat(np.cumsum(sizes) - sizes, sizes)
        u = box[prim, 0] + local % bw[prim]
        v = box[prim, 1] + local // bw[prim]
        ray = _unit(np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1],
                              np.ones(len(u))], 1))
        yield prim, v * w + u, ray
        start = stop


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", a, b)


def path_length_image(points_cam: np.ndarray, parents: np.ndarray, radii_mm: np.ndarray,
                      K: np.ndarray, size_px: tuple[int, int]) -> tuple[np.ndarray, float]:
    """Length (mm) of each pixel ray's path through the union of the tree's tubes, float32 (H, W),
    and the path-weighted mean depth (mm) of the lumen. Points are in camera coordinates (source
    at the origin, z along the central ray), ``K`` the intrinsics, ``size_px`` (width, height)."""
    P, par, R = np.asarray(points_cam, float), np.asarray(parents), np.asarray(radii_mm, float)
    w, h = size_px
    child = np.flatnonzero(par >= 0)
    a, b = P[par[child]], P[child]
    axis = _unit(b - a)
    r = 0.5 * (R[par[child]] + R[child])
    n_children = np.bincount(par[child], minlength=len(P))
    in_dir = np.zeros_like(P)
    in_dir[child] = axis
    out_dir = in_dir.copy()
    single = n_children == 1
    out_dir[par[child][single[par[child]]]] = axis[single[par[child]]]
    bisect = _unit(in_dir + out_dir)   # bisector of the bend at nodes with one parent, one child
    smooth = single & (par >= 0) & (np.linalg.norm(in_dir + out_dir, axis=1) > 1e-6)
    n0 = np.where(smooth[par[child]][:, None], bisect[par[child]], axis)
    n1 = np.where(smooth[child][:, None], bisect[child], axis)
    bend = single & (par >= 0) & (_dot(in_dir, out_dir) < _BEND_SPHERE_COS)
    sph = np.flatnonzero((n_children != 1) | (par < 0) | bend)   # ends, forks, sharp bends

    # Cylinder pieces lie in the convex hull of their end ellipses, each inside a disk of radius
    # r / cos(tilt) in its cutting plane.
    e0 = (r / np.maximum(np.abs(_dot(n0, axis)), 0.3))[:, None] * np.sqrt(np.clip(1 - n0**2, 0, 1))
    e1 = (r / np.maximum(np.abs(_dot(n1, axis)), 0.3))[:, None] * np.sqrt(np.clip(1 - n1**2, 0, 1))
    cyl_box = _boxes(np.minimum(a - e0, b - e1), np.maximum(a + e0, b + e1), K, w, h)
    qw, a_n0, b_n1 = -_dot(a, axis), _dot(a, n0), _dot(b, n1)
    c_cyl = _dot(a, a) - qw**2 - r**2
    pix, t0, t1 = [], [], []
    for prim, flat, ray in _pairs(cyl_box, K, w):
        dw, dq = _dot(ray, axis[prim]), -_dot(ray, a[prim])
        A = np.maximum(1 - dw**2, 1e-12)
        B = 2 * (dq - qw[prim] * dw)
        disc = B**2 - 4 * A * c_cyl[prim]
        root = np.sqrt(np.maximum(disc, 0))
        lo, hi = (-B - root) / (2 * A), (-B + root) / (2 * A)
        with np.errstate(divide="ignore", invalid="ignore"):
            for n, off, sign in ((n0, a_n0, 1.0), (n1, b_n1, -1.0)):
                dn = sign * _dot(ray, n[prim])
                t = sign * off[prim] / dn
                lo = np.where(dn > 0, np.maximum(lo, t), lo)
                hi = np.where(dn < 0, np.minimum(hi, t), hi)
        keep = (disc > 0) & (hi > lo)
        pix.append(flat[keep]), t0.append(lo[keep]), t1.append(hi[keep])
    c, rs = P[sph], R[sph]
    for prim, flat, ray in _pairs(_boxes(c - rs[:, None], c + rs[:, None], K, w, h), K, w):
        dc = _dot(ray, c[prim])
        disc = dc**2 - _dot(c[prim], c[prim]) + rs[prim] ** 2
        root = np.sqrt(np.maximum(disc, 0))
        keep = disc > 0
        pix.append(flat[keep]), t0.append((dc - root)[keep]), t1.append((dc + root)[keep])
    pix, t0, t1 = np.concatenate(pix), np.concatenate(t0), np.concatenate(t1)
    if len(pix) == 0:
        return np.zeros((h, w), np.float32), float(np.median(P[:, 2]))
    # Union of intervals per pixel: offset each pixel's times so one global sort and running max
    # of the interval ends handle all pixels at once.
    span = float(t1.max()) + 1.0
    start, end = pix * span + t0, pix * span + t1
    order = np.argsort(start, kind="stable")
    start, end = start[order], end[order]
    reach = np.maximum.accumulate(end)
    covered = np.maximum(end - np.maximum(start, np.concatenate([[-np.inf], reach[:-1]])), 0)
    length = np.bincount(pix[order], weights=covered, minlength=w * h)
    ray_z = 1 / np.hypot(np.hypot((pix % w - K[0, 2]) / K[0, 0], (pix // w - K[1, 2]) / K[1, 1]), 1)
    mean_depth = float(np.average(0.5 * (t0 + t1) * ray_z, weights=t1 - t0))
    return length.reshape(h, w).astype(np.float32), mean_depth


def background_density(tree: VesselTree, camera: Camera, seed: int, strength: float) -> np.ndarray:
    """Static optical density (H, W) float32 in [0, strength]: low-frequency soft tissue plus a
    vertebral column (cylinders with disc spaces) placed behind the large vessels, seeded by
    ``seed`` and the view."""
    w, h = camera.size_px
    view_key = zlib.crc32(np.round(camera.world_to_image, 6).tobytes())
    rng = np.random.default_rng([seed, view_key])
    tissue = cv2.resize(rng.standard_normal((5, 5)), (w, h), interpolation=cv2.INTER_CUBIC)
    tissue = (tissue - tissue.min()) / max(np.ptp(tissue), 1e-9)
    pts, rad = tree.points_mm, tree.radii_mm
    big = pts[rad >= 0.45 * rad.max()]
    z = np.arange(pts[:, 2].min() - 200, pts[:, 2].max() + 200, 2.0)
    body, period = 20.0, 32.0
    gap = (z + rng.uniform(0, period)) % period - period / 2     # mm from the next disc space
    radii = body * (1 - 0.3 * np.exp(-(gap / 3.5) ** 2))          # narrow at the discs
    centre = [np.median(big[:, 0]) - 10 + rng.uniform(-4, 4),
              big[:, 1].max() + rad.max() + body + rng.uniform(0, 6)]
    spine_world = np.stack([np.full_like(z, centre[0]), np.full_like(z, centre[1]), z], 1)
    spine, _ = path_length_image(camera.to_cam(spine_world), np.arange(-1, len(z) - 1), radii,
                                 camera.K, (w, h))
    spine = cv2.GaussianBlur(spine / (2 * body), (0, 0), 3.0)
    return (strength * (0.4 * tissue + 0.6 * np.clip(spine, 0, 1))).astype(np.float32)


def _check_wire(wire_mm: np.ndarray) -> np.ndarray:
    try:
        wire = np.asarray(wire_mm, dtype=np.float64)
    except (TypeError, ValueError):
        wire = np.zeros(0)
    if wire.ndim != 2 or wire.shape[1] != 3 or len(wire) < 2:
        raise ValueError(f"wire_mm must be an (N, 3) polyline of numbers (mm) with N >= 2, got "
                         f"{getattr(wire_mm, 'shape', type(wire_mm).__name__)}")
    if not np.isfinite(wire).all():
        raise ValueError("wire_mm contains NaN or infinite values")
    return wire


def _clip_segments(p0: np.ndarray, p1: np.ndarray, lo: float, hi_u: float, hi_v: float):
    """Liang-Barsky: parameters (s0, s1) of the 2D segments' parts inside the rectangle."""
    d = p1 - p0
    s0, s1 = np.zeros(len(p0)), np.ones(len(p0))
    with np.errstate(divide="ignore", invalid="ignore"):
        for k, hi in ((0, hi_u), (1, hi_v)):
            for q, pk in ((p0[:, k] - lo, -d[:, k]), (hi - p0[:, k], d[:, k])):
                t = q / pk
                s0 = np.where(pk < 0, np.maximum(s0, t), s0)
                s1 = np.where(pk > 0, np.minimum(s1, t), s1)
                s1 = np.where((pk == 0) & (q < 0), -1.0, s1)
    return s0, s1


def _chord_px(d: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Chord (px) of a disk of radius R at distance d, averaged over one pixel (anti-aliasing):
    the integral of 2 sqrt(R^2 - x^2) over [d - 1/2, d + 1/2]."""
    def F(x):
        x = np.clip(x, -R, R)
        return x * np.sqrt(np.maximum(R * R - x * x, 0)) + R * R * np.arcsin(x / R)
    return F(d + 0.5) - F(d - 0.5)


def _draw_wire(image: np.ndarray, wire: np.ndarray, camera: Camera, p: FluoroParams):
    """Attenuate ``image`` in place by the wire (only in the wire's pixel box); its mask."""
    h, w = image.shape
    mask = np.zeros((h, w), bool)
    cam = camera.to_cam(wire)
    front = (cam[:-1, 2] > _NEAR_MM) & (cam[1:, 2] > _NEAR_MM)
    a, b = cam[:-1][front], cam[1:][front]
    K2, f = camera.K[:2, :2], camera.K[0, 0]
    ua = (a[:, :2] / a[:, 2:]) @ K2.T + camera.K[:2, 2]
    ub = (b[:, :2] / b[:, 2:]) @ K2.T + camera.K[:2, 2]
    margin = 4.0 + p.wire_diameter_mm * f / _NEAR_MM
    s0, s1 = _clip_segments(ua, ub, -margin, w - 1 + margin, h - 1 + margin)
    keep = s1 > s0
    if not keep.any():
        return mask
    a, b, ua, ub, s0, s1 = a[keep], b[keep], ua[keep], ub[keep], s0[keep], s1[keep]
    sin_t = np.linalg.norm(np.cross(_unit(b - a), _unit(a + b)), axis=1)
    # Split into pieces at most 3 px long so one small stencil covers each.
    n = np.maximum(np.ceil(np.linalg.norm(ub - ua, axis=1) * (s1 - s0) / 3.0), 1).astype(int)
    seg = np.repeat(np.arange(len(n)), n)
    k = np.arange(len(seg)) - np.repeat(np.cumsum(n) - n, n)
    frac = (s1 - s0)[seg] / n[seg]
    sa = s0[seg] + frac * k
    pa = ua[seg] + sa[:, None] * (ub - ua)[seg]
    d_seg = frac[:, None] * (ub - ua)[seg]
    z = a[seg, 2] + (sa + 0.5 * frac) * (b - a)[seg, 2]
    rad = (0.5 * p.wire_diameter_mm * f / z).astype(np.float32)   # projected radius, px
    half = int(np.ceil(1.5 + rad.max() + 1.0))
    # float32 from here: the stencil is the frame's hot loop, and pixel coordinates are exact.
    grid = np.arange(-half, half + 1, dtype=np.float32)
    pa, d_seg = pa.astype(np.float32), d_seg.astype(np.float32)
    centre = np.round(pa + 0.5 * d_seg)
    pu, pv = centre[:, 0, None, None] + grid, centre[:, 1, None, None] + grid[:, None]
    ru, rv = pu - pa[:, 0, None, None], pv - pa[:, 1, None, None]
    du, dv = d_seg[:, 0, None, None], d_seg[:, 1, None, None]
    t = np.clip((ru * du + rv * dv) / np.maximum(du * du + dv * dv, 1e-12), 0, 1)
    dist = np.hypot(ru - t * du, rv - t * dv)
    inside = (dist < rad[:, None, None] + 0.5) & (pu >= 0) & (pu < w) & (pv >= 0) & (pv < h)
    piece, iv, iu = np.nonzero(inside)
    if len(piece) == 0:
        return mask
    du = (centre[piece, 0] + grid[iu]).astype(np.int64)
    dv = (centre[piece, 1] + grid[iv]).astype(np.int64)
    dd, R = dist[piece, iv, iu], rad[piece]
    # Chord in mm: px at the piece's depth, longer for a wire inclined to the ray (capped at 4x).
    chord = _chord_px(dd, R) * z[piece] / f / np.maximum(sin_t[seg[piece]], 0.25)
    u0, v0, u1, v1 = du.min(), dv.min(), du.max() + 1, dv.max() + 1
    roi = np.zeros((v1 - v0, u1 - u0), np.float32)
    np.maximum.at(roi.reshape(-1), (dv - v0) * (u1 - u0) + (du - u0), chord.astype(np.float32))
    image[v0:v1, u0:u1] *= np.exp(-p.wire_mu_per_mm * roi)
    on = dd <= np.maximum(R, 0.5)
    mask[dv[on], du[on]] = True
    return mask


def _normal32(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    """Standard normal float32 samples by Box-Muller on the rng's float32 uniforms (exact, and
    about twice as fast as ``rng.standard_normal``)."""
    n = int(np.prod(shape))
    u = rng.random((2, (n + 1) // 2), dtype=np.float32)
    r = np.sqrt(np.float32(-2) * np.log1p(-u[0]))
    theta = np.float32(2 * np.pi) * u[1]
    return np.concatenate([r * np.cos(theta), r * np.sin(theta)])[:n].reshape(shape)


def _detector(I: np.ndarray, p: FluoroParams, rng: np.random.Generator) -> np.ndarray:
    """Scatter, noise, blur, gamma and clip of the primary intensity ``I`` (modified in place)."""
    h, w = I.shape
    if p.scatter_fraction > 0:
        k = max(1, int(p.scatter_sigma_px // 4))
        small = cv2.resize(I, (max(w // k, 1), max(h // k, 1)), interpolation=cv2.INTER_AREA)
        small = cv2.GaussianBlur(small, (0, 0), p.scatter_sigma_px / k)
        I += p.scatter_fraction * cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)
        I *= 1.0 / (1.0 + p.scatter_fraction)
    photon_var = 0.0 if np.isinf(p.photons_per_px) else 1.0 / p.photons_per_px
    if photon_var > 0 or p.read_noise > 0:
        sd = np.sqrt(I * np.float32(photon_var) + np.float32(p.read_noise**2))
        noisy = I + sd * _normal32(rng, I.shape)
        low = I * p.photons_per_px < _POISSON_BELOW if photon_var > 0 else None
        if low is not None and low.any():
            exact = rng.poisson(I[low] * p.photons_per_px) / p.photons_per_px
            noisy[low] = exact + p.read_noise * rng.standard_normal(len(exact))
        I = noisy
    if p.blur_sigma_px > 0:
        I = cv2.GaussianBlur(I, (0, 0), p.blur_sigma_px)
    np.clip(I, 0, 1, out=I)
    if p.gamma != 1:
        cv2.pow(I, p.gamma, I)
    return I


class FluoroRenderer:
    """Renders frames of one view of a vessel tree (see the module docstring for the physics).

    Construction precomputes the static anatomy (path length, background; well under a second
    for the default phantom); :meth:`render` is fast (a few ms at 512 x 512). The background is
    static for a given ``seed`` and camera.
    """

    def __init__(self, tree: VesselTree, camera: Camera, params: FluoroParams = FluoroParams(),
                 *, seed: int = 0):
        if tuple(camera.size_px) != (params.size_px, params.size_px):
            raise ValueError(f"camera.size_px {camera.size_px} does not match "
                             f"params.size_px {params.size_px}")
        self.tree, self.camera, self.params = tree, camera, params
        self.path_length_mm, self.mean_depth_mm = path_length_image(
            camera.to_cam(tree.points_mm), tree.parents, tree.radii_mm, camera.K, camera.size_px)
        self.vessel_mask = self.path_length_mm > 0
        for arr in (self.path_length_mm, self.vessel_mask):
            arr.setflags(write=False)
        self.reseed(seed)

    def reseed(self, seed: int) -> None:
        """The background of ``seed`` (what construction with ``seed`` would have drawn; the
        anatomy's path length is kept)."""
        self.seed = int(seed)
        self.background = background_density(self.tree, self.camera, self.seed,
                                             self.params.background_strength)
        self.background.setflags(write=False)
        self._static = np.exp(-(self.params.contrast_mu_per_mm * self.path_length_mm
                                + self.background)).astype(np.float32)

    def _homography(self, T: np.ndarray) -> np.ndarray:
        """Pixel homography of the world motion ``T`` on the plane at the vessels' mean depth."""
        W = self.camera.world_to_image
        M = W @ T @ np.linalg.inv(W)
        n = np.array([[0.0, 0.0, 1.0 / self.mean_depth_mm]])
        K = self.camera.K
        return K @ (M[:3, :3] + M[:3, 3:] @ n) @ np.linalg.inv(K)

    def render(self, wire_mm: np.ndarray, rng: np.random.Generator, *,
               vessel_transform: np.ndarray | None = None, radius_scale: float = 1.0) -> Rendered:
        """One frame with the wire polyline ``wire_mm`` ((N, 3) world mm, already moved; its last
        point is the tip). ``vessel_transform`` (4, 4) moves the vessels rigidly in world
        coordinates (the frame :meth:`Camera.project` takes) and ``radius_scale`` scales their
        radii (both approximated, see the module). Bad input raises ValueError."""
        wire = _check_wire(wire_mm)
        scale = float(radius_scale)
        if not np.isfinite(scale) or scale <= 0:
            raise ValueError(f"radius_scale must be a positive finite number, got {radius_scale!r}")
        w, h = self.camera.size_px
        if vessel_transform is None and scale == 1.0:
            I, vessel_mask = self._static.copy(), self.vessel_mask
        else:
            T = np.eye(4) if vessel_transform is None else np.asarray(vessel_transform, float)
            if T.shape != (4, 4) or not np.isfinite(T).all():
                raise ValueError(f"vessel_transform must be a finite (4, 4) matrix, got {T.shape}")
            H = self._homography(T)
            L = cv2.warpPerspective(self.path_length_mm, H, (w, h), flags=cv2.INTER_LINEAR)
            vessel_mask = cv2.warpPerspective(self.vessel_mask.view(np.uint8), H, (w, h),
                                              flags=cv2.INTER_NEAREST).view(bool)
            vessel_mask.setflags(write=False)
            I = np.exp(-(np.float32(self.params.contrast_mu_per_mm * scale) * L
                         + self.background))
        wire_mask = _draw_wire(I, wire, self.camera, self.params)
        tip = self.camera.project(wire[-1:])[0]
        return Rendered(image=_detector(I, self.params, rng), wire_mask=wire_mask, tip_px=tip,
                        vessel_mask=vessel_mask)

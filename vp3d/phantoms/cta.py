"""A synthetic contrast-enhanced CT angiogram (CTA) of a vessel tree.

The volume holds: the contrast-filled lumen (the zero level set of
:func:`vp3d.phantoms.lumen.lumen_sdf_mm`, with a partial-volume edge one voxel wide), soft tissue
inside a smooth body outline (an elliptic cylinder along z around the tree and a margin), air
outside it, a vertebral column (a cylinder of vertebral bodies and discs along z, posterior to the
thickest vessel and at least ``BONE_CLEARANCE_MM`` from the lumen), and Gaussian noise.

Coordinates: the tree lives in patient LPS mm. The volume's axes run along +x, +y, +z of LPS
(towards patient left, posterior, superior) from its first voxel, and the returned affine maps a
voxel index (i, j, k) to NIfTI world coordinates, which are RAS:
``RAS = diag(-1, -1, 1) @ LPS`` with ``LPS = origin + spacing * (i, j, k)``.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass, fields
from pathlib import Path
from typing import NamedTuple

import nibabel as nib
import numpy as np
from numpy.typing import NDArray

from vp3d.errors import InputError
from vp3d.phantoms.lumen import BAND_CELL, lumen_band, lumen_sdf_mm
from vp3d.tree import VesselTree

__all__ = ["CtaParams", "synthetic_cta", "write_cta", "BONE_CLEARANCE_MM", "LPS_TO_RAS"]

BONE_CLEARANCE_MM = 3.0   # the least distance between bone and lumen
LPS_TO_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])
_VERTEBRA_RADIUS_MM = 12.0
_VERTEBRA_PITCH_MM, _DISC_MM, _DISC_HU = 28.0, 5.0, 90.0
_BLEND_MM = 2.0           # the lumen's smooth-union width (as lumen_mesh's default)
_SLAB = 16                # x-slices per noise slab: bounds the float temporaries


@dataclass(frozen=True)
class CtaParams:
    """How the CTA looks.

    ``spacing_mm``: isotropic voxel edge (mm). ``lumen_hu``: contrast-filled lumen (HU).
    ``tissue_hu``: soft tissue inside the body (HU). ``bone_hu``: vertebral bodies (HU).
    ``air_hu``: outside the body (HU). ``noise_hu``: standard deviation of the additive Gaussian
    noise (HU; 0 for none). ``margin_mm``: tissue added around the tree's bounding box on every
    side; the body ellipse and the volume grow with it (mm).
    """

    spacing_mm: float = 0.8
    lumen_hu: float = 400.0
    tissue_hu: float = 40.0
    bone_hu: float = 700.0
    air_hu: float = -1000.0
    noise_hu: float = 15.0
    margin_mm: float = 20.0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, (int, float)) or not np.isfinite(value):
                raise InputError(f"must be a finite number, got {value!r}", field=f.name)
        if self.spacing_mm <= 0:
            raise InputError(f"must be > 0, got {self.spacing_mm:g}", field="spacing_mm")
        for name in ("noise_hu", "margin_mm"):
            if getattr(self, name) < 0:
                raise InputError(f"must be >= 0, got {getattr(self, name):g}", field=name)
        for name in ("lumen_hu", "tissue_hu", "bone_hu", "air_hu"):
            if not -32768 <= getattr(self, name) <= 32767:
                raise InputError("must fit int16 [-32768, 32767]", field=name)


def _column_axis(tree: VesselTree) -> NDArray[np.float64]:
    """(x, y) of the column: behind the thickest vessel, clear of every node's lumen."""
    p, r = tree.points_mm, tree.radii_mm
    w = r ** 2
    x, y = (p[:, :2] * w[:, None]).sum(0) / w.sum()
    # Each node excludes an interval of y (its lumen would come too close); take the first
    # free y posterior of the thick vessels. The blend bulge and chords get a 1 mm allowance.
    reach = _VERTEBRA_RADIUS_MM + r + BONE_CLEARANCE_MM + _BLEND_MM / 4 + 1.0
    dx = p[:, 0] - x
    half = np.sqrt(np.maximum(reach ** 2 - dx ** 2, 0.0))
    lo, hi = np.where(half > 0, p[:, 1] - half, np.inf), p[:, 1] + half
    while ((lo < y) & (y < hi)).any():
        y = hi[(lo < y) & (y < hi)].max()
    return np.array([x, y])


def _body_ellipse(tree: VesselTree, column: NDArray, margin: float) -> tuple[NDArray, NDArray]:
    """Centre and semi-axes (mm) of the body outline: the tree and column with the margin."""
    p, r = tree.points_mm[:, :2], tree.radii_mm[:, None]
    rc = _VERTEBRA_RADIUS_MM
    extremes = np.concatenate([p - r, p + r, [column - rc, column + rc]])
    centre = (extremes.min(0) + extremes.max(0)) / 2
    axes = (extremes.max(0) - extremes.min(0)) / 2 + margin
    # Grow the ellipse (shape kept) until every lumen and column point lies margin/2 inside.
    corners = np.concatenate([np.abs(p - centre) + r, np.abs(column - centre)[None] + rc])
    scale = max(1.0, float(np.max(np.linalg.norm((corners + margin / 2) / axes, axis=1))))
    return centre, axes * scale


def _partial(signed_mm: NDArray, spacing: float) -> NDArray[np.float32]:
    """Fraction of a voxel inside a surface, from the signed distance (linear over one voxel)."""
    return np.clip(0.5 - signed_mm / spacing, 0.0, 1.0).astype(np.float32)


class _Body(NamedTuple):
    column: NDArray  # (x, y) of the vertebral column's axis, mm
    centre: NDArray  # (x, y) of the body ellipse, mm
    axes: NDArray    # its semi-axes, mm


def _grid(tree: VesselTree, params: CtaParams, body: _Body) -> tuple[NDArray, NDArray]:
    """Origin (LPS mm) and shape (multiples of BAND_CELL) of a volume around tree and body."""
    s, m, centre, axes = params.spacing_mm, params.margin_mm, body.centre, body.axes
    z, r = tree.points_mm[:, 2], tree.radii_mm
    lo = np.r_[centre - axes - 2 * s, (z - r).min() - m]
    hi = np.r_[centre + axes + 2 * s, (z + r).max() + m]
    shape = np.ceil((hi - lo) / s).astype(np.int64) + 1
    return lo, -(-shape // BAND_CELL) * BAND_CELL


def _background(tree: VesselTree, params: CtaParams, body: _Body, lo: NDArray,
                shape: NDArray) -> NDArray[np.int16]:
    """Air, tissue and bone, without the lumen (int16 HU)."""
    s, (column, centre, axes) = params.spacing_mm, body
    gx, gy, gz = (lo[a] + s * np.arange(shape[a]) for a in range(3))
    dx, dy = gx[:, None] - centre[0], gy[None, :] - centre[1]
    e = np.hypot(dx / axes[0], dy / axes[1])
    grad = np.hypot(dx / axes[0] ** 2, dy / axes[1] ** 2)
    with np.errstate(divide="ignore", invalid="ignore"):  # first-order distance to the ellipse
        body_sd = np.where(e > 0.5, (e - 1) * e / grad, -np.inf)
    tissue = params.air_hu + (params.tissue_hu - params.air_hu) * _partial(body_sd, s)
    bone = _partial(np.hypot(gx[:, None] - column[0], gy[None, :] - column[1])
                    - _VERTEBRA_RADIUS_MM, s)
    in_disc = np.mod(gz - gz[0], _VERTEBRA_PITCH_MM) < _DISC_MM
    bone_hu = np.where(in_disc, _DISC_HU, params.bone_hu).astype(np.float32)
    volume = np.empty(tuple(shape), np.int16)
    for i in range(0, shape[0], _SLAB):
        sl = np.s_[i:i + _SLAB]
        volume[sl] = np.rint(tissue[sl, :, None] + bone[sl, :, None] * (bone_hu - params.tissue_hu))
    # Bone the lumen comes near is cleared (the column axis is chosen to make that rare).
    ci, cj = np.nonzero(bone > 0)
    ijk = np.stack([np.repeat(ci, shape[2]), np.repeat(cj, shape[2]),
                    np.tile(np.arange(shape[2]), len(ci))], axis=1)
    sdf = lumen_sdf_mm(tree, lo + s * ijk, blend_mm=_BLEND_MM, far_mm=BONE_CLEARANCE_MM + s)
    near = ijk[sdf < BONE_CLEARANCE_MM]
    volume[tuple(near.T)] = np.rint(tissue[near[:, 0], near[:, 1]])
    return volume


def _add_lumen(volume: NDArray, tree: VesselTree, params: CtaParams, lo: NDArray) -> None:
    s, shape = params.spacing_mm, np.array(volume.shape)
    band = lumen_band(tree, lo, s, shape, level_mm=s / 2, blend_mm=_BLEND_MM)
    n = shape // BAND_CELL
    cells = volume.reshape(n[0], BAND_CELL, n[1], BAND_CELL, n[2], BAND_CELL)
    cells.transpose(0, 2, 4, 1, 3, 5)[band.state == -1] = np.int16(round(params.lumen_hu))
    frac = _partial(band.sdf_mm, s)
    idx = tuple(band.voxels.T)
    volume[idx] = np.rint(volume[idx] * (1 - frac) + params.lumen_hu * frac)


def synthetic_cta(tree: VesselTree, params: CtaParams = CtaParams(), *,
                  seed: int = 0) -> tuple[NDArray[np.int16], NDArray[np.float64]]:
    """A CTA of ``tree``: ``(volume, affine)``, volume int16 HU indexed (i, j, k) along LPS
    +x, +y, +z, affine (4, 4) from voxel index to RAS mm (see the module docstring).

    The volume covers the body ellipse and the tree's z-extent plus the margin. The noise comes
    from ``np.random.default_rng(seed)`` only, so a seed gives one volume.
    """
    if not isinstance(tree, VesselTree):
        raise InputError(f"expected a VesselTree, got {type(tree).__name__}", field="tree")
    if not isinstance(params, CtaParams):
        raise InputError(f"expected CtaParams, got {type(params).__name__}", field="params")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise InputError(f"must be an integer, got {seed!r}", field="seed")
    column = _column_axis(tree)
    body = _Body(column, *_body_ellipse(tree, column, params.margin_mm))
    lo, shape = _grid(tree, params, body)
    volume = _background(tree, params, body, lo, shape)
    _add_lumen(volume, tree, params, lo)
    if params.noise_hu > 0:
        rng = np.random.default_rng(seed)
        for i in range(0, shape[0], _SLAB):
            sl = np.s_[i:i + _SLAB]
            noise = rng.standard_normal(volume[sl].shape, dtype=np.float32) * params.noise_hu
            volume[sl] = np.clip(np.rint(volume[sl] + noise), -32768, 32767)
    s = params.spacing_mm
    affine = LPS_TO_RAS @ np.block([[s * np.eye(3), lo[:, None]], [np.zeros((1, 3)), 1.0]])
    return volume, affine


def write_cta(path: str | os.PathLike, volume: NDArray, affine: NDArray) -> None:
    """Write ``volume`` with its voxel -> RAS ``affine`` as NIfTI-1 (.nii or .nii.gz).

    The file appears whole or not at all: it is written next to ``path`` and renamed into place.
    Raises :class:`InputError` naming the path for another suffix or a missing folder, and for a
    volume that is not 3-D or an affine that is not a finite (4, 4) matrix.
    """
    path = Path(path)
    suffix = ".nii.gz" if path.name.endswith(".nii.gz") else path.suffix
    if suffix not in (".nii", ".nii.gz") or path.name == suffix:
        raise InputError("expected a .nii or .nii.gz file name", file=path)
    volume, affine = np.asarray(volume), np.asarray(affine, np.float64)
    if volume.ndim != 3:
        raise InputError(f"volume must be 3-D, got shape {volume.shape}", file=path)
    if affine.shape != (4, 4) or not np.isfinite(affine).all():
        raise InputError(f"affine must be a finite (4, 4) matrix, got {affine.shape}", file=path)
    if not path.parent.is_dir():
        raise InputError(f"folder {str(path.parent)!r} does not exist", file=path)
    image = nib.Nifti1Image(volume, affine)
    image.set_qform(affine, code=1)
    image.set_sform(affine, code=1)
    image.header.set_xyzt_units("mm")
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
    os.close(fd)
    try:
        nib.save(image, tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise

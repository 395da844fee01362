"""Pre-operative mapping: a CTA volume -> lumen segmentation -> 3D centerline :class:`VesselTree`.

The paper's map of the vessels, built the classical way:

1. threshold: voxels at or above ``threshold_hu`` (default 200 HU, the usual lower bound of
   contrast-filled lumen in a CTA: well above soft tissue at 30-60 HU and below a contrast lumen
   at 300-500 HU; ``None`` picks Otsu's threshold over the voxels inside the body);
2. the connected component (6-connectivity) of the voxel above threshold nearest the entry, which
   drops bone and other contrast-enhanced organs that do not touch the access vessel, cropped to
   its bounding box (the rest of the volume is never touched again), with its holes filled;
3. the centerline tree of that component (:mod:`vp3d.perception.skeleton3d`), rooted at the
   skeleton node nearest the entry.

Coordinates: a NIfTI affine maps a voxel index to RAS mm; the project's world (and the returned
tree) is patient LPS mm, ``LPS = diag(-1, -1, 1) @ RAS`` (:data:`vp3d.phantoms.cta.LPS_TO_RAS`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import ndimage as ndi

from vp3d.errors import InputError
from vp3d.perception.skeleton3d import SkeletonParams, centerline_tree
from vp3d.phantoms.cta import LPS_TO_RAS
from vp3d.tree import VesselTree

__all__ = ["MappingParams", "map_cta", "map_cta_file", "map_mask", "segment_lumen"]

_BODY_HU = -500.0      # Otsu's threshold is taken over voxels above this (inside the body)
_OTSU_SAMPLES = 2_000_000


@dataclass(frozen=True)
class MappingParams:
    """How a CTA becomes a tree.

    ``threshold_hu``: lumen threshold (HU); ``None`` for Otsu's. ``seed_search_mm``: the seed
    is the voxel above threshold nearest the entry, searched this far from it. ``fill_holes``:
    fill enclosed cavities of the component. ``skeleton``: pruning, smoothing and resampling
    (:class:`~vp3d.perception.skeleton3d.SkeletonParams`).
    """

    threshold_hu: float | None = 200.0
    seed_search_mm: float = 15.0
    fill_holes: bool = True
    skeleton: SkeletonParams = field(default_factory=SkeletonParams)

    def __post_init__(self) -> None:
        t = self.threshold_hu
        if t is not None and (isinstance(t, bool) or not isinstance(t, (int, float))
                              or not np.isfinite(t)):
            raise InputError(f"must be a finite number or None, got {t!r}", field="threshold_hu")
        s = self.seed_search_mm
        if isinstance(s, bool) or not isinstance(s, (int, float)) or not np.isfinite(s) or s <= 0:
            raise InputError(f"must be a finite number > 0, got {s!r}", field="seed_search_mm")
        if not isinstance(self.skeleton, SkeletonParams):
            raise InputError(f"expected SkeletonParams, got {type(self.skeleton).__name__}",
                             field="skeleton")


def _check_affine(affine: ArrayLike) -> NDArray[np.float64]:
    a = np.asarray(affine, np.float64)
    if a.shape != (4, 4) or not np.isfinite(a).all():
        raise InputError(f"must be a finite (4, 4) matrix, got shape {a.shape}", field="affine")
    if abs(np.linalg.det(a[:3, :3])) < 1e-9:
        raise InputError("is singular", field="affine")
    return a


def _otsu_hu(volume: NDArray) -> float:
    from skimage.filters import threshold_otsu

    flat = volume.ravel()
    sample = flat[:: max(1, flat.size // _OTSU_SAMPLES)]
    body = sample[sample > _BODY_HU]
    if body.size == 0 or body.min() == body.max():
        raise InputError("the volume has no contrast to threshold", field="volume")
    return float(threshold_otsu(body))


def _seed(mask: NDArray[np.bool_], voxel_to_lps: NDArray, entry_mm: NDArray,
          search_mm: float) -> tuple[int, int, int]:
    """The voxel of ``mask`` nearest ``entry_mm`` within ``search_mm``, searched in a box."""
    m = voxel_to_lps
    spacing = np.linalg.norm(m[:3, :3], axis=0)
    centre = np.linalg.solve(m, np.r_[entry_mm, 1.0])[:3]
    lo = np.clip(np.floor(centre - search_mm / spacing), 0, mask.shape).astype(int)
    hi = np.clip(np.ceil(centre + search_mm / spacing) + 1, 0, mask.shape).astype(int)
    window = mask[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
    idx = np.argwhere(window) + lo
    if len(idx):
        d = np.linalg.norm((idx @ m[:3, :3].T + m[:3, 3]) - entry_mm, axis=1)
        if d.min() <= search_mm:
            return tuple(int(v) for v in idx[np.argmin(d)])
    raise InputError(f"no lumen voxel within {search_mm:g} mm of the entry "
                     f"{np.round(entry_mm, 1).tolist()} (LPS mm)", field="entry_mm")


def _fill(mask: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """Fill cavities: background not connected to the box's outside (the box is padded)."""
    padded = np.pad(mask, 1)
    labels, _ = ndi.label(~padded)
    outside = labels[0, 0, 0]
    return (labels != outside)[1:-1, 1:-1, 1:-1]


def _component(mask: NDArray[np.bool_], voxel_to_lps: NDArray, entry_mm: NDArray | None,
               search_mm: float, fill_holes: bool) -> tuple[NDArray[np.bool_], NDArray]:
    """The component of the seed (or the largest one when ``entry_mm`` is None), cropped to its
    bounding box, and the crop's voxel -> LPS matrix."""
    labels, n = ndi.label(mask)
    if n == 0:
        raise InputError("no voxel is lumen (nothing at or above the threshold)", field="volume")
    if entry_mm is None:
        label = int(np.argmax(np.bincount(labels.ravel())[1:])) + 1
    else:
        label = int(labels[_seed(mask, voxel_to_lps, entry_mm, search_mm)])
    comp = labels == label
    del labels
    box = []
    for axis in range(3):
        hit = np.flatnonzero(comp.any(axis=tuple(a for a in range(3) if a != axis)))
        box.append(slice(int(hit[0]), int(hit[-1]) + 1))
    crop = comp[tuple(box)]
    if fill_holes:
        crop = _fill(crop)
    shift = np.eye(4)
    shift[:3, 3] = [s.start for s in box]
    return crop, voxel_to_lps @ shift


def segment_lumen(volume: ArrayLike, affine: ArrayLike, entry_mm: ArrayLike,
                  params: MappingParams = MappingParams()) -> tuple[NDArray[np.bool_], NDArray]:
    """The seeded lumen component of a CTA: ``(mask, voxel_to_lps)``, the mask cropped to the
    component's bounding box and the (4, 4) map from its voxel index to LPS mm."""
    volume = np.asarray(volume)
    if volume.ndim != 3:
        raise InputError(f"must be 3-D, got shape {volume.shape}", field="volume")
    if not np.issubdtype(volume.dtype, np.number) or np.iscomplexobj(volume):
        raise InputError(f"must hold real numbers, got {volume.dtype}", field="volume")
    voxel_to_lps = LPS_TO_RAS @ _check_affine(affine)
    entry = np.asarray(entry_mm, np.float64)
    if entry.shape != (3,) or not np.isfinite(entry).all():
        raise InputError(f"must be a finite (3,) point, got {entry.shape}", field="entry_mm")
    threshold = _otsu_hu(volume) if params.threshold_hu is None else params.threshold_hu
    mask = volume >= threshold
    return _component(mask, voxel_to_lps, entry, params.seed_search_mm, params.fill_holes)


def map_mask(mask: ArrayLike, voxel_to_lps: ArrayLike, entry_mm: ArrayLike | None = None,
             params: MappingParams = MappingParams()) -> VesselTree:
    """The centerline tree (LPS mm) of a binary lumen ``mask`` whose voxel index maps to LPS mm
    by ``voxel_to_lps`` (4, 4). With an entry, the tree is built from the component nearest it and
    rooted there; without, from the largest component, rooted at its lowest-z skeleton end."""
    mask = np.asarray(mask, bool)
    if mask.ndim != 3:
        raise InputError(f"must be 3-D, got shape {mask.shape}", field="mask")
    m = _check_affine(voxel_to_lps)
    entry = None if entry_mm is None else np.asarray(entry_mm, np.float64)
    if entry is not None and (entry.shape != (3,) or not np.isfinite(entry).all()):
        raise InputError(f"must be a finite (3,) point, got {entry.shape}", field="entry_mm")
    crop, crop_to_lps = _component(mask, m, entry, params.seed_search_mm, params.fill_holes)
    return centerline_tree(crop, crop_to_lps, entry, params.skeleton)


def map_cta(volume: ArrayLike, affine: ArrayLike, entry_mm: ArrayLike,
            params: MappingParams = MappingParams()) -> VesselTree:
    """The vessel tree of a CTA, in LPS mm, rooted at the skeleton node nearest ``entry_mm``.

    ``volume`` (3-D, HU) is indexed like its NIfTI ``affine`` (4, 4, voxel index -> RAS mm);
    ``entry_mm`` is the access point in LPS mm, inside (or within ``params.seed_search_mm`` of)
    the access vessel. Node spacing is at most ``params.skeleton.step_mm``; radii are in mm.
    Raises :class:`InputError` for a bad volume, affine or entry, or when no vessel tree is found.
    """
    crop, crop_to_lps = segment_lumen(volume, affine, entry_mm, params)
    return centerline_tree(crop, crop_to_lps, np.asarray(entry_mm, np.float64), params.skeleton)


def map_cta_file(path: str | os.PathLike, entry_mm: ArrayLike,
                 params: MappingParams = MappingParams()) -> VesselTree:
    """:func:`map_cta` of a NIfTI file (.nii / .nii.gz); every problem is an :class:`InputError`
    naming the file (unreadable, not 3-D, no vessel at the entry, ...)."""
    import nibabel as nib

    path = Path(path)
    try:
        image = nib.load(path)
        volume = np.asanyarray(image.dataobj)
        affine = image.affine
    except Exception as exc:  # nibabel raises many kinds for a missing or corrupt file
        raise InputError(f"cannot read a NIfTI volume: {exc}", file=path) from None
    if volume.ndim == 4 and volume.shape[3] == 1:
        volume = volume[..., 0]
    if volume.ndim != 3:
        raise InputError(f"expected a 3-D volume, got shape {volume.shape}", file=path)
    try:
        return map_cta(volume, affine, entry_mm, params)
    except InputError as exc:
        raise exc.at(file=path) from None

"""How well and how fast the CTA mapping recovers a known tree: accuracy metrics and the benchmark.

:func:`mapping_accuracy` compares an extracted tree with the true one (definitions in its
docstring); :func:`bench_mapping` times :func:`~vp3d.perception.mapping.map_cta` on the default
phantom's synthetic CTA and reports the accuracy numbers beside the time, in the ``vp3d perf``
metrics format.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from vp3d.perception.mapping import MappingParams, map_cta
from vp3d.tree import VesselTree

__all__ = ["MappingAccuracy", "mapping_accuracy", "bench_mapping", "branch_polylines"]

Metrics = dict[str, dict[str, float | str]]

_SAMPLE_MM = 0.5       # arc-length step of the points that are scored
_REFERENCE_MM = 0.2    # step of the dense polyline that distances are measured to
FOUND_FRACTION = 0.8   # a true branch is found when this much of its length is covered
BRANCH_RADII = 2.0     # branches shorter than this many radii are not scored


@dataclass(frozen=True)
class MappingAccuracy:
    """Extracted versus true tree (mm unless the name says otherwise); see
    :func:`mapping_accuracy` for the definitions."""

    mean_extracted_to_true_mm: float
    mean_true_to_extracted_mm: float
    radius_mean_abs_error_mm: float
    radius_bias_mm: float
    root_to_entry_mm: float
    true_branches: int
    found_branches: int
    missed_branches: tuple[int, ...]
    extracted_branches: int
    spurious_branches: int
    true_bifurcations: int
    extracted_bifurcations: int

    def as_dict(self) -> dict:
        return asdict(self)


def branch_polylines(tree: VesselTree) -> list[tuple[NDArray, NDArray]]:
    """Each branch (:attr:`VesselTree.branch_ids`) as ``(points_mm (K, 3), radii_mm (K,))``,
    from the bifurcation it leaves (the root for branch 0) to its distal end."""
    out = []
    for b in range(tree.n_branches):
        nodes = tree.branch_nodes(b)
        parent = int(tree.parents[nodes[0]])
        if parent >= 0:
            nodes = np.concatenate([[parent], nodes])
        out.append((tree.points_mm[nodes], tree.radii_mm[nodes]))
    return out


def _sample(points: NDArray, radii: NDArray, step: float) -> tuple[NDArray, NDArray, float]:
    """Points and radii every ``step`` mm along a polyline, and its length."""
    if len(points) == 1:
        return points, radii, 0.0
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    t = np.linspace(0.0, s[-1], max(int(np.ceil(s[-1] / step)), 1) + 1)
    pts = np.stack([np.interp(t, s, points[:, a]) for a in range(3)], axis=1)
    return pts, np.interp(t, s, radii), float(s[-1])


def _dense(tree: VesselTree, step: float) -> tuple[NDArray, NDArray]:
    samples = [_sample(p, r, step)[:2] for p, r in branch_polylines(tree)]
    return np.concatenate([s[0] for s in samples]), np.concatenate([s[1] for s in samples])


def mapping_accuracy(extracted: VesselTree, truth: VesselTree,
                     entry_mm: ArrayLike) -> MappingAccuracy:
    """Score ``extracted`` against ``truth`` (both LPS mm).

    Every centerline is sampled every 0.5 mm along its edges and distances are taken to the
    other tree's centerline sampled every 0.2 mm.

    - ``mean_extracted_to_true_mm`` / ``mean_true_to_extracted_mm``: mean distance of one
      centerline's samples to the other centerline.
    - radius errors: extracted node radius minus the radius of the true node whose tube holds
      the extracted node deepest (:meth:`VesselTree.containing_node`, so nodes at an ostium are
      compared with the parent vessel's radius); mean absolute value and mean.
    - a *true branch* is a :meth:`~VesselTree.branch_ids` segment (from the bifurcation it leaves
      or the root to the next bifurcation or end) that is longer than ``BRANCH_RADII`` times its
      median radius. It is *found* when at least ``FOUND_FRACTION`` of its samples lie within
      their local true radius of the extracted centerline.
    - an extracted branch (same segmentation of the extracted tree) is *spurious* when the arc
      length of its samples that lie outside the true lumen tubes
      (:meth:`VesselTree.lumen_clearance_mm` > 0) exceeds ``BRANCH_RADII`` times the branch's
      median extracted radius.
    """
    entry = np.asarray(entry_mm, np.float64)
    true_pts, true_r = _dense(truth, _REFERENCE_MM)
    ext_pts, _ = _dense(extracted, _REFERENCE_MM)
    true_kd, ext_kd = cKDTree(true_pts), cKDTree(ext_pts)
    ext_samples = _dense(extracted, _SAMPLE_MM)[0]
    true_samples = _dense(truth, _SAMPLE_MM)[0]

    containing = truth.containing_node(extracted.points_mm)
    radius_error = extracted.radii_mm - truth.radii_mm[containing]

    scored, missed = 0, []
    for b, (p, r) in enumerate(branch_polylines(truth)):
        pts, rad, length = _sample(p, r, _SAMPLE_MM)
        if length <= BRANCH_RADII * float(np.median(r)):
            continue
        scored += 1
        d, _ = ext_kd.query(pts)
        if np.mean(d <= rad) < FOUND_FRACTION:
            missed.append(b)
    spurious = 0
    for p, r in branch_polylines(extracted):
        pts, _, length = _sample(p, r, _SAMPLE_MM)
        outside = truth.lumen_clearance_mm(pts) > 0
        if outside.mean() * length > BRANCH_RADII * float(np.median(r)):
            spurious += 1
    return MappingAccuracy(
        mean_extracted_to_true_mm=float(true_kd.query(ext_samples)[0].mean()),
        mean_true_to_extracted_mm=float(ext_kd.query(true_samples)[0].mean()),
        radius_mean_abs_error_mm=float(np.abs(radius_error).mean()),
        radius_bias_mm=float(radius_error.mean()),
        root_to_entry_mm=float(np.linalg.norm(extracted.points_mm[extracted.root] - entry)),
        true_branches=scored, found_branches=scored - len(missed), missed_branches=tuple(missed),
        extracted_branches=extracted.n_branches, spurious_branches=spurious,
        true_bifurcations=len(truth.bifurcations),
        extracted_bifurcations=len(extracted.bifurcations))


def bench_mapping(spacing_mm: float = 0.8, n_runs: int = 3, seed: int = 0,
                  params: MappingParams | None = None) -> Metrics:
    """Median wall time of :func:`map_cta` on the default phantom's synthetic CTA (built once,
    untimed), with the accuracy of the result. Everything in the pipeline runs on one thread
    (scipy.ndimage, scikit-image's skeletonize, single-worker k-d trees); ``mapping_cpu_s`` is
    the process CPU time of the same runs, which matches the wall time when that holds."""
    from vp3d.phantoms import default_phantom
    from vp3d.phantoms.cta import CtaParams, synthetic_cta

    params = MappingParams() if params is None else params
    phantom = default_phantom()
    volume, affine = synthetic_cta(phantom.tree, CtaParams(spacing_mm=spacing_mm), seed=seed)
    walls, cpus = [], []
    tree = None
    for _ in range(n_runs):
        t0, c0 = time.perf_counter(), time.process_time()
        tree = map_cta(volume, affine, phantom.entry.point_mm, params)
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    acc = mapping_accuracy(tree, phantom.tree, phantom.entry.point_mm)
    return {
        "mapping_s": {"value": round(float(np.median(walls)), 3), "unit": "s"},
        "mapping_cpu_s": {"value": round(float(np.median(cpus)), 3), "unit": "s"},
        "mapping_voxels": {"value": int(volume.size), "unit": "voxels"},
        "mapping_spacing_mm": {"value": spacing_mm, "unit": "mm"},
        "mapping_extracted_to_true_mm": {"value": round(acc.mean_extracted_to_true_mm, 3),
                                         "unit": "mm"},
        "mapping_true_to_extracted_mm": {"value": round(acc.mean_true_to_extracted_mm, 3),
                                         "unit": "mm"},
        "mapping_radius_mae_mm": {"value": round(acc.radius_mean_abs_error_mm, 3), "unit": "mm"},
        "mapping_branches_found": {"value": acc.found_branches, "unit": "branches"},
        "mapping_branches_true": {"value": acc.true_branches, "unit": "branches"},
        "mapping_spurious_branches": {"value": acc.spurious_branches, "unit": "branches"},
    }

"""RKHS 3D-2D vessel registration (the paper's equation 1), solved by IRLS with Levenberg-Marquardt.

Objective (maximised over the rigid pose ``T`` and the displacements ``θ = {r_i}``)::

    E_data = Σ_i Σ_{j ∈ Δ(i)} w_j exp(-||π(T (p_i + r_i)) - q_j||² / (2 ℓ²))

subject to ``λ1 E_init + λ2 E_reg`` (see :class:`RegistrationParams`). Each iteration fixes the
pairs (i, j) within ``truncate_sigmas`` ℓ and takes one Levenberg-Marquardt step of the 6 SE(3)
parameters (a left twist about the centroid c of the points in view, the paper's ``- c``) and,
when non-rigid, of the control-point displacements, jointly (one small dense system). The step
is kept when the kernel objective over the same pairs improves, else the damping grows tenfold.
The rigid pose is solved first, down to the finest width; the non-rigid refinement then
starts from it (solved together from the start, the weakly held displacements slow the rigid
convergence and let the pose drift along the depth).

Curvature: the data term is scaled by ℓ² (so λ1 keeps its meaning at every width), and each
projected point's 2 x 2 curvature is the kernel's own Hessian ``Σ_j a_ij (I - e_ij e_ijᵀ/ℓ²)``
with its eigenvalues floored at ``curvature_floor`` ``Σ_j a_ij``. Along a vessel that Hessian
is about zero and across it about ``Σ a_ij``: a point-to-line step, which converges much faster
than the isotropic IRLS weight (point-to-point, ``curvature_floor = 1``) in the directions a
curve barely observes (out-of-plane rotation, sliding along vessels). The depth (the scale of
the projection) still converges slowly; hence the tight stopping tolerances.

Point-to-line at the last width: the kernel sum also pulls every point along its curve toward
where the 2D points are denser (a fork, a crossing, clutter, the end of a vessel the border
cuts), and with next to no curvature along the curve that pull becomes a slide. At the last
width of each rigid solve the data term is therefore each point's squared distance across the
line its kernel neighbours lie on (IRLS: the lines and weights fixed per iteration); points
whose neighbours lie on no line hold no data there. Started at the true pose of the 60 rigid
trials of ``experiments/registration.py``, the kernel floor ends more than 1 px (node error)
off in 10, the point-to-line floor in 4. The non-rigid refinement keeps the kernel sum (its
tangential regulariser already holds the slide).

Speed: the data term uses the nodes subsampled to about ``data_spacing_mm`` (the tree has ~1 mm
spacing), only those in view, and the 2D points merged on a grid of about ℓ/2 px while ℓ is
wide; Δ(i) comes from one grid query per iteration (the per-point sums are compiled,
:mod:`vp3d.registration.kernels`). A cold start first scores rotation
hypotheses x all image shifts by FFT (:mod:`vp3d.registration.search`), refines the best
few to ``select_sigma_px``, solves the best ``final_starts`` of those and the start itself to
the end, and keeps the one with the best two-sided score at ``final_tol_px`` (at 4 px most
wrong poses tie with the right one). Every cold start searches: clutter near every projected
point makes the largest residual a poor gauge of how far off a start is. A warm start after a
large motion takes one FFT shift. The solver is
:mod:`vp3d.registration.solver`.
"""

from __future__ import annotations

import hashlib

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vp3d.errors import InputError
from vp3d.geometry import Camera
from vp3d.registration.nonrigid import deformation_model, subsample
from vp3d.registration.params import RegistrationParams, RegistrationResult
from vp3d.registration.solver import Solver

__all__ = ["register"]

Arr = NDArray[np.float64]
_DEFAULT = RegistrationParams()
_SUBSAMPLES: dict[bytes, NDArray[np.int64]] = {}


def _check(points_mm: ArrayLike, parents: ArrayLike, points_px: ArrayLike,
           weights_px: ArrayLike | None, init: ArrayLike | None,
           init_displacements_mm: ArrayLike | None) -> tuple[Arr, NDArray[np.int64], Arr, Arr,
                                                             Arr, Arr]:
    p = np.asarray(points_mm, np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) == 0 or not np.isfinite(p).all():
        raise InputError(f"must be a finite (N, 3) array, got shape {p.shape}", field="points_mm")
    par = np.asarray(parents)
    if par.shape != (len(p),) or ((par < -1) | (par >= len(p))).any():
        raise InputError(f"must be (N,) = ({len(p)},) indices in [-1, N)", field="parents")
    q = np.asarray(points_px, np.float64)
    if q.ndim != 2 or q.shape[1] != 2 or not np.isfinite(q).all():
        raise InputError(f"must be a finite (M, 2) array, got shape {q.shape}", field="points_px")
    w = np.ones(len(q)) if weights_px is None else np.asarray(weights_px, np.float64)
    if w.shape != (len(q),) or not np.isfinite(w).all() or (w < 0).any():
        raise InputError(f"must be (M,) = ({len(q)},) non-negative numbers", field="weights_px")
    T = np.eye(4) if init is None else np.asarray(init, np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise InputError("must be a finite (4, 4) transform", field="init")
    r = np.zeros_like(p) if init_displacements_mm is None else np.array(init_displacements_mm,
                                                                          np.float64)
    if r.shape != p.shape or not np.isfinite(r).all():
        raise InputError(f"must match points_mm {p.shape}", field="init_displacements_mm")
    return p, par.astype(np.int64), q, w, T, r


def _data_nodes(p: Arr, spacing_mm: float) -> NDArray[np.int64]:
    h = hashlib.blake2b(np.ascontiguousarray(p).tobytes(), digest_size=16)
    h.update(np.float64(spacing_mm).tobytes())
    key = h.digest()
    if key not in _SUBSAMPLES:
        if len(_SUBSAMPLES) > 16:
            _SUBSAMPLES.clear()
        _SUBSAMPLES[key] = subsample(p, spacing_mm) if spacing_mm > 0 else np.arange(len(p))
    return _SUBSAMPLES[key]


def register(points_mm: ArrayLike, parents: ArrayLike, points_px: ArrayLike, camera: Camera,
             init: ArrayLike | None = None, nonrigid: bool = True, *,
             weights_px: ArrayLike | None = None,
             init_displacements_mm: ArrayLike | None = None,
             params: RegistrationParams = _DEFAULT) -> RegistrationResult:
    """Register the 3D centerline ``points_mm`` (N, 3, CT frame, tree ``parents`` (N,), -1 at
    the root) to the 2D centerline ``points_px`` (M, 2, (u, v), clutter allowed) seen by
    ``camera``.

    ``init`` (4, 4): the starting pose. None is a cold start from the calibration (identity):
    global search (its candidates and the start itself solved to the end, the best two-sided
    score kept), kernel from the largest residual, E_init weighted ``cold_init_scale`` λ1.
    A given ``init`` (the previous frame's ``transform``) is a warm start: no search, the kernel
    starts at the ``warm_percentile`` residual, E_init weighs λ1; unless the median residual
    there exceeds ``cold_residual_px``, when it is treated as a cold start from ``init``.
    ``init_displacements_mm`` (N, 3): the starting displacements (the previous frame's).
    ``weights_px`` (M,): per 2D point weights ``w_j`` (segmentation confidence; default 1).
    ``nonrigid=False`` keeps the displacements at their start values. The result's
    ``transform`` acts on the CT points before the camera (see :class:`RegistrationResult`);
    a failed divergence test returns ``converged=False`` and the reason in ``status`` rather
    than raising. Bad arguments raise InputError.
    """
    p, par, q, w, T, r0 = _check(points_mm, parents, points_px, weights_px, init,
                                 init_displacements_mm)
    prm = params
    cold = init is None
    sub = _data_nodes(p, prm.data_spacing_mm)
    model = deformation_model(p, par, prm.w_magnitude, prm.w_centerline, prm.w_spatial,
                              prm.spatial_radius_mm, prm.w_tangent,
                              prm.ctrl_spacing_mm) if nonrigid else None
    s = Solver(p, r0, q, w, camera, prm, model, sub)
    if len(q) == 0:
        return s.result(T, None, 0, 0.0, "no 2D points")
    uv, view = s.project(T, s.rd0)
    if view.sum() < min(prm.min_points_in_view, len(sub)):
        return s.result(T, None, 0, 0.0,
                        f"only {int(view.sum())} points project into the image")
    d0, _ = s.raw_tree.query(uv[view])
    if not cold and float(np.median(d0)) > prm.cold_residual_px:
        cold = True   # a "warm" start far from the data (e.g. the identity on a first frame)
    if cold:
        sigma = float(np.clip(d0.max(), prm.sigma_min_px, prm.sigma_max_px))
    else:
        sigma = float(np.clip(np.percentile(d0, prm.warm_percentile), prm.sigma_min_px,
                              prm.sigma_max_px))
    lam1 = prm.lambda_init * (prm.cold_init_scale if cold else 1.0)
    iters = 0
    found: list[tuple[Arr, float]] = []
    if cold and prm.search_px > 0 and sigma >= prm.search_min_px:
        poses, iters = s.global_start(T, lam1)
        found = [(Tc, min(prm.select_sigma_px, sigma)) for Tc in poses[:prm.final_starts]]
    elif not cold and prm.search_px > 0 and float(
            np.percentile(d0, prm.warm_shift_percentile)) > prm.warm_shift_px:
        # A warm frame after a larger motion (breathing) moves most points, not just the
        # outliers in the tail: one FFT shift search first, so the kernel can start narrow.
        T0_warm = T
        T = s.shift(T, min(prm.search_px, 4.0 * sigma))
        uv, view = s.project(T, s.rd0)
        if view.sum() >= min(prm.min_points_in_view, len(sub)):
            d1, _ = s.raw_tree.query(uv[view])
            sigma = float(np.clip(np.percentile(d1, prm.warm_percentile), prm.sigma_min_px,
                                  prm.sigma_max_px))
        else:
            T = T0_warm
    # The search's candidates, then the start itself (from its own width): the search adds
    # poses to try and never discards the start.
    starts = found + [(T, sigma)]
    best = None
    for Ts, sigma in starts:
        T_anchor = Ts if cold else None
        s.act = None
        Tr, dc, it, sig, done = s.anneal(Ts, None, sigma, prm.sigma_min_px, lam1,
                                         prm.max_iterations if cold else prm.warm_max_iterations,
                                         T0=T_anchor, rigid_only=True)
        iters += it
        if nonrigid:
            # The displacements refine a converged rigid pose (jointly with it): solved
            # together from the start, the weakly held displacements slow the rigid
            # convergence. Warm: the displacements start from the previous frame's, so the
            # refinement stays at the finest width (a wide kernel would re-bias the pose
            # along the depth).
            Tr, dc, it, sig, done = s.anneal(Tr, None, max(prm.nonrigid_sigma_px, sig)
                                             if cold else sig, prm.sigma_min_px, lam1,
                                             prm.nonrigid_iterations if cold
                                             else prm.warm_nonrigid_iterations, T0=T_anchor)
            iters += it
        score = s.two_sided_score(Tr, prm.final_tol_px, s.displacements(dc)) \
            if len(starts) > 1 else 0.0
        if best is None or score > best[0]:
            best = (score, Tr, dc, sig, done, s.act, s.Bd)
    _, T, dc, sigma, done, s.act, s.Bd = best
    status = "ok" if done else f"ok (stopped at the iteration limit, {prm.max_iterations})"
    return s.result(T, dc, iters, sigma, status)



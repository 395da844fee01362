"""Parameters and result of the RKHS 3D-2D registration."""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
from numpy.typing import NDArray

from vp3d.errors import InputError

__all__ = ["RegistrationParams", "RegistrationResult"]


@dataclass(frozen=True)
class RegistrationParams:
    """Hyper-parameters of :func:`vp3d.registration.register`.

    Objective (the paper's values are the defaults): ``lambda_init`` (λ1) weighs E_init, the
    squared SE(3) distance of the pose from the one it is anchored at (translation in mm,
    rotation in rad, about the centroid of the points in view); ``lambda_reg`` (λ2) weighs
    E_reg, made of ``w_magnitude`` (w1) ``Σ ||r_i||²``, ``w_centerline`` (w2) ``Σ ||r_i - mean
    of r over the centerline neighbours of i||²`` and ``w_spatial`` (w3) ``Σ ||r_i - r_j||²``
    over node pairs closer than ``spatial_radius_mm``. Additions to the paper's E_reg:
    ``w_tangent`` ``Σ (t_i . r_i)²`` (t_i the centerline direction: sliding along a vessel is
    unobservable in one view) and ``w_depth`` ``Σ (a . r_i)²`` (a the optical axis: so is a
    displacement along the ray). Displacements are interpolated from control points about
    ``ctrl_spacing_mm`` apart (:mod:`vp3d.registration.nonrigid`). Image residuals in px.

    Data: the nodes subsampled to about ``data_spacing_mm``; 2D points merged on a
    ``fine_cell_px`` grid at fine widths (about ℓ/2 at wide ones); only 2D points within
    ``truncate_sigmas`` ℓ, at most ``max_neighbours`` per projected point. Each point's 2 x 2
    curvature is the kernel Hessian with eigenvalues floored at ``curvature_floor`` times its
    kernel mass. Points within ``min(2 ℓ, border_max_px)`` of the image border hold no data.
    ``line_floor``: at the last width of each rigid solve the data term is point-to-line (each
    point's distance across the line its kernel neighbours lie on, weights fixed per
    iteration), and a point whose neighbours lie on no line (the Hessian's smaller eigenvalue
    above ``line_ratio`` times the larger: a fork, a crossing) holds no data there.

    Kernel width ℓ: a cold start (``init=None``) begins at the largest residual (each point in
    view to its nearest 2D point), a warm start at the ``warm_percentile`` residual (deviation
    from the paper, which always starts at the largest: in a control loop the previous pose
    is within a few px and the largest residual is an outlier); clipped to ``[sigma_min_px,
    sigma_max_px]``. ℓ halves after ``halve_every`` iterations, or earlier when the RMS step
    is below ``halve_step_frac`` ℓ or the objective gains less than ``10 ftol`` (relative).
    At ``sigma_min_px`` it stops when the RMS step is below ``step_tol_px``, the gain below
    ``ftol``, or after ``max_floor_iterations``; E_init there is proximal (``release_init``,
    T0 = the previous iterate, weight ``final_init_scale`` λ1). ``max_iterations`` (cold) and
    ``warm_max_iterations`` bound the rigid solve; then, when non-rigid, the displacements and
    the pose are refined jointly from ℓ = ``nonrigid_sigma_px`` for at most
    ``nonrigid_iterations`` (cold) / ``warm_nonrigid_iterations`` (warm). ``lm_damping``: the
    initial Levenberg-Marquardt factor.

    Cold start: E_init weighs ``cold_init_scale`` λ1 (the calibration is a weak prior; the
    anchor of a warm start, the previous frame, is a strong one). When the first ℓ is at least
    ``search_min_px`` (0, the default: every cold start; the largest residual is a poor gauge of
    how far off a start is, because clutter lies near every projected point: in one trial of
    ``experiments/registration.py`` a start 15 px off had every point within 12 px of a 2D
    point): rotation hypotheses about the camera axes (out-of-plane ± ``search_rot_deg``,
    in-plane ± ``search_inplane_deg``) each with its best image shift (FFT, up to ``search_px``
    on a ``search_cell_px`` grid, blur ``search_sigma_px``); ranked by the two-sided score
    (fraction of 2D points within ``rank_tol_px`` of a projected node plus fraction of projected
    nodes within it of a 2D point); the first ``n_starts`` (more, up to ``max_starts``, while
    the best scores below ``accept_score``) refined to ``select_sigma_px`` and ranked again by
    the two-sided score at ``select_tol_px``; the first ``final_starts`` solved to the end
    (rigid, then non-rigid when asked), and the start itself too, from its own first ℓ (the
    search adds candidates and never discards the start, which is often right already); the one
    with the best two-sided score at ``final_tol_px`` is kept (``search_px = 0`` turns the
    search off). A warm start whose residual exceeds ``warm_shift_px`` at its
    ``warm_shift_percentile`` (the median by default: a motion moves most points, while merged
    or missing vessels put outliers in the tail) first takes one FFT shift; one whose median
    residual exceeds ``cold_residual_px`` is treated as a cold start (from ``init``).

    Divergence: a projected data node in view is an inlier when a 2D point lies within
    ``inlier_px``; ``converged=False`` when fewer than ``min_inlier_ratio`` of them are
    inliers, when the inliers' RMS exceeds ``max_rms_px``, or when fewer than
    ``min_points_in_view`` nodes are in view. Running out of iterations alone is noted in
    ``status`` but does not fail the test.
    """

    lambda_init: float = 100.0
    lambda_reg: float = 1.0
    w_magnitude: float = 0.1
    w_centerline: float = 10.0
    w_spatial: float = 1.0
    spatial_radius_mm: float = 3.0
    w_tangent: float = 10.0
    w_depth: float = 10.0
    ctrl_spacing_mm: float = 10.0
    data_spacing_mm: float = 2.5
    fine_cell_px: float = 1.0
    truncate_sigmas: float = 3.0
    max_neighbours: int = 12
    curvature_floor: float = 0.001
    line_floor: bool = True
    line_ratio: float = 0.3
    border_max_px: float = 16.0
    sigma_min_px: float = 1.5
    sigma_max_px: float = 64.0
    warm_percentile: float = 90.0
    halve_every: int = 5
    halve_step_frac: float = 0.25
    step_tol_px: float = 0.005
    ftol: float = 1e-6
    max_floor_iterations: int = 20
    release_init: bool = True
    final_init_scale: float = 0.1
    max_iterations: int = 60
    warm_max_iterations: int = 6
    nonrigid_sigma_px: float = 6.0
    nonrigid_iterations: int = 12
    warm_nonrigid_iterations: int = 4
    lm_damping: float = 1e-4
    cold_init_scale: float = 0.01
    search_px: float = 96.0
    search_min_px: float = 0.0
    search_sigma_px: float = 8.0
    search_cell_px: float = 4.0
    search_rot_deg: float = 8.0
    search_inplane_deg: float = 8.0
    rank_tol_px: float = 8.0
    n_starts: int = 6
    final_starts: int = 3
    final_tol_px: float = 1.0
    max_starts: int = 9
    accept_score: float = 1.65
    select_sigma_px: float = 4.0
    select_tol_px: float = 4.0
    warm_shift_px: float = 4.0
    warm_shift_percentile: float = 50.0
    cold_residual_px: float = 24.0
    inlier_px: float = 3.0
    min_inlier_ratio: float = 0.85
    max_rms_px: float = 2.0
    min_points_in_view: int = 10

    def __post_init__(self) -> None:
        positive = {"sigma_min_px", "sigma_max_px", "truncate_sigmas", "inlier_px",
                    "max_rms_px", "border_max_px", "search_sigma_px", "search_cell_px",
                    "halve_every", "max_neighbours", "max_iterations", "warm_max_iterations",
                    "max_floor_iterations", "n_starts", "max_starts", "select_sigma_px",
                    "select_tol_px", "rank_tol_px", "ctrl_spacing_mm", "curvature_floor",
                    "final_starts", "final_tol_px", "line_ratio"}
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name in ("release_init", "line_floor"):
                continue
            if not isinstance(value, (int, float)) or isinstance(value, bool) \
                    or not np.isfinite(value):
                raise InputError(f"must be a finite number, got {value!r}", field=f.name)
            if f.name in positive and value <= 0:
                raise InputError(f"must be > 0, got {value}", field=f.name)
            if value < 0:
                raise InputError(f"must be >= 0, got {value}", field=f.name)
        for name in ("curvature_floor", "line_ratio"):
            if getattr(self, name) > 1:
                raise InputError("must be in (0, 1]", field=name)
        for name in ("warm_percentile", "warm_shift_percentile"):
            if getattr(self, name) > 100:
                raise InputError("must be in [0, 100]", field=name)
        if self.sigma_min_px > self.sigma_max_px:
            raise InputError("must not exceed sigma_max_px", field="sigma_min_px")
        if self.w_magnitude <= 0 and self.lambda_reg > 0:
            # w1 keeps the displacement system positive definite along the rays.
            raise InputError("must be > 0 (it fixes the unobservable depth of r)",
                             field="w_magnitude")


@dataclass(frozen=True, eq=False)
class RegistrationResult:
    """What :func:`register` found.

    ``transform`` (4, 4): the rigid correction in the CT (input points') frame: the registered
    centerline is ``se3.transform_points(transform, points_mm + displacements_mm)`` and its
    pixels are ``camera.project`` of that (the camera's ``ct_to_world`` and ``world_to_cam``
    apply after it); identity = the calibrated pose. ``displacements_mm`` (N, 3): the non-rigid
    ``r_i`` in the CT frame (zeros when rigid). ``rms_px``: RMS distance of the inlier points
    in view to their nearest 2D point; ``inlier_ratio``: inliers / points in view;
    ``n_in_view``: projected nodes on the image (ratio and RMS are over the data nodes, the
    ones subsampled to ``data_spacing_mm``). ``converged`` is False with the reason in
    ``status`` when the divergence test fails (``status`` starts with "ok" otherwise).
    ``sigma_px``: the final kernel width.
    """

    transform: NDArray[np.float64]
    displacements_mm: NDArray[np.float64]
    rms_px: float
    inlier_ratio: float
    n_in_view: int
    iterations: int
    converged: bool
    status: str
    sigma_px: float

    @property
    def reason(self) -> str:
        """Alias of ``status``."""
        return self.status

    def registered_points_mm(self, points_mm: NDArray[np.float64]) -> NDArray[np.float64]:
        """``transform`` applied to ``points_mm + displacements_mm`` (CT frame, (N, 3))."""
        p = np.asarray(points_mm, np.float64) + self.displacements_mm
        return p @ self.transform[:3, :3].T + self.transform[:3, 3]

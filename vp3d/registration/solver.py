"""The per-call solver of :func:`vp3d.registration.register`: the coarse-to-fine IRLS-LM
(``_Solver.anneal``), the cold-start global search (``global_start``) and the divergence test
(``result``). See :mod:`vp3d.registration.rkhs` for the objective and the method."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from vp3d.geometry import Camera, se3
from vp3d.registration.kernels import (
    line_energy,
    neighbours,
    point_terms,
    rigid_system,
    trial_energy,
)
from vp3d.registration.nonrigid import Deformation
from vp3d.registration.params import RegistrationParams, RegistrationResult
from vp3d.registration.search import ShiftSearch, rotation_hypotheses

__all__ = ["Solver"]

Arr = NDArray[np.float64]


class _Targets:
    """The 2D points with their weights, and coarser copies merged on square grids."""

    def __init__(self, q: Arr, w: Arr, fine_cell_px: float):
        self.q, self.w = q, w
        self.fine = fine_cell_px
        self._levels: dict[float, tuple[Arr, Arr]] = {}

    def level(self, sigma_px: float) -> tuple[Arr, Arr]:
        """The points and weights merged on a grid of about ``sigma_px / 2``."""
        cell = max(self.fine, float(2 ** np.floor(np.log2(max(sigma_px, 1.0) / 2.0))))
        if cell not in self._levels:
            if cell <= 0:
                q, w = self.q, self.w
            else:
                key = np.floor(self.q / cell).astype(np.int64)
                _, inv = np.unique(key[:, 0] * 1_000_003 + key[:, 1], return_inverse=True)
                inv = inv.ravel()
                w = np.bincount(inv, weights=self.w)
                q = np.stack([np.bincount(inv, weights=self.w * self.q[:, k]) for k in (0, 1)],
                             axis=1) / np.maximum(w, 1e-12)[:, None]
            self._levels[cell] = (q, w)
        return self._levels[cell]


def _log(M: Arr) -> Arr:
    """``se3.log`` for the small rotations E_init sees (exact; falls back beyond 90 deg)."""
    R = M[:3, :3]
    vee = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    cos_t = 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)
    if cos_t < 0.0:
        return se3.log(M)
    sin_t = 0.5 * float(np.sqrt(vee @ vee))
    theta = float(np.arctan2(sin_t, cos_t))
    w = 0.5 * vee if theta < 1e-6 else (theta / (2.0 * sin_t)) * vee
    Wm = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if theta < 1e-4:
        V_inv = np.eye(3) - 0.5 * Wm + Wm @ Wm / 12.0
    else:
        half = 0.5 * theta
        V_inv = np.eye(3) - 0.5 * Wm + (1.0 - half / np.tan(half)) / theta**2 * (Wm @ Wm)
    return np.concatenate([V_inv @ M[:3, 3], w])


class Solver:
    """One call's problem: the data nodes, the 2D targets, the camera; ``anneal`` runs the
    coarse-to-fine IRLS-LM from a pose."""

    def __init__(self, p: Arr, r0: Arr, q: Arr, w: Arr, camera: Camera,
                 prm: RegistrationParams, model: Deformation | None,
                 sub: NDArray[np.int64]):
        self.pd, self.r0, self.rd0, self.q, self.w, self.prm, self.model, self.sub = \
            p[sub], r0, r0[sub], q, w, prm, model, sub
        self.p = p
        A = camera.world_to_image
        self.RA, self.tA = A[:3, :3], A[:3, 3]
        self.K2, self.kc = camera.K[:2, :2], camera.K[:2, 2]
        self.size = camera.size_px
        self.camera = camera
        self.targets = _Targets(q, w, prm.fine_cell_px)
        self.raw_tree = cKDTree(q) if len(q) else None
        self.Bd: Arr | None = None      # (n_data, n_active) interpolation, once non-rigid
        self.act: NDArray[np.int64] | None = None

    def cam_points(self, T: Arr, rd: Arr) -> tuple[Arr, Arr]:
        z = (self.pd + rd) @ T[:3, :3].T + T[:3, 3]
        return z, z @ self.RA.T + self.tA

    def project(self, T: Arr, rd: Arr) -> tuple[Arr, NDArray[np.bool_]]:
        _, X = self.cam_points(T, rd)
        return self._uv(X)

    def _uv(self, X: Arr) -> tuple[Arr, NDArray[np.bool_]]:
        Z = X[:, 2]
        W, H = self.size
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = (X[:, :2] / Z[:, None]) @ self.K2.T + self.kc
        view = (Z > 1e-6) & (uv[:, 0] >= -0.5) & (uv[:, 0] <= W - 0.5) \
            & (uv[:, 1] >= -0.5) & (uv[:, 1] <= H - 0.5)
        return uv, view

    def rd(self, dc: Arr | None) -> Arr:
        return self.rd0 if dc is None else self.rd0 + self.Bd @ dc

    def global_start(self, T: Arr, lam1: float) -> tuple[list[Arr], int]:
        """Rotation hypotheses x FFT shifts; the best ``n_starts`` refined to
        ``select_sigma_px``. Returns the refined poses, best two-sided score first, and the
        iterations spent."""
        prm = self.prm
        search = ShiftSearch(self.q, self.w, self.size, prm.search_px, prm.search_sigma_px,
                             prm.search_cell_px)
        z, X = self.cam_points(T, self.rd0)
        uv, view = self._uv(X)
        centre = z[view].mean(axis=0)
        scored = []
        for Rh in rotation_hypotheses(self.RA, centre, prm.search_rot_deg,
                                      prm.search_inplane_deg):
            Th = Rh @ T
            zh, Xh = self.cam_points(Th, self.rd0)
            front = Xh[:, 2] > 1e-6
            uvh, _ = self._uv(Xh)
            shift, score = search.best(uvh[front])
            Zc = float(np.median(Xh[front, 2]))
            d_cam = np.linalg.solve(self.K2, shift) * Zc
            move = se3.from_rt(np.eye(3), self.RA.T @ np.array([d_cam[0], d_cam[1], 0.0]))
            scored.append((score, move @ Th))
        # Rank the shifted hypotheses by the two-sided score at a loose tolerance (the FFT
        # score is one-sided), refine the best ``n_starts``, and more while none is good.
        ranked = sorted(((self.two_sided_score(Th, prm.rank_tol_px), i, Th)
                         for i, (_, Th) in enumerate(scored)), key=lambda x: (-x[0], x[1]))
        best_score, total = -np.inf, 0
        refined = []
        for k, (_, _, Th) in enumerate(ranked[:prm.max_starts]):
            if k >= prm.n_starts and best_score >= prm.accept_score:
                break
            Tr, _, it, _, _ = self.anneal(Th, None, prm.search_sigma_px * 2.0,
                                            prm.select_sigma_px, lam1, prm.max_iterations,
                                            T0=Th, stop_at_floor=True, rigid_only=True)
            total += it
            sc = self.two_sided_score(Tr, prm.select_tol_px)
            refined.append((sc, k, Tr))
            best_score = max(best_score, sc)
        refined.sort(key=lambda x: (-x[0], x[1]))
        return [Tr for _, _, Tr in refined], total

    def displacements(self, dc: Arr | None) -> Arr:
        """The displacements (N, 3) of every node: ``r0`` plus the active control points'."""
        if dc is None or self.act is None:
            return self.r0
        return self.r0 + np.asarray(self.model.B[:, self.act] @ dc)

    def two_sided_score(self, T: Arr, tol_px: float, r: Arr | None = None) -> float:
        """Fraction of the 2D point weight within ``tol_px`` of a projected node plus the
        fraction of the projected nodes in view within ``tol_px`` of a 2D point. The kernel sum
        alone prefers poses that fold several vessels onto one 2D curve or pull vessels from
        outside the view onto clutter; a right pose both explains the 2D points and leaves few
        projected nodes in view unexplained."""
        r = self.r0 if r is None else r
        uv = self.camera.project(se3.transform_points(T, self.p + r))
        view = self.camera.in_image(uv)
        if view.sum() < 3:
            return -np.inf
        d_fit, _ = self.raw_tree.query(uv[view], distance_upper_bound=tol_px)
        d_cov, _ = cKDTree(uv[view]).query(self.q, distance_upper_bound=tol_px)
        cov = float(self.w[np.isfinite(d_cov)].sum() / max(self.w.sum(), 1e-12))
        return cov + float(np.isfinite(d_fit).mean())

    def shift(self, T: Arr, search_px: float) -> Arr:
        """``T`` moved parallel to the detector by the image shift (within ``search_px``)
        that best correlates the projection with the 2D points (one FFT)."""
        prm = self.prm
        search = ShiftSearch(self.q, self.w, self.size, search_px, prm.search_sigma_px / 2,
                             prm.search_cell_px / 2)
        _, X = self.cam_points(T, self.rd0)
        front = X[:, 2] > 1e-6
        uv, _ = self._uv(X)
        shift_px, _ = search.best(uv[front])
        d_cam = np.linalg.solve(self.K2, shift_px) * float(np.median(X[front, 2]))
        return se3.from_rt(np.eye(3), self.RA.T @ np.array([d_cam[0], d_cam[1], 0.0])) @ T

    def anneal(self, T: Arr, dc: Arr | None, sigma: float, sigma_stop: float, lam1: float,
               max_it: int, T0: Arr | None = None, stop_at_floor: bool = False,
               rigid_only: bool = False) -> tuple[Arr, Arr | None, int, float, bool]:
        """IRLS-LM from ``T`` at width ``sigma`` halving down to ``sigma_stop``. E_init is
        anchored at ``T0`` (default ``T``). Returns (T, control displacements, iterations,
        final width, converged-by-tolerance)."""
        prm = self.prm
        W, H = self.size
        T0_inv = se3.inverse(T if T0 is None else T0)
        nonrigid = self.model is not None and not rigid_only
        mu = prm.lm_damping
        in_stage, it, done = 0, 0, False
        z, X = self.cam_points(T, self.rd(dc))
        uv, view = self._uv(X)
        for it in range(1, max_it + 1):  # noqa: B007 (it is reported)
            lam = lam1
            at_floor = sigma <= sigma_stop * (1 + 1e-9)
            if at_floor and prm.release_init and sigma_stop <= prm.sigma_min_px:
                T0_inv = se3.inverse(T)   # the last width: E_init becomes proximal
                lam = lam1 * prm.final_init_scale
            if in_stage == 0:
                # Points whose kernel the image border cuts hold no data: otherwise shrinking
                # the projection (the weak depth) wins kernel mass by pulling points inside.
                margin = min(2.0 * sigma, prm.border_max_px)
                stage_idx = np.flatnonzero(
                    view & (uv[:, 0] >= margin - 0.5) & (uv[:, 0] <= W - 0.5 - margin)
                    & (uv[:, 1] >= margin - 0.5) & (uv[:, 1] <= H - 0.5 - margin))
            idx = stage_idx[X[stage_idx, 2] > 1e-6]
            if len(idx) < 3:
                break
            qs, ws = self.targets.level(sigma)
            dist, nb = neighbours(uv, idx, qs, prm.truncate_sigmas * sigma,
                                  min(prm.max_neighbours, len(qs)))
            # The last width of a rigid solve is point-to-line: the kernel sum also pulls each
            # point along its curve toward denser 2D points (forks, crossings, clutter, the
            # ends the border cuts), and the near-zero curvature along it makes that a slide.
            to_line = prm.line_floor and at_floor and not nonrigid
            keep, mass, bi, Sq, P, line = point_terms(uv, X, idx, dist, nb, qs, ws, sigma,
                                                      prm.curvature_floor, self.K2, self.RA,
                                                      to_line, prm.line_ratio)
            idx, nb = idx[keep], nb[keep]
            n = len(idx)
            if n < 3:
                break
            use_nr = nonrigid and sigma <= prm.nonrigid_sigma_px
            if use_nr and self.act is None:
                self._activate(view)
                dc = np.zeros((len(self.act), 3))
            if use_nr:
                Hd, g, c = self._joint_system(T, idx, z, Sq, bi, P)
            else:
                Hd, g, c = rigid_system(Sq, bi, P, z[idx])
            Cm = se3.from_rt(np.eye(3), c)
            Cm_inv = se3.from_rt(np.eye(3), -c)
            xi0 = _log(Cm_inv @ T @ T0_inv @ Cm)                         # E_init = ||xi0+d||^2
            Hd[:6, :6] += 2 * lam * np.eye(6)
            g[:6] += 2 * lam * xi0
            if to_line:
                f_cur = 0.5 * float(line[:, 2] @ line[:, 3] ** 2) + lam * float(xi0 @ xi0)
            else:
                f_cur = -sigma**2 * mass + lam * float(xi0 @ xi0)
            if use_nr:
                dvec = dc.T.reshape(-1)
                Hd[6:, 6:] += 2 * prm.lambda_reg * self.Rc
                g[6:] += 2 * prm.lambda_reg * (self.g0 + self.Rc @ dvec)
                f_cur += prm.lambda_reg * self._reg_energy(dvec)
            diag = np.diag(Hd).copy()
            eye = np.eye(len(g))
            step, gain = 0.0, 0.0
            base = self.pd[idx] + self.rd0[idx]
            uv_idx = uv[idx]
            for _ in range(6):
                x = -np.linalg.solve(Hd + (mu * diag + 1e-9) * eye, g)
                T_new = Cm @ se3.exp(x[:6]) @ Cm_inv @ T
                dc_new = dc
                pts_i = base
                if use_nr:
                    dc_new = dc + x[6:].reshape(3, -1).T
                    pts_i = base + self.Bd[idx] @ dc_new
                if to_line:
                    f_new, front, moved = line_energy(pts_i, T_new[:3, :3], T_new[:3, 3],
                                                      self.RA, self.tA, self.K2, self.kc,
                                                      uv_idx, line)
                else:
                    kernel, front, moved = trial_energy(pts_i, T_new[:3, :3], T_new[:3, 3],
                                                        self.RA, self.tA, self.K2, self.kc,
                                                        uv_idx, nb, qs, ws, sigma)
                    f_new = -sigma**2 * kernel
                xi_new = _log(Cm_inv @ T_new @ T0_inv @ Cm)
                f_new += lam * float(xi_new @ xi_new)
                if use_nr:
                    f_new += prm.lambda_reg * self._reg_energy(dc_new.T.reshape(-1))
                if f_new <= f_cur + 1e-12 * abs(f_cur) and front:
                    mu = max(mu / 10.0, 1e-9)
                    step = float(moved)
                    gain = (f_cur - f_new) / max(abs(f_cur), 1e-12)
                    T, dc = T_new, dc_new
                    z, X = self.cam_points(T, self.rd(dc))
                    uv, view = self._uv(X)
                    break
                mu *= 10.0
            in_stage += 1
            small = step < prm.step_tol_px or gain < prm.ftol
            at_floor = sigma <= sigma_stop * (1 + 1e-9)
            if at_floor and (small or (stop_at_floor and in_stage >= prm.halve_every)
                             or in_stage >= prm.max_floor_iterations) \
                    and (not nonrigid or self.act is not None):
                done = True
                break
            if not at_floor and (in_stage >= prm.halve_every
                                 or step < prm.halve_step_frac * sigma or gain < 10 * prm.ftol):
                # At the floor the stage (its set of points) stays: re-selecting the points
                # every few iterations lets the pose drift along the weak depth.
                sigma, in_stage = max(sigma / 2.0, sigma_stop), 0
        return T, dc, it, sigma, done

    def _joint_system(self, T: Arr, idx: NDArray[np.int64], z: Arr, Sq: Arr, bi: Arr, P: Arr
                      ) -> tuple[Arr, Arr, Arr]:
        """The Gauss-Newton system of the rigid parameters and the active control-point
        displacements together (:func:`~vp3d.registration.kernels.rigid_system` plus the
        columns ``P R B``), with the centroid of the points ``idx``."""
        n = len(idx)
        c = z[idx].mean(axis=0)
        zc = z[idx] - c
        Jrot = np.empty((n, 2, 3))                                       # P.(w x zc)
        Jrot[:, :, 0] = zc[:, None, 1] * P[:, :, 2] - zc[:, None, 2] * P[:, :, 1]
        Jrot[:, :, 1] = zc[:, None, 2] * P[:, :, 0] - zc[:, None, 0] * P[:, :, 2]
        Jrot[:, :, 2] = zc[:, None, 0] * P[:, :, 1] - zc[:, None, 1] * P[:, :, 0]
        Jr = P @ T[:3, :3]                                               # (n, 2, 3)
        Jn = np.concatenate([P, Jrot, (Jr[:, :, :, None] * self.Bd[idx][:, None, None, :])
                             .reshape(n, 2, -1)], axis=2)                # (n, 2, m)
        Jw = (Sq @ Jn).reshape(2 * n, -1)
        return Jw.T @ Jw, Jn.reshape(2 * n, -1).T @ bi.reshape(-1), c

    def _activate(self, view: NDArray[np.bool_]) -> None:
        """The control points that carry the nodes in view become unknowns."""
        B = self.model.B
        rows = B[self.sub[view]]
        self.act = np.unique(rows.indices)
        self.Bd = np.asarray(B[self.sub][:, self.act].todense())
        n_c = B.shape[1]
        act3 = np.concatenate([self.act + k * n_c for k in range(3)])
        self.Rc = self.model.Rc3[np.ix_(act3, act3)]
        self.g0 = self.model.reduced_gradient(self.r0)[act3]
        self.E0 = self.model.energy(self.r0)
        if self.prm.w_depth > 0:
            # The view cannot see a displacement along the ray: hold that part near zero.
            axis = self.RA[2]                                   # the optical axis, CT frame
            D = self.prm.w_depth * self.model.along(self.act, axis)
            r_ax = self.r0 @ axis
            self.Rc = self.Rc + D
            g_ax = self.prm.w_depth * np.asarray(B.T @ r_ax).ravel()[self.act]
            self.g0 = self.g0 + np.concatenate([axis[k] * g_ax for k in range(3)])
            self.E0 += self.prm.w_depth * float(r_ax @ r_ax)

    def _reg_energy(self, dvec: Arr) -> float:
        return self.E0 + 2.0 * float(self.g0 @ dvec) + float(dvec @ (self.Rc @ dvec))

    def result(self, T: Arr, dc: Arr | None, iterations: int, sigma: float,
               status: str) -> RegistrationResult:
        """The divergence test on the final pose (over the data nodes), and the result."""
        prm = self.prm
        r = np.array(self.displacements(dc))
        uv, view = self.project(T, r[self.sub])
        n_view = int(self.camera.in_image(self.camera.project(
            se3.transform_points(T, self.p + r))).sum())
        ratio, rms = 0.0, float("inf")
        if view.any() and self.raw_tree is not None:
            d, _ = self.raw_tree.query(uv[view], distance_upper_bound=4 * prm.inlier_px)
            inl = d <= prm.inlier_px
            ratio = float(inl.mean())
            rms = float(np.sqrt(np.mean(d[inl] ** 2))) if inl.any() else float("inf")
        if status.startswith("ok"):
            if n_view < prm.min_points_in_view:
                status = f"only {n_view} points project into the image"
            elif ratio < prm.min_inlier_ratio:
                status = (f"diverged: {ratio:.0%} of the points in view lie within "
                          f"{prm.inlier_px:g} px of the 2D centerline (need "
                          f"{prm.min_inlier_ratio:.0%})")
            elif rms > prm.max_rms_px:
                status = f"diverged: inlier RMS {rms:.2f} px > {prm.max_rms_px:g} px"
        T_out = np.array(T)
        T_out.setflags(write=False)
        r.setflags(write=False)
        return RegistrationResult(transform=T_out, displacements_mm=r, rms_px=rms,
                                  inlier_ratio=ratio, n_in_view=n_view, iterations=iterations,
                                  converged=status.startswith("ok"), status=status,
                                  sigma_px=sigma)

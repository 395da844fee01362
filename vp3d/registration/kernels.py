"""The per-point arithmetic of one IRLS-LM iteration (:meth:`Solver.anneal`), compiled by numba.

In numpy each iteration was some sixty array operations on a few hundred points, and their
dispatch, not the arithmetic, set the registration's time in the control loop. These
functions do the same sums in one pass each, and the pairs (i, j) within the truncated kernel
come from a grid of the 2D points (:func:`neighbours`, built per query: it costs less than a
k-d tree's construction).

Shapes: ``n`` projected points, each with ``k`` neighbour slots from :func:`neighbours`
(``nb == len(qs)`` and ``dist == inf`` mark an empty slot), ``qs`` (m, 2) the 2D points and
``ws`` (m,) their weights at the current kernel width. Compiled on first use and cached on
disk (``cache=True``), so a process pays the compile once per install.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = ["line_energy", "neighbours", "point_terms", "rigid_system", "trial_energy"]


@njit(cache=True, fastmath=False)
def point_terms(uv, X, idx, dist, nb, qs, ws, sigma, floor_frac, K2, RA, to_line, line_ratio):
    """Per point of ``idx`` with kernel mass: the kernel terms of the data objective.

    Returns ``keep`` (the positions into ``idx`` of points with mass), ``mass`` (Σ_ij a_ij,
    a_ij = w_j exp(-d_ij² / 2σ²)), ``b`` (n_keep, 2) = Σ_j a_ij (uv_i - q_j), ``S`` (n_keep,
    2, 2) with SᵀS = the kernel Hessian Σ_j a_ij (I - e_ij e_ijᵀ / σ²) with its eigenvalues
    floored at ``floor_frac`` Σ_j a_ij, ``P`` (n_keep, 2, 3) = d uv / d (the point in the CT
    frame) through the camera (``K2`` its 2 x 2 intrinsics, ``RA`` the rotation to the camera
    frame; ``X`` the points in the camera frame), and ``line`` (n_keep, 4) = (n_u, n_v, m, β):
    the Hessian's principal direction n (across the curve), the weight m = Σ_j a_ij and the
    signed distance β = n . (uv_i - the a-weighted mean of the q_j) of the point from the line
    its neighbours lie on (:func:`line_energy`).

    ``to_line``: the point-to-line terms instead (the data term ½ Σ_i m_i β_i²): ``b`` keeps
    only its component along n, and a point whose Hessian's smaller eigenvalue exceeds
    ``line_ratio`` times the larger (its neighbours lie on no line) gets m = 0, b = 0 and
    the floored curvature."""
    n, k = nb.shape
    m = qs.shape[0]
    s2 = 1.0 / (sigma * sigma)
    half = 0.5 * s2
    keep = np.empty(n, np.int64)
    b = np.empty((n, 2))
    S = np.empty((n, 2, 2))
    P = np.empty((n, 2, 3))
    line = np.empty((n, 4))
    fx, sk, fy = K2[0, 0], K2[0, 1], K2[1, 1]
    mass = 0.0
    n_keep = 0
    for r in range(n):
        i = idx[r]
        u, v = uv[i, 0], uv[i, 1]
        ai = bu = bv = huu = hvv = huv = 0.0
        for j in range(k):
            q = nb[r, j]
            if q >= m:
                continue
            a = ws[q] * np.exp(-dist[r, j] * dist[r, j] * half)
            eu, ev = u - qs[q, 0], v - qs[q, 1]
            ai += a
            bu += a * eu
            bv += a * ev
            huu += a * eu * eu
            hvv += a * ev * ev
            huv += a * eu * ev
        if not ai > 0.0:
            continue
        mass += ai
        hxx, hyy, hxy = ai - huu * s2, ai - hvv * s2, -huv * s2
        tr = 0.5 * (hxx + hyy)
        rad = np.sqrt((0.5 * (hxx - hyy)) ** 2 + hxy * hxy)
        theta = 0.5 * np.arctan2(2.0 * hxy, hxx - hyy)   # eigenvector of the larger: (c, s)
        ct, st = np.cos(theta), np.sin(theta)
        floor = floor_frac * ai
        s1 = np.sqrt(max(tr + rad, floor))
        s_2 = np.sqrt(max(tr - rad, floor))
        t = n_keep
        keep[t] = r
        bn = bu * ct + bv * st
        line[t, 0], line[t, 1], line[t, 2], line[t, 3] = ct, st, ai, bn / ai
        if to_line:
            bu, bv = bn * ct, bn * st
            if tr - rad > line_ratio * (tr + rad):
                line[t, 2] = 0.0
                bu = bv = 0.0
                s1 = s_2 = np.sqrt(floor)
        b[t, 0], b[t, 1] = bu, bv
        S[t, 0, 0], S[t, 0, 1] = s1 * ct, s1 * st
        S[t, 1, 0], S[t, 1, 1] = -s_2 * st, s_2 * ct
        iz = 1.0 / X[i, 2]
        xu, xv = X[i, 0] * iz, X[i, 1] * iz
        c0, c1, c2 = fx * iz, sk * iz, -(fx * xu + sk * xv) * iz
        d1, d2 = fy * iz, -fy * xv * iz
        for col in range(3):
            P[t, 0, col] = c0 * RA[0, col] + c1 * RA[1, col] + c2 * RA[2, col]
            P[t, 1, col] = d1 * RA[1, col] + d2 * RA[2, col]
        n_keep += 1
    return keep[:n_keep], mass, b[:n_keep], S[:n_keep], P[:n_keep], line[:n_keep]


@njit(cache=True, fastmath=False)
def rigid_system(S, b, P, zk):
    """The Gauss-Newton system of the 6 rigid parameters (translation, then the rotation about
    the centroid ``c`` of ``zk``, the kept points in the CT frame): ``H`` = Σ_i (S_i J_i)ᵀ (S_i
    J_i) and ``g`` = Σ_i J_iᵀ b_i with J_i = [P_i, P_i [·]× (z_i - c)]; returns (H, g, c)."""
    n = zk.shape[0]
    c = np.zeros(3)
    for i in range(n):
        for d in range(3):
            c[d] += zk[i, d]
    for d in range(3):
        c[d] /= n
    H = np.zeros((6, 6))
    g = np.zeros(6)
    J = np.empty((2, 6))
    row = np.empty(6)
    for i in range(n):
        z0, z1, z2 = zk[i, 0] - c[0], zk[i, 1] - c[1], zk[i, 2] - c[2]
        for r in range(2):
            p0, p1, p2 = P[i, r, 0], P[i, r, 1], P[i, r, 2]
            J[r, 0], J[r, 1], J[r, 2] = p0, p1, p2
            J[r, 3] = z1 * p2 - z2 * p1
            J[r, 4] = z2 * p0 - z0 * p2
            J[r, 5] = z0 * p1 - z1 * p0
        for col in range(6):
            g[col] += J[0, col] * b[i, 0] + J[1, col] * b[i, 1]
        for r in range(2):
            w0 = S[i, r, 0]
            w1 = S[i, r, 1]
            for col in range(6):
                row[col] = w0 * J[0, col] + w1 * J[1, col]
            for a in range(6):
                ra = row[a]
                for col in range(a, 6):
                    H[a, col] += ra * row[col]
    for a in range(6):
        for col in range(a):
            H[a, col] = H[col, a]
    return H, g, c


@njit(cache=True, fastmath=False, inline="always")
def _moved_pixel(pts, i, R, t, RA, tA, K2, kc):
    """Point ``i`` of ``pts`` (CT frame) moved by (``R``, ``t``) and projected: (u, v, its
    depth in the camera frame)."""
    y0 = pts[i, 0] * R[0, 0] + pts[i, 1] * R[0, 1] + pts[i, 2] * R[0, 2] + t[0]
    y1 = pts[i, 0] * R[1, 0] + pts[i, 1] * R[1, 1] + pts[i, 2] * R[1, 2] + t[1]
    y2 = pts[i, 0] * R[2, 0] + pts[i, 1] * R[2, 1] + pts[i, 2] * R[2, 2] + t[2]
    x0 = y0 * RA[0, 0] + y1 * RA[0, 1] + y2 * RA[0, 2] + tA[0]
    x1 = y0 * RA[1, 0] + y1 * RA[1, 1] + y2 * RA[1, 2] + tA[1]
    x2 = y0 * RA[2, 0] + y1 * RA[2, 1] + y2 * RA[2, 2] + tA[2]
    a0, a1 = x0 / x2, x1 / x2
    return a0 * K2[0, 0] + a1 * K2[0, 1] + kc[0], a0 * K2[1, 0] + a1 * K2[1, 1] + kc[1], x2


@njit(cache=True, fastmath=False)
def trial_energy(pts, R, t, RA, tA, K2, kc, uv_old, nb, qs, ws, sigma):
    """A Levenberg-Marquardt trial: the points ``pts`` (n, 3, CT frame) moved by (``R``,
    ``t``), projected (``RA``, ``tA``: CT to camera; ``K2``, ``kc``: intrinsics), against the
    fixed neighbour slots ``nb``. Returns (Σ_ij w_j exp(-||uv_i - q_j||² / 2σ²), whether every
    point stays in front of the camera, the RMS image motion from ``uv_old`` (n, 2))."""
    n, k = nb.shape
    m = qs.shape[0]
    half = 0.5 / (sigma * sigma)
    total = 0.0
    moved = 0.0
    front = True
    for i in range(n):
        u, v, z = _moved_pixel(pts, i, R, t, RA, tA, K2, kc)
        if not z > 1e-6:
            front = False
        moved += (u - uv_old[i, 0]) ** 2 + (v - uv_old[i, 1]) ** 2
        for j in range(k):
            q = nb[i, j]
            if q >= m:
                continue
            du, dv = u - qs[q, 0], v - qs[q, 1]
            total += ws[q] * np.exp(-(du * du + dv * dv) * half)
    return total, front, np.sqrt(moved / max(n, 1))


@njit(cache=True, fastmath=False)
def line_energy(pts, R, t, RA, tA, K2, kc, uv_old, line):
    """A Levenberg-Marquardt trial of the point-to-line data term (:func:`trial_energy`'s
    arguments, ``line`` from :func:`point_terms` at the projections ``uv_old``): returns
    (½ Σ_i m_i (n_i . (uv_i - uv_old_i) + β_i)², whether every point stays in front of the
    camera, the RMS image motion from ``uv_old``)."""
    n = pts.shape[0]
    total = 0.0
    moved = 0.0
    front = True
    for i in range(n):
        u, v, z = _moved_pixel(pts, i, R, t, RA, tA, K2, kc)
        if not z > 1e-6:
            front = False
        du, dv = u - uv_old[i, 0], v - uv_old[i, 1]
        moved += du * du + dv * dv
        e = line[i, 0] * du + line[i, 1] * dv + line[i, 3]
        total += 0.5 * line[i, 2] * e * e
    return total, front, np.sqrt(moved / max(n, 1))


@njit(cache=True, fastmath=False)
def neighbours(uv, idx, qs, radius, k):
    """The ``k`` nearest of the 2D points ``qs`` (m, 2) within ``radius`` of each point
    ``uv[idx]``, nearest first, through a grid of ``radius`` cells (each point looks in its
    3 x 3 block of cells; coarser cells where the points are sparse). Returns (dist (n, k),
    nb (n, k)) as ``cKDTree.query`` with ``distance_upper_bound`` does: an empty slot has
    distance inf and index m."""
    n, m = idx.shape[0], qs.shape[0]
    dist = np.full((n, k), np.inf)
    nb = np.full((n, k), m, np.int64)
    if m == 0 or n == 0:
        return dist, nb
    cell = max(radius, 1e-6)
    lo_u, lo_v, hi_u, hi_v = qs[0, 0], qs[0, 1], qs[0, 0], qs[0, 1]
    for j in range(m):
        lo_u, hi_u = min(lo_u, qs[j, 0]), max(hi_u, qs[j, 0])
        lo_v, hi_v = min(lo_v, qs[j, 1]), max(hi_v, qs[j, 1])
    nu = int((hi_u - lo_u) / cell) + 1
    nv = int((hi_v - lo_v) / cell) + 1
    while nu * nv > 4 * m + 64:      # a coarser grid is as exact (cells >= radius), and small
        cell *= 2.0
        nu = int((hi_u - lo_u) / cell) + 1
        nv = int((hi_v - lo_v) / cell) + 1
    # Counting sort of the points by cell: cell c holds order[start[c]:start[c + 1]].
    key = np.empty(m, np.int64)
    start = np.zeros(nu * nv + 1, np.int64)
    for j in range(m):
        key[j] = int((qs[j, 1] - lo_v) / cell) * nu + int((qs[j, 0] - lo_u) / cell)
        start[key[j] + 1] += 1
    for c in range(nu * nv):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    order = np.empty(m, np.int64)
    for j in range(m):
        order[fill[key[j]]] = j
        fill[key[j]] += 1
    r2 = radius * radius
    for r in range(n):
        u, v = uv[idx[r], 0], uv[idx[r], 1]
        cu = int(np.floor((u - lo_u) / cell))
        cv = int(np.floor((v - lo_v) / cell))
        found = 0
        for gv in range(max(cv - 1, 0), min(cv + 2, nv)):
            for gu in range(max(cu - 1, 0), min(cu + 2, nu)):
                c = gv * nu + gu
                for s in range(start[c], start[c + 1]):
                    j = order[s]
                    d2 = (u - qs[j, 0]) ** 2 + (v - qs[j, 1]) ** 2
                    if d2 > r2 or (found == k and d2 >= dist[r, k - 1]):
                        continue
                    # Insert into the sorted slots (squared distances until the end).
                    t = min(found, k - 1)
                    while t > 0 and dist[r, t - 1] > d2:
                        dist[r, t] = dist[r, t - 1]
                        nb[r, t] = nb[r, t - 1]
                        t -= 1
                    dist[r, t] = d2
                    nb[r, t] = j
                    found = min(found + 1, k)
        for t in range(found):
            dist[r, t] = np.sqrt(dist[r, t])
    return dist, nb

"""The compiled per-iteration sums of the registration equal their numpy formulation, the
point-to-line terms measure the distance across the 2D curve, and the grid neighbour search
equals a k-d tree query."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from vp3d.registration.kernels import (
    line_energy,
    neighbours,
    point_terms,
    rigid_system,
    trial_energy,
)


@pytest.mark.parametrize("case", range(40))
def test_neighbours_equal_a_kd_tree_query(case):
    rng = np.random.default_rng(case)
    m, n = int(rng.integers(1, 400)), int(rng.integers(1, 300))
    q = rng.uniform(0, 512, (m, 2))
    if case % 4 == 0:
        q[: m // 2] = np.round(q[: m // 2])        # points on a grid: ties and shared cells
    uv = rng.uniform(-40, 550, (n + 7, 2))
    idx = rng.permutation(n + 7)[:n]
    radius, k = float(rng.uniform(0.5, 80.0)), int(rng.integers(1, 13))
    dist, nb = neighbours(uv, idx, q, radius, k)
    d0, n0 = cKDTree(q).query(uv[idx], k=k, distance_upper_bound=radius)
    d0, n0 = d0.reshape(n, k), n0.reshape(n, k)
    assert np.array_equal(np.isinf(dist), np.isinf(d0))
    assert np.allclose(dist[np.isfinite(dist)], d0[np.isfinite(d0)], rtol=0, atol=1e-9)
    same = (nb == n0) | np.isclose(dist, d0, rtol=0, atol=1e-9)   # ties may swap
    assert same.all() and (nb[np.isinf(dist)] == m).all()


def test_neighbours_of_no_points_are_empty_slots():
    dist, nb = neighbours(np.zeros((2, 2)), np.arange(2), np.zeros((0, 2)), 5.0, 3)
    assert np.isinf(dist).all() and (nb == 0).all()


def _reference(uv, X, z, idx, dist, nb, qs, ws, sigma, floor_frac, K2, RA):
    """The numpy formulation of one IRLS iteration's rigid system (as the solver had it)."""
    ok = nb < len(qs)
    nbc = np.where(ok, nb, 0)
    a = np.where(ok, ws[nbc], 0.0) * np.exp(-np.where(ok, dist, 0.0) ** 2 / (2 * sigma**2))
    Ai = a.sum(1)
    keep = Ai > 0
    idx, a, nbc, Ai = idx[keep], a[keep], nbc[keep], Ai[keep]
    e = uv[idx, None, :] - qs[nbc]
    eu, ev = e[..., 0], e[..., 1]
    b = np.stack([(a * eu).sum(1), (a * ev).sum(1)], axis=1)
    H2 = np.empty((len(idx), 2, 2))
    H2[:, 0, 0] = Ai - (a * eu * eu).sum(1) / sigma**2
    H2[:, 1, 1] = Ai - (a * ev * ev).sum(1) / sigma**2
    H2[:, 0, 1] = H2[:, 1, 0] = -(a * eu * ev).sum(1) / sigma**2
    lam, vec = np.linalg.eigh(H2)
    lam = np.maximum(lam, floor_frac * Ai[:, None])
    Xi = X[idx]
    iz = 1.0 / Xi[:, 2]
    xu, xv = Xi[:, 0] * iz, Xi[:, 1] * iz
    Pc = np.zeros((len(idx), 2, 3))
    Pc[:, 0, 0], Pc[:, 0, 1] = K2[0, 0] * iz, K2[0, 1] * iz
    Pc[:, 0, 2] = -(K2[0, 0] * xu + K2[0, 1] * xv) * iz
    Pc[:, 1, 1], Pc[:, 1, 2] = K2[1, 1] * iz, -K2[1, 1] * xv * iz
    P = Pc @ RA
    c = z[idx].mean(0)
    zc = z[idx] - c
    Jrot = np.cross(zc[:, None, :], P)           # P . (w x zc) = w . (zc x P_row)
    J = np.concatenate([P, Jrot], axis=2)
    Hm = np.einsum("nij,nj,nkj->nik", vec, lam, vec)  # the floored kernel Hessian
    H = np.einsum("nri,nrs,nsj->ij", J, Hm, J)
    g = np.einsum("nri,nr->i", J, b)
    return idx, float(a.sum()), b, Hm, H, g, c


def test_the_compiled_rigid_system_equals_its_numpy_formulation():
    rng = np.random.default_rng(3)
    n_pts, m = 300, 250
    z = rng.normal(0, 40, (n_pts, 3))
    RA = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    X = z @ RA.T + (0.0, 0.0, 900.0)
    K2 = np.array([[1500.0, 2.0], [0.0, 1480.0]])
    uv = (X[:, :2] / X[:, 2:3]) @ K2.T + 256.0
    qs = uv[rng.permutation(n_pts)[:m]] + rng.normal(0, 2.0, (m, 2))
    ws = rng.uniform(0.2, 1.0, m)
    idx = np.flatnonzero(rng.random(n_pts) < 0.8)
    sigma = 3.0
    dist, nb = neighbours(uv, idx, qs, 3 * sigma, 12)
    keep, mass, b, S, P, _ = point_terms(uv, X, idx, dist, nb, qs, ws, sigma, 0.001, K2, RA,
                                         False, 0.3)
    H, g, c = rigid_system(S, b, P, z[idx[keep]])
    r_idx, r_mass, r_b, r_Hm, r_H, r_g, r_c = _reference(uv, X, z, idx, dist, nb, qs, ws, sigma,
                                                   0.001, K2, RA)
    assert len(keep) > 3 and np.array_equal(idx[keep], r_idx)
    assert mass == pytest.approx(r_mass, rel=1e-12)
    assert np.allclose(b, r_b, rtol=1e-10, atol=1e-12)
    assert np.allclose(S.transpose(0, 2, 1) @ S, r_Hm, rtol=1e-9, atol=1e-12)
    assert np.allclose(H, r_H, rtol=1e-9, atol=1e-9 * np.abs(r_H).max())
    assert np.allclose(g, r_g, rtol=1e-9, atol=1e-9 * np.abs(r_g).max())
    assert np.allclose(c, r_c)

    # The LM trial's kernel sum, front test and image motion, against numpy.
    R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    R *= np.sign(np.linalg.det(R))
    t = rng.normal(0, 2, 3)
    pts = z[idx[keep]]
    moved_X = (pts @ R.T + t) @ RA.T + (0.0, 0.0, 900.0)
    moved = (moved_X[:, :2] / moved_X[:, 2:3]) @ K2.T + 256.0
    nbk = nb[keep]
    okk = nbk < m
    d2 = ((moved[:, None, :] - qs[np.where(okk, nbk, 0)]) ** 2).sum(2)
    w_nb = np.where(okk, ws[np.where(okk, nbk, 0)], 0.0)
    want = float((w_nb * np.exp(-d2 / (2 * sigma**2))).sum())
    kernel, front, step = trial_energy(pts, R, t, RA, np.array([0.0, 0.0, 900.0]), K2,
                                       np.array([256.0, 256.0]), uv[idx[keep]], nbk, qs, ws,
                                       sigma)
    assert kernel == pytest.approx(want, rel=1e-12) and front
    assert step == pytest.approx(np.sqrt(((moved - uv[idx[keep]]) ** 2).sum(1).mean()))


def _straight_case(offset_px):
    """2D points every 0.5 px along the line v = 100 (u in [0, 60]) and three projected points:
    on the line mid-way, on it 1 px from its end (the kernel pulls it back along the line) and
    ``offset_px`` above it mid-way. A camera at 1000 mm, 1000 px focal length."""
    u = np.arange(0.0, 60.0 + 1e-9, 0.5)
    qs = np.stack([u, np.full_like(u, 100.0)], axis=1)
    ws = np.ones(len(qs))
    uv = np.array([[30.0, 100.0], [59.0, 100.0], [30.0, 100.0 + offset_px]])
    K2 = np.array([[1000.0, 0.0], [0.0, 1000.0]])
    X = np.column_stack([(uv - 256.0) / 1000.0 * 1000.0, np.full(3, 1000.0)])
    return uv, X, qs, ws, K2, np.eye(3)


def test_point_to_line_terms_keep_only_the_distance_across_the_curve():
    uv, X, qs, ws, K2, RA = _straight_case(0.7)
    idx = np.arange(3)
    sigma = 1.5
    dist, nb = neighbours(uv, idx, qs, 3 * sigma, 40)   # every point within 3 sigma
    _, _, b_k, _, _, _ = point_terms(uv, X, idx, dist, nb, qs, ws, sigma, 0.001, K2, RA,
                                     False, 0.3)
    keep, _, b, S, _, line = point_terms(uv, X, idx, dist, nb, qs, ws, sigma, 0.001, K2, RA,
                                         True, 0.3)
    assert np.array_equal(keep, idx)
    # The kernel pulls the point near the end along the line (toward the denser side) ...
    assert b_k[1, 0] > 0.1 * line[1, 2]
    # ... the point-to-line terms do not: no force along the line, anywhere.
    assert np.allclose(b[:, 0], 0.0, atol=1e-9)
    assert np.allclose(np.abs(line[:, 1]), 1.0)                        # normal = the v axis
    beta = line[:, 3] * np.sign(line[:, 1])                            # signed along +v
    assert np.allclose(beta, [0.0, 0.0, 0.7], atol=1e-9)
    assert np.allclose(b[:, 1], line[:, 2] * line[:, 3] * line[:, 1])
    # Its energy at the current projections is ½ Σ m β², and moving the off-line point onto
    # the line brings it to zero.
    R, t, tA, kc = np.eye(3), np.zeros(3), np.zeros(3), np.array([256.0, 256.0])
    pts = X.copy()
    e0, front, step = line_energy(pts, R, t, RA, tA, K2, kc, uv, line)
    assert front and step == pytest.approx(0.0, abs=1e-9)
    assert e0 == pytest.approx(0.5 * float(line[:, 2] @ line[:, 3] ** 2), rel=1e-12)
    pts[2, 1] -= 0.7                                   # 0.7 px at 1000 mm, f = 1000 px
    e1, _, _ = line_energy(pts, R, t, RA, tA, K2, kc, uv, line)
    assert e1 == pytest.approx(0.0, abs=1e-12) and e0 > 0.1


def test_a_point_at_a_crossing_holds_no_point_to_line_data():
    u = np.arange(-6.0, 6.0 + 1e-9, 0.5)
    qs = np.concatenate([np.stack([100 + u, np.full_like(u, 100.0)], 1),
                         np.stack([np.full_like(u, 100.0), 100 + u], 1)])
    uv = np.array([[100.3, 100.2]])
    X = np.array([[(100.3 - 256.0), (100.2 - 256.0), 1000.0]])
    K2 = np.array([[1000.0, 0.0], [0.0, 1000.0]])
    dist, nb = neighbours(uv, np.arange(1), qs, 4.5, 40)
    _, _, b, S, _, line = point_terms(uv, X, np.arange(1), dist, nb, qs, np.ones(len(qs)), 1.5,
                                      0.001, K2, np.eye(3), True, 0.3)
    assert line[0, 2] == 0.0 and np.allclose(b, 0.0)
    mass = np.exp(-dist[np.isfinite(dist)] ** 2 / (2 * 1.5**2)).sum()
    assert np.allclose(S[0].T @ S[0], 0.001 * mass * np.eye(2))      # the floor, isotropic

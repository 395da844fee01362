"""The non-rigid block: control points, the displacement regulariser E_reg and the tangent penalty.

The displacements of all N nodes are interpolated from control points (a subsample of the nodes,
about ``ctrl_spacing_mm`` apart): ``r = B c``, each row of ``B`` the normalised Gaussian weights
of the node's ``ctrl_neighbours`` nearest control points (width ``ctrl_spacing_mm``). The paper's
regulariser is evaluated on the full-resolution field: for one coordinate ``r^T R r`` with

    R = w1 I + w2 L^T L + w3 2 Ls,

``L = I - D^-1 A`` over the centerline graph (``(L r)_i`` is ``r_i`` minus the mean of its
centerline neighbours) and ``Ls`` the graph Laplacian of the node pairs closer than the spatial
radius in 3D (each pair counted from both ends, as the paper's double sum). A tangent penalty
``w_t Σ_i (t_i . r_i)^2`` (``t_i`` the unit centerline direction at node i) is added: one view of
a curve cannot observe a displacement along it, so it is regularised away instead of left to
slide. With all coordinates stacked coordinate-major (x of all nodes, then y, then z) the energy
is ``r3^T R3 r3``; on the control points it is ``c3^T (B3^T R3 B3) c3``. Everything depends only
on the tree and the weights, so it is cached.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import sparse
from scipy.spatial import cKDTree

__all__ = ["Deformation", "deformation_model", "subsample"]

Arr = NDArray[np.float64]
_CACHE: OrderedDict[bytes, Deformation] = OrderedDict()
_CACHE_SIZE = 8


def subsample(points_mm: Arr, spacing_mm: float) -> NDArray[np.int64]:
    """Indices of about one node per ``spacing_mm`` cube (the first node of each grid cell)."""
    key = np.floor(points_mm / spacing_mm).astype(np.int64)
    _, first = np.unique(key, axis=0, return_index=True)
    return np.sort(first).astype(np.int64)


@dataclass(frozen=True, eq=False)
class Deformation:
    """The control-point model of one tree. ``ctrl`` (n_c,) node index of each control point;
    ``B`` (N, n_c) CSR interpolation; ``R3`` (3N, 3N) CSR full-resolution energy (regulariser
    and tangent penalty); ``Rc3`` (3 n_c, 3 n_c) dense, ``B3^T R3 B3``; ``BtB`` (n_c, n_c)
    dense ``B^T B``."""

    ctrl: NDArray[np.int64]
    B: sparse.csr_matrix
    R3: sparse.csr_matrix
    Rc3: Arr
    BtB: Arr

    def along(self, active: NDArray[np.int64], axis: Arr) -> Arr:
        """``Σ_i (axis . r_i)^2`` on the control points ``active`` as a (3 n_a, 3 n_a) matrix,
        coordinate-major (the displacement of every node along one direction, e.g. the ray)."""
        G = self.BtB[np.ix_(active, active)]
        return np.kron(np.outer(axis, axis), G)

    def full(self, c: Arr) -> Arr:
        """Node displacements (N, 3) from control values (n_c, 3)."""
        return np.asarray(self.B @ c)

    def energy(self, r: Arr) -> float:
        """``r3^T R3 r3`` for node displacements (N, 3)."""
        r3 = r.T.reshape(-1)
        return float(r3 @ (self.R3 @ r3))

    def reduced_gradient(self, r: Arr) -> Arr:
        """``B3^T R3 r3`` (3 n_c,), coordinate-major: half the energy's gradient in ``c``."""
        g = (self.R3 @ r.T.reshape(-1)).reshape(3, -1).T    # (N, 3)
        return np.asarray(self.B.T @ g).T.reshape(-1)


def _tangents(points: Arr, parents: NDArray[np.int64]) -> Arr:
    n = len(points)
    t = np.zeros((n, 3))
    child = np.flatnonzero(parents >= 0)
    t[child] = points[child] - points[parents[child]]
    # The root takes the direction to (one of) its children.
    roots = np.flatnonzero(parents < 0)
    first_child = np.full(n, -1)
    first_child[parents[child[::-1]]] = child[::-1]
    for i in roots:
        if first_child[i] >= 0:
            t[i] = points[first_child[i]] - points[i]
    norm = np.linalg.norm(t, axis=1, keepdims=True)
    return np.where(norm > 0, t / np.maximum(norm, 1e-12), 0.0)


def _build(points: Arr, parents: NDArray[np.int64], w1: float, w2: float, w3: float,
           radius_mm: float, w_tangent: float, spacing_mm: float, k: int) -> Deformation:
    n = len(points)
    child = np.flatnonzero(parents >= 0)
    A = sparse.coo_matrix((np.ones(len(child)), (child, parents[child])), shape=(n, n)).tocsr()
    A = (A + A.T).tocsr()
    deg = np.asarray(A.sum(axis=1)).ravel()
    inv = np.where(deg > 0, 1.0 / np.maximum(deg, 1), 0.0)
    L = (sparse.identity(n, format="csr") - sparse.diags(inv) @ A).tocsr()
    R = w1 * sparse.identity(n, format="csr") + w2 * (L.T @ L)
    if w3 > 0 and radius_mm > 0:
        pairs = cKDTree(points).query_pairs(radius_mm, output_type="ndarray")
        if len(pairs):
            S = sparse.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])),
                                  shape=(n, n)).tocsr()
            S = S + S.T
            R = R + 2.0 * w3 * (sparse.diags(np.asarray(S.sum(axis=1)).ravel()) - S)
    R3 = sparse.kron(sparse.identity(3), R, format="csr")
    if w_tangent > 0:
        t = _tangents(points, parents)
        c1, c2 = np.meshgrid(np.arange(3), np.arange(3), indexing="ij")
        rows = (c1.ravel()[:, None] * n + np.arange(n)[None, :]).ravel()
        cols = (c2.ravel()[:, None] * n + np.arange(n)[None, :]).ravel()
        vals = (w_tangent * t[:, c1.ravel()] * t[:, c2.ravel()]).T.ravel()
        R3 = (R3 + sparse.coo_matrix((vals, (rows, cols)), shape=(3 * n, 3 * n))).tocsr()
    ctrl = subsample(points, spacing_mm)
    kk = min(k, len(ctrl))
    d, nb = cKDTree(points[ctrl]).query(points, k=kk)
    d, nb = d.reshape(n, kk), nb.reshape(n, kk)
    w = np.exp(-0.5 * (d / spacing_mm) ** 2)
    w /= w.sum(axis=1, keepdims=True)
    B = sparse.csr_matrix((w.ravel(), (np.repeat(np.arange(n), kk), nb.ravel())),
                          shape=(n, len(ctrl)))
    B3 = sparse.kron(sparse.identity(3), B, format="csr")
    Rc3 = np.asarray((B3.T @ R3 @ B3).todense())
    BtB = np.asarray((B.T @ B).todense())
    return Deformation(ctrl=ctrl, B=B, R3=R3, Rc3=Rc3, BtB=BtB)


def deformation_model(points: Arr, parents: NDArray[np.int64], w1: float, w2: float, w3: float,
                      radius_mm: float, w_tangent: float, spacing_mm: float,
                      k: int = 4) -> Deformation:
    """The (cached) control-point model of a centerline; the cache keys on the arrays' bytes."""
    h = hashlib.blake2b(digest_size=16)
    h.update(np.ascontiguousarray(points, np.float64).tobytes())
    h.update(np.ascontiguousarray(parents, np.int64).tobytes())
    h.update(np.array([w1, w2, w3, radius_mm, w_tangent, spacing_mm, k], np.float64).tobytes())
    key = h.digest()
    if key in _CACHE:
        _CACHE.move_to_end(key)
        return _CACHE[key]
    model = _build(points, parents, w1, w2, w3, radius_mm, w_tangent, spacing_mm, k)
    _CACHE[key] = model
    if len(_CACHE) > _CACHE_SIZE:
        _CACHE.popitem(last=False)
    return model

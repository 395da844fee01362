"""The pixel loops of the wire's endpoint analysis (:mod:`vp3d.perception.endpoint`), compiled
by numba: the spur walk of the pruning, the skeleton's 8-neighbour edges and the along-wire
distances (Dijkstra).

A wire's skeleton in a region of interest is some 30-100 pixels, so in numpy these steps
were all call overhead: about a millisecond of each tracker update, and the tip search updates
the tracker once per region it adds. Both functions here do what the numpy code did, in the
same order, so their results are the same (the tests compare them with plain-Python
references); compiled on first use and cached on disk (``cache=True``).
"""

from __future__ import annotations

import numpy as np
from numba import njit
from numpy.typing import NDArray

__all__ = ["geodesic", "prune_round", "skeleton_edges"]

# 8-neighbour steps (row, col) in the order the spur walk tries them.
_STEP_R = np.array([-1, -1, -1, 0, 0, 1, 1, 1], np.int64)
_STEP_C = np.array([-1, 0, 1, -1, 1, -1, 0, 1], np.int64)
# Each undirected edge once: right, down-left, down, down-right; and their lengths.
_EDGE_R = np.array([0, 1, 1, 1], np.int64)
_EDGE_C = np.array([1, -1, 0, 1], np.int64)
_EDGE_LEN = np.hypot(_EDGE_R, _EDGE_C).astype(np.float64)


@njit(cache=True)
def _prune_round(skel, prune_px, step_r, step_c):
    h, w = skel.shape
    deg = np.zeros((h, w), np.int64)          # before this round's removals, as walked
    for r in range(h):
        for c in range(w):
            if skel[r, c]:
                n = 0
                for k in range(8):
                    rr, cc = r + step_r[k], c + step_c[k]
                    if 0 <= rr < h and 0 <= cc < w and skel[rr, cc]:
                        n += 1
                deg[r, c] = n
    path_r = np.empty(prune_px + 1, np.int64)
    path_c = np.empty(prune_px + 1, np.int64)
    removed = False
    for r0 in range(h):
        for c0 in range(w):
            if deg[r0, c0] != 1:
                continue
            path_r[0], path_c[0] = r0, c0
            n_path = 1
            prev_r, prev_c = -1, -1
            cur_r, cur_c = r0, c0
            long_branch = False
            at_junction = False
            while True:
                if n_path > prune_px:
                    long_branch = True
                    break
                count = 0
                nr = nc = -1
                at_junction = False
                for k in range(8):
                    rr, cc = cur_r + step_r[k], cur_c + step_c[k]
                    if not (0 <= rr < h and 0 <= cc < w) or not skel[rr, cc]:
                        continue
                    if rr == prev_r and cc == prev_c:
                        continue
                    seen = False
                    for t in range(n_path):
                        if path_r[t] == rr and path_c[t] == cc:
                            seen = True
                            break
                    if seen:
                        continue
                    if count == 0:
                        nr, nc = rr, cc
                    count += 1
                    if deg[rr, cc] >= 3:
                        at_junction = True
                if count != 1 or deg[nr, nc] >= 3:
                    break
                prev_r, prev_c = cur_r, cur_c
                cur_r, cur_c = nr, nc
                path_r[n_path], path_c[n_path] = nr, nc
                n_path += 1
            if long_branch:
                continue
            if at_junction and n_path < prune_px:
                for t in range(n_path):
                    skel[path_r[t], path_c[t]] = 0
                removed = True
    return removed


def prune_round(skel: NDArray[np.uint8], prune_px: int) -> bool:
    """One round of spur pruning on ``skel`` (uint8 0/1, 2D), in place: from each endpoint (a
    pixel with one 8-neighbour before the round, in row-major order) walk along the
    skeleton while the way is unique and does not enter a junction (3+ neighbours), at most
    ``prune_px`` steps; a walk shorter than ``prune_px`` pixels that stopped beside a junction
    is a spur and is removed (later walks see the removals). Returns whether any was."""
    return bool(_prune_round(skel, int(prune_px), _STEP_R, _STEP_C))


@njit(cache=True)
def _edges(rr, cc, h, w, edge_r, edge_c, edge_len):
    n = len(rr)
    ids = np.full((h + 2, w + 2), -1, np.int64)      # padded: no bounds checks below
    for i in range(n):
        ids[rr[i] + 1, cc[i] + 1] = i
    src = np.empty(4 * n, np.int64)
    dst = np.empty(4 * n, np.int64)
    wt = np.empty(4 * n, np.float64)
    m = 0
    for k in range(4):
        for i in range(n):
            j = ids[rr[i] + 1 + edge_r[k], cc[i] + 1 + edge_c[k]]
            if j >= 0:
                src[m], dst[m], wt[m] = i, j, edge_len[k]
                m += 1
    return src[:m], dst[:m], wt[:m]


def skeleton_edges(rr: NDArray[np.int64], cc: NDArray[np.int64], shape: tuple[int, int]
                   ) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64]]:
    """The 8-neighbour edges of the skeleton pixels (``rr``, ``cc``) of an image of ``shape``,
    each undirected edge once: (source, destination, length 1 or sqrt 2), grouped by
    direction (right, down-left, down, down-right) and in pixel order within each."""
    return _edges(np.asarray(rr, np.int64), np.asarray(cc, np.int64), int(shape[0]),
                  int(shape[1]), _EDGE_R, _EDGE_C, _EDGE_LEN)


@njit(cache=True)
def _geodesic(n, src, dst, wt, starts):
    # Adjacency lists of the undirected graph (each edge given once).
    count = np.zeros(n + 1, np.int64)
    for e in range(len(src)):
        count[src[e] + 1] += 1
        count[dst[e] + 1] += 1
    start = np.cumsum(count)
    fill = start[:-1].copy()
    nbr = np.empty(2 * len(src), np.int64)
    length = np.empty(2 * len(src), np.float64)
    for e in range(len(src)):
        a, b = src[e], dst[e]
        nbr[fill[a]], length[fill[a]] = b, wt[e]
        fill[a] += 1
        nbr[fill[b]], length[fill[b]] = a, wt[e]
        fill[b] += 1
    dist = np.full(n, np.inf)
    done = np.zeros(n, np.bool_)
    for s in starts:
        dist[s] = 0.0
    for _ in range(n):      # a wire's skeleton is small: the O(n^2) scan beats a heap
        u, best = -1, np.inf
        for v in range(n):
            if not done[v] and dist[v] < best:
                u, best = v, dist[v]
        if u < 0:
            break
        done[u] = True
        for t in range(start[u], start[u + 1]):
            v = nbr[t]
            d = best + length[t]
            if d < dist[v]:
                dist[v] = d
    return dist


def geodesic(n: int, src: NDArray[np.int64], dst: NDArray[np.int64], wt: NDArray[np.float64],
             starts: NDArray[np.int64]) -> NDArray[np.float64]:
    """Shortest-path length from the nearest of ``starts`` to each of the ``n`` nodes of the
    undirected graph with edges (``src``, ``dst``) of lengths ``wt`` > 0 (inf where none
    reaches): Dijkstra, so each length is the same floating-point sum as
    :func:`scipy.sparse.csgraph.dijkstra` gives (``min_only=True``)."""
    return _geodesic(int(n), np.asarray(src, np.int64), np.asarray(dst, np.int64),
                     np.asarray(wt, np.float64), np.asarray(starts, np.int64))

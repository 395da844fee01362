"""The compiled loops of the endpoint analysis against plain references: the spur walk
(a Python walk), the edges (numpy), the components and the along-wire distances (SciPy)."""

import cv2
import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, dijkstra

from vp3d.perception.endpoint import _components, _Graph
from vp3d.perception.thinning import zhang_suen
from vp3d.perception.wire_graph import geodesic, prune_round, skeleton_edges

_STEPS = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]


def _wires(seed: int, n: int = 60):
    """Skeletons of random strokes (curves, crossings, blobs, specks)."""
    rng = np.random.default_rng(seed)
    for _ in range(n):
        h, w = (int(v) for v in rng.integers(12, 80, 2))
        img = np.zeros((h, w), np.uint8)
        for _ in range(int(rng.integers(1, 6))):
            pts = rng.integers(0, [w, h], size=(int(rng.integers(2, 6)), 2)).astype(np.int32)
            cv2.polylines(img, [pts], False, 1, int(rng.integers(1, 5)))
        img |= (rng.random((h, w)) < 0.01).astype(np.uint8)
        yield zhang_suen(img)


def _reference_prune_round(skel: np.ndarray, prune_px: int) -> bool:
    """The walk in Python, as the numpy pipeline had it (a bool skeleton, in place)."""
    H, W = skel.shape
    u8 = skel.astype(np.uint8)
    count = cv2.filter2D(u8, cv2.CV_16S, np.ones((3, 3), np.float32),
                         borderType=cv2.BORDER_CONSTANT) - u8
    deg = np.where(skel, count, 0)
    removed = False
    for r0, c0 in np.argwhere(deg == 1):
        path, prev, cur = [(r0, c0)], None, (r0, c0)
        while len(path) <= prune_px:
            nxt = [(cur[0] + dr, cur[1] + dc) for dr, dc in _STEPS
                   if 0 <= cur[0] + dr < H and 0 <= cur[1] + dc < W
                   and skel[cur[0] + dr, cur[1] + dc] and (cur[0] + dr, cur[1] + dc) != prev
                   and (cur[0] + dr, cur[1] + dc) not in path]
            if len(nxt) != 1 or deg[nxt[0]] >= 3:
                break
            prev, cur = cur, nxt[0]
            path.append(cur)
        else:
            continue
        at_junction = any(deg[p] >= 3 for p in nxt) if nxt else False
        if at_junction and len(path) < prune_px:
            rr, cc = zip(*path)
            skel[list(rr), list(cc)] = False
            removed = True
    return removed


@pytest.mark.parametrize("prune_px", [0, 3, 10])
def test_prune_round_removes_what_the_python_walk_removes(prune_px):
    changed = 0
    for skel in _wires(1):
        ref = skel.copy()
        want = _reference_prune_round(ref, prune_px)
        work = skel.astype(np.uint8)
        assert prune_round(work, prune_px) == want
        np.testing.assert_array_equal(work.astype(bool), ref)
        changed += want
    assert prune_px == 0 or changed > 5     # the cases hold spurs to remove


def test_edges_are_the_numpy_edges_in_the_same_order():
    for skel in _wires(2):
        rr, cc = np.nonzero(skel)
        h, w = skel.shape
        ids = np.full((h + 2, w + 2), -1, np.int64)
        ids[rr + 1, cc + 1] = np.arange(len(rr))
        src, dst, wt = [], [], []
        for dr, dc in ((0, 1), (1, -1), (1, 0), (1, 1)):
            other = ids[rr + 1 + dr, cc + 1 + dc]
            ok = other >= 0
            src.append(np.flatnonzero(ok)), dst.append(other[ok])
            wt.append(np.full(int(ok.sum()), np.hypot(dr, dc)))
        got = skeleton_edges(rr, cc, skel.shape)
        for a, b in zip(got, (np.concatenate(src), np.concatenate(dst), np.concatenate(wt))):
            np.testing.assert_array_equal(a, b)


def test_components_and_along_wire_distances_are_scipys():
    rng = np.random.default_rng(3)
    bridged = 0
    for skel in _wires(4):
        g = _Graph(skel, bridge_px=12)
        src, dst, wt = g.edges
        n = len(g.rr)
        graph = coo_matrix((wt, (src, dst)), shape=(n, n)).tocsr()
        _, labels = connected_components(graph, directed=False)
        np.testing.assert_array_equal(g.comp, labels)
        bridged += len(src) > len(skeleton_edges(g.rr, g.cc, skel.shape)[0])
        if n == 0:
            continue
        starts = np.unique(rng.integers(0, n, int(rng.integers(1, 4))))
        want = dijkstra(graph, directed=False, indices=starts, min_only=True)
        np.testing.assert_array_equal(geodesic(n, src, dst, wt, starts), want)
    assert bridged > 5


def test_components_join_the_bridged_pieces_in_first_pixel_order():
    piece = np.array([3, 1, 2, 3, 2, 1, 4])
    np.testing.assert_array_equal(_components(piece, np.array([4]), np.array([1])),
                                  [0, 1, 2, 0, 2, 1, 1])
    np.testing.assert_array_equal(_components(piece, np.zeros(0, int), np.zeros(0, int)),
                                  [0, 1, 2, 0, 2, 1, 3])

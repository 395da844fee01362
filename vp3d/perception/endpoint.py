"""Guidewire endpoint candidates: the Zhang-Suen skeleton of a wire mask, short spurs pruned,
and the skeleton pixels with exactly one 8-neighbour (as the paper: "the skeleton points that
have one adjacent are presumed to be candidate endpoints").

A clean wire gives exactly two candidates: the tip and the proximal end (where the wire leaves
the image or fades). Each candidate also carries its *along-wire distance* from the proximal
side of its skeleton component (the pixels within ``border_px`` of the image border or, for a
component that does not reach the border, its endpoint nearest the border): the tip is the
candidate farthest along the wire, which the tracker uses to (re-)acquire without an operator.

A mask segmented only in regions of interest is cut where the wire leaves them: pass the
``region`` that was looked at, and its boundary plays the image border's part (a cut end is a
proximal side, not a tip).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from vp3d.perception.thinning import zhang_suen
from vp3d.perception.wire_graph import geodesic, prune_round, skeleton_edges

__all__ = ["EndpointParams", "WireSkeleton", "analyze_wire", "wire_endpoints", "as_mask"]



@dataclass(frozen=True)
class EndpointParams:
    """``close_px``: radius of the morphological closing applied first (bridges gaps in the
    mask up to about twice this; 0 turns it off). ``min_area_px``: mask components smaller
    than this are dropped before skeletonizing (noise specks). ``prune_px``: skeleton branches
    shorter than this from an endpoint to a junction are spurs and removed (repeated
    ``prune_rounds`` times). ``bridge_px``: skeleton endpoints of different pieces this close
    are joined (a gap in the mask; the pieces count as one wire). ``min_length_px``: joined
    pieces with fewer skeleton pixels are dropped (blobs and short strokes are not a wire).
    ``border_px``: skeleton pixels this close to the image border are where the wire leaves
    the image (its proximal side). ``cut_length_px``: the shorter length that suffices for a
    piece cut by the boundary of the region that was segmented (``analyze_wire(region=)``).
    Defaults: measured on simulator sequences
    (``experiments/perception_eval.py``); ``prune_px`` = 10 removes Zhang-Suen spurs of
    2-4 px wide masks but also a J tip's hook shorter than that in projection."""

    close_px: int = 0
    min_area_px: int = 6
    prune_px: int = 10
    prune_rounds: int = 3
    bridge_px: int = 12
    min_length_px: int = 15
    border_px: int = 3
    cut_length_px: int = 5

    def __post_init__(self) -> None:
        for name in ("close_px", "min_area_px", "prune_px", "prune_rounds", "bridge_px",
                     "min_length_px", "border_px", "cut_length_px"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 0:
                raise ValueError(f"EndpointParams.{name} must be an int >= 0, got {v!r}")


@dataclass(frozen=True, eq=False)
class WireSkeleton:
    """``skeleton`` bool (H, W), pruned; ``endpoints_px`` (K, 2) float (col, row) candidates;
    ``along_px`` (K,) along-wire distance of each from its wire's proximal side (px);
    ``wire_id`` (K,) which wire (skeleton pieces joined across gaps) each belongs to;
    ``anchored`` (K,) whether that wire reaches the image border (then its proximal side is
    known; for a wire inside the image it is a guess: its endpoint nearest the border)."""

    skeleton: NDArray[np.bool_]
    endpoints_px: NDArray[np.float64]
    along_px: NDArray[np.float64]
    wire_id: NDArray[np.int64]
    anchored: NDArray[np.bool_]


def as_mask(mask: object) -> NDArray[np.bool_]:
    """A 2D bool array from ``mask`` (bool or numbers; > 0.5 is wire, NaN is not); ValueError
    for anything that is not a 2D numeric or bool array."""
    arr = np.asarray(mask)
    if arr.ndim != 2 or arr.size == 0 or not (arr.dtype == bool
                                              or np.issubdtype(arr.dtype, np.number)):
        raise ValueError(f"mask must be a non-empty 2D bool or numeric array, got "
                         f"{getattr(arr, 'dtype', type(mask))} {getattr(arr, 'shape', '')}")
    if arr.dtype == bool:
        return arr
    with np.errstate(invalid="ignore"):
        return np.nan_to_num(arr.astype(np.float64), nan=0.0) > 0.5


def _prune(skel: np.ndarray, prune_px: int, rounds: int) -> np.ndarray:
    """Remove branches shorter than ``prune_px`` that run from an endpoint to a junction
    (:func:`~vp3d.perception.wire_graph.prune_round`, up to ``rounds`` times)."""
    for _ in range(rounds):
        work = skel.astype(np.uint8)
        if not prune_round(work, prune_px):
            break
        # Removing a spur can leave a 2-px stub at the junction; a thinning pass cleans it.
        skel = zhang_suen(work)
    return skel


def analyze_wire(mask: object, params: EndpointParams = EndpointParams(),
                 region: NDArray[np.bool_] | None = None) -> WireSkeleton:
    """Skeleton, endpoint candidates and their along-wire distances of a wire ``mask`` (see
    the module docstring). ``region``: bool (H, W), where the mask was segmented (None: the
    whole image); skeleton pixels within ``border_px`` of its boundary count as at the border.
    An empty mask gives no candidates. ValueError only if ``mask`` (or ``region``) is not a 2D
    bool/numeric array of the right shape."""
    m = as_mask(mask)
    H, W = m.shape
    if region is not None:
        region = as_mask(region)
        if region.shape != m.shape:
            raise ValueError(f"region shape {region.shape} != mask shape {m.shape}")
    full = np.zeros((H, W), bool)
    none = WireSkeleton(full, np.zeros((0, 2)), np.zeros(0), np.zeros(0, np.int64),
                        np.zeros(0, bool))
    x, y, w, h = cv2.boundingRect(np.ascontiguousarray(m).view(np.uint8))
    if w == 0 or h == 0:
        return none
    # Work on the mask's bounding box, with a margin for the closing (and 1 px more, so the
    # skeleton may end at the image border).
    pad = params.close_px + 1
    x0, y0, x1, y1 = max(x - pad, 0), max(y - pad, 0), min(x + w + pad, W), min(y + h + pad, H)
    crop = m[y0:y1, x0:x1].astype(np.uint8)
    if region is not None:
        crop &= region[y0:y1, x0:x1]
    n, labels, stats, _ = cv2.connectedComponentsWithStats(crop, connectivity=8)
    small = np.flatnonzero(stats[1:, cv2.CC_STAT_AREA] < params.min_area_px) + 1
    if len(small):
        crop[np.isin(labels, small)] = 0
    if params.close_px > 0:
        k = 2 * params.close_px + 1
        crop = cv2.morphologyEx(crop, cv2.MORPH_CLOSE,
                                cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
    if not crop.any():
        return none
    skel = _prune(zhang_suen(crop), params.prune_px, params.prune_rounds)
    graph = _Graph(skel, params.bridge_px)
    rr, cc = graph.rr, graph.cc
    b = params.border_px
    near = (rr + y0 <= b) | (rr + y0 >= H - 1 - b) | (cc + x0 <= b) | (cc + x0 >= W - 1 - b)
    keep = graph.sizes[graph.comp] >= params.min_length_px      # per skeleton pixel
    if region is not None:
        # Outside the region, dilated by border_px: the pixels near the region's boundary
        # (computed on the crop grown by border_px, which is exact inside the crop).
        wy0, wx0 = max(y0 - b, 0), max(x0 - b, 0)
        window = ~region[wy0:min(y1 + b, H), wx0:min(x1 + b, W)]
        outside = cv2.dilate(window.view(np.uint8),
                             cv2.getStructuringElement(cv2.MORPH_RECT, (2 * b + 1, 2 * b + 1)))
        cut = outside[rr + y0 - wy0, cc + x0 - wx0].astype(bool)
        near |= cut
        # A piece the region's boundary cuts is the visible end of a longer wire (a tip just
        # inside a region after a pull-back), not a speck: it needs only cut_length_px.
        cut_piece = np.isin(graph.comp, graph.comp[cut])
        keep |= cut_piece & (graph.sizes[graph.comp] >= params.cut_length_px)
    ends = graph.ends[keep[graph.ends]]
    along = graph.along(ends, near, (H, W), (y0, x0))
    full[y0:y1, x0:x1][rr[keep], cc[keep]] = True
    pts = np.stack([cc[ends] + x0, rr[ends] + y0], axis=1).astype(np.float64)
    wire_id = graph.comp[ends].astype(np.int64)
    anchored = np.isin(wire_id, graph.comp[near])
    return WireSkeleton(full, pts.reshape(-1, 2), along, wire_id, anchored)


def _components(piece: NDArray[np.int64], a: NDArray[np.int64], b: NDArray[np.int64]
                ) -> NDArray[np.int64]:
    """Per pixel, its component once the pieces ``a[k]`` and ``b[k]`` are joined, numbered
    0, 1, ... in the order of each component's first pixel (the numbering of
    :func:`scipy.sparse.csgraph.connected_components` on the same graph)."""
    root = np.arange(int(piece.max(initial=0)) + 1)

    def find(x: int) -> int:
        while root[x] != x:
            root[x] = root[root[x]]
            x = int(root[x])
        return x

    for x, y in zip(a.tolist(), b.tolist()):
        rx, ry = find(x), find(y)
        if rx != ry:
            root[max(rx, ry)] = min(rx, ry)
    label = np.array([find(x) for x in range(len(root))])[piece]
    _, first, inverse = np.unique(label, return_index=True, return_inverse=True)
    rank = np.empty(len(first), np.int64)
    rank[np.argsort(first)] = np.arange(len(first))
    return rank[inverse.ravel()]


class _Graph:
    """The skeleton as a graph: 8-neighbour edges (length 1 or sqrt 2) plus *bridges* between
    endpoints of different pieces closer than ``bridge_px`` (a gap in the mask), their
    connected components (``comp`` per pixel, ``sizes`` in pixels) and endpoints (indices)."""

    def __init__(self, skel: np.ndarray, bridge_px: float):
        rr, cc = np.nonzero(skel)
        self.rr, self.cc = rr, cc
        n = len(rr)
        src_a, dst_a, wt_a = skeleton_edges(rr, cc, skel.shape)
        deg = np.bincount(src_a, minlength=n) + np.bincount(dst_a, minlength=n)
        self.ends = np.flatnonzero(deg == 1)
        # The pieces of the 8-neighbour graph are the skeleton's 8-connected components.
        piece = cv2.connectedComponents(skel.astype(np.uint8), connectivity=8)[1][rr, cc]
        e = self.ends
        pairs = np.zeros((2, 0), np.int64)
        if len(e) > 1 and bridge_px > 0:
            d = np.hypot(rr[e, None] - rr[None, e], cc[e, None] - cc[None, e])
            i, j = np.nonzero((d <= bridge_px) & (piece[e, None] != piece[None, e]))
            up = i < j
            pairs = np.stack([e[i[up]], e[j[up]]])
            src_a, dst_a = np.r_[src_a, pairs[0]], np.r_[dst_a, pairs[1]]
            wt_a = np.r_[wt_a, d[i[up], j[up]]]
        self.edges = (src_a, dst_a, wt_a)
        self.comp = _components(piece, piece[pairs[0]], piece[pairs[1]])
        self.sizes = np.bincount(self.comp)

    def along(self, ends: np.ndarray, near: np.ndarray, shape: tuple[int, int],
              offset: tuple[int, int]) -> NDArray[np.float64]:
        """Geodesic distance from each endpoint's component's proximal side (its pixels
        ``near`` the image border, else its endpoint nearest the border) to each endpoint."""
        if len(ends) == 0:
            return np.zeros(0)
        rr, cc, comp = self.rr, self.cc, self.comp
        H, W = shape
        y0, x0 = offset
        starts = []
        for lab in np.unique(comp[ends]):
            mine = np.flatnonzero((comp == lab) & near)
            if len(mine) == 0:
                cand = ends[comp[ends] == lab]
                edge = np.minimum.reduce([rr[cand] + y0, H - 1 - rr[cand] - y0, cc[cand] + x0,
                                          W - 1 - cc[cand] - x0])
                mine = cand[[int(np.argmin(edge))]]
            starts.extend(mine.tolist())
        dist = geodesic(len(rr), *self.edges, np.asarray(starts, np.int64))
        d = dist[ends]
        return np.where(np.isfinite(d), d, 0.0).astype(np.float64)


def wire_endpoints(mask: object, params: EndpointParams = EndpointParams()) -> NDArray[np.float64]:
    """Endpoint candidates (K, 2) float (col, row) of a wire ``mask``: Zhang-Suen skeleton
    pixels with exactly one 8-neighbour after spur pruning. ValueError only for a non-2D or
    non-numeric mask; an empty mask gives (0, 2)."""
    return analyze_wire(mask, params).endpoints_px

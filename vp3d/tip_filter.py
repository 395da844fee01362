"""Lifting as a Bayes filter over the vessel tree: where is the tip, given every frame so far?

:func:`vp3d.lifting.lift_tip` decides one frame at a time from the previous node. Where two
vessels overlap in the image for several frames (the left subclavian seen along the top of the
descending aorta, the ascending aorta behind the arch), one wrong decision is then kept: the
next frame's window is centred on it. :class:`TipFilter` keeps a belief over all tree nodes
instead and updates it each loop with two things the pilot knows:

* **motion** (predict): the robot's translation since the last estimate moves the tip along the
  tree. For a node pair (i, j) within ``window_mm`` of travel (below), the signed displacement
  ``s = depth(j) - depth(i)`` (travel from the entry along the tree) is scored with a normal
  density around ``gain * translate_mm``; an advance cannot go back toward the entry by more
  than ``back_slack_mm`` (a buckling wire, a J tip that flips), a retraction cannot go into
  another branch by more than ``retract_slack_mm`` (it retraces the way it came: both read on
  centerline length). Depth is the wire's travel along the tree: centerline length, except
  where a push crosses a narrow side branch's entry stretch (:func:`vp3d.ostium.entry_stretch`:
  its first nodes, inside the lumen of the vessel it leaves, between that vessel's axis and
  its wall). A wire at the wall enters the ostium without travelling along that stretch, one
  on the axis travels all of it, so a push's travel across it is anywhere between none and its
  length: where a pair's way crosses such a stretch, ``s`` spans an interval and the pair's
  score is the normal density averaged over it (uniformly: a branch keeps its share of the
  belief per mm of travel, spread over more of its nodes). A still wire stays where it is and
  a pull-back retraces the way it came: both keep the centerline length;
* **appearance** (update): the tracked 2D tip lies inside the projected tube of the node that
  holds it, uniformly across the tube's width, so the likelihood is ``1 / r_px`` inside (a
  narrow vessel explains a tip better than a wide one that also covers it: Bayes, not a
  tie-break) with a Gaussian fall-off of ``sigma_px`` outside (tracking and registration error).
  Along the projected vessel it is uniform too, over what the lumen's cross-section covers
  there (``r_px`` times the sine of the vessel's inclination to the image plane): a wire
  against the wall of a vessel seen nearly end-on shows up that far along it, in every frame,
  and a peaked likelihood read that same offset as fresh evidence each time, pulling the
  belief some 5-8 mm along the vessel (the right subclavian in the LAO 60 view of task 3 of
  ``experiments/registration.py``).

A small uniform share ``relocate`` of the predicted belief lets it recover when the tip shows up
where the belief did not expect it: only then, when the tubes the belief holds fit the tip far
worse than the best tube does (``relocate_below``). Mixed in every frame, the share would add up
where two vessels overlap in the image: a narrower vessel there explains the tip a little better
than the wide one that holds it, in every frame (it is the same tip on the same wall, not fresh
evidence), and some 20 frames of that made a jump of 250 mm along the tree the estimate (task 2
of ``experiments/registration.py``, at the left common carotid's target). The estimate is the
node of largest belief, its 3D point moved to the viewing ray as :func:`lift_tip` moves one;
its branch is the one whose lumen holds that node's point
(:attr:`~vp3d.tree.VesselTree.lumen_branch_ids`), the rule that names the branch of the true
tip too: a side branch's first nodes, inside the parent at the ostium, are the parent's. The
filter is deterministic; the tree's neighbourhood tables are cached per tree.
"""

from __future__ import annotations

import dataclasses
import math
import weakref
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import sparse
from scipy.sparse import csgraph
from scipy.special import ndtr

from vp3d.errors import InputError
from vp3d.geometry import Camera
from vp3d.lifting import (
    Lifted,
    LiftingParams,
    _edge_graph,
    _edge_lengths_mm,
    _lift,
    _path_lengths,
    _registered,
    _Registration,
    lift_tip,
)
from vp3d.ostium import entry_stretch
from vp3d.tree import VesselTree

__all__ = ["FilterParams", "TipFilter"]


@dataclass(frozen=True)
class FilterParams:
    """``window_mm``: the longest move along the tree in one loop (one command moves the tip
    up to ~12 mm; two when a frame was missed); ``gain``: the expected tip motion per mm of
    commanded translation; ``motion_sigma``: the spread of the tip motion as a fraction of the
    command, at least ``motion_sigma_min_mm``. Measured in physics with
    ``experiments/estimate_eval.py`` on the frame-by-frame lifting's 20-trial benchmark (17,137
    vp3d and vp3d-plus translations): the true tip's change of depth along the tree over the
    command has median 0.97 (25-75 %: 0.81-1.06), and a residual spread of 3.8 mm at 8-12 mm
    commands (0.3 x 10 mm = 3 mm is the default);
    ``back_slack_mm`` / ``retract_slack_mm``: see the module docstring; ``sigma_px``: the 2D
    error outside the projected tube; ``relocate``: the uniform share of the predicted belief,
    mixed in when the predicted belief's mean tube fit (the likelihood without its ``1 / r_px``)
    is below ``relocate_below`` times the best node's (0.01: the tip some 3 ``sigma_px`` outside
    every tube it holds; 0.001 and 0.1 gave the same lifting in a throwaway sweep of
    ``experiments/registration.py``'s lifting part);
    ``point_mm``: the reported point is the nearest projected point (as :func:`lift_tip`
    takes it) on the edges of the node of largest belief's branch within this distance along
    the tree of it; 0, the default, reports that node itself. Along a vessel seen nearly
    end-on the nearest projected point lies where the wire's offset from the centerline puts
    it, not where the tip is: with 3 mm, 37 (and with the uniform likelihood along, 45) of
    task 3's 60 frames in ``experiments/registration.py`` had the 3D tip within the local
    radius, with 0, 52 (throwaway runs of that experiment's lifting part, task by task);
    ``entry_ratio``: a side branch narrower than this share of the radius at its fork has an
    entry stretch (the module docstring; :func:`vp3d.ostium.entry_stretch`); 0 turns the
    stretch model off (travel is centerline length everywhere, the model before 2026-12-25).
    Without it, travel into a side branch from a wide vessel is overestimated by up to that
    vessel's radius and the belief lags behind a wire that entered one (task 5, the left
    subclavian's first loop after the arch: one 16 mm push moved the tip 30 mm along the
    benchmark's map). On the physics benchmark (seeds 0-19; ``python
    experiments/estimate_eval.py results/bench/episodes.jsonl``) the estimate is within the
    local radius of the true tip in 93.0 % (vp3d) and 92.7 % (vp3d-plus) of frames, against
    88.9 % and 91.7 % without, and vp3d and vp3d-plus reached 100 and 100 of 100 (99 and 98
    without); vp3d-plus's task 4 took 21.4 mean loops against 16.8 (in 6 of 20 episodes the
    wire goes on up the aorta past the mesenteric's ostium 4 times instead of 2, the estimate
    following it each time); the kinematic world, whose tip slides along the centerline across
    every stretch, loses its task 4 (``docs/results.md``, *Kinematic fake world*). In throwaway
    replays of 69 recorded episodes (not committed), widths 0.5 and 0.85 gave the same as
    0.7; with no width test (every branch) the arch's pieces in the skeletonized map
    (branches as wide as the arch) became stretches, and task 2's frames within the radius
    fell from 91 % to 83 %; the same replays chose the interval over a fixed share of the
    stretch."""

    window_mm: float = 30.0
    gain: float = 1.0
    motion_sigma: float = 0.3
    motion_sigma_min_mm: float = 2.0
    back_slack_mm: float = 8.0
    retract_slack_mm: float = 2.0
    sigma_px: float = 3.0
    relocate: float = 1e-3
    relocate_below: float = 0.01
    point_mm: float = 0.0
    entry_ratio: float = 0.7

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if not math.isfinite(value) or value < 0:
                raise InputError(f"must be a finite number >= 0, got {value}", field=f.name)
        if self.window_mm <= 0 or self.motion_sigma_min_mm <= 0 or self.sigma_px <= 0:
            raise InputError("window_mm, motion_sigma_min_mm and sigma_px must be > 0",
                             field="FilterParams")
        if self.relocate >= 1:
            raise InputError(f"must be < 1, got {self.relocate}", field="relocate")
        if self.relocate_below > 1:
            raise InputError(f"must be <= 1, got {self.relocate_below}", field="relocate_below")


@dataclass(frozen=True)
class _Pairs:
    """Node pairs (i, j) within the window: the signed displacement along the centerline and
    with the entry stretches crossed at no cost (the same but where the way crosses one), and
    how far the way goes back toward the entry (up to the common ancestor) and then forward
    (down from it) along the centerline."""

    rows: NDArray[np.int64]
    cols: NDArray[np.int64]
    indptr: NDArray[np.int64]
    signed_mm: NDArray[np.float64]
    short_mm: NDArray[np.float64]
    up_mm: NDArray[np.float64]
    down_mm: NDArray[np.float64]


_LIFTING = LiftingParams()
# Sparse graphs drop explicit zeros: a stretch's edge keeps at least this length (mm).
_MIN_EDGE_MM = 1e-6

_PAIRS: weakref.WeakKeyDictionary[VesselTree, dict[tuple[float, float], _Pairs]] = \
    weakref.WeakKeyDictionary()


def _window_pairs(short: sparse.csr_matrix, full: sparse.csr_matrix | None, window_mm: float,
                  chunk: int = 256) -> tuple[NDArray[np.int64], NDArray[np.int64],
                                             NDArray[np.float64]]:
    """Every node pair (i, j) within ``window_mm`` on ``short`` (the diagonal included), in
    row-major order, and the way between them on ``full`` (inf past twice the window; on
    ``short`` itself when ``full`` is None). Dijkstra runs from ``chunk`` sources at a time,
    so the memory is ``chunk`` rows of distances, not a dense N x N matrix."""
    n = short.shape[0]
    rows, cols, way = [], [], []
    for start in range(0, n, chunk):
        sources = np.arange(start, min(start + chunk, n))
        d = csgraph.dijkstra(short, directed=False, indices=sources, limit=window_mm)
        r, c = np.nonzero(np.isfinite(d))
        if full is not None:
            d = csgraph.dijkstra(full, directed=False, indices=sources, limit=2 * window_mm)
        rows.append(sources[r])
        cols.append(c.astype(np.int64))
        way.append(d[r, c])
    return np.concatenate(rows), np.concatenate(cols), np.concatenate(way)


def _pairs(tree: VesselTree, window_mm: float, entry_ratio: float) -> _Pairs:
    """The pair table, cached per tree: pairs within ``window_mm`` of the shortest travel (the
    entry stretches crossed at no cost), their depth change with the stretches at no cost and
    at full length, and their way's centerline length up and down for the slack tests. Built
    when a filter is made, not in a loop."""
    cache = _PAIRS.setdefault(tree, {})
    key = (window_mm, entry_ratio)
    if key not in cache:
        n = len(tree)
        length = _edge_lengths_mm(tree)
        stretch = np.zeros(len(length), bool)
        stretch[:n - 1] = entry_stretch(tree, entry_ratio)[tree.edges[:n - 1, 1]]
        full = _edge_graph(tree, length)
        short = _edge_graph(tree, np.where(stretch, _MIN_EDGE_MM, length))
        rows, cols, way = _window_pairs(short, full if stretch.any() else None, window_mm)
        signed = []
        for graph in (full, short):
            depth = csgraph.dijkstra(graph, directed=False, indices=tree.root)
            signed.append(depth[cols] - depth[rows])
        up = 0.5 * (way - signed[0])     # inf where the centerline way is past the limit
        with np.errstate(invalid="ignore"):     # inf - inf past the limit, replaced by inf
            down = np.where(np.isfinite(way), way - up, np.inf)
        indptr = np.searchsorted(rows, np.arange(n + 1))
        cache[key] = _Pairs(rows, cols, indptr, signed[0], signed[1], up, down)
    return cache[key]


class TipFilter:
    """The belief over the nodes of ``tree`` where the guidewire tip is.

    ``update(tip_px, camera, registration, translate_mm)`` once per frame with a tracked tip:
    ``translate_mm`` is the robot's translation since the previous update (0 on the first);
    the answer is a :class:`~vp3d.lifting.Lifted` for the node of largest belief.
    ``reset()`` forgets everything (the next update is a first frame, lifted as
    :func:`lift_tip` lifts one).
    """

    def __init__(self, tree: VesselTree, params: FilterParams = FilterParams(),
                 lifting: LiftingParams = _LIFTING):
        self.tree, self.params, self.lifting = tree, params, lifting
        self._pairs = _pairs(tree, params.window_mm, params.entry_ratio)
        # Each node's neighbour for the vessel's direction: its parent (the root: a child).
        par = np.asarray(tree.parents)
        kids = np.flatnonzero(par == int(tree.root))
        self._neighbour = np.where(par >= 0, par, int(kids[0]) if len(kids) else 0)
        self.belief: NDArray[np.float64] | None = None

    def reset(self) -> None:
        self.belief = None

    def _weights(self, translate_mm: float, pick: NDArray[np.bool_] | slice = slice(None)
                 ) -> NDArray[np.float64]:
        """Unnormalized motion weights of the pairs ``pick`` for ``translate_mm``."""
        p, q = self.params, self._pairs
        c = float(translate_mm)
        sigma = max(p.motion_sigma * abs(c), p.motion_sigma_min_mm)
        x = p.gain * c
        lo = q.signed_mm[pick]
        w = np.exp(-0.5 * ((lo - x) / sigma) ** 2)
        # Only a push can take the short way across an entry stretch: without one the wire
        # stays where it is, and a pull-back retraces the way it came.
        hi = q.short_mm[pick] if c > 0 else lo
        wide = np.flatnonzero(np.abs(hi - lo) > 1e-3 * sigma)
        if len(wide):   # the density averaged over the interval, in the same units
            a, b = np.minimum(lo[wide], hi[wide]), np.maximum(lo[wide], hi[wide])
            w[wide] = (math.sqrt(2 * math.pi) * sigma / (b - a)
                       * (ndtr((b - x) / sigma) - ndtr((a - x) / sigma)))
        if c > 0:
            w[q.up_mm[pick] > p.back_slack_mm] = 0.0
        elif c < 0:
            w[q.down_mm[pick] > p.retract_slack_mm] = 0.0
        return w

    def transition(self, translate_mm: float) -> sparse.csr_matrix:
        """The row-stochastic motion model for a translation of ``translate_mm``: row i is
        where a tip at node i goes (every row holds its diagonal, so none is empty)."""
        q, n = self._pairs, len(self.tree)
        w = self._weights(translate_mm)
        total = np.add.reduceat(w, q.indptr[:-1])
        w /= np.maximum(total, 1e-300)[q.rows]
        return sparse.csr_matrix((w, q.cols, q.indptr), shape=(n, n))

    def predict(self, belief: NDArray[np.float64], translate_mm: float) -> NDArray[np.float64]:
        """``belief @ transition(translate_mm)``, computed from the rows that hold mass only
        (the belief is concentrated: a few branches' worth of nodes)."""
        q, n = self._pairs, len(self.tree)
        active = belief > 1e-12 * float(belief.max())
        pick = active[q.rows]
        rows, cols = q.rows[pick], q.cols[pick]
        w = self._weights(translate_mm, pick)
        total = np.bincount(rows, weights=w, minlength=n)
        w *= belief[rows] / np.maximum(total[rows], 1e-300)
        return np.bincount(cols, weights=w, minlength=n)

    def tube_fit(self, tip_px: NDArray[np.float64], camera: Camera,
                 registration: _Registration | None
                 ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """How well each node's projected tube holds ``tip_px``, in [0, 1] (0 behind the
        source), and each node's projected radius (px; inf behind the source); ``fit / r_px``
        is the filter's likelihood, p(tip_px | tip at node j) up to a constant.

        The tip lies within the lumen, across the vessel from its nearest centerline node:
        across the projected vessel anywhere in the tube's width; along it, anywhere within
        what an across offset shows along the axis when the vessel is inclined to the image
        plane (``r_px * sin(inclination)``). Both are uniform, with a Gaussian fall-off
        outside (``sigma_px``; along, also half the projected node spacing). A vessel seen
        end-on thus leaves the tip's place along it to the motion model, and one in the image
        plane is sharp along."""
        reg = _registered(self.tree, registration)
        uv = camera.project(reg)
        depth = camera.depth_mm(reg)
        ok = np.isfinite(uv).all(1) & (depth > 0)
        scale = np.where(ok, camera.K[0, 0] / np.where(ok, depth, 1.0), 0.0)   # px per mm
        r_px = np.where(ok, np.maximum(scale * self.tree.radii_mm, 0.5), np.inf)
        rel = np.where(ok[:, None], tip_px - uv, 0.0)
        nb = self._neighbour
        tangent = np.where((ok & ok[nb])[:, None], uv - uv[nb], 0.0)
        step_px = np.linalg.norm(tangent, axis=1)
        step_mm = np.linalg.norm(reg - reg[nb], axis=1)
        cos = np.clip(step_px / np.maximum(scale * step_mm, 1e-9), 0.0, 1.0)
        along = (rel * tangent).sum(1) / np.maximum(step_px, 1e-9)
        across = np.sqrt(np.maximum((rel * rel).sum(1) - along * along, 0.0))
        sigma = self.params.sigma_px
        half_along = r_px * np.sqrt(1.0 - cos * cos)
        spread = np.sqrt(sigma * sigma + 0.25 * step_px * step_px)
        out = np.maximum(across - r_px, 0.0) / sigma
        out_along = np.maximum(np.abs(along) - half_along, 0.0) / spread
        fit = np.exp(-0.5 * (out * out + out_along * out_along))
        return np.where(ok, fit, 0.0), r_px

    def update(self, tip_px: ArrayLike, camera: Camera, registration: _Registration | None,
               translate_mm: float = 0.0) -> Lifted:
        """Predict with ``translate_mm`` (the robot's translation since the last update), weigh
        with the tip pixel, and lift onto the node of largest belief (see the class docstring)."""
        tip = np.asarray(tip_px, np.float64).reshape(-1)
        if tip.shape != (2,) or not np.isfinite(tip).all():
            raise InputError(f"must be a finite (u, v) pixel, got {tip_px!r}", field="tip_px")
        if not math.isfinite(translate_mm):
            raise InputError(f"must be finite, got {translate_mm}", field="translate_mm")
        n, p = len(self.tree), self.params
        fit, r_px = self.tube_fit(tip, camera, registration)
        mixed = False
        if self.belief is None:
            first = lift_tip(tip, self.tree, camera, registration, params=self.lifting)
            prior = np.zeros(n)
            prior[first.node] = 1.0
            predicted = prior = self.predict(prior, 0.0)
        else:
            predicted = prior = self.predict(self.belief, translate_mm)
            mixed = float(predicted @ fit) < p.relocate_below * float(fit.max())
            if mixed:
                prior = (1 - p.relocate) * predicted + p.relocate / n
        likelihood = fit / r_px
        posterior = prior * likelihood
        if not posterior.sum() > 0:   # the tip explains no node at all (far outside every tube)
            posterior = likelihood + 1e-300
        posterior /= float(posterior.sum())
        node = int(np.argmax(posterior))
        relocated = mixed and bool((1 - p.relocate) * predicted[node] < p.relocate / n)
        self.belief = posterior
        branch = self.tree.branch_ids
        if self.params.point_mm > 0:
            near = _path_lengths(self.tree, node, self.params.point_mm)
            near[branch != branch[node]] = np.inf
        else:   # the node itself: no graph search (about 0.2 ms a loop on the default map)
            near = np.full(n, np.inf)
            near[node] = 0.0
        lifted = _lift(tip, self.tree, camera, registration, near, None, 0.0)
        return dataclasses.replace(lifted, n_candidates=int((posterior > 1e-6).sum()),
                                   relocated=relocated)

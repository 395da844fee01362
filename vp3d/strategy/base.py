"""What a navigation strategy sees and says: :class:`Observation`, :class:`Command`, and the
:class:`Strategy` protocol that the pilot loop and the benchmark harness call.

A strategy is the last stage of one control loop (DESIGN §3): it gets what the pilot *estimates*
(the lifted 3D tip, never ground truth), the pre-operative :class:`~vp3d.tree.VesselTree` and the
operator's target, and answers one robot command. Route geometry helpers shared by the
strategies live here too (pure functions of a tree and a node path).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vp3d.tree import VesselTree

__all__ = ["Observation", "Command", "Strategy", "RoutePosition", "route_position",
           "route_arc_mm"]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


def _vec3(value: ArrayLike, name: str) -> FloatArray:
    arr = np.array(value, dtype=np.float64).reshape(-1)
    if arr.shape != (3,) or not np.isfinite(arr).all():
        raise ValueError(f"Observation.{name} must be 3 finite numbers, got {value!r}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class Observation:
    """What the pilot knows at one loop (estimates only, never ground truth).

    ``tip_node``: the tree node of the estimated 3D tip (the lifting's centerline node);
    ``tip_mm``: the estimated 3D tip (3,) in the tree's frame, mm; ``tip_found``: False when
    the 2D endpoint was not found this frame; ``registration_ok``: False when the 3D-2D
    registration did not converge (the lifted tip is then not trusted); ``tip_history_mm``:
    (K, 3) earlier estimates, oldest first (may be empty); ``tip_direction``: optional unit
    vector, the estimated direction the angled tip points to (e.g. the wire's distal end in
    the image, lifted: then without its component along the viewing ray), None when unknown;
    ``view_direction``: optional unit vector, the viewing ray at the tip (source to tip): the
    one direction a single frame cannot resolve, None when unknown; ``reach_visible``: False
    when this view cannot show the tip at the target (the vessel there is so foreshortened
    that a tip anywhere across its lumen may lie several mm along it): the strategy then never
    claims arrival (the operator confirms it).

    When ``usable`` is False, ``tip_node`` and ``tip_mm`` are ignored (build one with
    :meth:`lost`).
    """

    tip_node: int
    tip_mm: FloatArray
    tip_found: bool = True
    registration_ok: bool = True
    tip_history_mm: FloatArray | None = None
    tip_direction: FloatArray | None = None
    view_direction: FloatArray | None = None
    reach_visible: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "tip_node", int(self.tip_node))
        object.__setattr__(self, "tip_mm", _vec3(self.tip_mm, "tip_mm"))
        hist = np.zeros((0, 3)) if self.tip_history_mm is None else np.array(
            self.tip_history_mm, dtype=np.float64).reshape(-1, 3)
        hist.setflags(write=False)
        object.__setattr__(self, "tip_history_mm", hist)
        for name in ("tip_direction", "view_direction"):
            if getattr(self, name) is not None:
                d = _vec3(getattr(self, name), name)
                norm = float(np.linalg.norm(d))
                if norm < 1e-9:
                    raise ValueError(f"Observation.{name} must not be zero")
                d = d / norm
                d.setflags(write=False)
                object.__setattr__(self, name, d)

    @property
    def usable(self) -> bool:
        """The tip estimate can be trusted: the tip was found and the registration holds."""
        return self.tip_found and self.registration_ok

    @classmethod
    def from_tip(cls, tree: VesselTree, tip_mm: ArrayLike, **kwargs: object) -> Observation:
        """An observation of an estimated tip point; its node is the tree's nearest node."""
        return cls(tip_node=int(tree.nearest_node(np.asarray(tip_mm, float))), tip_mm=tip_mm,
                   **kwargs)  # type: ignore[arg-type]

    @classmethod
    def lost(cls, *, tip_found: bool = False, registration_ok: bool = True) -> Observation:
        """'No usable tip this loop' (endpoint not found, or registration failed)."""
        return cls(tip_node=-1, tip_mm=np.zeros(3), tip_found=tip_found,
                   registration_ok=registration_ok)


@dataclass(frozen=True)
class Command:
    """One robot command: advance (> 0) or retract (< 0) ``translate_mm`` and roll
    ``rotate_deg`` about the wire axis. ``done``: the strategy believes the target is reached
    (the command is then (0, 0)); ``rule``: which rule produced it, for logs and tests (the
    Algorithm 1 line for the paper's strategy, e.g. ``"L5 backward"``)."""

    translate_mm: float
    rotate_deg: float
    done: bool = False
    rule: str = ""

    def __post_init__(self) -> None:
        for name in ("translate_mm", "rotate_deg"):
            value = float(getattr(self, name))
            if not math.isfinite(value):
                raise ValueError(f"Command.{name} must be finite, got {value}")
            object.__setattr__(self, name, value)

    @property
    def pair(self) -> tuple[float, float]:
        """``(translate_mm, rotate_deg)`` as ``Robot.command`` takes them."""
        return self.translate_mm, self.rotate_deg


@runtime_checkable
class Strategy(Protocol):
    """A navigation strategy: reset once per episode, then one :meth:`step` per loop."""

    name: str

    def reset(self, tree: VesselTree, target_node: int, rng: np.random.Generator, *,
              target_mm: ArrayLike | None = None) -> None:
        """Start an episode toward ``target_node`` of ``tree`` (the target point
        ``target_mm`` defaults to that node's point). ``rng`` is the strategy's only source of
        randomness (one seed, one sequence of commands)."""
        ...

    def step(self, obs: Observation) -> Command:
        """The command for this loop, given what the pilot estimates."""
        ...


# ---------------------------------------------------------------------- route geometry
def route_arc_mm(tree: VesselTree, path: ArrayLike) -> FloatArray:
    """Cumulative arc length (mm) of each node of ``path`` from its first node."""
    pts = tree.points_mm[np.asarray(path, np.int64)]
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])


@dataclass(frozen=True)
class RoutePosition:
    """Where a point lies along a node path: ``index`` of the nearest path node, ``arc_mm``
    along the path (projected onto the nearest polyline segment), ``to_end_mm`` left to the
    path's last node, ``to_fork_mm`` to the next node ahead where the path *descends* through
    a bifurcation (inf when none), ``fork_index`` that node's path index (-1 when none),
    ``past_fork_index`` the path index of the last such node behind the point (-1 when none)."""

    index: int
    arc_mm: float
    to_end_mm: float
    to_fork_mm: float
    fork_index: int
    past_fork_index: int = -1


def route_position(tree: VesselTree, path: IntArray, arc_mm: FloatArray,
                   point_mm: FloatArray) -> RoutePosition:
    """Locate ``point_mm`` along ``path`` (with its :func:`route_arc_mm`)."""
    pts = tree.points_mm[path]
    i = int(np.argmin(np.linalg.norm(pts - point_mm, axis=1)))
    s = float(arc_mm[i])
    for j in (i - 1, i):   # project onto the neighbouring segments for sub-node precision
        if 0 <= j < len(path) - 1:
            seg = pts[j + 1] - pts[j]
            t = float(np.dot(point_mm - pts[j], seg) / max(float(np.dot(seg, seg)), 1e-12))
            if 0.0 <= t <= 1.0:
                s = float(arc_mm[j] + t * (arc_mm[j + 1] - arc_mm[j]))
                break
    depth, nchild = tree.depth, tree.n_children
    forks = np.flatnonzero((nchild[path[:-1]] >= 2) & (depth[path[1:]] > depth[path[:-1]]))
    ahead = arc_mm[forks] >= s - 1e-9
    fork = int(forks[ahead][0]) if ahead.any() else -1
    past = int(forks[~ahead][-1]) if (~ahead).any() else -1
    return RoutePosition(index=i, arc_mm=s, to_end_mm=float(arc_mm[-1] - s),
                         to_fork_mm=float(arc_mm[fork] - s) if fork >= 0 else math.inf,
                         fork_index=fork, past_fork_index=past)

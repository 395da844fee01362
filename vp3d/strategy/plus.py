"""vp3d-plus: Algorithm 1's state machine with motion intensities read off the map.

The paper names its limitation: fixed motion intensities (c in [8, 12] mm, one roll step) make
some turns slow. vp3d-plus keeps every rule of :class:`BackwardForward` (same flags, same
counter, same replanning, same inputs: the estimated tip, the tree, the target; never ground
truth) and changes only how far and how much each rule moves:

* **Translation by distance to the next fork** (L6, L13, L14). Far from the next bifurcation on
  the route, advance up to ``max_step_mm`` but stop ``approach_mm`` before the fork; at the fork,
  cross it by ``probe_mm`` only, so a wrong branch is seen (M says "off path") while the tip is
  still shallow in it; never advance past the target node. Why: the loop count is dominated by
  straight runs taken 10 mm at a time and by deep excursions into wrong branches.
* **Short steps just inside a side branch** (L6, L13, L14). For the first ``enter_mm`` past a
  fork where the route takes a child narrower than its sibling, advance at most
  ``enter_step_mm``. Why: in physics a 20 mm push from a tip just inside the left renal or the
  superior mesenteric ostium buckles the wire back into the aorta (traced on task 1, where it
  cost vp3d-plus a trial at the loop limit).
* **Re-cross by probe_mm after a retreat** (L14). The L15 retreat left the tip ``approach_mm``
  before the fork, so the first advance after it is at most ``approach_mm + probe_mm``, however
  far behind the fork the estimate lags (a lagging estimate made it a 20 mm push past the fork).
* **Retreat exactly out of a wrong branch** (L15). Back up by the tree distance from the tip to
  the path (where it left it) plus ``approach_mm``: one command instead of several c-steps, and
  no overshoot back past the previous fork.
* **Roll search per fork** (L15; L14 rolls 0). After entering a wrong branch at a fork, roll to
  the commanded roll of the first failure there plus 180, 90, 270, 45, ... degrees (each try
  halves the unexplored roll range) instead of 30 degrees at a time. Without an estimate of the
  tip's bend the roll is the only knob, and the commanded roll is known to the pilot.
* **Aim before a fork, when the pilot estimates the tip's direction** (L13, L14 with
  ``Observation.tip_direction``): roll by the signed angle, about the vessel axis, between the
  tip's bend and the side where the route's child leaves (away from the other children). The
  pilot reads the bend from the image (:mod:`vp3d.perception.tip_bend`), which shows only its
  part across the viewing ray; so with ``Observation.view_direction`` known, a fork whose
  route side lies within 30 degrees of the ray (``aim_min_seen``) is not aimed. Why: the
  roll search of L15 finds the side by trial, one wrong-branch excursion per try; one look
  at the tip before the fork saves those (traced on task 4, where the reverse-angle superior
  mesenteric took vp3d-plus up to 119 loops), and aiming at a side the view cannot show
  cost loops (task 5, where the left subclavian leaves the arch along the RAO 45 ray).
* **Backward phase only when needed** (L4/L5). When the path from the tip does not climb (the
  tip is already proximal to the target's branch) there is nothing to back out of: L4 answers
  "off path" at once. When it climbs, L5 backs up to ``approach_mm`` past the common ancestor in
  one command.
* **The stall guard counts progress against the best** (L11, ``forward_stall_from_best`` in
  ``base``). A forward command counts as stalled unless it brought the estimate 3 mm nearer
  the target (along the path) than its best since the count started, not, as for Algorithm 1,
  unless the estimate moved 3 mm. Why: pushing a wire jammed before the right subclavian, the
  estimate flipped between two nodes 6 mm apart every other loop (the tip there lies nearly
  along the LAO 60 ray), which command by command looks like motion, and vp3d-plus's
  1-mm steps before the fork and its retreats kept it there for 120 loops (task 3 seed 8,
  traced with the 2 px vessel skeleton). Over seeds 0-9 and 100-119 (150 records each) the
  rule, before its junction exception (``BackwardForward``'s docstring), changed 4 vp3d-plus
  records, 3 to fewer loops (that trial: 84 loops, not the 200-loop limit; 39 -> 18;
  20 -> 19) and 1 to more (63 -> 89), and 4 vp3d records, each to more loops (one to the
  limit), so Algorithm 1 keeps its command-by-command guard.
* **M(.) ignores "behind the path"** (L11). The on-path test also accepts the vessels proximal to
  the path's common ancestor, so a tip that backed up before the path's start is not taken for a
  wrong branch (only a side branch is).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vp3d.strategy.backward_forward import BackwardForward, BackwardForwardParams, _on
from vp3d.strategy.base import Command, Observation, route_arc_mm, route_position
from vp3d.tree import VesselTree

__all__ = ["PlusParams", "VP3DPlus", "bench_strategy"]

# Offsets (degrees) from the roll of the first failure at a fork, in trial order: a van der
# Corput sequence, so each try lands in the middle of the largest untried roll interval.
_ROLL_OFFSETS_DEG = (180.0, 90.0, 270.0, 45.0, 225.0, 135.0, 315.0)


@dataclass(frozen=True)
class PlusParams:
    """``base``: Algorithm 1's parameters (r_th, w_th, M's tolerance, stall guard);
    ``max_step_mm``: longest advance or retreat (twice the paper's mean c: long pushes buckle
    a real wire); ``min_step_mm``: shortest; ``approach_mm``: stop this far before a fork (and
    before/after it when backing out); ``probe_mm``: how far past a fork to cross it (more than
    M's tolerance needs to tell a wrong branch); ``aim_tol_deg``: do not roll when the estimated
    bend is this close to the wanted side; ``aim_min_seen``: aim only where the wanted side
    shows across the viewing ray by at least this fraction; ``look_ahead_mm``: the route's
    child direction is measured this far past the fork; ``enter_step_mm``: longest advance
    within ``enter_mm`` past a fork into a side branch (the paper's mean c)."""

    base: BackwardForwardParams = field(
        default_factory=lambda: BackwardForwardParams(forward_stall_from_best=True))
    max_step_mm: float = 20.0
    min_step_mm: float = 1.0
    approach_mm: float = 3.0
    probe_mm: float = 5.0
    aim_tol_deg: float = 30.0
    aim_min_seen: float = 0.5
    look_ahead_mm: float = 8.0
    enter_mm: float = 20.0
    enter_step_mm: float = 10.0

    def __post_init__(self) -> None:
        for name in ("max_step_mm", "min_step_mm", "approach_mm", "probe_mm", "aim_tol_deg",
                     "aim_min_seen", "look_ahead_mm", "enter_mm", "enter_step_mm"):
            value = getattr(self, name)
            if not math.isfinite(value) or value <= 0:
                raise ValueError(f"PlusParams.{name} must be finite and > 0, got {value}")
        if self.min_step_mm > self.max_step_mm:
            raise ValueError("PlusParams.min_step_mm must be <= max_step_mm")
        if self.approach_mm <= self.base.on_path_tol_mm:
            raise ValueError("PlusParams.approach_mm must exceed base.on_path_tol_mm (a tip "
                             "backed past the common ancestor must read as off the path)")


def _wrap_deg(angle: float) -> float:
    return float((angle + 180.0) % 360.0 - 180.0)


def _unit(v: NDArray[np.float64]) -> NDArray[np.float64]:
    return v / max(float(np.linalg.norm(v)), 1e-12)


class VP3DPlus(BackwardForward):
    """vp3d-plus (see the module docstring): :class:`BackwardForward` with map-adapted motion."""

    name = "vp3d-plus"

    def __init__(self, params: PlusParams | None = None):
        self.plus = params if params is not None else PlusParams()
        super().__init__(self.plus.base)

    def reset(self, tree: VesselTree, target_node: int, rng: np.random.Generator, *,
              target_mm: ArrayLike | None = None) -> None:
        super().reset(tree, target_node, rng, target_mm=target_mm)
        self._roll_deg = 0.0                       # cumulative commanded roll
        self._fork_tries: dict[int, tuple[float, int]] = {}   # fork -> (first failed roll, n)
        self._extended: NDArray[np.int64] | None = None
        self._radius_mm: dict[int, float] = {}     # branch id -> median radius

    # ------------------------------------------------------------------ geometry
    def _extend(self, path: NDArray[np.int64]) -> NDArray[np.int64]:
        """The path from its common ancestor on, with the ancestor's root chain before it."""
        tree = self._tree
        lca = int(np.argmin(tree.depth[path]))  # type: ignore[union-attr]
        chain = tree.path(tree.root, int(path[lca]))  # type: ignore[union-attr]
        return np.concatenate([chain[:-1], path[lca:]])

    def _plan(self, obs: Observation) -> None:
        super()._plan(obs)
        self._extended = self._extend(self._path)  # type: ignore[arg-type]

    def _on_path(self, obs: Observation) -> bool:
        return _on(self._tree, obs, self._extended, self.params.on_path_tol_mm)

    def _climb(self, obs: Observation, nodes: NDArray[np.int64]) -> tuple[int, float]:
        """From the tip's node up the parents to the first node in ``nodes``: (node, mm)."""
        tree = self._tree
        pts, par = tree.points_mm, tree.parents  # type: ignore[union-attr]
        inside = np.zeros(len(pts), bool)
        inside[nodes] = True
        v, dist = obs.tip_node, float(np.linalg.norm(obs.tip_mm - pts[obs.tip_node]))
        while not inside[v] and par[v] >= 0:
            dist += float(np.linalg.norm(pts[v] - pts[par[v]]))
            v = int(par[v])
        return v, dist

    def _clip_step(self, step: float) -> float:
        return float(np.clip(step, self.plus.min_step_mm, self.plus.max_step_mm))

    def _route_step(self, obs: Observation, route: NDArray[np.int64]) -> tuple[float, int]:
        """(advance, fork path index or -1 when the step does not cross a fork) on ``route``."""
        p = self.plus
        arc = route_arc_mm(self._tree, route)  # type: ignore[arg-type]
        pos = route_position(self._tree, route, arc, obs.tip_mm)  # type: ignore[arg-type]
        if pos.to_fork_mm > p.approach_mm + 0.5:
            step, crossing = pos.to_fork_mm - p.approach_mm, -1
        elif math.isfinite(pos.to_fork_mm):
            step, crossing = pos.to_fork_mm + p.probe_mm, pos.fork_index
        else:
            step, crossing = math.inf, -1
        if self._in_side_branch(route, pos.past_fork_index) and \
                pos.arc_mm - arc[pos.past_fork_index] < p.enter_mm:
            step = min(step, p.enter_step_mm)
        return self._clip_step(min(step, max(pos.to_end_mm, p.min_step_mm))), crossing

    def _in_side_branch(self, route: NDArray[np.int64], j: int) -> bool:
        """``route`` leaves its fork at path index ``j`` into a child narrower than a sibling
        (a side branch, where a pushed wire tends to fall back into the wider vessel); False
        for ``j`` -1 (no fork)."""
        if j < 0:
            return False
        children = self._tree.children(int(route[j]))  # type: ignore[union-attr]
        widths = [self._branch_radius_mm(int(c)) for c in children]
        return self._branch_radius_mm(int(route[j + 1])) < max(widths)

    def _branch_radius_mm(self, node: int) -> float:
        """The median radius of the branch that holds ``node``."""
        ids, radii = self._tree.branch_ids, self._tree.radii_mm  # type: ignore[union-attr]
        branch = int(ids[node])
        if branch not in self._radius_mm:
            self._radius_mm[branch] = float(np.median(radii[ids == branch]))
        return self._radius_mm[branch]

    # ------------------------------------------------------------------ motion hooks
    def _backward_on_path(self, obs: Observation) -> bool:
        path = self._path
        if int(np.argmin(self._tree.depth[path])) == 0:  # type: ignore[union-attr, index]
            return False      # the path never climbs: nothing to back out of
        return super()._on_path(obs)

    def _backward_mm(self, obs: Observation) -> float:
        path = self._path
        lca = int(np.argmin(self._tree.depth[path]))  # type: ignore[union-attr, index]
        _, up_mm = self._climb(obs, path[lca:lca + 1])  # type: ignore[index]
        return self._clip_step(up_mm + self.plus.approach_mm)

    def _leave_backward_mm(self, obs: Observation) -> float:
        route = self._extend(self._tree.path(obs.tip_node, self.target_node))  # type: ignore
        return self._route_step(obs, route)[0]

    def _advance_mm(self, obs: Observation) -> float:
        step = self._route_step(obs, self._extended)[0]  # type: ignore[arg-type]
        if not self._flag_on_path_last:   # L14: the L15 retreat left the tip approach_mm
            step = min(step, self.plus.approach_mm + self.plus.probe_mm)   # before the fork
        return step

    def _retreat_mm(self, obs: Observation) -> float:
        _, out_mm = self._climb(obs, self._extended)  # type: ignore[arg-type]
        return self._clip_step(out_mm + self.plus.approach_mm)

    def _rotate_deg(self, obs: Observation, rule: str) -> float:
        if rule == "L15":
            fork, _ = self._climb(obs, self._extended)  # type: ignore[arg-type]
            first, tries = self._fork_tries.get(fork, (self._roll_deg, 0))
            self._fork_tries[fork] = (first, tries + 1)
            if tries >= len(_ROLL_OFFSETS_DEG):
                return self.params.rotate_step_deg
            return _wrap_deg(first + _ROLL_OFFSETS_DEG[tries] - self._roll_deg)
        if obs.tip_direction is None:
            return 0.0        # L13 as listed; L14: the L15 retreat already rolled
        step, fork_index = self._route_step(obs, self._extended)  # type: ignore[arg-type]
        return 0.0 if fork_index < 0 else self._aim_deg(obs, self._extended, fork_index)

    def _aim_deg(self, obs: Observation, route: NDArray[np.int64], j: int) -> float:
        """Signed roll (about the vessel axis before the fork ``route[j]``) taking the tip's
        estimated bend to the side where the route's child leaves, away from the others."""
        tree, p = self._tree, self.plus
        pts = tree.points_mm  # type: ignore[union-attr]
        fork = int(route[j])
        axis = _unit(pts[fork] - pts[route[max(j - 3, 0)]])
        arc = route_arc_mm(tree, route)  # type: ignore[arg-type]
        k = int(np.searchsorted(arc, arc[j] + p.look_ahead_mm).clip(j + 1, len(route) - 1))
        want = _unit(pts[route[k]] - pts[fork])
        others = [_unit(pts[c] - pts[fork]) for c in tree.children(fork)  # type: ignore
                  if int(c) != int(route[j + 1])]
        if others:
            want = want - np.mean(others, axis=0)
        want_side = want - float(np.dot(want, axis)) * axis
        tip_side = obs.tip_direction - float(np.dot(obs.tip_direction, axis)) * axis
        if np.linalg.norm(want_side) < 1e-6 or np.linalg.norm(tip_side) < 1e-6:
            return 0.0
        ray = obs.view_direction
        if ray is not None:
            # The tip's bend is seen only across the ray: aim only where the route's side
            # shows across it too (a side along the ray is where the estimate is blind).
            seen = want_side - float(np.dot(want_side, ray)) * ray
            if np.linalg.norm(seen) < p.aim_min_seen * np.linalg.norm(want_side):
                return 0.0
        angle = math.degrees(math.atan2(float(np.dot(np.cross(tip_side, want_side), axis)),
                                        float(np.dot(tip_side, want_side))))
        return 0.0 if abs(angle) <= p.aim_tol_deg else angle

    def _after_command(self, obs: Observation, cmd: Command) -> None:
        self._roll_deg += cmd.rotate_deg


def bench_strategy(n_steps: int = 2_000, seed: int = 0) -> dict[str, dict[str, float | str]]:
    """Median time of one ``step`` for both strategies on a 100,000-node vessel-like tree: the
    tip walks the root-to-deepest-node route, and every 5th loop it is 3 nodes into the wrong
    child of the last fork passed (so every rule runs); one core, microseconds."""
    from vp3d.perf import vessel_like_tree

    rng = np.random.default_rng(seed)
    tree = vessel_like_tree(100_000, rng)
    target = int(np.argmax(tree.depth))
    route = tree.path(tree.root, target)
    forks = np.flatnonzero(tree.n_children[route[:-1]] >= 2)
    index = np.linspace(0, len(route) - 10, n_steps).astype(np.int64)
    walk = route[index]
    for k in range(0, n_steps, 5):
        passed = forks[forks < index[k]]
        if len(passed):
            i = int(passed[-1])
            node = next(int(c) for c in tree.children(int(route[i])) if c != route[i + 1])
            for _ in range(2):
                node = int(tree.children(node)[0]) if tree.n_children[node] else node
            walk[k] = node
    out: dict[str, dict[str, float | str]] = {}
    for key, strategy in (("strategy_step_us", BackwardForward()),
                          ("strategy_plus_step_us", VP3DPlus())):
        strategy.reset(tree, target, np.random.default_rng(seed))
        times = []
        for node in walk.tolist():
            obs = Observation(tip_node=node, tip_mm=tree.points_mm[node])
            t0 = time.perf_counter()
            strategy.step(obs)
            times.append(time.perf_counter() - t0)
        out[key] = {"value": round(float(np.median(times)) * 1e6, 1), "unit": "us"}
    out["strategy_route_nodes"] = {"value": len(route), "unit": "nodes"}
    return out

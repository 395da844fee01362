"""A scripted operator that reads the simulator's ground truth.

It is the simulator's acceptance test (can a wire with an angled tip reach each target at all?)
and the expert whose demonstrations pre-train the RL baseline. It is never the pilot: it sees
the true tip. Policy: in a wrong branch, pull back (unless the tip is still beside the route
branch's opening and aimed at it: push on); approaching a bifurcation on the route, roll (the
shorter way) until the tip's end lies on the side of the vessel where the route's branch leaves;
otherwise advance, in short steps near the target. It reads only what a scripted expert watching
the wire would: the tip's position and direction, and the tree.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from vp3d.sim.simulator import Simulator
from vp3d.tree import VesselTree

__all__ = ["OracleParams", "Oracle", "run_oracle", "OracleResult", "bring_into_view",
           "tip_in_view"]


@dataclass(frozen=True)
class OracleParams:
    """``advance_mm`` per forward command (``fork_step_mm`` near a fork and for the first
    ``bifurcation_mm`` into a branch); ``retract_mm`` out of a wrong branch; ``roll_deg`` per
    rotation command; ``aim_deg``: how far (in the vessel's cross-section) the tip may point
    from the side that tells the route's branch from its closest sibling and still push;
    ``look_ahead_mm``: how far into the branches that side is measured; ``bifurcation_mm``:
    steer only this close to the next fork; ``back_off_mm``: out of a wrong branch, pull back
    to this far before its fork before pushing again; ``route_tol_mm``: a tip this far outside
    the route's lumen tubes still counts as on the route; ``reach_mm``: success radius;
    ``max_commands``: give up after this many; ``rotate``: False never rolls (the tip-shape
    ablation); ``aim_by_position``: aim with where the tip END lies in the cross-section (its
    offset from the parent vessel's axis, within ``aim_position_deg`` of the branch's side),
    as an operator watching the tip would, rather than with the way the tip points (a rolled J
    swings its end around on a circle, so the two can differ by up to 90 degrees); the tip's
    direction decides while its end is near the axis. Within 45 degrees the rolls shrink to
    ``fine_roll_deg``; ``roll_shorter_way``: roll toward the branch's side the shorter way
    round (else always the same way); ``approach_step_mm``: the forward step within
    ``approach_mm`` of the target (along the route); ``push_past_ostium``: a tip just past
    the route's fork, off the route but still beside the branch's opening and aimed at it,
    keeps pushing (see :meth:`Oracle._ostium_extent`) before it is pulled back, and a tip
    still beside the opening of the other branch at the fork just passed pushes on before it
    rolls for the next fork."""

    advance_mm: float = 10.0
    fork_step_mm: float = 4.0
    retract_mm: float = 10.0
    roll_deg: float = 30.0
    aim_deg: float = 45.0
    look_ahead_mm: float = 12.0
    bifurcation_mm: float = 20.0
    back_off_mm: float = 3.0
    route_tol_mm: float = 0.5
    reach_mm: float = 5.0
    max_commands: int = 300
    rotate: bool = True
    aim_by_position: bool = True
    aim_position_deg: float = 20.0
    fine_roll_deg: float = 10.0
    roll_shorter_way: bool = True
    approach_mm: float = 15.0
    approach_step_mm: float = 2.0
    push_past_ostium: bool = True


@dataclass(frozen=True)
class OracleResult:
    success: bool
    commands: int
    final_error_mm: float
    tips_mm: NDArray[np.float64]
    max_force_n: float
    peak_force_n: float = 0.0


def _arc(tree: VesselTree, route: NDArray[np.int64]) -> NDArray[np.float64]:
    pts = tree.points_mm[route]
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])


class Oracle:
    """Ground-truth steering toward ``target_mm`` along the tree route from the entry."""

    def __init__(self, tree: VesselTree, target_mm: NDArray[np.float64],
                 params: OracleParams = OracleParams()):
        self.tree, self.params = tree, params
        self.target_mm = np.asarray(target_mm, float)
        self.route = tree.path(tree.root, tree.nearest_node(self.target_mm))
        self._index = {int(n): i for i, n in enumerate(self.route.tolist())}
        self._arc = _arc(tree, self.route)
        self._forks = self._arc[np.isin(self.route, tree.bifurcations)]
        self._sides = {float(self._arc[i]): self._branch_side(int(n), int(self.route[i + 1]))
                       for i, n in enumerate(self.route[:-1].tolist())
                       if n in set(tree.bifurcations.tolist())}
        self._rolled = 0.0
        self._skip_aim = 0
        pts = tree.points_mm[self.route]
        seg = np.diff(pts, axis=0)
        self._seg = (pts[:-1], seg, np.maximum((seg * seg).sum(-1), 1e-12))
        self._back_to: float | None = None
        self._extent = {float(f): self._ostium_extent(float(f)) for f in self._forks}
        self._sibling_extent = {float(f): self._ostium_extent(float(f), sibling=True)
                                for f in self._forks}

    def _ahead(self, node: int, child: int) -> NDArray[np.float64]:
        """Unit direction from ``node`` to the point ``look_ahead_mm`` down ``child``'s vessel
        (following the first child at later forks)."""
        pts, here, s = self.tree.points_mm, int(child), 0.0
        s = float(np.linalg.norm(pts[here] - pts[node]))
        while s < self.params.look_ahead_mm:
            nxt = self.tree.children(here)
            if len(nxt) == 0:
                break
            s += float(np.linalg.norm(pts[int(nxt[0])] - pts[here]))
            here = int(nxt[0])
        d = pts[here] - pts[node]
        return d / max(float(np.linalg.norm(d)), 1e-9)

    def _branch_side(self, fork: int, route_child: int) -> NDArray[np.float64]:
        """The direction that tells the route's branch from its closest sibling at ``fork``:
        their difference. A tip pointing that way picks the route's branch."""
        want = self._ahead(fork, route_child)
        others = [self._ahead(fork, int(c)) for c in self.tree.children(fork) if c != route_child]
        closest = max(others, key=lambda d: float(np.dot(d, want)))
        return want - closest

    def _point_at(self, s_mm: float) -> NDArray[np.float64]:
        i = int(np.clip(np.searchsorted(self._arc, s_mm), 0, len(self.route) - 1))
        return self.tree.points_mm[self.route[i]]

    def act(self, tip_mm: NDArray[np.float64], tip_dir: NDArray[np.float64]) -> tuple[float, float]:
        """The next (translate_mm, rotate_deg) command."""
        p = self.params
        s = self._route_arc(tip_mm)
        if s is None:
            # In a wrong branch near the route's fork: aim at the route's side and pull back
            # slowly until the tip is back before the fork (a tip that overshot an ostium drops
            # into it); deeper in a wrong branch: pull back fast.
            fork = self._nearest_fork(tip_mm)
            if fork is None:
                self._rolled = 0.0
                return -p.retract_mm, 0.0
            if p.push_past_ostium and self._back_to is None:
                # Just past the fork but still beside the branch's opening, aimed at it: push
                # on, the tip drops in further along (a shallow branch opens late).
                past = float(np.dot(tip_mm - self._point_at(fork), self._fork_axis(fork)))
                aim = self._aim_error(fork, tip_mm, tip_dir)
                if (0.0 < past < self._extent[fork] and aim is not None
                        and aim[0] <= aim[1]):
                    return p.fork_step_mm, 0.0
            self._back_to = fork - p.back_off_mm
            return self._aim_then(fork, tip_mm, tip_dir, -p.fork_step_mm)
        if self._back_to is not None:
            if s > self._back_to:
                return self._aim_then(self._back_to + p.back_off_mm, tip_mm, tip_dir,
                                      -p.fork_step_mm)
            self._back_to = None
        # The fork just passed (the tip may still hang at its ostium) unless the next step
        # would cross the one after it: that one decides now.
        ahead = self._forks[self._forks > s - 3.0]
        if len(ahead) > 1 and ahead[1] - s <= p.fork_step_mm:
            ahead = ahead[1:]
        behind = self._forks[self._forks <= s]
        beside = (p.push_past_ostium and len(behind) > 0 and len(ahead) > 0
                  and ahead[0] > behind[-1] and ahead[0] - s > p.fork_step_mm
                  and s - behind[-1] < self._sibling_extent[float(behind[-1])])
        if beside:
            # Still beside the opening of the other branch at the fork just passed: rolling
            # now would drop the tip into it. Push on first.
            self._rolled = 0.0
            return p.fork_step_mm, 0.0
        if len(ahead) == 0 or ahead[0] - s > p.bifurcation_mm:
            self._rolled = 0.0
            behind = self._forks[self._forks <= s]
            if len(behind) and s - behind[-1] < p.bifurcation_mm:
                return p.fork_step_mm, 0.0  # just into a branch: push gently, it may prolapse
            if self._arc[-1] - s < p.approach_mm:
                # Close to the target: short steps, or an angled tip riding the wall passes
                # it (its end is off the vessel's axis) between two pushes.
                return p.approach_step_mm, 0.0
            return p.advance_mm, 0.0
        return self._aim_then(ahead[0], tip_mm, tip_dir, p.fork_step_mm)

    def _route_arc(self, tip_mm: NDArray[np.float64]) -> float | None:
        """Arc length along the route of a tip inside the route's lumen tubes (the deepest
        one), else None. Unlike the tree's containing node, a tip in a branch's first
        millimetres, still inside the wide parent, counts as on the route."""
        pa, seg, len2 = self._seg
        t = np.clip(((tip_mm - pa) * seg).sum(-1) / len2, 0.0, 1.0)
        dist = np.linalg.norm(tip_mm - (pa + t[:, None] * seg), axis=-1)
        r = self.tree.radii_mm[self.route]
        c = dist - (r[:-1] * (1 - t) + r[1:] * t)
        best = int(np.argmin(c))
        if c[best] > self.params.route_tol_mm:
            return None
        return float(self._arc[best] + t[best] * (self._arc[best + 1] - self._arc[best]))

    def _nearest_fork(self, tip_mm: NDArray[np.float64]) -> float | None:
        """Arc position of the route fork nearest the tip, if within ``bifurcation_mm``."""
        if len(self._forks) == 0:
            return None
        dist = [float(np.linalg.norm(self._point_at(f) - tip_mm)) for f in self._forks]
        k = int(np.argmin(dist))
        return float(self._forks[k]) if dist[k] < self.params.bifurcation_mm else None

    def _fork_axis(self, fork: float) -> NDArray[np.float64]:
        axis = self._point_at(fork) - self._point_at(fork - 10.0)
        return axis / max(np.linalg.norm(axis), 1e-9)

    def _ostium_extent(self, fork: float, sibling: bool = False) -> float:
        """How far past ``fork`` (along the parent's axis) the route's branch (or, with
        ``sibling``, the widest-opening other branch) still opens out of the parent: where its
        centerline leaves the parent's radius, plus its own radius. A shallow branch (a
        subclavian off the arch) opens well past its fork."""
        tree, i = self.tree, int(np.searchsorted(self._arc, fork))
        fork_node = int(self.route[i])
        pf, axis = tree.points_mm[fork_node], self._fork_axis(fork)
        R = float(tree.radii_mm[fork_node])
        if sibling:
            starts = [int(c) for c in tree.children(fork_node) if c != self.route[i + 1]]
        else:
            starts = [int(self.route[i + 1])]
        extent = 0.0
        for node in starts:
            for _ in range(len(tree)):
                d = tree.points_mm[node] - pf
                axial = float(np.dot(d, axis))
                if np.linalg.norm(d - axial * axis) > R:
                    extent = max(extent, max(axial, 0.0) + float(tree.radii_mm[node]))
                    break
                nxt = tree.children(node)
                if len(nxt) == 0:
                    break
                node = int(nxt[0])
        return extent

    def _aim_error(self, fork: float, tip_mm: NDArray[np.float64],
                   tip_dir: NDArray[np.float64]) -> tuple[float, float, float] | None:
        """(error, tolerance, turn) of the tip's aim at the route's side at ``fork`` (degrees;
        turn > 0: the route's side lies counter-clockwise about the vessel's axis), or None if
        the branches leave the same way."""
        p = self.params
        axis = self._fork_axis(fork)
        want = self._sides[fork]
        want_side = want - np.dot(want, axis) * axis
        if np.linalg.norm(want_side) < 0.1:
            return None
        tip_side = tip_dir - np.dot(tip_dir, axis) * axis
        tolerance = p.aim_deg
        if p.aim_by_position:
            off = tip_mm - self._point_at(fork)
            off = off - np.dot(off, axis) * axis
            node = self.route[int(np.clip(np.searchsorted(self._arc, fork), 0,
                                          len(self.route) - 1))]
            if np.linalg.norm(off) > 0.4 * float(self.tree.radii_mm[node]):
                tip_side, tolerance = off, p.aim_position_deg
        cos = float(np.dot(want_side, tip_side)
                    / max(np.linalg.norm(want_side) * np.linalg.norm(tip_side), 1e-9))
        turn = float(np.dot(np.cross(tip_side, want_side), axis))
        return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))), tolerance, turn

    def _aim_then(self, fork: float, tip_mm: NDArray[np.float64], tip_dir: NDArray[np.float64],
                  translate_mm: float) -> tuple[float, float]:
        """Turn the tip toward the side of the vessel where the route's branch leaves (the
        clock-face angle in the cross-section), then move ``translate_mm``."""
        p = self.params
        aim = self._aim_error(fork, tip_mm, tip_dir)
        if aim is None or not p.rotate:
            self._rolled = 0.0  # the branches leave the same way: no side to aim at
            return translate_mm, 0.0
        error, tolerance, turn = aim
        aimed = error <= tolerance
        if not aimed and self._skip_aim == 0 and self._rolled < 360.0:
            roll = p.fine_roll_deg if error < 45.0 else p.roll_deg
            self._rolled += roll
            if p.roll_shorter_way and turn < 0:
                # A roll of the base turns the tip the same way about the vessel's axis (the
                # wire runs along it): take the shorter way round.
                roll = -roll
            return 0.0, roll
        if not aimed and self._skip_aim == 0:
            self._skip_aim = 3  # a full turn did not aim: move a few steps before trying again
        else:
            self._skip_aim = max(self._skip_aim - 1, 0)
        self._rolled = 0.0
        return translate_mm, 0.0


def run_oracle(sim: Simulator, target_mm: NDArray[np.float64],
               params: OracleParams = OracleParams()) -> OracleResult:
    """Drive ``sim`` with the oracle until the tip is within ``reach_mm`` of the target."""
    oracle = Oracle(sim.phantom.tree, target_mm, params)
    tips, max_force, peak = [sim.tip_mm], 0.0, 0.0
    for k in range(params.max_commands):
        if np.linalg.norm(sim.tip_mm - oracle.target_mm) <= params.reach_mm:
            return OracleResult(True, k, float(np.linalg.norm(sim.tip_mm - oracle.target_mm)),
                                np.array(tips), max_force, peak)
        translate, rotate = oracle.act(sim.tip_mm, sim.tip_direction)
        result = sim.command(translate, rotate)
        max_force = max(max_force, result.max_force_n)
        peak = max(peak, getattr(result, "peak_force_n", 0.0))
        tips.append(sim.tip_mm)
    error = float(np.linalg.norm(sim.tip_mm - oracle.target_mm))
    return OracleResult(error <= params.reach_mm, params.max_commands, error, np.array(tips),
                        max_force, peak)


def tip_in_view(world, margin_px: float) -> bool:
    """The true tip projects at least ``margin_px`` inside the world camera's image."""
    uv = world.camera.project(world.tip_mm[None])[0]
    w, h = world.camera.size_px
    return bool(margin_px <= uv[0] <= w - 1 - margin_px and margin_px <= uv[1] <= h - 1 - margin_px)


def bring_into_view(world, tree: VesselTree, target_mm: NDArray[np.float64], *,
                    margin_px: float, near_mm: float, max_commands: int) -> int | None:
    """Drive ``world`` with the oracle until the true tip is on the route to ``target_mm`` and
    ``margin_px`` inside the image (or within ``near_mm`` of the target, for a view that shows
    only its surroundings). Returns the number of commands it took, None if ``max_commands``
    were not enough. How the benchmark harness and the RL demonstrations start a trial."""
    oracle = Oracle(tree, target_mm)
    for k in range(max_commands):
        node = int(tree.containing_node(world.tip_mm)[0])
        if node in oracle._index and tip_in_view(world, margin_px):
            return k
        if np.linalg.norm(world.tip_mm - oracle.target_mm) <= near_mm:
            return k
        world.command(*oracle.act(world.tip_mm, world.tip_direction))
    return None

"""A scripted operator that reads the simulator's ground truth.

It is the simulator's acceptance test (can a wire with an angled tip reach each target at all?)
and the expert whose demonstrations pre-train the RL baseline. It is never the pilot: it sees
the true tip. Policy: in a wrong branch, pull back; approaching a bifurcation on the route, roll
until the tip points into the route's next stretch; otherwise advance.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from vp3d.sim.simulator import Simulator
from vp3d.tree import VesselTree

__all__ = ["OracleParams", "Oracle", "run_oracle", "OracleResult"]


@dataclass(frozen=True)
class OracleParams:
    """``advance_mm`` per forward command (``fork_step_mm`` near a fork); ``retract_mm`` out
    of a wrong branch; ``roll_deg`` per rotation command; ``aim_deg``: how far (in the vessel's
    cross-section) the tip may point from the side where the route's branch leaves and still
    push; ``look_ahead_mm``: how far into the branch that side is measured; ``bifurcation_mm``:
    steer only this close to the next fork; ``reach_mm``: success radius; ``max_commands``: give
    up after this many; ``rotate``: False never rolls (the tip-shape ablation)."""

    advance_mm: float = 10.0
    fork_step_mm: float = 4.0
    retract_mm: float = 10.0
    roll_deg: float = 30.0
    aim_deg: float = 45.0
    look_ahead_mm: float = 12.0
    bifurcation_mm: float = 20.0
    reach_mm: float = 5.0
    max_commands: int = 300
    rotate: bool = True


@dataclass(frozen=True)
class OracleResult:
    success: bool
    commands: int
    final_error_mm: float
    tips_mm: NDArray[np.float64]
    max_force_n: float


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
        self._rolled = 0.0

    def _point_at(self, s_mm: float) -> NDArray[np.float64]:
        i = int(np.clip(np.searchsorted(self._arc, s_mm), 0, len(self.route) - 1))
        return self.tree.points_mm[self.route[i]]

    def act(self, tip_mm: NDArray[np.float64], tip_dir: NDArray[np.float64]) -> tuple[float, float]:
        """The next (translate_mm, rotate_deg) command."""
        p = self.params
        node = int(self.tree.containing_node(tip_mm)[0])
        if node not in self._index:
            # Just past the route's fork in the parent vessel: aim at the ostium and pull back
            # slowly, so the tip drops into it; deeper in a wrong branch: pull back.
            fork = self._nearest_fork(tip_mm)
            if fork is None:
                self._rolled = 0.0
                return -p.retract_mm, 0.0
            return self._aim_then(fork, tip_dir, -p.fork_step_mm)
        s = self._arc[self._index[node]]
        ahead = self._forks[self._forks > s - 3.0]
        if len(ahead) == 0 or ahead[0] - s > p.bifurcation_mm:
            self._rolled = 0.0
            return p.advance_mm, 0.0
        return self._aim_then(ahead[0], tip_dir, p.fork_step_mm)

    def _nearest_fork(self, tip_mm: NDArray[np.float64]) -> float | None:
        """Arc position of a route fork within ``bifurcation_mm`` of the tip, if any."""
        for fork in self._forks:
            if np.linalg.norm(self._point_at(fork) - tip_mm) < self.params.bifurcation_mm:
                return float(fork)
        return None

    def _aim_then(self, fork: float, tip_dir: NDArray[np.float64],
                  translate_mm: float) -> tuple[float, float]:
        """Turn the tip toward the side of the vessel where the route's branch leaves (the
        clock-face angle in the cross-section), then move ``translate_mm``."""
        p = self.params
        axis = self._point_at(fork) - self._point_at(fork - 10.0)
        axis /= max(np.linalg.norm(axis), 1e-9)
        want = self._point_at(fork + p.look_ahead_mm) - self._point_at(fork)
        want_side = want - np.dot(want, axis) * axis
        tip_side = tip_dir - np.dot(tip_dir, axis) * axis
        if np.linalg.norm(want_side) < 0.35 * np.linalg.norm(want) or not p.rotate:
            self._rolled = 0.0  # the route runs on nearly straight: no need to aim
            return translate_mm, 0.0
        cos = float(np.dot(want_side, tip_side)
                    / max(np.linalg.norm(want_side) * np.linalg.norm(tip_side), 1e-9))
        aimed = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))) <= p.aim_deg
        if not aimed and self._rolled < 360.0:
            self._rolled += p.roll_deg
            return 0.0, p.roll_deg
        self._rolled = 0.0
        return translate_mm, 0.0


def run_oracle(sim: Simulator, target_mm: NDArray[np.float64],
               params: OracleParams = OracleParams()) -> OracleResult:
    """Drive ``sim`` with the oracle until the tip is within ``reach_mm`` of the target."""
    oracle = Oracle(sim.phantom.tree, target_mm, params)
    tips, max_force = [sim.tip_mm], 0.0
    for k in range(params.max_commands):
        if np.linalg.norm(sim.tip_mm - oracle.target_mm) <= params.reach_mm:
            return OracleResult(True, k, float(np.linalg.norm(sim.tip_mm - oracle.target_mm)),
                                np.array(tips), max_force)
        translate, rotate = oracle.act(sim.tip_mm, sim.tip_direction)
        max_force = max(max_force, sim.command(translate, rotate).max_force_n)
        tips.append(sim.tip_mm)
    error = float(np.linalg.norm(sim.tip_mm - oracle.target_mm))
    return OracleResult(error <= params.reach_mm, params.max_commands, error, np.array(tips),
                        max_force)

"""Reward of the navigation environment, as stEVE's: reaching, a step penalty, route progress.

``reward = success_reward * reached + step_reward + progress_reward_per_mm * progress_mm``

``progress_mm`` is the decrease of the remaining route: the centerline length of
``tree.path(node, target_node)``, where ``node`` is the tree node of the edge holding the true
tip (``tree.containing_node``, robust at ostia) and ``target_node`` the node nearest the target.
Going up a wrong branch towards the fork is progress, since the route from there goes back
through the fork; over an episode the progress terms sum to
``progress_reward_per_mm * (remaining at reset - remaining at the end)``. Its resolution is the
tree's node spacing (1 mm in the default phantom).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from vp3d.errors import InputError
from vp3d.sim.oracle import OracleParams
from vp3d.tree import VesselTree

__all__ = ["RewardParams", "RouteProgress", "step_reward"]

# "Reached" is judged as the ground-truth oracle judges it.
REACH_MM = OracleParams().reach_mm


@dataclass(frozen=True)
class RewardParams:
    """stEVE's reward weights; ``reach_mm``: success radius (the true tip within this distance
    of the target; the oracle's ``reach_mm``)."""

    success_reward: float = 1.0
    step_reward: float = -0.005
    progress_reward_per_mm: float = 0.001
    reach_mm: float = REACH_MM

    def __post_init__(self) -> None:
        for name in ("success_reward", "step_reward", "progress_reward_per_mm", "reach_mm"):
            value = getattr(self, name)
            if not isinstance(value, int | float) or not math.isfinite(value):
                raise InputError(f"must be a finite number, got {value!r}",
                                 field=f"RewardParams.{name}")
        if self.reach_mm <= 0:
            raise InputError(f"must be positive, got {self.reach_mm}",
                             field="RewardParams.reach_mm")


class RouteProgress:
    """Remaining route length (mm) from a tip position to ``target_mm`` along ``tree``."""

    def __init__(self, tree: VesselTree, target_mm: NDArray[np.float64]):
        self.tree = tree
        self.target_mm = np.asarray(target_mm, np.float64)
        self.target_node = int(tree.nearest_node(self.target_mm))

    def remaining_mm(self, tip_mm: NDArray[np.float64]) -> float:
        node = int(self.tree.containing_node(np.asarray(tip_mm, np.float64))[0])
        return self.tree.path_length_mm(self.tree.path(node, self.target_node))


def step_reward(params: RewardParams, reached: bool, progress_mm: float) -> float:
    """One step's reward (see the module docstring)."""
    return (params.success_reward * bool(reached) + params.step_reward
            + params.progress_reward_per_mm * float(progress_mm))

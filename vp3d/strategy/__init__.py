"""Navigation strategies: the paper's backward-and-forward Algorithm 1, and vp3d-plus.

Both implement :class:`Strategy`: ``reset(tree, target_node, rng)`` once per episode, then
``step(Observation) -> Command`` once per control loop, from the pilot's estimates only.
"""

from vp3d.strategy.backward_forward import BackwardForward, BackwardForwardParams, StrategyState
from vp3d.strategy.base import Command, Observation, Strategy
from vp3d.strategy.plus import PlusParams, VP3DPlus, bench_strategy

__all__ = ["BackwardForward", "BackwardForwardParams", "Command", "Observation", "PlusParams",
           "STRATEGIES", "Strategy", "StrategyState", "VP3DPlus", "bench_strategy"]

STRATEGIES: dict[str, type[BackwardForward]] = {"vp3d": BackwardForward, "vp3d-plus": VP3DPlus}
"""The strategies by their ``--methods`` name."""

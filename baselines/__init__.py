"""vp3d.baselines: the Behr-style RL baseline and the 2D operator model.

Installed as ``vp3d.baselines`` from the top-level ``baselines/`` folder. Both are
:class:`~vp3d.methods.Method` s, scored by the same harness as the pilot; :data:`METHODS` maps
their ``--methods`` names to ``factory(seed) -> Method`` (imported on first use: the RL policy
loads torch and stable-baselines3).
"""

from __future__ import annotations

from collections.abc import Callable

from vp3d.methods import Method

__all__ = ["METHODS"]


def _rl(seed: int) -> Method:
    from vp3d.baselines.rl import make_rl

    return make_rl(seed)


def _operator(seed: int) -> Method:
    from vp3d.baselines.operator import make_operator

    return make_operator(seed)


METHODS: dict[str, Callable[[int], Method]] = {"rl": _rl, "operator": _operator}

"""vp3d.baselines.rl: the Behr-style RL baseline.

A CNN policy (SB3 DQN ``CnnPolicy``, NatureCNN) on the last four fluoroscopy frames, pre-trained
by behaviour cloning on ground-truth oracle demonstrations and fine-tuned with DQN
(:mod:`~vp3d.baselines.rl.train`, ``vp3d train-rl``). :func:`make_rl` is the benchmark method
(name ``"rl"``) with the policy that ships in ``weights/``. Importing this package imports no
torch; the names below load lazily.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from vp3d.baselines.rl.method import RLMethod

__all__ = ["make_rl", "RLMethod"]


def make_rl(seed: int, **kwargs) -> RLMethod:
    """The ``rl`` method with the shipped policy; see :func:`vp3d.baselines.rl.method.make_rl`
    (``path``, ``epsilon``)."""
    from vp3d.baselines.rl.method import make_rl as _make

    return _make(seed, **kwargs)


def __getattr__(name: str):
    if name == "RLMethod":
        from vp3d.baselines.rl.method import RLMethod

        return RLMethod
    raise AttributeError(name)

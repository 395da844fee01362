"""An example of bringing your own method to ``vp3d bench`` (README: "Compare your own strategy").

A method is anything with a ``name``, ``reset(briefing)`` and ``act(frame) -> Action``
(:mod:`vp3d.methods`); ``factory(seed)`` makes one per episode. This one is deliberately naive:
it sees the frame but ignores it, advancing ``step_mm`` and rolling ``roll_deg`` every
``roll_every`` loops, so that a real method has something to beat.

    PYTHONPATH=experiments vp3d bench --methods vp3d,my_strategy:make --trials 5 --out runs/mine
"""

from __future__ import annotations

import numpy as np

from vp3d.interfaces import Frame
from vp3d.methods import Action, Briefing


class Corkscrew:
    """Advance and, every few loops, roll: a blind corkscrew toward the target."""

    name = "corkscrew"

    def __init__(self, seed: int, step_mm: float = 8.0, roll_deg: float = 60.0,
                 roll_every: int = 3):
        self.rng = np.random.default_rng(seed)
        self.step_mm, self.roll_deg, self.roll_every = step_mm, roll_deg, roll_every

    def reset(self, briefing: Briefing) -> None:
        self.briefing, self.loop = briefing, 0

    def act(self, frame: Frame) -> Action:
        self.loop += 1
        roll = self.roll_deg if self.loop % self.roll_every == 0 else 0.0
        return Action(translate_mm=self.step_mm, rotate_deg=roll)


def make(seed: int) -> Corkscrew:
    """The factory ``vp3d bench --methods my_strategy:make`` calls once per episode."""
    return Corkscrew(seed)

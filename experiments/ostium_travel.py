"""vp3d-plus with the lifting filter's ``FilterParams.ostium_travel`` changed: the share of a
side branch's centerline inside its parent's lumen that the motion model counts as the
wire's travel (1, the default, counts it all). Factories for ``vp3d bench --methods``:

    PYTHONPATH=experiments vp3d bench --methods vp3d-plus,ostium_travel:plus_none \\
        --trials 20 --seed 20 --out results/ostium-travel
    PYTHONPATH=experiments vp3d bench --methods ostium_travel:plus_half --tasks 2 \\
        --trials 20 --seed 20 --out results/ostium-travel-half

Trial i of every method uses seed ``seed + i`` and the same world, so the records compare
episode by episode with the default's.
"""

from __future__ import annotations

from vp3d.cli.registry import _segmenter, pilot_strategy
from vp3d.pilot import Pilot, PilotParams
from vp3d.tip_filter import FilterParams


def _plus(seed: int, ostium_travel: float, name: str) -> Pilot:
    params = PilotParams(tip_filter=FilterParams(ostium_travel=ostium_travel))
    return Pilot(pilot_strategy("vp3d-plus"), seed=seed, name=name, segmenter=_segmenter(),
                 params=params)


def plus_none(seed: int) -> Pilot:
    """vp3d-plus whose filter counts no travel on a side branch's stretch inside the parent."""
    return _plus(seed, 0.0, "vp3d-plus-ostium0")


def plus_half(seed: int) -> Pilot:
    """vp3d-plus whose filter counts half of it."""
    return _plus(seed, 0.5, "vp3d-plus-ostium0.5")

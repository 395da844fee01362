"""The methods the benchmark and ``vp3d navigate`` know by name, and a user's own.

Built in: ``vp3d`` (VascularPilot3D, the paper's Algorithm 1), ``vp3d-plus`` (the adaptive
variant), ``rl`` (the Behr-style RL baseline) and ``operator`` (the 2D operator model). Any other
name must be ``package.module:factory`` where ``factory(seed) -> Method``.
"""

from __future__ import annotations

import dataclasses
from functools import lru_cache

from vp3d.errors import InputError
from vp3d.methods import Method, load_factory
from vp3d.phantoms import Phantom
from vp3d.tree import VesselTree

__all__ = ["BUILTIN", "check_method", "make_method", "preop_map"]

PILOTS = ("vp3d", "vp3d-plus")
BASELINES = ("rl", "operator")
BUILTIN = PILOTS + BASELINES


@lru_cache(maxsize=1)
def _segmenter():
    """One guidewire segmenter per process (loading the weights is the slow part)."""
    from vp3d.perception.guidewire import GuidewireSegmenter

    return GuidewireSegmenter()


def _baseline_factory(name: str):
    try:
        from vp3d.baselines import METHODS
    except ImportError:
        METHODS = {}
    if name not in METHODS:
        raise InputError(f"the {name!r} baseline is not available in this version",
                         field="--methods")
    return METHODS[name]


def check_method(name: str) -> None:
    """InputError naming ``--methods`` unless ``name`` can be made."""
    if name in PILOTS:
        return
    if name in BASELINES:
        _baseline_factory(name)
        return
    load_factory(name)


# The pilot claims arrival only when its estimate is this close, well inside the harness's 5 mm:
# the true tip rides the wall up to a radius off the centerline, and where the vessel runs along
# the viewing ray the estimate lags the tip along it by up to ~6 mm (task 3, LAO 60). At 3 mm,
# every claim the pilot made in the 20-trial benchmark was wrong (16 of 16, vp3d and vp3d-plus,
# true tip 5.1-8.1 mm off): the harness ends a trial as soon as the true tip is in, so a claim
# only ever comes when it is not (experiments/lift_trace.py shows one). Where the view
# foreshortens the vessel at the target (task 3), the pilot does not claim at all
# (PilotParams.max_reach_ambiguity_mm): vp3d-plus's short final steps brought its estimate
# within 1 mm there while the true tip was 6-10 mm on (1 of 100 benchmark trials, 4 of 100 in
# generalization).
PILOT_REACH_MM = 1.0


def pilot_strategy(name: str):
    """Algorithm 1 ("vp3d") or vp3d-plus with the pilot's reach radius."""
    from vp3d.strategy import BackwardForward, BackwardForwardParams, PlusParams, VP3DPlus

    base = BackwardForwardParams(r_th_mm=PILOT_REACH_MM)
    if name == "vp3d":
        return BackwardForward(base)
    return VP3DPlus(PlusParams(base=dataclasses.replace(base, forward_stall_from_best=True)))


def make_method(name: str, seed: int) -> Method:
    """A fresh method for one episode."""
    if name in PILOTS:
        from vp3d.pilot import Pilot, PilotParams

        # Algorithm 1 never reads the tip's direction, so its pilot does not estimate it.
        params = PilotParams() if name == "vp3d-plus" else PilotParams(tip_bend=None)
        return Pilot(pilot_strategy(name), seed=seed, name=name, segmenter=_segmenter(),
                     params=params)
    if name in BASELINES:
        return _baseline_factory(name)(seed)
    method = load_factory(name)(seed)
    if not isinstance(method, Method):
        raise InputError(f"{name!r} returned {type(method).__name__}, which lacks "
                         "name/reset/act", field="--methods")
    return method


_MAPS: dict[str, VesselTree] = {}


def preop_map(phantom: Phantom, method: str) -> VesselTree:
    """The pre-operative map every method plans on, as a real system has it: the phantom's CTA
    (:func:`vp3d.phantoms.cta.synthetic_cta`, seed 0) through the mapping module
    (:func:`vp3d.perception.mapping.map_cta`: segmentation, skeleton, tree rooted at the
    entry), never the phantom's own centerlines. Cached per process and on disk (``VP3D_CACHE``
    or ``~/.cache/vp3d``) by the phantom's content, so a benchmark maps each phantom once."""
    import hashlib
    import json
    import os
    from pathlib import Path

    import numpy as np

    tree = phantom.tree
    digest = hashlib.sha1(b"preop-map-v1")
    for arr in (tree.points_mm, tree.parents, tree.radii_mm, phantom.entry.point_mm):
        digest.update(np.ascontiguousarray(arr).tobytes())
    key = digest.hexdigest()[:16]
    if key in _MAPS:
        return _MAPS[key]
    root = Path(os.environ.get("VP3D_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "vp3d"))
    path = root / f"preop-map-{key}.json"
    if path.exists():
        data = json.loads(path.read_text())
    else:
        from vp3d.perception.mapping import map_cta
        from vp3d.phantoms.cta import synthetic_cta

        volume, affine = synthetic_cta(tree, seed=0)
        mapped = map_cta(volume, affine, phantom.entry.point_mm)
        data = {"points_mm": mapped.points_mm.round(4).tolist(),
                "parents": mapped.parents.tolist(), "radii_mm": mapped.radii_mm.round(4).tolist()}
        root.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(data))
        tmp.replace(path)
    # The map as stored, also on the run that stores it: a cold cache must not give other
    # records than a warm one.
    mapped = VesselTree.from_arrays(np.array(data["points_mm"]), np.array(data["parents"]),
                                    np.array(data["radii_mm"]))
    _MAPS[key] = mapped
    return mapped

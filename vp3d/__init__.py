"""vp3d: an open, simulation-backed re-implementation and benchmark of VascularPilot3D.

The pipeline (this package's core) sees only what a real system sees: the pre-operative map,
the C-arm calibration, fluoroscopy frames and the operator's target. The simulator
(:mod:`vp3d.sim`), the Gymnasium environments (:mod:`vp3d.envs`) and the baselines
(:mod:`vp3d.baselines`) live beside it and are composed only by the command line.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("vascularpilot3d")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+source"

__all__ = ["__version__"]

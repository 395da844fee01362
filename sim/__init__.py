"""vp3d.sim: the PyBullet guidewire-in-phantom simulator and synthetic fluoroscopy.

Installed as ``vp3d.sim`` from the top-level ``sim/`` folder. It uses the core data types
(geometry, VesselTree, Phantom) and implements the core ``Imager``/``Robot`` protocols through
:class:`SimBackend`; it never imports pipeline logic. Only :mod:`vp3d.sim.physics` imports
PyBullet.

- :class:`Simulator` — the world: ``command(translate_mm, rotate_deg)``, ground truth
  (``tip_mm``, ``wire_mm``, ``branch_id``, contact force), ``frame()``.
- :class:`SimBackend` — what the pilot gets: frames and commands, no ground truth.
- :class:`KinematicWorld` — a fast fake (the tip slides along the centerline) for tests.
"""

from vp3d.sim.backend import SimBackend
from vp3d.sim.kinematic import KinematicWorld
from vp3d.sim.params import LatencyParams, MotionParams, PhysicsParams, WireParams
from vp3d.sim.simulator import CommandResult, SimulationError, Simulator

__all__ = ["CommandResult", "KinematicWorld", "LatencyParams", "MotionParams", "PhysicsParams",
           "SimBackend", "SimulationError", "Simulator", "WireParams"]

"""vp3d.sim: the PyBullet guidewire-in-phantom simulator and synthetic fluoroscopy.

Installed as ``vp3d.sim`` from the top-level ``sim/`` folder. It may use the core data types
(geometry, VesselTree, Phantom) and implements the core ``Imager``/``Robot`` protocols; it never
imports pipeline logic. The simulator itself is tracked as its own issue and not in this release.
"""

"""vp3d.baselines: the Behr-style RL baseline and the 2D operator model.

Installed as ``vp3d.baselines`` from the top-level ``baselines/`` folder. The baselines are
tracked as their own issue and not in this release.
"""

"""vp3d.envs: Gymnasium environments over the simulator, a phantom and a task.

Installed as ``vp3d.envs`` from the top-level ``envs/`` folder. The environments are tracked as
their own issue and not in this release.
"""

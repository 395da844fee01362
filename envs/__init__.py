"""vp3d.envs: Gymnasium environments over the simulator, a phantom and a task.

Installed as ``vp3d.envs`` from the top-level ``envs/`` folder. Importing it registers
``vp3d/Navigate-v0`` (:class:`~vp3d.envs.navigate.NavigateEnv`; its docstring is the spec)::

    import gymnasium as gym
    import vp3d.envs  # noqa: F401

    env = gym.make("vp3d/Navigate-v0", task=1, obs="state", action="discrete", world="sim")

Keyword arguments go to :class:`NavigateEnv`: ``task``, ``obs`` (``"image"`` | ``"state"``),
``action`` (``"discrete"`` | ``"continuous"``), ``world`` (``"sim"`` | ``"kinematic"`` | a world
object), ``max_steps``, ``phantom``, ``actions``, ``observation``, ``reward``, ``render_mode``.
The episode limit is the env's own ``max_steps`` (no extra ``TimeLimit``).
"""

from gymnasium.envs.registration import register, registry

from vp3d.envs.actions import ActionParams
from vp3d.envs.navigate import NavigateEnv, World
from vp3d.envs.observations import ObservationParams
from vp3d.envs.rewards import RewardParams

__all__ = ["ENV_ID", "ActionParams", "NavigateEnv", "ObservationParams", "RewardParams", "World"]

ENV_ID = "vp3d/Navigate-v0"

if ENV_ID not in registry:   # importing twice (or reloading) must not re-register
    register(id=ENV_ID, entry_point="vp3d.envs.navigate:NavigateEnv", disable_env_checker=False)

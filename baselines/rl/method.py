"""The RL baseline as a benchmark :class:`~vp3d.methods.Method`: a trained Q-network on the
last four fluoroscopy frames, acting through the environment's discrete command set.

The policy file is a PyTorch state dict of SB3's DQN ``CnnPolicy`` Q-network (NatureCNN on
uint8 ``(4, 84, 84)``, :data:`POLICY_KWARGS`), with a JSON beside it holding the training budget.
The package ships one (``weights/policy.pt`` + ``weights/policy.json``); ``vp3d train-rl``
writes new ones.
"""

from __future__ import annotations

import json
import os
import pickle
from pathlib import Path

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from vp3d.envs.actions import ActionParams, DiscreteActions
from vp3d.envs.observations import ObservationParams, downsample_u8
from vp3d.errors import InputError
from vp3d.interfaces import Frame
from vp3d.methods import Action, Briefing

__all__ = ["POLICY_KWARGS", "PPO_POLICY_KWARGS", "SHIPPED_POLICY", "RLMethod", "make_rl",
           "PolicyLogits", "build_q_net",
           "load_q_net", "save_q_net"]



class SmallCNN(nn.Module):
    """NatureCNN's first two layers at half the channels (16, 32), then a linear layer to
    ``features_dim``: on a shared 2-core machine NatureCNN's training step (130 ms for a batch
    of 32, one thread) would cap DQN at a few environment steps per second; this one takes
    about 50 ms. Same input contract as SB3's extractors (normalised float images)."""

    def __init__(self, observation_space: spaces.Box, features_dim: int = 256):
        super().__init__()
        self.features_dim = features_dim
        self.cnn = nn.Sequential(
            nn.Conv2d(observation_space.shape[0], 16, 8, stride=4), nn.ReLU(),
            nn.Conv2d(16, 32, 4, stride=2), nn.ReLU(), nn.Flatten())
        with torch.no_grad():
            n = self.cnn(torch.zeros(1, *observation_space.shape)).shape[1]
        self.linear = nn.Sequential(nn.Linear(n, features_dim), nn.ReLU())

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.linear(self.cnn(obs))


class SmallCNNExtractor(BaseFeaturesExtractor):
    """:class:`SmallCNN` as an SB3 features extractor."""

    def __init__(self, observation_space: spaces.Box, features_dim: int = 256):
        super().__init__(observation_space, features_dim)
        self.net = SmallCNN(observation_space, features_dim)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs)

POLICY_KWARGS: dict = {"features_extractor_class": SmallCNNExtractor,
                       "features_extractor_kwargs": {"features_dim": 256}, "net_arch": [64]}
PPO_POLICY_KWARGS: dict = {**POLICY_KWARGS, "net_arch": {"pi": [64], "vf": [64]}}
SHIPPED_POLICY = Path(__file__).with_name("weights") / "policy.pt"
# Atari-style evaluation: a few random actions keep a deterministic policy out of cycles the
# images cannot tell apart (the wire's roll is invisible in a frame).
EVAL_EPSILON = 0.05

# The default rule of make_rl: sample softmax(Q / T) at the cloning temperature (on 15 dev
# episodes the shipped policy reached 2 targets this way and none greedily, epsilon 0.05).
EVAL_TEMPERATURE = 0.05
_OBS, _ACTIONS = ObservationParams(), ActionParams()   # frozen defaults
N_ACTIONS = 5


def observation_space(params: ObservationParams = _OBS) -> spaces.Box:
    return spaces.Box(0, 255, shape=(params.n_frames, params.size_px, params.size_px),
                      dtype=np.uint8)


class PolicyLogits(nn.Module):
    """A PPO ``ActorCriticCnnPolicy`` seen as a network from images to action logits (the
    greedy action is their argmax, as for a Q-network)."""

    def __init__(self, policy: nn.Module):
        super().__init__()
        self.policy = policy

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        p = self.policy
        features = p.extract_features(obs, p.pi_features_extractor)
        return p.action_net(p.mlp_extractor.forward_actor(features))


def build_q_net(algo: str = "dqn") -> nn.Module:
    """An untrained network of the policy's architecture (uint8 (B, 4, 84, 84) -> (B, 5)):
    DQN's Q-network, or for ``algo="ppo"`` the actor's logits (:class:`PolicyLogits`)."""
    if algo == "ppo":
        from stable_baselines3.common.policies import ActorCriticCnnPolicy

        return PolicyLogits(ActorCriticCnnPolicy(observation_space(), spaces.Discrete(N_ACTIONS),
                                                 lambda _: 0.0, **PPO_POLICY_KWARGS))
    from stable_baselines3.dqn.policies import CnnPolicy

    policy = CnnPolicy(observation_space(), spaces.Discrete(N_ACTIONS), lambda _: 0.0,
                       **POLICY_KWARGS)
    return policy.q_net


def save_q_net(q_net: nn.Module, path: str | os.PathLike, info: dict) -> Path:
    """Write ``q_net``'s weights to ``path`` and ``info`` to the JSON beside it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().clone() for k, v in q_net.state_dict().items()}
    torch.save(state, path)
    path.with_suffix(".json").write_text(json.dumps(info, indent=1))
    return path


def load_q_net(path: str | os.PathLike = SHIPPED_POLICY) -> nn.Module:
    """The network stored at ``path`` (default: the shipped policy; the JSON beside it names
    the ``algo``, default DQN), in eval mode, on CPU. InputError naming the file if it is
    missing or does not fit the architecture."""
    path = Path(path)
    if not path.is_file():
        raise InputError("no such policy file", file=path)
    meta = path.with_suffix(".json")
    algo = json.loads(meta.read_text()).get("algo", "dqn") if meta.is_file() else "dqn"
    q_net = build_q_net(algo)
    try:
        q_net.load_state_dict(torch.load(path, map_location="cpu", weights_only=True))
    except (RuntimeError, OSError, ValueError, pickle.UnpicklingError) as exc:
        raise InputError(f"not a policy of this architecture: {exc}".splitlines()[0],
                         file=path) from None
    return q_net.eval()


class RLMethod:
    """The Behr-style RL baseline: a Q-network's action on the last 4 frames.

    Each frame's image is downsampled exactly as the environment does
    (:func:`~vp3d.envs.observations.downsample_u8`); at the first frame of an episode it fills
    every slot of the stack. ``temperature`` None: the greedy action, uniform with probability
    ``epsilon``; a number: an action drawn from ``softmax(Q / temperature)`` (the cloned
    policy's own distribution at the cloning temperature; a frame does not show the wire's
    roll, so a deterministic policy that rolls sees the same frames again and rolls forever).
    The step size of a translation is drawn in [8, 12] mm (the env's
    :class:`~vp3d.envs.actions.DiscreteActions`). All draws come from a generator seeded with
    ``seed`` at construction: one seed and one frame sequence, one command sequence. The method
    never ends an episode itself (``done`` is always False) and has no tip estimate.
    """

    name = "rl"

    def __init__(self, q_net: nn.Module, seed: int, epsilon: float = EVAL_EPSILON,
                 temperature: float | None = None, actions: ActionParams = _ACTIONS,
                 observation: ObservationParams = _OBS):
        if not 0.0 <= epsilon <= 1.0:
            raise InputError(f"must be in [0, 1], got {epsilon!r}", field="epsilon")
        if temperature is not None and not temperature > 0:
            raise InputError(f"must be positive or None, got {temperature!r}",
                             field="temperature")
        self.q_net, self.epsilon, self.observation = q_net.eval(), float(epsilon), observation
        self.temperature = temperature
        self._actions = DiscreteActions(actions)
        self._rng = np.random.default_rng(np.random.SeedSequence(int(seed)).spawn(1)[0])
        self._stack: np.ndarray | None = None

    def reset(self, briefing: Briefing) -> None:
        """Forget the frame stack; the briefing is not used (the policy sees only frames)."""
        self._stack = None

    def _push(self, image: np.ndarray) -> np.ndarray:
        small = downsample_u8(image, self.observation.size_px)
        if self._stack is None:
            self._stack = np.repeat(small[None], self.observation.n_frames, axis=0)
        else:
            self._stack = np.roll(self._stack, -1, axis=0)
            self._stack[-1] = small
        return self._stack

    def q_values(self, stack: np.ndarray) -> np.ndarray:
        """Q-values (5,) of a uint8 (4, 84, 84) stack."""
        with torch.no_grad():
            return self.q_net(torch.as_tensor(stack[None]).float())[0].numpy()

    def act(self, frame: Frame) -> Action:
        stack = self._push(frame.image)
        q = self.q_values(stack)
        if self.temperature is not None:
            z = (q - q.max()) / self.temperature
            p = np.exp(z) / np.exp(z).sum()
            index = int(self._rng.choice(N_ACTIONS, p=p))
        elif self._rng.random() < self.epsilon:
            index = int(self._rng.integers(N_ACTIONS))
        else:
            index = int(np.argmax(q))
        translate_mm, rotate_deg = self._actions.to_command(index, self._rng)
        return Action(translate_mm=translate_mm, rotate_deg=rotate_deg)


def make_rl(seed: int, path: str | os.PathLike = SHIPPED_POLICY,
            epsilon: float = EVAL_EPSILON,
            temperature: float | None = EVAL_TEMPERATURE) -> RLMethod:
    """The ``rl`` method with the shipped policy (or the one at ``path``), seeded; see
    :class:`RLMethod` for ``epsilon`` and ``temperature``."""
    return RLMethod(load_q_net(path), seed, epsilon, temperature)

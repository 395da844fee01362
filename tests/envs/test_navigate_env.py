"""vp3d/Navigate-v0: the Gymnasium and SB3 checkers, seeding, actions, observations, reward and
episode end, over the kinematic fake (fast) and the real simulator (one shared instance)."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import vp3d.envs
from vp3d.envs import ENV_ID, ActionParams, NavigateEnv, ObservationParams
from vp3d.envs.actions import ContinuousActions, DiscreteActions
from vp3d.envs.observations import STATE_BOUND, normalized_px, tip_points_mm
from vp3d.errors import InputError
from vp3d.sim import KinematicWorld, SimulationError, Simulator
from vp3d.sim.oracle import Oracle

CONFIGS = [(obs, action) for obs in ("state", "image") for action in ("discrete", "continuous")]


@pytest.fixture(scope="module")
def sim(phantom):
    with Simulator(phantom, task=1, seed=0) as s:
        yield s


def check_both(env):
    with warnings.catch_warnings():
        # Both checkers advise a [-1, 1] Box; the continuous actions are in mm and degrees.
        warnings.filterwarnings("ignore", message=".*symmetric and normalized.*")
        gym_check_env(env)
        sb3_check_env(env)


def rollout(env, seed, n_steps, actions_seed=0):
    rng = np.random.default_rng(actions_seed)
    env.action_space.seed(actions_seed)
    obs, info = env.reset(seed=seed)
    records = [(obs, 0.0, False, False, info)]
    for _ in range(n_steps):
        action = env.action_space.sample()
        if rng.random() < 0.5 and env.action_space.shape == ():
            action = 0          # mostly forward: get somewhere
        records.append(env.step(action))
        if records[-1][2] or records[-1][3]:
            break
    return records


def assert_same(a, b):
    assert len(a) == len(b)
    for (o1, r1, te1, tr1, i1), (o2, r2, te2, tr2, i2) in zip(a, b):
        np.testing.assert_array_equal(o1, o2)
        assert (r1, te1, tr1) == (r2, te2, tr2)
        np.testing.assert_array_equal(i1["tip_mm"], i2["tip_mm"])
        assert {k: v for k, v in i1.items() if k != "tip_mm"} == \
            {k: v for k, v in i2.items() if k != "tip_mm"}


# ---------------------------------------------------------------------- checkers
def test_importing_registers_the_env():
    assert ENV_ID == "vp3d/Navigate-v0" and ENV_ID in gym.registry
    assert gym.registry[ENV_ID].entry_point == "vp3d.envs.navigate:NavigateEnv"
    assert vp3d.envs.NavigateEnv is NavigateEnv


@pytest.mark.parametrize("obs, action", CONFIGS)
def test_registered_configurations_pass_both_checkers(obs, action):
    env = gym.make(ENV_ID, task=1, obs=obs, action=action, world="kinematic", max_steps=50)
    check_both(env.unwrapped)
    assert env.observation_space.dtype == (np.uint8 if obs == "image" else np.float32)
    assert np.isfinite(env.observation_space.low).all()
    assert np.isfinite(env.observation_space.high).all()
    env.close()


def test_real_simulator_passes_both_checkers(sim):
    env = NavigateEnv(1, obs="image", action="discrete", world=sim, render_mode="rgb_array")
    check_both(env)
    assert env.render().shape == (512, 512, 3)
    env.close()
    sim.command(1.0, 0.0)       # the env did not close a world it did not build


@pytest.mark.slow
@pytest.mark.parametrize("obs, action", CONFIGS)
def test_real_simulator_every_configuration(sim, obs, action):
    check_both(NavigateEnv(1, obs=obs, action=action, world=sim))


# ---------------------------------------------------------------------- seeding
@pytest.mark.parametrize("obs, action", CONFIGS)
def test_one_seed_one_rollout_kinematic(obs, action):
    env = gym.make(ENV_ID, task=1, obs=obs, action=action, world="kinematic")
    first, second = rollout(env, 7, 15), rollout(env, 7, 15)
    assert_same(first, second)
    if (obs, action) != ("state", "continuous"):
        # Another seed redraws the step sizes c (discrete) and the image noise; continuous
        # commands near the entry, seen as state, have nothing random to differ in.
        other = rollout(env, 8, 15)
        assert any(not np.array_equal(a[0], b[0]) for a, b in zip(first, other))


def test_one_seed_one_rollout_real_simulator(sim):
    for obs in ("state", "image"):
        env = NavigateEnv(1, obs=obs, world=sim)
        n = 12 if obs == "state" else 4
        assert_same(rollout(env, 3, n), rollout(env, 3, n))


def test_reset_reseeds_the_world(phantom):
    world = KinematicWorld(phantom, task=1, seed=0)
    env = NavigateEnv(1, world=world)
    env.reset(seed=5)
    seed_a = world.seed
    env.reset(seed=5)
    assert world.seed == seed_a
    env.reset(seed=6)
    assert world.seed != seed_a


# ---------------------------------------------------------------------- actions
def test_discrete_actions_are_the_pilots_commands():
    actions = DiscreteActions(ActionParams(rotate_step_deg=45.0))
    rng = np.random.default_rng(0)
    commands = [[actions.to_command(a, rng) for _ in range(50)] for a in range(5)]
    for a, sign, rolls in ((0, 1, 0), (1, -1, 0), (2, 1, 1), (3, -1, 1)):
        mm = np.array([c[0] for c in commands[a]])
        assert np.all(np.sign(mm) == sign) and np.all((8 <= abs(mm)) & (abs(mm) <= 12))
        assert len(np.unique(mm)) == 50                       # c is drawn afresh
        assert {c[1] for c in commands[a]} == {45.0 * rolls}
    assert set(commands[4]) == {(0.0, 45.0)}
    for bad in (5, -1, 1.5, np.nan, "forward", [0, 1]):
        with pytest.raises(InputError):
            actions.to_command(bad, rng)


def test_continuous_actions_clip_and_reject_nan():
    actions = ContinuousActions()
    rng = np.random.default_rng(0)
    assert actions.to_command(np.array([5.5, -20.0]), rng) == (5.5, -20.0)
    assert actions.to_command(np.array([30.0, -400.0]), rng) == (12.0, -180.0)
    with pytest.raises(InputError):
        actions.to_command(np.array([np.nan, 0.0]), rng)


def test_bad_arguments_raise_input_errors(phantom):
    for kwargs in ({"obs": "rgb"}, {"action": "torque"}, {"world": "ode"}, {"max_steps": 0},
                   {"task": 99}, {"render_mode": "human"}):
        with pytest.raises(InputError):
            NavigateEnv(**({"world": "kinematic"} | kwargs))
    with pytest.raises(InputError):     # an injected world brings its own phantom
        NavigateEnv(world=KinematicWorld(phantom, task=1), phantom="default")
    with pytest.raises(InputError):
        ActionParams(step_min_mm=10.0, step_max_mm=8.0)


# ---------------------------------------------------------------------- observations
def test_state_is_the_projected_wire_target_and_last_command(phantom):
    world = KinematicWorld(phantom, task=2, seed=0)
    params = ObservationParams(n_points=3, spacing_mm=2.0)
    env = NavigateEnv(2, obs="state", action="continuous", world=world, observation=params)
    obs, _ = env.reset(seed=0)
    target = normalized_px(world.camera, phantom.targets[phantom.task(2).target][None])[0]
    np.testing.assert_allclose(obs[12:14], target, atol=1e-6)
    np.testing.assert_array_equal(obs[0:6], obs[6:12])
    np.testing.assert_array_equal(obs[14:16], 0.0)
    assert 1.0 < obs[1] < STATE_BOUND        # below the arch view, but not clipped away
    previous = obs
    obs, *_ = env.step(np.array([9.0, -45.0], np.float32))
    tip_px = normalized_px(world.camera, world.tip_mm[None])[0]
    np.testing.assert_allclose(obs[0:2], tip_px, atol=1e-5)
    np.testing.assert_allclose(obs[6:12], previous[0:6])
    np.testing.assert_allclose(obs[14:16], [9.0 / 12.0, -45.0 / 180.0], atol=1e-6)
    assert not np.allclose(obs[0:2], previous[0:2])      # the tip moved in the image


def test_tip_points_are_spaced_back_along_the_wire():
    wire = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 10.0], [5.0, 0.0, 10.0]])
    np.testing.assert_allclose(tip_points_mm(wire, 4, 2.0),
                               [[5, 0, 10], [3, 0, 10], [1, 0, 10], [0, 0, 9]])
    np.testing.assert_allclose(tip_points_mm(wire, 2, 40.0), [[5, 0, 10], [0, 0, 0]])


def test_image_stack_holds_the_last_frames(phantom):
    world = KinematicWorld(phantom, task=1, seed=0)
    env = NavigateEnv(1, obs="image", world=world, observation=ObservationParams(size_px=64),
                      render_mode="rgb_array")
    obs, _ = env.reset(seed=1)
    assert obs.shape == (4, 64, 64) and obs.dtype == np.uint8
    assert all(np.array_equal(obs[0], frame) for frame in obs)
    assert 0 < obs.mean() < 255
    for _ in range(3):
        new, *_ = env.step(0)
        np.testing.assert_array_equal(new[:3], obs[1:])
        assert not np.array_equal(new[3], obs[3])
        obs = new
    full = env.render()
    assert full.shape == (512, 512, 3) and full.dtype == np.uint8


# ---------------------------------------------------------------------- reward and episode end
def test_reward_is_step_penalty_plus_route_progress(phantom):
    world = KinematicWorld(phantom, task=1, seed=0)
    env = NavigateEnv(1, action="continuous", world=world)
    _, info = env.reset(seed=0)
    remaining = info["remaining_mm"]
    _, reward, terminated, _, info = env.step(np.array([10.0, 0.0], np.float32))
    assert not terminated
    assert info["progress_mm"] == pytest.approx(remaining - info["remaining_mm"])
    assert info["progress_mm"] == pytest.approx(10.0, abs=1.5)       # 1 mm node spacing
    assert reward == pytest.approx(-0.005 + 0.001 * info["progress_mm"])
    _, reward, *_, info = env.step(np.array([-10.0, 0.0], np.float32))
    assert info["progress_mm"] == pytest.approx(-10.0, abs=1.5)
    assert reward < -0.005


def test_reaching_the_target_terminates_with_success(phantom):
    world = KinematicWorld(phantom, task=1, seed=1)
    env = NavigateEnv(1, obs="state", action="continuous", world=world, max_steps=300)
    _, info = env.reset(seed=1)
    oracle = Oracle(phantom.tree, env.target_mm)
    progress, start = 0.0, info["remaining_mm"]
    for n in range(1, 301):  # noqa: B007 (n is the step count after the loop)
        command = np.array(oracle.act(world.tip_mm, world.tip_direction), np.float32)
        _, reward, terminated, truncated, info = env.step(command)
        progress += info["progress_mm"]
        if terminated or truncated:
            break
    assert terminated and not truncated and info["success"] and info["error"] is None
    assert info["final_error_mm"] <= 5.0
    assert reward == pytest.approx(1.0 - 0.005 + 0.001 * info["progress_mm"])
    assert info["loops"] == n and info["sim_time_s"] > 0
    assert progress == pytest.approx(start - info["remaining_mm"])     # progress telescopes
    with pytest.raises(RuntimeError):
        env.step(np.zeros(2, np.float32))


def test_truncated_at_max_steps(phantom):
    env = NavigateEnv(1, world=KinematicWorld(phantom, task=1), max_steps=3)
    env.reset(seed=0)
    ends = [env.step(4)[2:4] for _ in range(3)]
    assert ends == [(False, False), (False, False), (False, True)]


class _Breaks(KinematicWorld):
    """Raises SimulationError on the ``fail_at``-th command of an episode."""

    fail_at = 2

    def reset(self, seed=None):
        super().reset(seed)
        self.n = 0

    def command(self, translate_mm, rotate_deg):
        self.n += 1
        if self.n == self.fail_at:
            raise SimulationError("the wire left the lumen by 2.5 mm")
        return super().command(translate_mm, rotate_deg)


def test_simulation_error_ends_the_episode_as_a_failure(phantom):
    env = NavigateEnv(1, obs="state", world=_Breaks(phantom, task=1))
    env.reset(seed=0)
    obs, *_ = env.step(0)
    again, reward, terminated, truncated, info = env.step(0)
    assert terminated and not truncated and not info["success"]
    assert "left the lumen" in info["error"] and info["loops"] == 2
    assert reward == pytest.approx(-0.005)
    np.testing.assert_array_equal(again, obs)
    _, info = env.reset(seed=0)
    assert info["error"] is None and info["loops"] == 0


def test_info_carries_the_episode_record_fields(phantom):
    env = NavigateEnv(1, world=KinematicWorld(phantom, task=1))
    _, info = env.reset(seed=0)
    for key in ("tip_mm", "success", "final_error_mm", "max_force_n", "sim_time_s", "loops",
                "error"):
        assert key in info
    *_, info = env.step(0)
    assert info["loops"] == 1 and info["sim_time_s"] == pytest.approx(env.world.sim_time_s)
    np.testing.assert_array_equal(info["tip_mm"], env.world.tip_mm)
    assert info["final_error_mm"] == pytest.approx(np.linalg.norm(info["tip_mm"] - env.target_mm))


@pytest.mark.slow
def test_bench_env_reports_both_rates():
    from vp3d.envs.bench import bench_env

    metrics = bench_env(n_steps=5)
    for name in ("env_steps_per_s_state", "env_steps_per_s_image", "env_world_commands_per_s"):
        assert metrics[name]["value"] > 0 and metrics[name]["unit"] == "1/s"


@pytest.mark.slow
def test_sb3_cnn_policy_trains_on_image_observations():
    from stable_baselines3 import PPO

    env = gym.make(ENV_ID, task=1, obs="image", world="kinematic", max_steps=20)
    PPO("CnnPolicy", env, n_steps=16, batch_size=16, n_epochs=1, seed=0).learn(32)

"""The RL baseline: the shipped policy as a benchmark method, behaviour cloning, determinism,
and ``vp3d train-rl`` end to end."""

import json

import numpy as np
import pytest

from vp3d.baselines.rl import make_rl
from vp3d.baselines.rl.bc import BCParams, bc_loss, behaviour_clone
from vp3d.baselines.rl.demos import InViewWorld, oracle_action, record_demos
from vp3d.baselines.rl.method import SHIPPED_POLICY, build_q_net, load_q_net
from vp3d.cli import main as cli_main
from vp3d.errors import InputError
from vp3d.methods import Method
from vp3d.sim import KinematicWorld


@pytest.fixture(autouse=True)
def one_torch_thread():
    """One torch thread: on a shared 2-core machine two threads thrash."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture()
def main():
    """``vp3d.cli.main.main``, which registers ``train-rl``."""
    return cli_main.main


def _frames(phantom, n, seed=3):
    world = KinematicWorld(phantom, task=1, seed=seed)
    frames = []
    for _ in range(n):
        frames.append(world.frame())
        world.command(10.0, 0.0)
    return frames


def _briefing(phantom):
    from vp3d.methods import Briefing

    cam = phantom.camera(phantom.task(1).view)
    target = phantom.task(1).target
    return Briefing(tree=phantom.tree, camera=cam, target_mm=phantom.target_mm(target),
                    target_name=target, r_th_mm=5.0, max_loops=10)


def test_shipped_policy_loads_and_acts(phantom):
    assert SHIPPED_POLICY.is_file() and SHIPPED_POLICY.stat().st_size < 5e6
    info = json.loads(SHIPPED_POLICY.with_suffix(".json").read_text())
    assert info["rl_steps"] > 0 and info["bc_demo_episodes"] > 0 and "wall_s" in info
    method = make_rl(0)
    assert isinstance(method, Method) and method.name == "rl"
    method.reset(_briefing(phantom))
    for frame in _frames(phantom, 3):
        action = method.act(frame)
        assert not action.done and action.estimated_tip_mm is None
        assert action.rotate_deg in (0.0, 30.0)
        assert action.translate_mm == 0.0 or 8.0 <= abs(action.translate_mm) <= 12.0
        assert (action.translate_mm, action.rotate_deg) != (0.0, 0.0)


def test_method_is_deterministic_per_seed(phantom):
    frames = _frames(phantom, 6)
    runs = []
    for seed in (5, 5, 6):
        method = make_rl(seed, epsilon=0.5)   # exercise the seeded exploration too
        method.reset(_briefing(phantom))
        runs.append([(a.translate_mm, a.rotate_deg) for a in map(method.act, frames)])
    assert runs[0] == runs[1]
    assert runs[0] != runs[2]


def test_load_rejects_missing_and_foreign_files(tmp_path):
    with pytest.raises(InputError, match="no such policy"):
        load_q_net(tmp_path / "none.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a policy")
    with pytest.raises(InputError):
        load_q_net(bad)


def test_oracle_commands_map_to_discrete_actions():
    assert oracle_action(10.0, 0.0) == 0 and oracle_action(-10.0, 0.0) == 1
    assert oracle_action(4.0, 30.0) == 2 and oracle_action(-4.0, 30.0) == 3
    assert oracle_action(0.0, 30.0) == 4


def test_episodes_start_in_view(phantom):
    target = phantom.target_mm(phantom.task(1).target)
    world = InViewWorld(KinematicWorld(phantom, task=1), target)
    world.reset(11)
    uv = world.camera.project(world.tip_mm[None])[0]
    assert world.setup_commands > 0
    assert 0 <= uv[0] < world.camera.size_px[0] and 0 <= uv[1] < world.camera.size_px[1]


def test_behaviour_cloning_reduces_loss(phantom):
    import torch

    torch.manual_seed(0)
    demos = record_demos(phantom, [1], 1, seed=0)
    assert len(demos) > 5 and demos.episodes[0]["success"]
    assert demos.obs.shape == (len(demos), 4, 84, 84) and demos.obs.dtype == np.uint8
    net = build_q_net()
    assert (demos.labels == demos.actions).all()   # no noise injected
    before = bc_loss(net, demos.obs, demos.labels)
    history = behaviour_clone(net, demos.obs, demos.labels, BCParams(epochs=4, batch_size=8),
                              seed=0)
    after = bc_loss(net, demos.obs, demos.labels)
    assert len(history) == 4 and after < 0.7 * before


def test_tiny_train_rl_end_to_end(tmp_path, main, capsys):
    out = tmp_path / "run"
    argv = ["train-rl", "--out", str(out), "--tasks", "1", "--bc-episodes", "1", "--steps",
            "20", "--max-steps", "10", "--seed", "3"]
    assert main(argv) == 0
    for name in ("policy.pt", "policy.json", "policy_bc.pt", "episodes.csv",
                 "learning_curve.png"):
        assert (out / name).is_file(), name
    assert list((out / "checkpoints").glob("step_*.zip"))
    report = json.loads((out / "policy.json").read_text())
    assert report["rl_steps"] == 20 and report["bc_demo_episodes"] == 1
    assert report["bc_loss_after"] < report["bc_loss_before"]
    assert "RL steps" in capsys.readouterr().out
    assert make_rl(0, path=out / "policy.pt").name == "rl"   # the written policy loads
    # Resuming at the step budget trains nothing more and keeps the count.
    assert main(argv + ["--resume"]) == 0
    assert json.loads((out / "policy.json").read_text())["rl_steps"] == 20


@pytest.mark.parametrize("bad", [["--tasks", "9"], ["--tasks", "x"], ["--steps", "0"],
                                 ["--seed", "-1"], ["--algo", "sac"], ["--world", "mars"]])
def test_bad_arguments_exit_2(tmp_path, main, capsys, bad):
    out = tmp_path / "run"
    assert main(["train-rl", "--out", str(out)] + bad) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("vp3d: error:") and "\n" not in err
    assert not out.exists()

"""The PyBullet simulator: stays in the lumen, deterministic, validates commands."""

import math

import numpy as np
import pytest

from vp3d.sim.params import MotionParams
from vp3d.sim.simulator import Simulator

LUMEN_MARGIN_MM = 0.5  # the bound: distance to centerline <= local radius + 0.5 mm


@pytest.fixture(scope="module")
def sim(phantom):
    with Simulator(phantom, task=1, seed=0) as s:
        yield s


def random_commands(rng, n):
    return [(float(rng.uniform(-8.0, 12.0)), float(rng.choice([0.0, 0.0, 45.0, -45.0])))
            for _ in range(n)]


@pytest.mark.parametrize("task", [1, 2, 3, 4, 5])
def test_random_commands_stay_in_the_lumen(phantom, task):
    tree = phantom.tree
    with Simulator(phantom, task=task, seed=task) as s:
        for translate, rotate in random_commands(np.random.default_rng(task), 40):
            s.command(translate, rotate)
            wire = s.wire_mm
            assert np.isfinite(wire).all()
            assert tree.lumen_clearance_mm(s.chain_mm).max() <= LUMEN_MARGIN_MM
        # the drawn proximal shaft lies on the centerline, inside too
        assert tree.lumen_clearance_mm(wire).max() <= LUMEN_MARGIN_MM


@pytest.mark.slow
@pytest.mark.parametrize("task", [1, 2, 3, 4, 5])
def test_ten_thousand_random_commands(phantom, task):
    tree = phantom.tree
    with Simulator(phantom, task=task, seed=100 + task) as s:
        worst = -np.inf
        for translate, rotate in random_commands(np.random.default_rng(100 + task), 10_000):
            s.command(translate, rotate)
            worst = max(worst, float(tree.lumen_clearance_mm(s.chain_mm).max()))
        assert worst <= LUMEN_MARGIN_MM


def test_same_seed_same_trajectory(phantom):
    commands = random_commands(np.random.default_rng(7), 12)

    def run(sim):
        tips = []
        for c in commands:
            sim.command(*c)
            tips.append(sim.tip_mm)
        return np.array(tips)

    with Simulator(phantom, task=2, seed=3) as a, Simulator(phantom, task=2, seed=0) as b:
        first = run(a)
        b.reset(3)  # a reset to the same seed replays exactly, too
        assert np.array_equal(first, run(b))
        a.reset(4)
        assert not np.array_equal(first, run(a))


@pytest.mark.parametrize("bad", [(math.nan, 0.0), (0.0, math.inf), (60.0, 0.0), (0.0, -400.0),
                                 ("5", 0.0)])
def test_bad_commands_raise_and_move_nothing(sim, bad):
    tip, t = sim.tip_mm, sim.sim_time_s
    with pytest.raises(ValueError):
        sim.command(*bad)
    assert np.array_equal(sim.tip_mm, tip) and sim.sim_time_s == t


def test_insertion_is_clamped_at_the_start(phantom):
    with Simulator(phantom, task=1, seed=0) as s:
        s.command(-20.0, 0.0)
        assert s.insertion_mm == 0.0
        s.command(10.0, 0.0)
        assert s.insertion_mm == pytest.approx(10.0)


def test_advance_moves_the_tip_along_the_access_vessel(phantom):
    with Simulator(phantom, task=1, seed=0) as s:
        start = s.tip_mm
        for _ in range(6):
            result = s.command(10.0, 0.0)
        assert result.duration_s == pytest.approx(10.0 / 35.0, abs=1 / 240)
        assert s.sim_time_s == pytest.approx(6 * 10.0 / 35.0, abs=6 / 240)
        # the femoral access runs cranially: the tip climbed, nearly as far as pushed
        assert 45.0 < np.linalg.norm(s.tip_mm - start) <= 61.0


def test_rotation_turns_the_tip_and_keeps_the_insertion(phantom):
    with Simulator(phantom, task=1, seed=0) as s:
        for _ in range(24):
            s.command(10.0, 0.0)  # up into the abdominal aorta, room to turn
        insertion, directions, tips = s.insertion_mm, [], []
        for _ in range(8):
            s.command(0.0, 45.0)
            directions.append(s.tip_direction)
            tips.append(s.tip_mm)
        assert s.insertion_mm == insertion
        directions = np.array(directions)
        # the angled tip sweeps around: its directions span a wide cone
        spread = np.degrees(np.arccos(np.clip(directions @ directions.T, -1, 1))).max()
        assert spread > 90.0
        assert np.ptp(np.array(tips)[:, 2]) < 5.0  # no cranking along the vessel


def test_frame_and_ground_truth_render(sim, phantom):
    while not sim.camera.in_image(sim.camera.project(sim.tip_mm[None]))[0]:
        sim.command(10.0, 0.0)  # up into the task's field of view
    frame = sim.frame()
    assert frame.image.shape == (512, 512) and frame.image.dtype == np.float32
    assert frame.camera is sim.camera and frame.t_s == sim.sim_time_s
    truth = sim.last_rendered
    tip_px = sim.camera.project(sim.tip_mm[None])[0]
    assert np.allclose(truth.tip_px, tip_px, atol=1e-6)
    assert truth.wire_mask.any()


def test_vessel_motion_moves_the_picture(phantom):
    motion = MotionParams(breath_amplitude_mm=5.0, pulse_amplitude=0.05)
    with Simulator(phantom, task=1, seed=0, motion=motion) as s:
        T0, scale0 = s.motion_transform(0.0)
        T1, scale1 = s.motion_transform(1.0)
        assert np.linalg.norm(T1[:3, 3] - T0[:3, 3]) > 0.5 and scale0 != scale1
        assert np.linalg.norm(T0[:3, 3]) <= 5.0 + 1e-9
        s.frame()


def test_close_twice_is_safe(phantom):
    s = Simulator(phantom, task=1, seed=0)
    s.close()
    s.close()


def test_force_metrics_are_bounded(phantom):
    with Simulator(phantom, task=1, seed=0) as s:
        results = [s.command(t, r) for t, r in random_commands(np.random.default_rng(3), 30)]
    for r in results:
        assert 0.0 <= r.max_force_n <= r.peak_force_n
        # the grip cannot pull harder than its constraint's cap on each of x, y, z (sim units
        # * 0.01 N), so the force vector is at most sqrt(3) times the cap
        assert r.push_force_n <= s.physics_params.base_max_force * 0.01 * math.sqrt(3) * 1.001
    assert any(r.max_force_n > 0 for r in results)


@pytest.mark.parametrize("world_kind", ["sim", "kinematic"])
def test_a_world_reset_to_a_seed_renders_as_one_built_with_it(phantom, world_kind):
    """The benchmark reuses one world per worker and task and resets it for every episode, so
    a reset world must render exactly what a fresh one does (the background is per seed): an
    episode's record must not depend on which episode its worker ran first."""
    from vp3d.sim.kinematic import KinematicWorld

    make = (lambda seed: Simulator(phantom, 1, seed=seed)) if world_kind == "sim" else \
        (lambda seed: KinematicWorld(phantom, task=1, seed=seed))
    fresh, reused = make(7), make(0)
    try:
        reused.render()                    # the first episode's frames
        reused.command(5.0, 0.0)
        reused.reset(7)
        for world in (fresh, reused):
            world.command(8.0, 20.0)
        a, b = fresh.render(), reused.render()
        np.testing.assert_array_equal(a.image, b.image)
        np.testing.assert_array_equal(fresh.tip_mm, reused.tip_mm)
    finally:
        fresh.close()
        reused.close()

"""SimBackend: both protocols, the procedure clock, closing, and errors passing through."""

import math

import numpy as np
import pytest

from vp3d.interfaces import BackendError, Frame, Imager, Robot
from vp3d.sim.backend import SimBackend
from vp3d.sim.kinematic import KinematicWorld
from vp3d.sim.params import LatencyParams
from vp3d.sim.simulator import SimulationError, Simulator

COMMANDS = [(10.0, 0.0), (5.0, 30.0), (-3.0, -15.0), (12.0, 90.0)]


@pytest.fixture(scope="module")
def simulator(phantom):
    with Simulator(phantom, task=1, seed=0) as sim:
        yield sim


def run(world, seed, latency=None, frames=2):
    backend = SimBackend(world, latency or LatencyParams(), seed=seed)
    for _ in range(frames):
        backend.frame()
    for c in COMMANDS:
        backend.command(*c)
    return backend


def test_is_an_imager_and_a_robot(phantom):
    backend = SimBackend(KinematicWorld(phantom), seed=0)
    assert isinstance(backend, Imager) and isinstance(backend, Robot)


def test_exposes_no_ground_truth(phantom):
    world = KinematicWorld(phantom)
    backend = SimBackend(world, seed=0)
    public = [n for n in dir(backend) if not n.startswith("_")]
    assert not {"tip_mm", "tip_direction", "wire_mm", "branch_id", "insertion_mm",
                "render", "sim_time_s"} & set(public)
    assert not any(getattr(backend, n) is world for n in public)


def test_procedure_time_adds_up(phantom):
    fixed = LatencyParams(imaging_s=0.25, mechanics_min_s=1.5, mechanics_max_s=1.5)
    backend = run(KinematicWorld(phantom), seed=0, latency=fixed, frames=3)
    assert backend.procedure_time_s == pytest.approx(3 * 0.25 + len(COMMANDS) * 1.5)
    assert (backend.n_frames, backend.n_commands) == (3, len(COMMANDS))
    lat = LatencyParams()
    t = run(KinematicWorld(phantom), seed=0).procedure_time_s - 2 * lat.imaging_s
    assert len(COMMANDS) * lat.mechanics_min_s <= t <= len(COMMANDS) * lat.mechanics_max_s


def test_one_seed_one_procedure_time(phantom):
    a = run(KinematicWorld(phantom, seed=1), seed=5).procedure_time_s
    b = run(KinematicWorld(phantom, seed=2), seed=5).procedure_time_s   # world seed irrelevant
    c = run(KinematicWorld(phantom, seed=1), seed=6).procedure_time_s
    assert a == b and a != c


def test_forwards_frames_and_commands(phantom):
    world = KinematicWorld(phantom, task=1, seed=0)
    backend = SimBackend(world, seed=0)
    assert backend.command(20.0, 45.0) is None
    assert world.insertion_mm == pytest.approx(20.0)
    frame = backend.frame()
    assert isinstance(frame, Frame) and frame.t_s == world.sim_time_s
    assert frame.camera is world.camera


def test_closed_backend_raises(phantom):
    world = KinematicWorld(phantom)
    backend = SimBackend(world, seed=0)
    backend.stop()
    assert backend.n_stops == 1
    backend.close()
    backend.close()
    assert backend.closed
    for call in (backend.frame, backend.stop, lambda: backend.command(1.0, 0.0)):
        with pytest.raises(BackendError):
            call()
    world.command(1.0, 0.0)                  # the harness still owns the world
    with SimBackend(world, seed=0, close_simulator=True):
        pass
    with pytest.raises(SimulationError):
        world.command(1.0, 0.0)


class _Failing:
    def frame(self):
        raise SimulationError("the wire left the lumen by 3.0 mm")

    def command(self, translate_mm, rotate_deg):
        raise SimulationError("physics produced NaN")

    def close(self):
        pass


def test_simulation_error_passes_through():
    backend = SimBackend(_Failing(), seed=0)
    for call in (backend.frame, lambda: backend.command(1.0, 0.0)):
        with pytest.raises(SimulationError) as info:
            call()
        assert isinstance(info.value, BackendError)
    assert backend.procedure_time_s == 0.0 and backend.n_commands == 0


def test_real_simulator_nan_moves_nothing(simulator):
    backend = SimBackend(simulator, seed=0)
    backend.command(5.0, 10.0)
    tip, t_sim, t_proc = simulator.tip_mm, simulator.sim_time_s, backend.procedure_time_s
    for bad in [(math.nan, 0.0), (0.0, math.inf), (1e3, 0.0)]:
        with pytest.raises(ValueError):
            backend.command(*bad)
    assert np.array_equal(simulator.tip_mm, tip) and simulator.sim_time_s == t_sim
    assert backend.procedure_time_s == t_proc and backend.n_commands == 1
    frame = backend.frame()
    assert frame.image.shape == (512, 512) and frame.t_s == simulator.sim_time_s
    assert backend.procedure_time_s == pytest.approx(t_proc + LatencyParams().imaging_s)

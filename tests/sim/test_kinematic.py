"""The kinematic fake world: centerline sliding, roll-chosen branches, retraction, determinism,
argument validation, and the Simulator's ground-truth surface."""

import math

import numpy as np
import pytest

from vp3d.interfaces import Frame
from vp3d.sim import simulator
from vp3d.sim.kinematic import START_DEPTH_MM, KinematicWorld
from vp3d.sim.params import PhysicsParams, WireParams
from vp3d.sim.simulator import CommandResult, SimulationError


def tip_arc_mm(world):
    """Arc length of the tip from the root along the travelled path."""
    tree, path = world.phantom.tree, world.node_path
    return tree.path_length_mm(path[:-1]) + float(
        np.linalg.norm(world.tip_mm - tree.points_mm[path[-2]]))


def advance_to(world, arc_mm):
    while (gap := arc_mm - tip_arc_mm(world)) > 1e-9:
        world.command(min(gap, 50.0), 0.0)


def steer_along(world, route):
    """Drive along ``route`` (root first): 1 mm before each fork, roll in 30 degree steps until
    a 2 mm probe enters the route's child."""
    tree = world.phantom.tree
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(
        np.diff(tree.points_mm[route], axis=0), axis=1))])
    for i in np.flatnonzero(tree.n_children[route[:-1]] >= 2):
        advance_to(world, arc[i] - 1.0)
        for _ in range(12):
            world.command(2.0, 0.0)
            if len(world.node_path) > i + 1 and world.node_path[i + 1] == route[i + 1]:
                break
            world.command(-2.0, 0.0)
            world.command(0.0, 30.0)
        else:
            pytest.fail(f"no roll enters node {route[i + 1]} at fork {route[i]}")
    advance_to(world, arc[-1])


def test_starts_where_the_simulator_does(phantom):
    world = KinematicWorld(phantom, task=1, seed=0)
    assert START_DEPTH_MM == simulator.START_DEPTH_MM
    assert tip_arc_mm(world) == pytest.approx(START_DEPTH_MM + WireParams().dynamic_length_mm)
    assert world.insertion_mm == 0.0 and world.sim_time_s == 0.0 and world.branch_id == 0
    assert np.allclose(world.wire_mm[0], phantom.entry.point_mm)
    assert np.allclose(world.wire_mm[-1], world.tip_mm)
    assert np.linalg.norm(world.tip_direction) == pytest.approx(1.0)
    assert np.dot(world.bend_direction, world.tip_direction) > 0


def test_advances_along_the_route_to_the_target(phantom):
    world = KinematicWorld(phantom, task=1, seed=3)
    route = phantom.route(phantom.task(1).target)
    steer_along(world, route)
    assert world.node_path.tolist() == route.tolist()
    assert np.allclose(world.tip_mm, phantom.tree.points_mm[route[-1]])
    assert world.branch_id == phantom.tree.branch_ids[route[-1]]
    start = START_DEPTH_MM + WireParams().dynamic_length_mm
    assert world.insertion_mm == pytest.approx(phantom.tree.path_length_mm(route) - start)


def test_command_takes_the_simulators_time(phantom):
    world, p = KinematicWorld(phantom, seed=0), PhysicsParams()
    result = world.command(10.0, 30.0)
    steps = math.ceil(10.0 / p.translate_speed_mm_s / p.dt_s - 1e-9)
    assert isinstance(result, CommandResult)
    assert result.steps == steps and result.duration_s == pytest.approx(steps * p.dt_s)
    assert result.insertion_mm == pytest.approx(10.0) and world.sim_time_s == result.duration_s
    assert world.command(0.0, 90.0).steps == math.ceil(0.5 / p.dt_s - 1e-9)
    assert world.command(0.0, 0.0).steps == 1


def test_roll_picks_each_child_of_the_aortic_arch(phantom):
    tree = phantom.tree
    node = {k: int(tree.nearest_node(v)) for k, v in phantom.targets.items()}
    first = tree.lowest_common_ancestor(node["left_subclavian"], node["left_common_carotid"])
    bct = tree.lowest_common_ancestor(node["right_subclavian"], node["right_common_carotid"])
    route = tree.path(tree.root, node["right_subclavian"]).tolist()
    arch = [n for n in route[route.index(first):route.index(bct)] if tree.n_children[n] >= 2]
    assert len(arch) == 3            # left subclavian, left common carotid, brachiocephalic
    for fork in arch:
        world = KinematicWorld(phantom, task=2, seed=fork)
        steer_along(world, tree.path(tree.root, fork))
        world.command(-1.0, 0.0)
        depth = len(tree.path(tree.root, fork))
        taken = set()
        for _ in range(12):
            world.command(2.0, 30.0)
            taken.add(int(world.node_path[depth]))
            world.command(-2.0, 0.0)
        assert taken == set(tree.children(fork).tolist()), fork


def test_retract_returns_along_the_travelled_path(phantom):
    world = KinematicWorld(phantom, task=2, seed=1)
    steer_along(world, phantom.route(phantom.task(2).target)[:600])
    path, tip = world.node_path.copy(), world.tip_mm
    for translate, rotate in [(30.0, 90.0), (-12.0, 0.0), (40.0, -120.0), (25.0, 45.0)]:
        world.command(translate, rotate)
    world.command(-(30.0 - 12.0 + 40.0 + 25.0) / 2, 0.0)
    world.command(-(30.0 - 12.0 + 40.0 + 25.0) / 2, 0.0)
    assert world.node_path.tolist() == path.tolist()
    assert np.allclose(world.tip_mm, tip)
    world.command(-50.0, 0.0)
    for _ in range(20):
        world.command(-50.0, 0.0)
    assert world.insertion_mm == 0.0                     # never behind the start
    assert tip_arc_mm(world) == pytest.approx(START_DEPTH_MM + WireParams().dynamic_length_mm)


def test_stops_at_a_vessel_end(phantom):
    world = KinematicWorld(phantom, seed=5)
    for _ in range(60):
        world.command(50.0, 0.0)
    end = int(world.node_path[-1])
    assert phantom.tree.n_children[end] == 0
    assert np.allclose(world.tip_mm, phantom.tree.points_mm[end])
    assert world.command(50.0, 0.0).insertion_mm == world.insertion_mm


def test_one_seed_one_trajectory(phantom):
    commands = [(12.0, 20.0), (45.0, -30.0), (-8.0, 170.0), (50.0, 0.0), (50.0, 90.0)] * 6

    def run(seed):
        world = KinematicWorld(phantom, task=1, seed=seed)
        tips = [world.command(*c) and world.tip_mm for c in commands]
        return world, np.array(tips)

    (a, tips_a), (b, tips_b), (c, _) = run(7), run(7), run(8)
    assert np.array_equal(tips_a, tips_b) and a.node_path.tolist() == b.node_path.tolist()
    assert not np.allclose(a.bend_direction, c.bend_direction)
    fa, fb = a.frame(), b.frame()
    assert isinstance(fa, Frame) and np.array_equal(fa.image, fb.image)
    assert fa.image.shape == (512, 512) and fa.camera is a.camera and fa.t_s == a.sim_time_s
    rendered = a.render()
    assert np.allclose(rendered.tip_px, a.camera.project(a.tip_mm[None])[0])
    a.reset(8)
    assert np.allclose(a.bend_direction, KinematicWorld(phantom, task=1, seed=8).bend_direction)


@pytest.mark.parametrize("bad", [(math.nan, 0.0), (0.0, math.inf), (50.5, 0.0), (0.0, -361.0),
                                 ("3", 0.0), (None, 0.0), (1.0, np.array([1.0]))])
def test_bad_arguments_move_nothing(phantom, bad):
    world = KinematicWorld(phantom, seed=2)
    world.command(20.0, 10.0)
    before = (world.tip_mm, world.bend_direction, world.sim_time_s, world.insertion_mm)
    with pytest.raises(ValueError):
        world.command(*bad)
    after = (world.tip_mm, world.bend_direction, world.sim_time_s, world.insertion_mm)
    assert all(np.array_equal(x, y) for x, y in zip(before, after))


def test_closed_world_raises(phantom):
    world = KinematicWorld(phantom, seed=0)
    world.close()
    world.close()
    with pytest.raises(SimulationError):
        world.command(1.0, 0.0)
    with pytest.raises(SimulationError):
        world.frame()

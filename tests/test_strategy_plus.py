"""vp3d-plus: map-adapted steps, one-command retreats, the per-fork roll search, aiming with an
estimated tip direction, the backward phase only when needed; and, in the kinematic fake
world, that it reaches every task in fewer loops than Algorithm 1."""

import numpy as np
import pytest

from vp3d.strategy import (
    BackwardForward,
    BackwardForwardParams,
    Observation,
    PlusParams,
    VP3DPlus,
    bench_strategy,
)
from vp3d.tree import VesselTree

FORK, N_BRANCH = 100, 60
A0, B0 = FORK + 1, FORK + 1 + N_BRANCH          # first nodes of branch A (route) and B
TARGET = A0 + N_BRANCH - 1


def long_y(radius_a_mm=3.0, radius_b_mm=3.0):
    """Trunk 0..100 along +z (1 mm apart), branch A leaning +x and B leaning -x (30 degrees);
    radius 3 mm, A and B as given."""
    trunk = np.stack([np.zeros(FORK + 1), np.zeros(FORK + 1), np.arange(FORK + 1.0)], axis=1)
    s = np.arange(1, N_BRANCH + 1.0)[:, None]
    a = trunk[-1] + s * [np.sin(np.pi / 6), 0, np.cos(np.pi / 6)]
    b = trunk[-1] + s * [-np.sin(np.pi / 6), 0, np.cos(np.pi / 6)]
    parents = np.concatenate([[-1], np.arange(FORK), [FORK], np.arange(A0, A0 + N_BRANCH - 1),
                              [FORK], np.arange(B0, B0 + N_BRANCH - 1)])
    radii = np.concatenate([np.full(FORK + 1, 3.0), np.full(N_BRANCH, radius_a_mm),
                            np.full(N_BRANCH, radius_b_mm)])
    return VesselTree.from_arrays(np.vstack([trunk, a, b]), parents, radii)


@pytest.fixture
def tree():
    return long_y()


def at(tree, node, **kw):
    return Observation(tip_node=node, tip_mm=tree.points_mm[node], **kw)


def started(tree, params=None):
    s = VP3DPlus(params)
    s.reset(tree, TARGET, np.random.default_rng(0))
    return s


def test_no_backward_phase_when_the_path_does_not_climb(tree):
    s = started(tree)
    cmd = s.step(at(tree, 10))
    assert cmd.rule == "L6 forward" and cmd.pair == (20.0, 0.0)   # the longest step


@pytest.mark.parametrize("node, step", [(10, 20.0), (90, 7.0), (97, 8.0), (TARGET - 8, 8.0)])
def test_advance_by_the_distance_to_the_next_fork(tree, node, step):
    """Far: the longest step; near: stop approach_mm (3) before the fork; at it: cross by
    probe_mm (5); never past the target."""
    s = started(tree)
    s.step(at(tree, 0))
    cmd = s.step(at(tree, node))
    assert cmd.rule == "L13 forward" and cmd.translate_mm == pytest.approx(step, abs=1e-6)


@pytest.mark.parametrize("radius_a_mm, radius_b_mm, step", [(1.5, 3.0, 10.0), (3.0, 1.5, 20.0),
                                                          (3.0, 3.0, 20.0)])
def test_short_steps_just_inside_a_side_branch(radius_a_mm, radius_b_mm, step):
    """10 mm into the route's child: a side branch (narrower than its sibling) gets
    enter_step_mm (10) until enter_mm (20) in, where a pushed wire falls back into the wider
    vessel; the widest child gets the full step (20)."""
    tree = long_y(radius_a_mm, radius_b_mm)
    s = started(tree)
    s.step(at(tree, 50))
    cmd = s.step(at(tree, A0 + 9))
    assert cmd.rule == "L13 forward" and cmd.translate_mm == pytest.approx(step, abs=1e-6)
    assert s.step(at(tree, A0 + 24)).translate_mm == pytest.approx(20.0)   # 25 mm in


def test_forward_after_a_retreat_crosses_the_fork_by_probe_mm_only(tree):
    """L14: the L15 retreat left the tip approach_mm before the fork, so the advance is
    approach_mm + probe_mm (8) even where the estimate lags 20 mm behind the fork."""
    s = started(tree)
    s.step(at(tree, 50))
    s.step(at(tree, 97))
    assert s.step(at(tree, B0 + 9)).rule == "L15 backward and rotate"
    cmd = s.step(at(tree, FORK - 20))
    assert cmd.rule == "L14 forward and rotate" and cmd.translate_mm == pytest.approx(8.0)
    assert s.step(at(tree, FORK - 20)).translate_mm == pytest.approx(17.0)   # L13: to the fork


def test_retreat_out_of_a_wrong_branch_in_one_command_and_roll_search(tree):
    s = started(tree)
    s.step(at(tree, 50))
    s.step(at(tree, 97))
    cmd = s.step(at(tree, B0 + 9))                  # 10 mm into the wrong child
    assert cmd.rule == "L15 backward and rotate"
    assert cmd.translate_mm == pytest.approx(-13.0, abs=1e-6)   # out, and 3 mm before the fork
    assert abs(cmd.rotate_deg) == pytest.approx(180.0)   # first failure: the opposite roll
    back = s.step(at(tree, 97))
    assert back.rule == "L14 forward and rotate" and back.rotate_deg == 0.0
    assert back.translate_mm == pytest.approx(8.0)  # cross again
    rolls = [s.step(at(tree, B0 + 4)).rotate_deg]
    s.step(at(tree, 97))
    rolls.append(s.step(at(tree, B0 + 4)).rotate_deg)
    # Commanded roll after each try: 180, then 0 + 90, then 0 + 270 (modulo 360).
    assert rolls[0] == pytest.approx(-90.0) and abs(rolls[1]) == pytest.approx(180.0)


def test_aim_with_an_estimated_tip_direction(tree):
    s = started(tree)
    s.step(at(tree, 50))
    # 3 mm before the fork, the route's child leaves to +x: a tip bent to +y needs -90 degrees
    # about +z (right-handed), one bent to -x needs 180, one bent to +x needs nothing.
    for direction, roll in (([0, 1, 1], -90.0), ([-1, 0, 1], 180.0), ([1, 0, 1], 0.0)):
        cmd = s.step(at(tree, 97, tip_direction=direction))
        assert cmd.rule == "L13 forward" and abs(cmd.rotate_deg) == pytest.approx(abs(roll))
        if roll == -90.0:
            assert cmd.rotate_deg == pytest.approx(-90.0)
    # (A fresh strategy: on ``s`` the jump back would be a third push without progress.)
    fresh = started(tree)
    fresh.step(at(tree, 40))
    assert fresh.step(at(tree, 50, tip_direction=[0, 1, 1])).rotate_deg == 0.0  # no fork near


def test_no_aim_where_the_routes_side_lies_along_the_viewing_ray(tree):
    # The route's child leaves to +x. Seen along y, that side shows: the aim is as without a
    # view. Seen along x, or within 30 degrees of it (the side shows across the ray by less
    # than aim_min_seen = 0.5), a single frame cannot aim it: no roll.
    for view, roll in (([0, 1, 0], -90.0), ([1, 0, 0], 0.0), ([1, 0, 0.5], 0.0),
                       ([1, 0, 0.7], -90.0)):
        s = started(tree)
        s.step(at(tree, 50))
        cmd = s.step(at(tree, 97, tip_direction=[0, 1, 1], view_direction=view))
        assert cmd.rule == "L13 forward" and cmd.rotate_deg == pytest.approx(roll)


def test_backward_phase_backs_past_the_common_ancestor_in_one_command(tree):
    s = started(tree, PlusParams(base=BackwardForwardParams(w_th=0)))
    s.step(at(tree, 50))
    s.step(at(tree, 60))
    assert s.step(at(tree, B0 + 19)).rule == "L15 backward and rotate"
    cmd = s.step(at(tree, B0 + 14))                 # w = 1 > w_th: redo from 15 mm in B
    assert cmd.rule == "L9-10 replan, L5 backward"
    assert cmd.translate_mm == pytest.approx(-18.0, abs=1e-6)   # 15 mm up + 3 mm past the fork
    assert s.step(at(tree, FORK - 3)).rule == "L6 forward"


def test_a_tip_behind_the_path_start_is_not_a_wrong_branch(tree):
    s = started(tree)
    s.step(at(tree, 50))
    s.step(at(tree, 60))            # the path now starts here
    cmd = s.step(at(tree, 50))      # 10 mm behind the path's first node
    assert cmd.rule == "L13 forward" and cmd.translate_mm == pytest.approx(20.0)


def test_bad_params_raise():
    with pytest.raises(ValueError, match="approach_mm"):
        PlusParams(approach_mm=1.0)
    with pytest.raises(ValueError, match="min_step_mm"):
        PlusParams(min_step_mm=30.0)


def _loops(phantom, strategy, task, seed, max_loops=300):
    from vp3d.sim import KinematicWorld

    tree = phantom.tree
    target = phantom.target_mm(phantom.task(task).target)
    strategy.reset(tree, tree.nearest_node(target), np.random.default_rng(seed), target_mm=target)
    world = KinematicWorld(phantom, task=task, seed=seed)
    for loop in range(max_loops):
        cmd = strategy.step(Observation.from_tip(tree, world.tip_mm))
        if cmd.done:
            return loop, float(np.linalg.norm(world.tip_mm - target))
        world.command(*cmd.pair)
    return max_loops, float(np.linalg.norm(world.tip_mm - target))


@pytest.mark.parametrize("task", [1, 2, 3, 4, 5])
def test_reaches_every_task_in_fewer_loops_than_algorithm_1(phantom, task):
    plus, error = _loops(phantom, VP3DPlus(), task, seed=0)
    paper, _ = _loops(phantom, BackwardForward(), task, seed=0)
    assert error <= 5.0 and plus < paper


def test_bench_strategy_reports_both_strategies():
    metrics = bench_strategy(n_steps=30)
    assert set(metrics) == {"strategy_step_us", "strategy_plus_step_us", "strategy_route_nodes"}
    assert all(metrics[k]["unit"] == "us" and metrics[k]["value"] > 0
               for k in ("strategy_step_us", "strategy_plus_step_us"))

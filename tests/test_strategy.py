"""Algorithm 1 (the paper's backward-and-forward strategy): one test per branch of the listing,
the documented choices, holding without a usable estimate, and determinism with a seed."""

import numpy as np
import pytest

from vp3d.strategy import (
    BackwardForward,
    BackwardForwardParams,
    Command,
    Observation,
    Strategy,
    VP3DPlus,
)
from vp3d.tree import VesselTree

FORK = 40          # trunk 0..40 along +z (1 mm apart), then two 40 mm branches
A_END, B_START = 80, 81
TARGET = A_END


def y_tree():
    """A Y: trunk along +z to the fork (node 40), branch A (41..80) leaning +x, branch B
    (81..120) leaning -x, both 30 degrees off the trunk."""
    trunk = np.stack([np.zeros(41), np.zeros(41), np.arange(41.0)], axis=1)
    s = np.arange(1, 41.0)[:, None]
    a = trunk[-1] + s * [np.sin(np.pi / 6), 0, np.cos(np.pi / 6)]
    b = trunk[-1] + s * [-np.sin(np.pi / 6), 0, np.cos(np.pi / 6)]
    parents = np.concatenate([[-1], np.arange(40), [FORK], np.arange(41, 80), [FORK],
                              np.arange(81, 120)])
    return VesselTree.from_arrays(np.vstack([trunk, a, b]), parents, np.full(121, 3.0))


@pytest.fixture
def tree():
    return y_tree()


def at(tree, node, **kw):
    return Observation(tip_node=node, tip_mm=tree.points_mm[node], **kw)


def started(tree, params=None, seed=0):
    s = BackwardForward(params)
    s.reset(tree, TARGET, np.random.default_rng(seed))
    return s


def in_forward_phase(tree, params=None, seed=0, node=12):
    """L5 at node 10, L6 once 10 mm back (off the path), then the forward phase at ``node``."""
    s = started(tree, params, seed)
    assert s.step(at(tree, 10)).rule == "L5 backward"
    assert s.step(at(tree, 0)).rule == "L6 forward"
    assert not s.state.flag_back
    assert s.step(at(tree, node)).rule == "L13 forward"
    return s


def test_both_strategies_satisfy_the_protocol(tree):
    from vp3d.strategy import VP3DPlus

    assert isinstance(BackwardForward(), Strategy) and isinstance(VP3DPlus(), Strategy)
    with pytest.raises(RuntimeError, match="reset"):
        BackwardForward().step(at(tree, 0))


def test_L1_initial_state_and_first_path_from_the_first_estimate(tree):
    s = started(tree)
    st = s.state
    assert st.flag_back and st.flag_on_path_last and st.w == 0 and st.path is None
    s.step(at(tree, 10))
    assert s.path[0] == 10 and s.path[-1] == TARGET


def test_L2_reached_within_r_th_says_done(tree):
    s = started(tree)
    near = tree.points_mm[TARGET] + [0, 4.9, 0]
    cmd = s.step(Observation(tip_node=TARGET, tip_mm=near))
    assert cmd.done and cmd.pair == (0.0, 0.0) and cmd.rule == "L2 reached"
    assert not s.step(Observation(tip_node=TARGET, tip_mm=tree.points_mm[TARGET] + [0, 5.1, 0])
                      ).done


@pytest.mark.parametrize("make", [BackwardForward, VP3DPlus])
def test_no_arrival_claim_where_the_view_cannot_show_it(tree, make):
    s = make()
    s.reset(tree, TARGET, np.random.default_rng(0))
    at_target = tree.points_mm[TARGET]
    cmd = s.step(Observation(tip_node=TARGET, tip_mm=at_target, reach_visible=False))
    assert not cmd.done and cmd.rule != "L2 reached"
    assert s.step(Observation(tip_node=TARGET, tip_mm=at_target)).done


def test_L5_backward_while_on_the_path(tree):
    s = started(tree)
    cmd = s.step(at(tree, 10))
    assert cmd.pair == (-10.0, 0.0) and cmd.rule == "L5 backward" and s.state.flag_back
    cmd = s.step(at(tree, 5))    # 5 mm behind the path's first node: off the path
    assert cmd.rule == "L6 forward"


def test_L5_repeats_while_the_tip_stays_on_a_climbing_path(tree):
    s = started(tree)
    s.step(at(tree, 100))        # in branch B: the path climbs 100 -> fork -> A
    assert s.step(at(tree, 90)).rule == "L5 backward"
    assert s.step(at(tree, 82)).rule == "L5 backward"
    assert s.step(at(tree, 30)).rule == "L6 forward"   # backed past the fork: off the path


def test_L6_forward_off_the_path_and_L7_replans_from_the_next_estimate(tree):
    s = started(tree)
    s.step(at(tree, 10))
    cmd = s.step(at(tree, 0))
    assert cmd.pair == (10.0, 0.0) and cmd.rule == "L6 forward"
    st = s.state
    assert not st.flag_back and st.replan_pending and st.path[0] == 10
    s.step(at(tree, 10))
    assert s.path[0] == 10 and not s.state.replan_pending
    assert in_forward_phase(tree, node=14).path[0] == 14


def test_L6_when_a_backward_command_stalls_at_the_insertion_limit(tree):
    s = started(tree)
    assert s.step(at(tree, 0)).rule == "L5 backward"
    cmd = s.step(at(tree, 0))    # the wire could not back up: the tip did not move
    assert cmd.rule == "L6 forward (backward stalled)" and cmd.pair == (10.0, 0.0)


def test_L13_forward_by_c_on_the_path(tree):
    s = in_forward_phase(tree)
    cmd = s.step(at(tree, 12))
    assert cmd.rule == "L13 forward" and cmd.rotate_deg == 0.0
    assert 8.0 <= cmd.translate_mm <= 12.0


def test_L11_stall_guard_backs_off_a_tip_that_forward_commands_do_not_move(tree):
    """A tip caught on the path: three forward commands that leave the estimate in place make
    M(L()) False once (L15), and the count starts over."""
    s = in_forward_phase(tree)
    rules = [s.step(at(tree, 20)).rule for _ in range(4)]
    assert rules[:3] == ["L13 forward"] * 3
    assert rules[3] == "L15 backward and rotate (forward stalled)" and s.state.w == 1
    moving = in_forward_phase(tree)    # 4 mm per command: more than forward_stall_mm
    assert all(moving.step(at(tree, 16 + 4 * k)).rule == "L13 forward" for k in range(8))
    off = in_forward_phase(tree, params=BackwardForwardParams(forward_stall_loops=0))
    assert all(off.step(at(tree, 20)).rule == "L13 forward" for _ in range(8))


def test_L11_stall_guard_from_best_sees_through_an_estimate_that_flips_between_two_nodes(tree):
    """With forward_stall_from_best, a still tip whose estimate flips 5 mm back and forth (more
    than forward_stall_mm each time) under forward commands gets no nearer the target than its
    best: after three pushes M(L()) is False once; an estimate that gains forward_stall_mm on its
    best resets the count. Command by command (the default) the flips look like motion."""
    best = BackwardForwardParams(forward_stall_from_best=True)
    flips = (20, 25, 20, 25, 20)
    s = in_forward_phase(tree, params=best)
    rules = [s.step(at(tree, node)).rule for node in flips]
    assert rules[:4] == ["L13 forward"] * 4     # 12 -> 20 -> 25 is progress; then flips
    assert rules[4] == "L15 backward and rotate (forward stalled)"
    creeping = in_forward_phase(tree, params=best)
    assert all(creeping.step(at(tree, node)).rule == "L13 forward"
               for node in (20, 16, 24, 20, 28, 24, 32))
    default = in_forward_phase(tree)
    assert all(default.step(at(tree, node)).rule == "L13 forward" for node in flips)


def test_L11_junction_a_tip_arriving_just_past_the_fork_on_the_other_branch_is_pushed_on(tree):
    """3 mm into the wrong branch B (radius 3 mm; 2.6 mm off A's centerline, beyond
    on_path_tol_mm) after a push from the path: still in the junction, so L13; 8 mm in: off the
    path (L15); back at 3 mm after that backward: M(L()) alone decides, so off again."""
    s = in_forward_phase(tree, node=36)
    assert s.step(at(tree, B_START + 2)).rule == "L13 forward"
    assert s.step(at(tree, B_START + 7)).rule == "L15 backward and rotate"
    assert s.step(at(tree, B_START + 2)).rule == "L15 backward and rotate"
    off = in_forward_phase(tree, params=BackwardForwardParams(on_path_fork_radii=0.0), node=36)
    assert off.step(at(tree, B_START + 2)).rule == "L15 backward and rotate"


def test_c_is_uniform_in_8_to_12_mm(tree):
    s = in_forward_phase(tree, params=BackwardForwardParams(forward_stall_loops=0))
    c = np.array([s.step(at(tree, 12 + k % 20)).translate_mm for k in range(400)])
    assert c.min() >= 8.0 and c.max() <= 12.0
    assert c.min() < 8.3 and c.max() > 11.7 and abs(c.mean() - 10.0) < 0.3


def test_L15_backward_and_rotate_off_the_path_counts_w(tree):
    s = in_forward_phase(tree)
    s.step(at(tree, 30))
    cmd = s.step(at(tree, 90))   # branch B: 9 mm into the wrong child
    assert cmd.rule == "L15 backward and rotate"
    assert -12.0 <= cmd.translate_mm <= -8.0 and cmd.rotate_deg == 30.0
    assert s.state.w == 1 and not s.state.flag_on_path_last
    s.step(at(tree, 86))
    assert s.state.w == 2


def test_L14_forward_and_rotate_when_back_on_the_path(tree):
    s = in_forward_phase(tree)
    s.step(at(tree, 90))
    cmd = s.step(at(tree, 35))
    assert cmd.rule == "L14 forward and rotate" and cmd.rotate_deg == 30.0
    assert 8.0 <= cmd.translate_mm <= 12.0
    assert s.step(at(tree, 45)).rule == "L13 forward"    # on the path twice: no rotation


def test_L12_back_on_the_path_resets_w(tree):
    s = in_forward_phase(tree)
    s.step(at(tree, 90))
    s.step(at(tree, 88))
    assert s.state.w == 2
    s.step(at(tree, 30))
    assert s.state.w == 0


def test_L8_to_L10_replan_after_w_th_then_back_out(tree):
    s = in_forward_phase(tree, BackwardForwardParams(w_th=1))
    for node in (100, 96):       # two off-path loops: w = 2 > w_th
        assert s.step(at(tree, node)).rule == "L15 backward and rotate"
    cmd = s.step(at(tree, 92))
    assert cmd.rule == "L9-10 replan, L5 backward" and cmd.pair == (-10.0, 0.0)
    st = s.state
    assert st.flag_back and st.w == 0 and st.path[0] == 92 and FORK in st.path
    assert s.step(at(tree, 84)).rule == "L5 backward"     # still on the climbing path
    assert s.step(at(tree, 30)).rule == "L6 forward"      # past the common ancestor


def test_L8_to_L10_literal_falls_through_to_L11(tree):
    s = in_forward_phase(tree, BackwardForwardParams(w_th=1, literal_replan=True))
    s.step(at(tree, 100))
    s.step(at(tree, 96))
    cmd = s.step(at(tree, 92))
    assert cmd.rule == "L9-10 replan, L14 forward and rotate" and cmd.translate_mm > 0
    assert s.state.flag_back and s.state.path[0] == 92


@pytest.mark.parametrize("lost", [Observation.lost(),
                                  Observation.lost(tip_found=True, registration_ok=False)])
def test_hold_without_a_usable_estimate_and_keep_the_state(tree, lost):
    s = in_forward_phase(tree)
    s.step(at(tree, 90))
    before = s.state
    cmd = s.step(lost)
    assert cmd.pair == (0.0, 0.0) and not cmd.done and cmd.rule.startswith("hold")
    after = s.state
    assert (after.flag_back, after.flag_on_path_last, after.w) == (
        before.flag_back, before.flag_on_path_last, before.w)
    assert s.step(at(tree, 35)).rule == "L14 forward and rotate"


def test_bad_inputs_raise(tree):
    with pytest.raises(ValueError, match="c_max_mm"):
        BackwardForwardParams(c_min_mm=12, c_max_mm=8)
    with pytest.raises(ValueError, match="w_th"):
        BackwardForwardParams(w_th=-1)
    with pytest.raises(ValueError, match="target_node"):
        BackwardForward().reset(tree, 999, np.random.default_rng(0))
    with pytest.raises(TypeError, match="Generator"):
        BackwardForward().reset(tree, TARGET, 0)
    with pytest.raises(ValueError, match="tip_mm"):
        Observation(tip_node=0, tip_mm=[0, np.nan, 0])
    with pytest.raises(ValueError, match="tip_node"):
        started(tree).step(Observation(tip_node=500, tip_mm=[0, 0, 0]))
    with pytest.raises(ValueError, match="finite"):
        Command(np.inf, 0.0)


def _episode(phantom, strategy, task, seed, max_loops=300):
    from vp3d.sim import KinematicWorld

    tree = phantom.tree
    target = phantom.target_mm(phantom.task(task).target)
    strategy.reset(tree, tree.nearest_node(target), np.random.default_rng(seed), target_mm=target)
    world = KinematicWorld(phantom, task=task, seed=seed)
    commands = []
    for _ in range(max_loops):
        cmd = strategy.step(Observation.from_tip(tree, world.tip_mm))
        if cmd.done:
            break
        commands.append(cmd.pair)
        world.command(*cmd.pair)
    return commands, float(np.linalg.norm(world.tip_mm - target))


def test_one_seed_one_episode_and_it_reaches_the_target(phantom):
    first, error = _episode(phantom, BackwardForward(), 1, seed=3)
    again, _ = _episode(phantom, BackwardForward(), 1, seed=3)
    other, _ = _episode(phantom, BackwardForward(), 1, seed=4)
    assert first == again and first != other
    assert error <= BackwardForwardParams().r_th_mm


def test_L11_stall_guard_from_best_judges_a_push_into_the_junction_by_how_far_it_moved(tree):
    """An estimate in the junction (off the path, pushed on by the junction rule) has no
    distance along the path to gain: with forward_stall_from_best such a push counts by how
    far the estimate moved, so a tip that keeps reaching into the other branch's first radius
    and back is not taken for a stalled one (counted from the best, the fourth push backed off)."""
    best = BackwardForwardParams(forward_stall_from_best=True)
    s = in_forward_phase(tree, params=best, node=36)
    nodes = (B_START + 2, 38, B_START + 2, 38, B_START + 2)
    rules = [s.step(at(tree, node)).rule for node in nodes]
    assert rules == ["L13 forward"] * 5

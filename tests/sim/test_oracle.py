"""The ground-truth oracle, the base track's off-centre shaft, and the sustained-force metric."""

import numpy as np
import pytest

from vp3d.sim.kinematic import KinematicWorld
from vp3d.sim.oracle import Oracle, OracleParams, run_oracle
from vp3d.sim.simulator import FORCE_WINDOW_STEPS, _sustained_max
from vp3d.sim.track import BaseTrack


@pytest.mark.parametrize("task", [1, 2, 3, 4, 5])
def test_oracle_reaches_every_task_in_the_kinematic_world(phantom, task):
    target = phantom.targets[phantom.tasks[task].target]
    for seed in range(3):
        with KinematicWorld(phantom, task=task, seed=seed) as world:
            result = run_oracle(world, target)
            assert result.success, (task, seed, result.final_error_mm)


def test_without_rotation_the_kinematic_oracle_fails_somewhere(phantom):
    reached = []
    for task in (1, 2):
        target = phantom.targets[phantom.tasks[task].target]
        for seed in range(3):
            with KinematicWorld(phantom, task=task, seed=seed) as world:
                reached.append(run_oracle(world, target, OracleParams(rotate=False)).success)
    assert not all(reached)


def test_a_tip_in_a_branch_origin_counts_as_on_the_route(phantom):
    # 4 mm up the left common carotid, still inside the wide arch: on task 2's route
    tree = phantom.tree
    oracle = Oracle(tree, phantom.targets[phantom.tasks[2].target])
    fork = oracle.route[np.isin(oracle.route, tree.bifurcations)][-1]
    child = oracle.route[list(oracle.route).index(fork) + 1]
    d = tree.points_mm[child] - tree.points_mm[fork]
    tip = tree.points_mm[fork] + 4.0 * d / np.linalg.norm(d)
    assert oracle._route_arc(tip) is not None
    # the same distance the other way, into the ascending aorta: off the route
    other = [c for c in tree.children(fork) if c != child][0]
    d = tree.points_mm[other] - tree.points_mm[fork]
    far = tree.points_mm[fork] + 25.0 * d / np.linalg.norm(d)
    assert oracle._route_arc(far) is None


def test_off_centre_base_stays_inside_the_radius_margin(phantom):
    tree = phantom.tree
    path = tree.path(tree.root, int(np.argmax(tree.depth)))
    track = BaseTrack(tree.points_mm, path, 6.0, tree.radii_mm, offset_mm=6.0, margin_mm=2.0)
    for _ in range(60):
        track.move(5.0)
        track.roll(0.7)
        shift = np.linalg.norm(track.position_mm - track.centerline_mm)
        r = float(tree.radii_mm[path][np.searchsorted(track._arc, track.arc_mm) - 1])
        assert shift <= max(r - 2.0, 0.0) + 0.5
        assert tree.lumen_clearance_mm(track.position_mm[None])[0] < 0.0


def test_sustained_force_ignores_one_step_spikes():
    forces = np.full(40, 0.2)
    forces[10] = 4.8e10   # a Dantzig impulse
    forces[25:25 + FORCE_WINDOW_STEPS] = 1.5   # a real, held contact
    assert _sustained_max(forces) == pytest.approx(1.5)
    assert _sustained_max(np.array([0.3])) == pytest.approx(0.3)

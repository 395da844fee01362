"""The base track: follow-the-leader steering and the ostium chords into side branches."""

import numpy as np
import pytest

from vp3d.sim.oracle import run_oracle
from vp3d.sim.simulator import Simulator
from vp3d.sim.track import BaseTrack, OstiumChords


def _route(phantom, task):
    tree = phantom.tree
    return tree.path(tree.root, tree.nearest_node(phantom.targets[phantom.tasks[task].target]))


@pytest.mark.parametrize("task", [1, 2, 3, 4, 5])
def test_chords_stay_inside_the_lumen(phantom, task):
    tree = phantom.tree
    chords = OstiumChords(tree, margin_mm=0.6)
    pts, node_s = chords.cut(_route(phantom, task))
    # sample the polyline densely: every point well inside the vessel tubes
    seg = np.diff(pts, axis=0)
    t = np.linspace(0.0, 1.0, 8)[:, None, None]
    samples = (pts[:-1][None] + t * seg[None]).reshape(-1, 3)
    assert tree.lumen_clearance_mm(samples).max() < -0.5
    assert np.all(np.diff(node_s) >= 0.0)


def test_a_right_angle_side_branch_gets_a_chord(phantom):
    # the left renal leaves the aorta at ~90 degrees: the shaft cuts the corner to its ostium
    tree = phantom.tree
    route = _route(phantom, 1)
    pts, _ = OstiumChords(tree).cut(route)
    assert len(pts) < len(route)
    # the straight-through aorta path keeps its centerline
    aorta = tree.path(tree.root, int(tree.containing_node(tree.points_mm[route[300]])[0]))
    assert len(OstiumChords(tree).cut(aorta)[0]) == len(aorta)


def test_steering_into_a_chorded_branch_never_jumps_the_base(phantom):
    tree = phantom.tree
    route = _route(phantom, 1)
    fork = int(np.flatnonzero(np.isin(route, tree.bifurcations))[-1])
    node = [int(c) for c in tree.children(route[fork]) if c != route[fork + 1]][0]
    for _ in range(20):  # 20 nodes on up the aorta, past the renal fork
        node = int(tree.children(node)[0])
    aorta = tree.path(tree.root, node)
    track = BaseTrack(tree.points_mm, aorta, 6.0, tree.radii_mm, chords=OstiumChords(tree))
    last = track.position_mm
    while track.arc_mm < track.length_mm - 1e-6:
        track.move(1.0)
        track.steer(route)  # refused while the chord would start behind the base
        assert np.linalg.norm(track.position_mm - last) <= 1.0 + 1e-6
        last = track.position_mm
        assert tree.lumen_clearance_mm(track.position_mm[None])[0] < 0.0


@pytest.mark.parametrize("task", [1, 4])
def test_the_physics_oracle_enters_a_right_angle_side_branch(phantom, task):
    # issue 3: the renal (task 1) and the reverse-angle SMA (task 4)
    target = phantom.targets[phantom.tasks[task].target]
    with Simulator(phantom, task=task, seed=0) as sim:
        result = run_oracle(sim, target)
    assert result.success, result.final_error_mm

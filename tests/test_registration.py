"""RKHS 3D-2D registration: recovery, outliers, non-rigid, warm start, divergence."""

import numpy as np
import pytest

from vp3d.errors import InputError
from vp3d.geometry import se3
from vp3d.registration import RegistrationParams, register
from vp3d.registration.nonrigid import _tangents
from vp3d.registration.synthetic import (
    Case,
    curve_distance_px,
    densified_projection,
    image_disagreement_px,
    make_case,
    random_rigid,
    reprojection_error_px,
)


@pytest.fixture(scope="module")
def setup(phantom):
    tree = phantom.tree
    return tree.points_mm, tree.parents, phantom


def _errors(case, P, par, res):
    return (reprojection_error_px(case.camera, P, res.transform, res.displacements_mm, case),
            curve_distance_px(case.camera, P, par, res.transform, res.displacements_mm, case))


def test_exact_recovery_of_a_rigid_perturbation_without_noise(setup):
    P, par, phantom = setup
    cam = phantom.camera(phantom.task(2).view)
    case = make_case(P, par, cam, np.random.default_rng(3), max_mm=5.0, max_deg=5.0,
                     noise_px=0.0, outlier_fraction=0.0, max_visible_fraction=1.0)
    before = reprojection_error_px(case.camera, P, np.eye(4), np.zeros_like(P), case)
    res = register(P, par, case.points_px, case.camera, nonrigid=False)
    err, curve = _errors(case, P, par, res)
    assert before > 5.0
    assert res.converged and res.inlier_ratio > 0.99
    # The curve is matched to a tenth of a pixel; the node-to-node error keeps a few tenths
    # of sliding along the vessels (the depth is weakly observed in one view).
    assert curve < 0.15 and err < 1.0
    assert np.allclose(res.displacements_mm, 0.0)


def test_robust_to_thirty_percent_outliers_and_noise(setup):
    P, par, phantom = setup
    cam = phantom.camera(phantom.task(4).view)
    case = make_case(P, par, cam, np.random.default_rng(5), max_mm=5.0, max_deg=5.0,
                     noise_px=0.5, outlier_fraction=0.3, max_visible_fraction=1.0)
    res = register(P, par, case.points_px, case.camera, nonrigid=False)
    err, curve = _errors(case, P, par, res)
    assert res.converged
    assert err < 1.0 and curve < 0.5


def test_nonrigid_halves_the_error_on_a_deformed_tree(setup):
    P, par, phantom = setup
    cam = phantom.camera(phantom.task(2).view)
    case = make_case(P, par, cam, np.random.default_rng(11), max_mm=2.0, max_deg=2.0,
                     noise_px=0.3, outlier_fraction=0.0, max_visible_fraction=1.0,
                     deform_mm=5.0, deform_length_mm=25.0)
    rigid = register(P, par, case.points_px, case.camera, nonrigid=False)
    nonrigid = register(P, par, case.points_px, case.camera, nonrigid=True)
    _, c_rigid = _errors(case, P, par, rigid)
    _, c_nr = _errors(case, P, par, nonrigid)
    assert c_rigid > 1.0
    assert c_nr <= 0.5 * c_rigid
    assert np.abs(nonrigid.displacements_mm).max() > 0.5


def test_deformation_in_view_deforms_the_vessels_the_window_shows(setup):
    P, par, phantom = setup
    cam = phantom.camera(phantom.task(3).view)
    shown_peak = []
    for seed in range(4):
        case = make_case(P, par, cam, np.random.default_rng(seed), deform_mm=5.0,
                         deform_length_mm=25.0, deform_in_view=True)
        assert 0.3 <= case.visible_fraction <= 0.6
        moved = se3.transform_points(case.T_true, P + case.displacements_true_mm)
        shown = case.camera.in_image(case.camera.project(moved))
        shown_peak.append(np.linalg.norm(case.displacements_true_mm, axis=1)[shown].max())
    # Anywhere on the tree, seed 1's window shows 0.006 mm of it; centred, about the peak.
    assert min(shown_peak) > 4.0


def test_the_default_case_is_unchanged_by_the_in_view_option(setup):
    # The sum of seed 0's 2D points as the code before deform_in_view drew them: the
    # experiment's first two parts keep their trials.
    P, par, phantom = setup
    case = make_case(P, par, phantom.camera(phantom.task(3).view), np.random.default_rng(0),
                     deform_mm=5.0, deform_length_mm=25.0)
    assert case.points_px.sum() == pytest.approx(207782.988417, abs=1e-5)


def test_cold_start_finds_partial_views_among_clutter(setup):
    # One case per task view, +-10 mm / +-10 deg, 30 % clutter, at most 60 % of the tree in
    # view: the cases where a single local search from the calibration got stuck before.
    P, par, phantom = setup
    rng = np.random.default_rng(0)
    for task in sorted(phantom.tasks):
        case = make_case(P, par, phantom.camera(phantom.task(task).view), rng)
        before = curve_distance_px(case.camera, P, par, np.eye(4), np.zeros_like(P), case)
        res = register(P, par, case.points_px, case.camera, nonrigid=False)
        _, curve = _errors(case, P, par, res)
        assert before > 5.0
        assert res.converged and curve < 1.0, (task, curve)


def test_nonrigid_displacements_are_perpendicular_to_the_vessels(setup):
    P, par, phantom = setup
    cam = phantom.camera(phantom.task(2).view)
    case = make_case(P, par, cam, np.random.default_rng(11), max_mm=2.0, max_deg=2.0,
                     noise_px=0.3, outlier_fraction=0.0, max_visible_fraction=1.0,
                     deform_mm=5.0, deform_length_mm=25.0)
    res = register(P, par, case.points_px, case.camera, nonrigid=True)
    r = res.displacements_mm
    moved = np.linalg.norm(r, axis=1) > 0.2
    along = np.abs((r[moved] * _tangents(P, par)[moved]).sum(1)) / np.linalg.norm(r[moved], axis=1)
    ray = np.abs(r[moved] @ cam.world_to_image[2, :3]) / np.linalg.norm(r[moved], axis=1)
    assert moved.sum() > 50
    # The true field slides along the vessels too (unobservable); the estimate does not.
    assert np.median(along) < 0.2 and np.median(ray) < 0.2


def test_warm_nonrigid_keeps_the_previous_displacements_close(setup):
    P, par, phantom = setup
    cam = phantom.camera(phantom.task(2).view)
    case = make_case(P, par, cam, np.random.default_rng(11), max_mm=2.0, max_deg=2.0,
                     noise_px=0.3, outlier_fraction=0.0, max_visible_fraction=1.0,
                     deform_mm=5.0, deform_length_mm=25.0)
    first = register(P, par, case.points_px, case.camera, nonrigid=True)
    again = register(P, par, case.points_px, case.camera, init=first.transform,
                     init_displacements_mm=first.displacements_mm, nonrigid=True)
    _, c1 = _errors(case, P, par, first)
    _, c2 = _errors(case, P, par, again)
    assert again.converged and c2 <= c1 + 0.1
    assert again.iterations <= 12
    assert np.abs(again.displacements_mm - first.displacements_mm).max() < 1.0


def test_warm_start_converges_in_few_iterations(setup):
    P, par, phantom = setup
    cam = phantom.camera(phantom.task(1).view)
    rng = np.random.default_rng(2)
    centre = P[cam.in_image(cam.project(P))].mean(axis=0)
    T1 = random_rigid(rng, 8.0, 8.0, centre)
    q1 = densified_projection(se3.transform_points(T1, P), par, cam)
    first = register(P, par, q1, cam, nonrigid=False)
    T2 = se3.from_rt(np.eye(3), [0.5, 0.2, 0.8]) @ T1        # the next frame: breathing
    q2 = densified_projection(se3.transform_points(T2, P), par, cam)
    cold = register(P, par, q2, cam, nonrigid=False)
    warm = register(P, par, q2, cam, init=first.transform, nonrigid=False)
    assert warm.converged and warm.iterations <= 20
    assert warm.iterations < cold.iterations
    uv_true = cam.project(se3.transform_points(T2, P))
    uv_warm = cam.project(warm.registered_points_mm(P))
    m = cam.in_image(uv_true)
    assert np.linalg.norm(uv_warm[m] - uv_true[m], axis=1).mean() < 1.0


def test_divergence_is_detected_forty_mm_forty_deg_off(setup):
    P, par, phantom = setup
    cam = phantom.camera(phantom.task(3).view)
    case = make_case(P, par, cam, np.random.default_rng(7), max_mm=0.0, max_deg=0.0,
                     noise_px=0.5, outlier_fraction=0.3, max_visible_fraction=1.0)
    centre = P[cam.in_image(cam.project(P))].mean(axis=0)
    R = se3.exp(np.radians([0, 0, 0, 40.0, -40.0, 40.0]) / np.sqrt(3))[:3, :3]
    init = se3.from_rt(R, centre - R @ centre + np.array([40.0, -40.0, 40.0]) / np.sqrt(3))
    res = register(P, par, case.points_px, case.camera, init=init, nonrigid=False)
    err, _ = _errors(case, P, par, res)
    assert err > 5.0                 # it did not find the pose...
    assert not res.converged         # ...and says so
    assert "diverged" in res.status or "image" in res.status


def test_bad_inputs_raise(setup):
    P, par, phantom = setup
    cam = phantom.camera(phantom.task(1).view)
    with pytest.raises(InputError):
        register(P[:, :2], par, np.zeros((5, 2)), cam)
    with pytest.raises(InputError):
        register(P, par, np.zeros((5, 3)), cam)
    with pytest.raises(InputError):
        register(P, par, np.zeros((5, 2)), cam, init=np.eye(3))
    with pytest.raises(InputError):
        RegistrationParams(sigma_min_px=-1.0)
    with pytest.raises(InputError):
        RegistrationParams(curvature_floor=0.0)
    with pytest.raises(InputError):
        RegistrationParams(ctrl_spacing_mm=0.0)
    with pytest.raises(InputError):
        RegistrationParams(w_tangent=-1.0)
    res = register(P, par, np.zeros((0, 2)), cam)
    assert not res.converged


def test_a_slide_along_a_straight_vessel_draws_the_same_picture(setup):
    """A pose slid along a straight vessel that crosses the whole view has a node error but
    draws the true picture (unobservable in one view); a sideways shift draws another."""
    _, _, phantom = setup
    cam = phantom.camera(phantom.task(2).view)
    src = cam.source_mm
    depth = float(cam.depth_mm(np.zeros((1, 3)))[0])
    # A line through the rays of two pixels of row 256, reaching far past both image sides.
    ends = src + 0.7 * depth * cam.rays(np.array([[50.0, 256.0], [460.0, 256.0]]))
    along = (ends[1] - ends[0]) / np.linalg.norm(ends[1] - ends[0])
    P = ends[0] + np.linspace(-400.0, 600.0, 501)[:, None] * along
    par = np.arange(-1, len(P) - 1)
    Z = np.zeros_like(P)
    case = Case(camera=cam, points_px=np.zeros((0, 2)), T_true=np.eye(4),
                displacements_true_mm=Z, visible_fraction=1.0)
    side = np.cross(along, src - P[250])           # across the line and the viewing ray
    side /= np.linalg.norm(side)
    for shift, same in ((6.0 * along, True), (2.0 * side, False)):
        T = np.eye(4)
        T[:3, 3] = shift
        node = reprojection_error_px(cam, P, T, Z, case)
        disagree = image_disagreement_px(cam, P, par, T, Z, case)
        assert node > 3.0
        assert (disagree < 0.3) == same, (shift, node, disagree)


def test_the_point_to_line_last_width_slides_less_than_the_kernel_sum(setup):
    """Started at the true pose (no search), the kernel sum's last width drifts along the
    vessels toward denser 2D points; the point-to-line last width stays closer, in sum over
    windows of the five task views (0.5 px noise, 30 % clutter, at most 60 % of the tree)."""
    from dataclasses import replace

    P, par, phantom = setup
    rng = np.random.default_rng(11)
    err = {True: [], False: []}
    for task in range(1, 6):
        cam = phantom.camera(phantom.task(task).view)
        for _ in range(2):
            case = make_case(P, par, cam, rng)
            for line in (True, False):
                prm = replace(RegistrationParams(), search_px=0.0, cold_residual_px=0.0,
                              line_floor=line)
                res = register(P, par, case.points_px, case.camera, init=case.T_true,
                               nonrigid=False, params=prm)
                err[line].append(reprojection_error_px(case.camera, P, res.transform,
                                                       np.zeros_like(P), case))
    assert np.sum(err[True]) < 0.8 * np.sum(err[False])
    assert np.max(err[True]) < 1.5


def _near_case(setup, seed: int):
    """A case whose start (the calibration) is within a pixel or two of the truth, among 30 %
    clutter: every projected point is close to some 2D point."""
    P, par, phantom = setup
    return make_case(P, par, phantom.camera(phantom.task(1).view), np.random.default_rng(seed),
                     max_mm=0.5, max_deg=0.3)


def test_every_cold_start_searches(setup, monkeypatch):
    # The largest residual is a poor gauge of how far off a start is among clutter (a start
    # 15 px off can have every point within 12 px of a 2D point), so the search runs on every
    # cold start, however small that residual.
    from vp3d.registration.solver import Solver

    P, par, _ = setup
    case = _near_case(setup, 2)
    calls = []
    search = Solver.global_start
    monkeypatch.setattr(Solver, "global_start",
                        lambda self, T, lam1: calls.append(1) or search(self, T, lam1))
    res = register(P, par, case.points_px, case.camera, nonrigid=False)
    assert calls == [1]
    assert curve_distance_px(case.camera, P, par, res.transform, np.zeros_like(P), case) < 0.5


def test_the_search_never_discards_the_start(setup, monkeypatch):
    # Every candidate the search returns is 40 px off; the start, within a pixel or two of the
    # truth, is solved too and wins on the two-sided score.
    from vp3d.registration.solver import Solver

    P, par, _ = setup
    case = _near_case(setup, 3)

    def wrong_candidates(self, T, lam1):
        shift = se3.from_rt(np.eye(3), self.RA.T @ np.array([12.0, -12.0, 0.0]))
        return [shift @ T, shift @ shift @ T, se3.inverse(shift) @ T], 0

    monkeypatch.setattr(Solver, "global_start", wrong_candidates)
    res = register(P, par, case.points_px, case.camera, nonrigid=False,
                   params=RegistrationParams(search_min_px=0.0))
    assert reprojection_error_px(case.camera, P, res.transform, np.zeros_like(P), case) < 1.0
    assert res.converged


def test_new_parameters_are_checked():
    for field, value in (("line_ratio", 1.5), ("line_ratio", 0.0), ("final_starts", 0),
                         ("final_tol_px", -1.0)):
        with pytest.raises(InputError, match=field):
            RegistrationParams(**{field: value})

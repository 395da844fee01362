"""Part 3 of the registration experiment (issue 5): oracle-driven simulator runs on the five
tasks with respiratory and cardiac motion, every frame registered from the previous one and the
rendered tip lifted by the filter, the frame-by-frame constrained lifting and the naive one
(``experiments/registration.py`` runs it and prints the table)."""

from __future__ import annotations

import time

import numpy as np

from vp3d.geometry import se3
from vp3d.lifting import lift_tip, lift_tip_naive
from vp3d.phantoms import default_phantom, false_intersections
from vp3d.registration import register
from vp3d.registration.synthetic import densified_projection
from vp3d.tip_filter import FilterParams, TipFilter


def lifting_runs(seed: int, commands: int) -> tuple[list[dict], dict[str, list[float]]]:
    """Oracle-driven simulator runs; every frame registered twice from the previous frame's
    result (a rigid chain, whose result the lifting uses, and a non-rigid chain, timed), the
    rendered tip lifted by the filter (with and without the entry stretch), constrained and
    naive. Returns one dict per frame with a tip in view, and the timings."""
    from vp3d.sim import MotionParams, SimulationError, Simulator
    from vp3d.sim.oracle import Oracle, bring_into_view

    ph = default_phantom()
    tree = ph.tree
    P, par = tree.points_mm, tree.parents
    frames: list[dict] = []
    times: dict[str, list[float]] = {k: [] for k in ("rigid_ms", "rigid_cpu_ms", "nonrigid_ms",
                                                     "nonrigid_cpu_ms", "lift_cpu_ms",
                                                     "filter_cpu_ms")}
    rng = np.random.default_rng(seed + 1)
    for task in sorted(ph.tasks):
        sim = Simulator(ph, task, seed=seed,
                        motion=MotionParams(breath_amplitude_mm=5.0, pulse_amplitude=0.05))
        cam = sim.camera
        fis = false_intersections(tree, cam)
        fi_px = np.array([f.pixel for f in fis]).reshape(-1, 2)
        target_mm = ph.target_mm(ph.task(task).target)
        # As the benchmark starts a trial: the wire driven (unrecorded) until its tip is on
        # the route and well inside the view; the frames before show no tip to lift.
        if bring_into_view(sim, tree, target_mm, margin_px=100.0, near_mm=15.0,
                           max_commands=150) is None:
            print(f"task {task}: the wire did not reach the view; no lifting frames")
            sim.close()
            continue
        oracle = Oracle(tree, target_mm)
        res = res_nr = None
        prev = None
        sent_mm = 0.0
        belief = TipFilter(tree)   # the pilot's default lifting
        # The same without the entry-stretch motion model (travel = centerline length).
        belief0 = TipFilter(tree, FilterParams(entry_ratio=0.0))
        k = 0
        try:
            for k in range(commands):
                T_m, _ = sim.motion_transform()
                q = densified_projection(se3.transform_points(T_m, P), par, cam)
                q = q + rng.normal(0.0, 0.5, q.shape)
                t0, c0 = time.perf_counter(), time.process_time()
                res = register(P, par, q, cam, init=None if res is None else res.transform,
                               nonrigid=False)
                wall, cpu = time.perf_counter() - t0, time.process_time() - c0
                t0, c0 = time.perf_counter(), time.process_time()
                res_nr = register(P, par, q, cam,
                                  init=None if res_nr is None else res_nr.transform,
                                  init_displacements_mm=None if res_nr is None
                                  else res_nr.displacements_mm, nonrigid=True)
                wall_nr, cpu_nr = time.perf_counter() - t0, time.process_time() - c0
                if k > 0:
                    times["rigid_ms"].append(1e3 * wall)
                    times["rigid_cpu_ms"].append(1e3 * cpu)
                    times["nonrigid_ms"].append(1e3 * wall_nr)
                    times["nonrigid_cpu_ms"].append(1e3 * cpu_nr)
                tip_px = sim.render().tip_px
                truth_node = int(tree.containing_node(sim.tip_mm)[0])
                if not cam.in_image(np.asarray(tip_px, float)[None], margin_px=4.0)[0]:
                    # The tip left the view: nothing to lift (the pilot searches for it).
                    command = oracle.act(sim.tip_mm, sim.tip_direction)
                    sent_mm += float(command[0])
                    sim.command(*command)
                    continue
                c0 = time.process_time()
                # As the pilot lifts: with the sign of the last command (the robot's own); the
                # first frame unconstrained.
                con = lift_tip(tip_px, tree, cam, res, previous_node=prev,
                               retracting=sent_mm < 0, advancing=sent_mm > 0)
                times["lift_cpu_ms"].append(1e3 * (time.process_time() - c0))
                c0 = time.process_time()
                fil = belief.update(tip_px, cam, res, sent_mm)
                times["filter_cpu_ms"].append(1e3 * (time.process_time() - c0))
                fil0 = belief0.update(tip_px, cam, res, sent_mm)
                nai = lift_tip_naive(tip_px, tree, cam, res)
                prev = con.node
                near = bool(len(fi_px)) and float(
                    np.linalg.norm(fi_px - cam.project(se3.transform_points(T_m, sim.tip_mm)),
                                   axis=1).min()) <= 15.0
                radius = float(tree.radii_mm[truth_node])
                true_pts = se3.transform_points(T_m, P)
                in_view = cam.in_image(cam.project(true_pts))
                reg_err = {}
                for label, rr in (("rigid", res), ("nonrigid", res_nr)):
                    est = rr.registered_points_mm(P)
                    reg_err[f"{label}_reg_mm"] = float(
                        np.linalg.norm(est - true_pts, axis=1)[in_view].mean())
                frames.append({
                    "task": task, "k": k, "near_false_intersection": near,
                    "junction_r": _junction_r(tree, truth_node, int(fil.node), sim.tip_mm),
                    "truth_branch": sim.branch_id, "constrained_branch": con.branch_id,
                    "naive_branch": nai.branch_id, "filter_branch": fil.branch_id,
                    "filter0_branch": fil0.branch_id,
                    "filter_lumen_holds_tip": bool(
                        tree.branch_clearance_mm(sim.tip_mm, fil.branch_id)[0] <= 0.0),
                    "filter0_err_r": float(np.linalg.norm(fil0.tip_mm - sim.tip_mm)) / radius,
                    "registered": res.converged,
                    "filter_err_r": float(np.linalg.norm(fil.tip_mm - sim.tip_mm)) / radius,
                    "constrained_err_r": float(np.linalg.norm(con.tip_mm - sim.tip_mm)) / radius,
                    "constrained_centerline_err_r":
                        float(np.linalg.norm(con.point_mm - sim.tip_mm)) / radius,
                    "naive_err_r": float(np.linalg.norm(nai.tip_mm - sim.tip_mm)) / radius,
                    "naive_centerline_err_r":
                        float(np.linalg.norm(nai.point_mm - sim.tip_mm)) / radius,
                    **reg_err})
                command = oracle.act(sim.tip_mm, sim.tip_direction)
                sent_mm = float(command[0])
                sim.command(*command)
        except SimulationError as e:
            print(f"task {task}: simulation stopped after {k} commands ({e})")
        finally:
            sim.close()
    return frames, times


def _junction_r(tree, truth_node: int, node: int, tip_mm) -> tuple[float, float]:
    """How far the lifted ``node`` is from ``truth_node`` along the tree, and the true tip
    from the fork where their branches meet, both in radii of that fork (the branches share
    one lumen there, so a wrong branch this close is a junction frame)."""
    fork = int(tree.lowest_common_ancestor(truth_node, node))
    r = float(tree.radii_mm[fork])
    along = tree.path_length_mm(tree.path(truth_node, node))
    return along / r, float(np.linalg.norm(np.asarray(tip_mm) - tree.points_mm[fork])) / r


def one_frame_lags(frames: list[dict]) -> int:
    """Wrong-branch frames that lag a branch crossing by one frame: the true tip has just
    entered a new branch, the filter still names the one it left, and the next frame is
    right."""
    n = 0
    for a, b, c in zip(frames, frames[1:], frames[2:]):
        if (a["task"] == b["task"] == c["task"] and b["k"] == a["k"] + 1
                and c["k"] == b["k"] + 1 and b["filter_branch"] != b["truth_branch"]
                and b["truth_branch"] != a["truth_branch"]
                and b["filter_branch"] == a["truth_branch"]
                and c["filter_branch"] == c["truth_branch"]):
            n += 1
    return n

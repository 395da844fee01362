"""Registration and lifting experiment (issue 5): prints the table and writes
results/registration/registration.md.

Part 1 (rigid): known perturbations (each translation component uniform in ±10 mm, each rotation
component in ±10°) on the default phantom's five task views and procedural variants; 2D points =
the true projected centerline densified to ~1 px, 0.5 px noise, 30 % clutter, a detector window
that shows at most 60 % of the tree. Part 2 (non-rigid): the same with a smooth random deformation
(peak 5 mm), once anywhere on the tree and once centred on the vessels in view. Part 3 (lifting):
oracle-driven simulator runs on the five tasks with respiratory (5 mm) and cardiac (5 %) motion;
every frame is registered from the previous one (2D points = the moving projected centerline with
noise; a rigid chain, used for the lifting, and a non-rigid chain, timed) and the rendered tip
lifted by the filter, the frame-by-frame constrained lifting and the naive one
(``experiments/lifting_sequences.py``). The 3D tip error is the distance from the true tip (inside
the lumen, off the centerline by up to a radius) to the lifted estimate (the centerline point moved
onto the viewing ray; the centerline point itself is reported too), divided by the local radius.

    .venv/bin/python experiments/registration.py [--trials 4] [--variants 2] [--commands 60]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

# ruff: noqa: E402 (the imports below must follow the thread settings)
# The speed targets are for one core, so BLAS (numpy's OpenBLAS) gets one thread; it must be set
# before numpy loads. On two threads the warm registration took 10.1 ms wall and 20.2 ms CPU
# (its small solves gain nothing from a second thread), on one 7.9-9.4 ms.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np
from lifting_sequences import lifting_runs, one_frame_lags

from vp3d.geometry import se3
from vp3d.phantoms import default_phantom, generate_phantom, random_params
from vp3d.registration import RegistrationParams, register
from vp3d.registration.synthetic import (
    curve_distance_px,
    image_disagreement_px,
    make_case,
    reprojection_error_px,
)


@dataclass(frozen=True)
class Config:
    trials: int = 4
    variants: int = 2
    commands: int = 60
    seed: int = 0
    out: str = "results/registration"


def _phantoms(cfg: Config, rng: np.random.Generator):
    yield "default", default_phantom()
    for k in range(cfg.variants):
        seed = int(rng.integers(1 << 30))
        yield f"variant{k}", generate_phantom(random_params(np.random.default_rng(seed)), seed)


def registration_trials(cfg: Config, deform_mm: float, rng: np.random.Generator,
                        in_view: bool = False) -> list[dict]:
    """``in_view``: the deformation centred on the vessels the window shows (``make_case``'s
    ``deform_in_view``), so that every trial's vessels in view are deformed."""
    rows = []
    for name, ph in _phantoms(cfg, rng):
        P, par = ph.tree.points_mm, ph.tree.parents
        for task in sorted(ph.tasks):
            cam = ph.camera(ph.task(task).view)
            for _ in range(cfg.trials):
                case = make_case(P, par, cam, rng, deform_mm=deform_mm, deform_length_mm=25.0,
                                 deform_in_view=in_view)
                Z = np.zeros_like(P)
                true_mm = se3.transform_points(case.T_true, P + case.displacements_true_mm)
                row = {"phantom": name, "task": task, "visible": case.visible_fraction,
                       # Whether the window shows a fork, which a slide along one vessel moves.
                       "fork_in_view": bool(case.camera.in_image(case.camera.project(
                           true_mm[ph.tree.bifurcations]), margin_px=16.0).any()),
                       "before_px": reprojection_error_px(case.camera, P, np.eye(4), Z, case),
                       "before_curve_px": curve_distance_px(case.camera, P, par, np.eye(4), Z,
                                                            case)}
                # Non-rigid runs on the undeformed cases too: what it leaves there is its floor
                # on these 2D points (noise and clutter), below which no error can be halved.
                for label, nr in (("rigid", False), ("nonrigid", True)):
                    t0, c0 = time.perf_counter(), time.process_time()
                    res = register(P, par, case.points_px, case.camera, nonrigid=nr)
                    row[f"{label}_ms"] = 1e3 * (time.perf_counter() - t0)
                    row[f"{label}_cpu_ms"] = 1e3 * (time.process_time() - c0)
                    row[f"{label}_px"] = reprojection_error_px(case.camera, P, res.transform,
                                                               res.displacements_mm, case)
                    row[f"{label}_curve_px"] = curve_distance_px(
                        case.camera, P, par, res.transform, res.displacements_mm, case)
                    row[f"{label}_converged"] = res.converged
                    row[f"{label}_disagree_px"] = image_disagreement_px(
                        case.camera, P, par, res.transform, res.displacements_mm, case)
                    row[f"{label}_depth_mm"] = _depth_error_mm(case.camera, true_mm,
                                                             res.registered_points_mm(P))
                if deform_mm == 0.0:
                    row.update(_from_truth(P, par, case))
                rows.append(row)
    return rows


def _from_truth(P, par, case) -> dict:
    """The node error of a cold solve started at the true pose (no search), with the shipped
    point-to-line last width and with the kernel sum there: what the objective itself allows
    on these 2D points, whatever the search finds."""
    out = {}
    for label, line in (("truth", True), ("truth_kernel", False)):
        prm = replace(RegistrationParams(), search_px=0.0, cold_residual_px=0.0,
                      line_floor=line)
        res = register(P, par, case.points_px, case.camera, init=case.T_true, nonrigid=False,
                       params=prm)
        out[f"{label}_px"] = reprojection_error_px(case.camera, P, res.transform,
                                                   np.zeros_like(P), case)
    return out


def _depth_error_mm(camera, true_mm, est_mm) -> float:
    """Mean offset along the viewing direction of the registered nodes ``est_mm`` from their
    true places ``true_mm``, over the nodes in ``camera``'s view at the true pose: a single
    view sees it only through the magnification."""
    m = camera.in_image(camera.project(true_mm))
    to_cam = np.asarray(camera.world_to_cam) @ np.asarray(camera.ct_to_world)
    axis = to_cam[2, :3] / np.linalg.norm(to_cam[2, :3])
    return float(((est_mm - true_mm)[m] @ axis).mean()) if m.any() else float("nan")


def _rate(x) -> str:
    x = np.asarray(x, bool)
    return f"{100 * x.mean():.1f} % ({x.sum()}/{len(x)})" if len(x) else "n/a"


def main() -> None:
    ap = argparse.ArgumentParser()
    for f, v in asdict(Config()).items():
        ap.add_argument(f"--{f}", type=type(v), default=v)
    cfg = Config(**vars(ap.parse_args()))
    rng = np.random.default_rng(cfg.seed)
    rigid = registration_trials(cfg, 0.0, rng)
    deformed = registration_trials(cfg, 5.0, rng)
    in_view = registration_trials(cfg, 5.0, rng, in_view=True)
    frames, times = lifting_runs(cfg.seed, cfg.commands)

    def col(rows, key):
        return np.array([r[key] for r in rows], float)

    def med(x) -> str:
        return f"{np.median(x):.1f}" if len(x) else "n/a"

    lines = ["# Registration and lifting (issue 5)", "",
             f"`.venv/bin/python experiments/registration.py` with {asdict(cfg)}.", "",
             "Errors: *node* = mean distance between estimated and true projection of each tree "
             "node in view; *curve* = mean distance from each estimated projected node to the true "
             "projected centerline (the correspondence-free reprojection error, blind to sliding "
             "along a vessel). Medians over trials. Times: *cpu* = process CPU time (one thread, "
             "what one core would take), *wall* = elapsed on the shared machine.", "",
             "| quantity | value |", "|---|---|"]

    def add(k, v):
        lines.append(f"| {k} | {v} |")

    n = len(rigid)
    add("rigid trials (5 views x phantoms x trials)", n)
    add("visible fraction of the tree (median)", f"{np.median(col(rigid, 'visible')):.2f}")
    add("error before, node / curve (median px)",
        f"{np.median(col(rigid, 'before_px')):.1f} / "
        f"{np.median(col(rigid, 'before_curve_px')):.1f}")
    add("error after rigid, node / curve (median px)",
        f"{np.median(col(rigid, 'rigid_px')):.2f} / {np.median(col(rigid, 'rigid_curve_px')):.2f}")
    add("success: node error <= 1 px", _rate(col(rigid, "rigid_px") <= 1.0))
    add("the same, a cold solve started at the true pose (no search; what the objective allows "
        "on these 2D points): point-to-line last width (shipped) / kernel sum there",
        f"{_rate(col(rigid, 'truth_px') <= 1.0)} / {_rate(col(rigid, 'truth_kernel_px') <= 1.0)}")
    add("success: curve error <= 1 px", _rate(col(rigid, "rigid_curve_px") <= 1.0))
    missed = col(rigid, "rigid_px") > 1.0
    same = missed & (col(rigid, "rigid_disagree_px") <= 1.0)
    add("node failures that draw the true picture (both projected centerlines within 1 px of "
        "each other, p99): unobservable in this view", f"{same.sum()}/{missed.sum()}")
    add("success: node error <= 1 px, or the same picture as the true pose",
        _rate(~missed | same))
    depth = np.abs(col(rigid, "rigid_depth_mm"))
    add("rigid: depth error of the nodes in view (mean offset along the viewing direction; "
        "median of its absolute value, mm): successes / node failures / the failures that "
        "draw the true picture",
        f"{np.median(depth[~missed]):.1f} / {np.median(depth[missed]):.1f} / "
        f"{np.median(depth[same]):.1f} (range {depth[same].min():.1f}-{depth[same].max():.1f})"
        if same.any() and (~missed).any() else "n/a")
    fork = col(rigid, "fork_in_view").astype(bool)
    add("success: node error <= 1 px, trials whose window shows a fork (16 px inside) / "
        "the others", f"{_rate((~missed)[fork])} / {_rate((~missed)[~fork])}")
    conv = col(rigid, "rigid_converged").astype(bool)
    bad = col(rigid, "rigid_curve_px") > 1.0
    add("curve failures flagged converged=False", f"{(bad & ~conv).sum()}/{bad.sum()}")
    add("false alarms (curve <= 1 px, converged=False)", f"{(~bad & ~conv).sum()}/{(~bad).sum()}")
    add("cold rigid time, cpu / wall (median ms)",
        f"{med(col(rigid, 'rigid_cpu_ms'))} / {med(col(rigid, 'rigid_ms'))}")
    add("cold rigid time, cpu p95 (ms)", f"{np.percentile(col(rigid, 'rigid_cpu_ms'), 95):.0f}")
    add("deformed trials", len(deformed))
    add("deformed: curve error rigid-only / non-rigid (median px)",
        f"{np.median(col(deformed, 'rigid_curve_px')):.2f} / "
        f"{np.median(col(deformed, 'nonrigid_curve_px')):.2f}")
    add("deformed: node error rigid-only / non-rigid (median px)",
        f"{np.median(col(deformed, 'rigid_px')):.2f} / "
        f"{np.median(col(deformed, 'nonrigid_px')):.2f}")
    add("deformed: trials where non-rigid <= half rigid (curve)",
        _rate(col(deformed, "nonrigid_curve_px") <= 0.5 * col(deformed, "rigid_curve_px")))
    add("deformed: trials where non-rigid < rigid (curve)",
        _rate(col(deformed, "nonrigid_curve_px") < col(deformed, "rigid_curve_px")))
    floor = float(np.median(col(rigid, "nonrigid_curve_px")))
    add("undeformed: curve error after non-rigid (median px; its floor on these 2D points)",
        f"{floor:.2f}")
    ratio = (np.median(col(deformed, "nonrigid_curve_px"))
             / np.median(col(deformed, "rigid_curve_px")))
    add("deformed: median non-rigid / median rigid-only curve error", f"{ratio:.2f}")
    big = col(deformed, "rigid_curve_px") >= 2.0 * floor
    add(f"deformed: trials where non-rigid <= half rigid (curve), of those whose rigid-only "
        f"error is at least twice the floor ({2.0 * floor:.2f} px)",
        _rate((col(deformed, "nonrigid_curve_px") <= 0.5 * col(deformed, "rigid_curve_px"))[big]))
    add("deformed in view (the bumps centred on the vessels the window shows, peak 5 mm among "
        "them): trials", len(in_view))
    add("deformed in view: curve error rigid-only / non-rigid (median px)",
        f"{np.median(col(in_view, 'rigid_curve_px')):.2f} / "
        f"{np.median(col(in_view, 'nonrigid_curve_px')):.2f}")
    ratio_view = (np.median(col(in_view, "nonrigid_curve_px"))
                  / np.median(col(in_view, "rigid_curve_px")))
    add("deformed in view: median non-rigid / median rigid-only curve error", f"{ratio_view:.2f}")
    add("deformed in view: trials where non-rigid <= half rigid (curve)",
        _rate(col(in_view, "nonrigid_curve_px") <= 0.5 * col(in_view, "rigid_curve_px")))
    big_view = col(in_view, "rigid_curve_px") >= 2.0 * floor
    add(f"deformed in view: trials where non-rigid <= half rigid (curve), of those whose "
        f"rigid-only error is at least twice the floor ({2.0 * floor:.2f} px)",
        _rate((col(in_view, "nonrigid_curve_px")
               <= 0.5 * col(in_view, "rigid_curve_px"))[big_view]))
    add("deformed in view: trials where non-rigid < rigid (curve)",
        _rate(col(in_view, "nonrigid_curve_px") < col(in_view, "rigid_curve_px")))
    add("cold rigid + non-rigid time, cpu / wall (median ms)",
        f"{med(col(deformed, 'nonrigid_cpu_ms'))} / {med(col(deformed, 'nonrigid_ms'))}")
    add("warm rigid in the simulator sequences, cpu / wall (median ms)",
        f"{med(times['rigid_cpu_ms'])} / {med(times['rigid_ms'])}")
    if times["rigid_cpu_ms"]:
        add("warm rigid, cpu p95 (ms)", f"{np.percentile(times['rigid_cpu_ms'], 95):.1f}")
    add("warm rigid + non-rigid in the simulator sequences, cpu / wall (median ms)",
        f"{med(times['nonrigid_cpu_ms'])} / {med(times['nonrigid_ms'])}")
    add("lifting time, cpu (median ms): frame by frame / filter",
        f"{med(times['lift_cpu_ms'])} / {med(times['filter_cpu_ms'])}")
    add("lifting frames (5 tasks)", len(frames))
    if frames:
        add("registered 3D error, rigid / non-rigid chain (median mm over nodes in view)",
            f"{np.median(col(frames, 'rigid_reg_mm')):.2f} / "
            f"{np.median(col(frames, 'nonrigid_reg_mm')):.2f}")
        tb = np.array([f["truth_branch"] for f in frames])
        cb = np.array([f["constrained_branch"] for f in frames])
        nb = np.array([f["naive_branch"] for f in frames])
        fb = np.array([f["filter_branch"] for f in frames])
        near = np.array([f["near_false_intersection"] for f in frames])
        add("correct branch, filter / constrained frame by frame / naive (all frames)",
            f"{_rate(fb == tb)} / {_rate(cb == tb)} / {_rate(nb == tb)}")
        add("correct branch near false intersections (tip within 15 px), filter / "
            "constrained / naive",
            f"{_rate((fb == tb)[near])} / {_rate((cb == tb)[near])} / {_rate((nb == tb)[near])}")
        off = fb != tb
        if off.any():
            jr = np.array([f["junction_r"] for f in frames])[off]
            add("filter's wrong-branch frames: lifted node to true node along the tree, true "
                "tip to their fork (max, fork radii); 3D tip error (max, local radii)",
                f"{off.sum()} frames: {jr[:, 0].max():.2f}, {jr[:, 1].max():.2f}; "
                f"{col(frames, 'filter_err_r')[off].max():.2f}")
            add("filter's wrong-branch frames with the true tip within one fork radius of "
                "their fork (the branches' shared lumen)", f"{(jr[:, 1] <= 1.0).sum()}")
            holds = np.array([f["filter_lumen_holds_tip"] for f in frames])[off]
            add("filter's wrong-branch frames whose lifted branch's lumen holds the true tip "
                "too (both labels are inside: the judge's rule takes the deeper tube)",
                f"{holds.sum()}")
            add("filter's wrong-branch frames one frame behind a branch crossing (the tip has "
                "just entered a new branch, the filter names the one it left, the next frame "
                "is right)", f"{one_frame_lags(frames)}")
        tasks = np.array([f["task"] for f in frames])
        add("correct branch, filter, per task (tasks in order)",
            " / ".join(f"{(fb == tb)[tasks == t].sum()} of {(tasks == t).sum()}"
                       for t in sorted(set(tasks.tolist()))))
        wrong = nb != tb
        add("correct branch on the frames where the naive lifting is wrong, filter / "
            "constrained", f"{_rate((fb == tb)[wrong])} / {_rate((cb == tb)[wrong])}")
        fe = col(frames, "filter_err_r")
        add("3D tip error <= local radius, filter (tip on the viewing ray)", _rate(fe <= 1.0))
        f0 = np.array([f["filter0_branch"] for f in frames])
        add("the filter without the side-branch entry stretch (FilterParams.entry_ratio 0: "
            "travel is centerline length everywhere, the motion model before): correct "
            "branch; 3D tip error <= local radius",
            f"{_rate(f0 == tb)}; {_rate(col(frames, 'filter0_err_r') <= 1.0)}")
        add("3D tip error <= local radius, filter, per task (tasks in order)",
            " / ".join(f"{(fe <= 1.0)[tasks == t].sum()} of {(tasks == t).sum()}"
                       for t in sorted(set(tasks.tolist()))))
        ce, ne = col(frames, "constrained_err_r"), col(frames, "naive_err_r")
        add("3D tip error <= local radius, constrained / naive (tip on the viewing ray)",
            f"{_rate(ce <= 1.0)} / {_rate(ne <= 1.0)}")
        cc, nc = col(frames, "constrained_centerline_err_r"), col(frames, "naive_centerline_err_r")
        add("3D tip error <= local radius, constrained / naive (centerline point)",
            f"{_rate(cc <= 1.0)} / {_rate(nc <= 1.0)}")
        add("3D tip error / local radius, constrained (median, p95)",
            f"{np.median(ce):.2f}, {np.percentile(ce, 95):.2f}")
    text = "\n".join(lines) + "\n"
    print(text)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "registration.md").write_text(text)
    (out / "config.json").write_text(json.dumps(asdict(cfg), indent=1) + "\n")


if __name__ == "__main__":
    main()

"""Benchmark of registration and lifting for ``vp3d perf`` (medians, one thread)."""

from __future__ import annotations

import time

import numpy as np

from vp3d.geometry import se3
from vp3d.lifting import lift_tip
from vp3d.phantoms import default_phantom
from vp3d.registration.rkhs import register
from vp3d.registration.synthetic import densified_projection, make_case

__all__ = ["bench_registration"]

Metrics = dict[str, dict[str, float | str]]


class _Clock:
    """Elapsed and CPU seconds of the calls between ``start`` and ``stop`` under a key."""

    def __init__(self) -> None:
        self.wall: dict[str, list[float]] = {}
        self.cpu: dict[str, list[float]] = {}

    def start(self) -> None:
        self._t0, self._c0 = time.perf_counter(), time.process_time()

    def stop(self, key: str | None) -> None:
        wall, cpu = time.perf_counter() - self._t0, time.process_time() - self._c0
        if key is not None:
            self.wall.setdefault(key, []).append(wall)
            self.cpu.setdefault(key, []).append(cpu)


def bench_registration(trials_per_view: int = 3, warm_frames: int = 10, seed: int = 0) -> Metrics:
    """Cold start: ``register`` from the calibrated pose on cases of the default phantom's five
    task views (±10 mm, ±10°, 0.5 px noise, 30 % clutter, at most 60 % of the tree in view),
    rigid + non-rigid (the default) and rigid only. Warm start: a breathing sequence (up to
    2.5 mm between frames) per view, each frame started from the previous result, rigid (as
    the control loop calls it) and rigid + non-rigid. Lifting: ``lift_tip`` with the default
    travel limit. ``*_ms``: elapsed (``perf_counter``); ``*_cpu_ms``: process CPU time, which
    a loaded machine does not inflate. Medians over calls."""
    rng = np.random.default_rng(seed)
    phantom = default_phantom()
    tree = phantom.tree
    P, par = tree.points_mm, tree.parents
    clock = _Clock()
    for task in sorted(phantom.tasks):
        cam = phantom.camera(phantom.task(task).view)
        for _ in range(trials_per_view):
            case = make_case(P, par, cam, rng)
            clock.start()
            register(P, par, case.points_px, case.camera)
            clock.stop("cold")
            clock.start()
            register(P, par, case.points_px, case.camera, nonrigid=False)
            clock.stop("cold_rigid")
        centre = P[cam.in_image(cam.project(P))].mean(axis=0)
        axis = np.array([0.2, -0.3, 1.0]) / np.linalg.norm([0.2, -0.3, 1.0])
        node = int(tree.nearest_node(centre))
        res = res_nr = None
        for k in range(warm_frames + 1):
            T = se3.from_rt(np.eye(3), axis * 8.0 * np.sin(2 * np.pi * k / 20.0))
            q = densified_projection(se3.transform_points(T, P), par, cam)
            q = q + rng.normal(0.0, 0.5, q.shape)
            clock.start()
            res = register(P, par, q, cam, init=None if res is None else res.transform,
                           nonrigid=False)
            clock.stop("warm" if k > 0 else None)
            clock.start()
            res_nr = register(P, par, q, cam, init=None if res_nr is None else res_nr.transform,
                              init_displacements_mm=None if res_nr is None
                              else res_nr.displacements_mm)
            clock.stop("warm_nonrigid" if k > 0 else None)
            tip = cam.project(se3.transform_points(T, P[node]))
            clock.start()
            lift_tip(tip, tree, cam, res, previous_node=node)
            clock.stop("lift")
    names = {"cold": "registration_cold", "cold_rigid": "registration_cold_rigid",
             "warm": "registration_warm", "warm_nonrigid": "registration_warm_nonrigid",
             "lift": "lifting"}
    out: Metrics = {}
    for k, name in names.items():
        out[f"{name}_ms"] = {"value": round(1e3 * float(np.median(clock.wall[k])), 2),
                             "unit": "ms"}
        out[f"{name}_cpu_ms"] = {"value": round(1e3 * float(np.median(clock.cpu[k])), 2),
                                 "unit": "ms"}
    return out

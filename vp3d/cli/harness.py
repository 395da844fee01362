"""The benchmark harness: runs one method for one episode in a world and judges it from the
world's ground truth.

This is the composition root's side of the "pilot never sees ground truth" rule: the method
gets a :class:`~vp3d.methods.Briefing` and frames through the backend; the harness alone reads
the world's true tip, decides when the episode ends, and writes the record.

Episode start: trials begin with the wire tip in the task's field of view, as the paper's
trials did. Before the method's first frame the harness advances the wire from the femoral
access with the ground-truth oracle (:mod:`vp3d.sim.oracle`) until the true tip is on the route
and at least ``view_margin_px`` inside the image; these setup commands are recorded
(``setup_commands``) but not counted as loops and never shown to the method.

Episode end, for every method alike: before each loop the harness checks the true tip; within
``r_th_mm`` of the target it ends the episode as "reached" (the operator at the C-arm confirms
arrival, as in the paper's trials). It also ends when the method says ``done``
("method_done"), at ``max_loops`` ("loop_limit"), or when the world fails ("error"). ``success``
is always judged the same way: the true tip within ``r_th_mm`` at the end.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass

import numpy as np

from vp3d import __version__
from vp3d.interfaces import BackendError
from vp3d.methods import Briefing, Method
from vp3d.phantoms import Phantom
from vp3d.records import EpisodeRecord

__all__ = ["HarnessConfig", "run_episode", "drive", "make_world", "briefing_for", "operator_click"]


@dataclass(frozen=True)
class HarnessConfig:
    """``world``: "sim" (PyBullet) or "kinematic" (the test fake); ``r_th_mm``: reach radius;
    ``max_loops``: loop limit per episode."""

    world: str = "sim"
    r_th_mm: float = 5.0
    max_loops: int = 200
    view_margin_px: float = 100.0
    max_setup_commands: int = 150

    def __post_init__(self) -> None:
        if self.world not in ("sim", "kinematic"):
            raise ValueError(f"world must be 'sim' or 'kinematic', got {self.world!r}")
        if not self.r_th_mm > 0 or self.max_loops < 1:
            raise ValueError("r_th_mm must be > 0 and max_loops >= 1")


def make_world(phantom: Phantom, task: int | None, seed: int, world: str):
    """A fresh simulated world (the only place the harness builds one)."""
    from vp3d.sim import KinematicWorld, Simulator

    cls = Simulator if world == "sim" else KinematicWorld
    return cls(phantom, task=task, seed=seed)


def advance_into_view(world, phantom: Phantom, target: str, config: HarnessConfig) -> int:
    """Drive the wire with the ground-truth oracle until the true tip is on the route and inside
    the view; returns the number of setup commands. Raises BackendError if it cannot."""
    from vp3d.sim.oracle import bring_into_view

    k = bring_into_view(world, phantom.tree, phantom.target_mm(target),
                        margin_px=config.view_margin_px, near_mm=3 * config.r_th_mm,
                        max_commands=config.max_setup_commands)
    if k is None:
        raise BackendError(f"setup: the wire did not reach the field of view in "
                           f"{config.max_setup_commands} commands")
    return k


def operator_click(world) -> Callable[[np.ndarray, tuple[int, int]], int]:
    """The scripted operator's first-frame click: the wire end nearest the true tip in the
    last rendered frame, as a surgeon would click the tip on the screen."""
    def click(candidates_px: np.ndarray, shape: tuple[int, int]) -> int:
        tip = np.asarray(world.last_rendered.tip_px, float)
        return int(np.argmin(np.linalg.norm(np.asarray(candidates_px) - tip, axis=1)))
    return click


def briefing_for(phantom: Phantom, target: str, camera, config: HarnessConfig,
                 tree=None, world=None) -> Briefing:
    """What the method knows up front: the map (``tree``, by default the phantom's own
    centerlines), the calibrated camera, the target, and the operator's click."""
    return Briefing(tree=phantom.tree if tree is None else tree, camera=camera,
                    target_mm=phantom.target_mm(target), target_name=target,
                    r_th_mm=config.r_th_mm, max_loops=config.max_loops,
                    click_tip=None if world is None else operator_click(world))


def run_episode(phantom: Phantom, task: int | None, target: str, method: Method, seed: int,
                config: HarnessConfig = HarnessConfig(), *, world=None, tree=None,
                on_loop: Callable[[int, dict], None] | None = None,
                label: str | None = None) -> EpisodeRecord:
    """Run ``method`` for one episode and return its record.

    ``world`` (a Simulator or KinematicWorld already built for ``phantom`` and ``task``) is
    reset to ``seed`` and reused; by default one is built and closed. ``on_loop(k, info)`` is
    called after each loop (progress lines, video frames). ``label``: the method's name in the
    record (default ``method.name``; the benchmark records the ``--methods`` entry).
    """
    from vp3d.sim import SimBackend

    own_world = world is None
    if own_world:
        world = make_world(phantom, task, seed, config.world)
    else:
        world.reset(seed)
    backend = SimBackend(world, seed=seed)
    try:
        try:
            setup = advance_into_view(world, phantom, target, config)
        except BackendError as exc:
            setup = -1
            setup_error = f"{type(exc).__name__}: {exc}"
        else:
            setup_error = None
        record = drive(method, backend, world, phantom, task, target, seed, config, tree=tree,
                       on_loop=on_loop, label=label, setup_commands=setup,
                       setup_error=setup_error)
    finally:
        backend.close()
        if own_world:
            world.close()
    return record


def drive(method: Method, backend, truth, phantom: Phantom, task: int | None, target: str,
          seed: int, config: HarnessConfig, *, tree=None, on_loop=None, label=None,
          setup_commands: int = 0, setup_error: str | None = None) -> EpisodeRecord:
    """The episode loop over a ``backend`` (Imager + Robot: the method's only channel) and a
    ``truth`` source (the judge's: ``tip_mm``, ``last.max_force_n``, ``sim_time_s``,
    ``camera``, ``last_rendered.tip_px``): a local simulator, or the ground-truth topic of
    ``vp3d serve-sim`` behind a ROS backend."""
    target_mm = phantom.target_mm(target)
    tips, estimates, commands, compute = [], [], [], []
    max_force, stop, error = 0.0, "loop_limit", setup_error
    start_time_s = truth.sim_time_s
    if error is not None:
        stop = "error"
    else:
        try:
            method.reset(briefing_for(phantom, target, truth.camera, config, tree, truth))
            for k in range(config.max_loops):
                tips.append(np.round(truth.tip_mm, 3).tolist())
                if np.linalg.norm(truth.tip_mm - target_mm) <= config.r_th_mm:
                    stop = "reached"
                    break
                frame = backend.frame()
                t0 = time.perf_counter()
                action = method.act(frame)
                compute.append(round((time.perf_counter() - t0) * 1e3, 3))
                estimates.append(None if action.estimated_tip_mm is None
                                 else np.round(action.estimated_tip_mm, 3).tolist())
                if action.done:
                    stop = "method_done"
                    break
                backend.command(float(action.translate_mm), float(action.rotate_deg))
                commands.append([round(float(action.translate_mm), 4),
                                 round(float(action.rotate_deg), 4)])
                max_force = max(max_force, float(truth.last.max_force_n))
                if on_loop is not None:
                    on_loop(k, {"frame": frame, "action": action, "world": truth,
                                "truth_tip_mm": truth.tip_mm})
        except BackendError as exc:   # SimulationError included: a failure, never a success
            stop, error = "error", f"{type(exc).__name__}: {exc}"
    if not tips or stop in ("error", "loop_limit"):
        tips.append(np.round(truth.tip_mm, 3).tolist())
    final_error = float(np.linalg.norm(np.asarray(tips[-1]) - target_mm))
    success = error is None and final_error <= config.r_th_mm
    clock = getattr(truth, "procedure_time_s", None)
    procedure = (backend.procedure_time_s if clock is None else clock) + sum(compute) / 1e3
    return EpisodeRecord(
        phantom=phantom.name, task=task, target=target, method=label or method.name,
        seed=int(seed), success=bool(success), stop_reason=stop, loops=len(commands),
        final_error_mm=round(final_error, 3), r_th_mm=config.r_th_mm,
        target_mm=np.round(target_mm, 3).tolist(), truth_tip_mm=tips,
        estimated_tip_mm=estimates, commands=commands, max_force_n=round(max_force, 6),
        compute_ms=compute, setup_commands=setup_commands,
        sim_time_s=round(float(truth.sim_time_s - start_time_s), 4),
        procedure_time_s=round(procedure, 3), error=error, world=config.world,
        config=asdict(config), version=__version__)

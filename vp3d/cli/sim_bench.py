"""Simulator benchmarks behind ``vp3d perf`` (``--only sim``): speed and memory of one
:class:`~vp3d.sim.simulator.Simulator` on the default phantom, task 1, in this process.

* ``sim_real_time_factor``: simulated seconds / wall seconds over a fixed seeded sequence of
  random commands from the entry (8-12 mm, two in three advancing, and +-30 degree rolls);
* ``sim_commands_per_s``: commands of that sequence per wall second;
* ``fluoro_frames_per_s``: 1 / the median wall time of ``Simulator.frame()`` (after one warm-up
  frame, which builds the renderer);
* ``sim_setup_s``: constructing the simulator (the lumen mesh is cached on disk);
* ``sim_memory_mb``: peak resident memory added by creating and running it (the peak is reset
  through ``/proc/self/clear_refs`` where Linux allows; otherwise the rise of ``ru_maxrss``, a
  lower bound when the process peaked higher before).

Sizes: ``VP3D_PERF_SIM_COMMANDS`` (default 60) and ``VP3D_PERF_SIM_FRAMES`` (default 100).
A ``SimulationError`` during the run is reported on the metrics it spoils (value None and an
``error`` message), never raised.

This module is part of the composition root: it imports ``vp3d.sim`` lazily, inside functions.
"""

from __future__ import annotations

import os
import resource
import sys
import time

import numpy as np

__all__ = ["bench_sim", "sim_sizes"]

Metrics = dict[str, dict[str, object]]


def sim_sizes() -> tuple[int, int]:
    """(commands, frames) from the environment, defaults (60, 100)."""
    def read(name: str, default: int) -> int:
        raw = os.environ.get(name, "")
        try:
            value = int(raw) if raw else default
        except ValueError:
            value = -1
        if value < 1:
            from vp3d.errors import InputError

            raise InputError(f"must be a positive integer, got {raw!r}", field=name)
        return value

    return read("VP3D_PERF_SIM_COMMANDS", 60), read("VP3D_PERF_SIM_FRAMES", 100)


def _status_kb(key: str) -> int | None:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return int(line.split()[1])
    except OSError:
        pass
    return None


def _maxrss_kb() -> int:
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss // 1024 if sys.platform == "darwin" else rss   # bytes on macOS, kB on Linux


def _reset_peak() -> bool:
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")                      # resets VmHWM to the current RSS (Linux >= 4.0)
        return True
    except OSError:
        return False


def command_sequence(n: int, seed: int = 0) -> list[tuple[float, float]]:
    """The fixed random command sequence: 8-12 mm (advance with probability 2/3), +-30 deg."""
    rng = np.random.default_rng(seed)
    mm = rng.uniform(8.0, 12.0, n) * np.where(rng.random(n) < 2 / 3, 1.0, -1.0)
    deg = rng.uniform(-30.0, 30.0, n)
    return [(float(a), float(b)) for a, b in zip(mm, deg)]


def _error(unit: str, exc: BaseException) -> dict[str, object]:
    return {"value": None, "unit": unit, "error": f"{type(exc).__name__}: {exc}"}


def bench_sim(n_commands: int | None = None, n_frames: int | None = None,
              seed: int = 0) -> Metrics:
    """Real-time factor, command and frame rates, setup time and peak memory of one simulator
    (default phantom, task 1); sizes default to :func:`sim_sizes`."""
    from vp3d.phantoms import default_phantom
    from vp3d.sim.simulator import SimulationError, Simulator

    env_commands, env_frames = sim_sizes()
    n_commands = env_commands if n_commands is None else n_commands
    n_frames = env_frames if n_frames is None else n_frames
    phantom = default_phantom()
    phantom.tree.lumen_clearance_mm(phantom.entry.point_mm)   # warm the tree's lazy parts
    exact_peak = _reset_peak()
    rss0 = (_status_kb("VmRSS") if exact_peak else None) or _maxrss_kb()
    metrics: Metrics = {}

    names = {"sim_real_time_factor": "x", "sim_commands_per_s": "1/s",
             "fluoro_frames_per_s": "1/s", "sim_setup_s": "s"}
    sim = None
    try:
        t0 = time.perf_counter()
        sim = Simulator(phantom, task=1, seed=seed)
        metrics["sim_setup_s"] = {"value": round(time.perf_counter() - t0, 2), "unit": "s"}
        sim_s, wall_s, done = 0.0, 0.0, 0
        try:
            for translate, rotate in command_sequence(n_commands, seed):
                t0 = time.perf_counter()
                result = sim.command(translate, rotate)
                wall_s += time.perf_counter() - t0
                sim_s += result.duration_s
                done += 1
            metrics["sim_real_time_factor"] = {"value": round(sim_s / wall_s, 2), "unit": "x"}
            metrics["sim_commands_per_s"] = {"value": round(done / wall_s, 1), "unit": "1/s"}
        except SimulationError as exc:
            failed = SimulationError(f"{exc} (command {done + 1} of {n_commands})")
            for name in ("sim_real_time_factor", "sim_commands_per_s"):
                metrics[name] = _error(names[name], failed)
            sim.reset()
        sim.frame()                                    # builds the renderer
        times = []
        for _ in range(n_frames):
            t0 = time.perf_counter()
            sim.frame()
            times.append(time.perf_counter() - t0)
        metrics["fluoro_frames_per_s"] = {"value": round(1.0 / float(np.median(times)), 1),
                                          "unit": "1/s"}
    except SimulationError as exc:
        for name, unit in names.items():
            metrics.setdefault(name, _error(unit, exc))
    finally:
        if sim is not None:
            sim.close()
    peak = (_status_kb("VmHWM") if exact_peak else None) or _maxrss_kb()
    metrics["sim_memory_mb"] = {"value": round(max(peak - rss0, 0) / 1024, 1), "unit": "MB"}
    order = ("sim_real_time_factor", "sim_commands_per_s", "fluoro_frames_per_s", "sim_setup_s",
             "sim_memory_mb")
    return {k: metrics[k] for k in order}

"""The simulator behind the pilot's two interfaces: :class:`SimBackend` is an ``Imager`` and a
``Robot`` (:mod:`vp3d.interfaces`) and nothing more.

It forwards frames and commands to a :class:`~vp3d.sim.simulator.Simulator` (or anything with
its ``frame()`` / ``command()`` surface, such as the test fake
:class:`~vp3d.sim.kinematic.KinematicWorld`) and keeps the *procedure clock*: the time the real
system would have taken, which the simulation does not sleep for. Each frame adds the imaging
latency and each completed command a mechanics time drawn uniformly from
``[mechanics_min_s, mechanics_max_s]`` (:class:`~vp3d.sim.params.LatencyParams`).

It exposes no ground truth: the simulator is private, and the harness that judges an episode
keeps its own reference to it.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from vp3d.interfaces import BackendError, Frame
from vp3d.sim.params import LatencyParams

__all__ = ["SimBackend"]

_LATENCY = LatencyParams()   # the paper's latencies (frozen, so safe to share)


class _World(Protocol):
    """What the backend needs of a simulated world."""

    def frame(self) -> Frame: ...

    def command(self, translate_mm: float, rotate_deg: float) -> object: ...

    def close(self) -> None: ...


class SimBackend:
    """``Imager`` and ``Robot`` over ``simulator``, with a seeded procedure clock.

    Contract:

    * :meth:`frame` returns the simulator's frame unchanged (its ``t_s`` is simulated time, the
      clock vessel motion runs on) and adds ``latency.imaging_s`` to :attr:`procedure_time_s`.
    * :meth:`command` executes one command and returns None. It adds one mechanics time drawn
      uniformly from ``[latency.mechanics_min_s, latency.mechanics_max_s]`` by a generator
      spawned from ``seed`` (no global random state), so one seed and one command sequence give
      one procedure time. ValueError for bad arguments passes through (nothing moves, no time is
      added, nothing is drawn); the simulator's ``SimulationError`` (a :class:`BackendError`)
      passes through unchanged (the episode has failed; no time is added).
    * :meth:`stop` does nothing (a simulated command is over when it returns) but is counted in
      :attr:`n_stops`.
    * :meth:`close` marks the backend closed; it is safe to call twice, after which every
      :meth:`frame`, :meth:`command` and :meth:`stop` raises :class:`BackendError`. The
      simulator is closed too only when ``close_simulator`` is True: by default the harness,
      which owns it, still reads its ground truth afterwards.
    """

    def __init__(self, simulator: _World, latency: LatencyParams = _LATENCY, *,
                 seed: int, close_simulator: bool = False):
        self._sim = simulator
        self._latency = latency
        self._close_simulator = close_simulator
        self._rng = np.random.default_rng(np.random.SeedSequence(int(seed)).spawn(1)[0])
        self._procedure_time_s = 0.0
        self._n_frames = self._n_commands = self._n_stops = 0
        self._closed = False

    # ------------------------------------------------------------------ Imager
    def frame(self) -> Frame:
        """Acquire one frame; adds the imaging latency to the procedure clock."""
        self._check_open()
        frame = self._sim.frame()
        self._n_frames += 1
        self._procedure_time_s += self._latency.imaging_s
        return frame

    # ------------------------------------------------------------------ Robot
    def command(self, translate_mm: float, rotate_deg: float) -> None:
        """Execute one command (advance > 0, retract < 0, roll in degrees); adds one mechanics
        time. ValueError: bad arguments, nothing moved; BackendError: the simulation failed."""
        self._check_open()
        self._sim.command(translate_mm, rotate_deg)
        self._n_commands += 1
        lat = self._latency
        self._procedure_time_s += float(self._rng.uniform(lat.mechanics_min_s,
                                                          lat.mechanics_max_s))

    def stop(self) -> None:
        """Stop all motion: nothing is moving between commands, so only counted."""
        self._check_open()
        self._n_stops += 1

    def close(self) -> None:
        """Release the backend (and the simulator if ``close_simulator``); safe to call twice."""
        if self._closed:
            return
        self._closed = True
        if self._close_simulator:
            self._sim.close()

    def __enter__(self) -> SimBackend:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ bookkeeping
    @property
    def procedure_time_s(self) -> float:
        """Estimated procedure time so far (s): imaging latency per frame plus mechanics time
        per completed command."""
        return self._procedure_time_s

    @property
    def latency(self) -> LatencyParams:
        return self._latency

    @property
    def n_frames(self) -> int:
        return self._n_frames

    @property
    def n_commands(self) -> int:
        """Commands completed (rejected or failed ones are not counted)."""
        return self._n_commands

    @property
    def n_stops(self) -> int:
        return self._n_stops

    @property
    def closed(self) -> bool:
        return self._closed

    def _check_open(self) -> None:
        if self._closed:
            raise BackendError("the simulator backend is closed")

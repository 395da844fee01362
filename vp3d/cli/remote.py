"""``vp3d navigate --backend ws://HOST:PORT``: the pilot over the ROS (rosbridge) backend.

The method drives a :class:`~vp3d.backends.RosBackend` (frames and commands only). When the
server is ``vp3d serve-sim``, the judge reads the simulator's ground truth from its truth topic
(:data:`vp3d.cli.serve_sim.TRUTH_TOPIC`) on a separate connection, so the record is judged
exactly as in process; against real hardware there is no truth topic and the run stops with a
clear error (judging a real procedure is the operator's, not this harness's).
"""

from __future__ import annotations

import argparse
import json
import threading
from dataclasses import dataclass

import numpy as np

from vp3d.errors import InputError
from vp3d.interfaces import BackendError

__all__ = ["RemoteTruth", "navigate_remote"]


@dataclass
class _Last:
    max_force_n: float = 0.0


@dataclass
class _Rendered:
    tip_px: np.ndarray


class RemoteTruth:
    """The judge's view of a remote simulator: the latest message on the truth topic.

    After the backend's n-th acknowledged command, :meth:`wait` blocks until the truth of that
    command has arrived (the two travel on different connections)."""

    def __init__(self, url: str, camera, timeout_s: float = 5.0):
        from vp3d.backends.ros import RoslibpyTransport
        from vp3d.cli.serve_sim import TRUTH_TOPIC

        self.camera, self.timeout_s = camera, timeout_s
        self._cond = threading.Condition()
        self._msg: dict | None = None
        self._transport = RoslibpyTransport(url, timeout_s)
        self._transport.subscribe(TRUTH_TOPIC, "std_msgs/String", self._on_msg)
        self.wait(0)

    def _on_msg(self, msg: dict) -> None:
        with self._cond:
            self._msg = json.loads(msg["data"])
            self._cond.notify_all()

    def wait(self, n_commands: int) -> None:
        with self._cond:
            ok = self._cond.wait_for(lambda: self._msg is not None
                                     and self._msg["n_commands"] >= n_commands, self.timeout_s)
        if not ok:
            raise BackendError(f"no ground truth from the server within {self.timeout_s:g} s "
                               "(is it vp3d serve-sim?)")

    @property
    def tip_mm(self) -> np.ndarray:
        return np.asarray(self._msg["tip_mm"], float)

    @property
    def sim_time_s(self) -> float:
        return float(self._msg["sim_time_s"])

    @property
    def procedure_time_s(self) -> float:
        return float(self._msg["procedure_time_s"])

    @property
    def setup_commands(self) -> int:
        return int(self._msg["setup_commands"])

    @property
    def last(self) -> _Last:
        return _Last(float(self._msg["max_force_n"]))

    @property
    def last_rendered(self) -> _Rendered:
        return _Rendered(np.asarray(self._msg["tip_px"], float))

    def close(self) -> None:
        self._transport.close()


class _CountingBackend:
    """The ROS backend, plus: after each command, wait for that command's ground truth."""

    def __init__(self, backend, truth: RemoteTruth):
        self._backend, self._truth, self._n = backend, truth, 0

    def frame(self):
        return self._backend.frame()

    def command(self, translate_mm: float, rotate_deg: float) -> None:
        self._backend.command(translate_mm, rotate_deg)
        self._n += 1
        self._truth.wait(self._n)

    def stop(self) -> None:
        self._backend.stop()

    def close(self) -> None:
        self._backend.close()


def _calibration(backend, timeout_s: float):
    """The C-arm calibration the backend received (it is latched: it arrives on connect)."""
    import time

    deadline = time.monotonic() + timeout_s
    while backend.camera is None:
        if time.monotonic() > deadline:
            raise BackendError(f"no C-arm calibration within {timeout_s:g} s")
        time.sleep(0.01)
    return backend.camera


def navigate_remote(args: argparse.Namespace, phantom, task, target):
    """One episode of ``args.method`` over ``args.backend`` (ws://), judged from the truth
    topic. BackendError (a dead server, a watchdog) is recorded as a failed episode."""
    from vp3d.backends import RosBackend
    from vp3d.backends.ros_config import RosConfig, load_ros_config
    from vp3d.cli.harness import HarnessConfig, drive
    from vp3d.cli.registry import make_method, preop_map

    if not args.backend.startswith("ws://"):
        raise InputError(f"expected 'sim' or ws://HOST:PORT, got {args.backend!r}",
                         field="--backend")
    config = load_ros_config(args.ros_config) if args.ros_config else RosConfig()
    method = make_method(args.method, args.seed)
    try:
        backend = RosBackend(args.backend, config)
    except BackendError as exc:
        raise InputError(str(exc), field="--backend") from None
    try:
        camera = _calibration(backend, config.frame_timeout_s)
        truth = RemoteTruth(args.backend, camera)
    except BackendError as exc:
        backend.close()
        raise InputError(str(exc), field="--backend") from None
    counting = _CountingBackend(backend, truth)
    try:
        return drive(method, counting, truth, phantom, task, target, args.seed,
                     HarnessConfig(world="sim", max_loops=args.max_loops),
                     tree=preop_map(phantom, args.method), setup_commands=truth.setup_commands,
                     on_loop=lambda k, info: print(
                         f"loop {k + 1:4d}  cmd {info['action'].translate_mm:+6.1f} mm "
                         f"{info['action'].rotate_deg:+6.1f} deg", flush=True))
    finally:
        try:
            backend.stop()
        except BackendError:
            pass
        counting.close()
        truth.close()

"""``vp3d serve-sim``: the simulator behind the hardware protocol, as a minimal rosbridge v2
server, so the ROS backend (or any rosbridge client) can be tested without ROS.

It speaks rosbridge v2 JSON over a websocket (the ``websockets`` package, asyncio):
``advertise``, ``unadvertise``, ``publish``, ``subscribe``, ``unsubscribe`` and, answered with a
failure, ``call_service``. Behind it is a :class:`~vp3d.sim.SimBackend` over a
:class:`~vp3d.sim.Simulator` (``--kinematic``: the fast :class:`~vp3d.sim.KinematicWorld`):

* a command on the command topic is executed, then acknowledged on the ack topic
  (``[seq, status, insertion_mm]``); with no frame-request topic configured a frame follows
  every acknowledgement;
* a std_msgs/Empty on the frame-request topic publishes one frame on the image topic;
* ``true`` on the e-stop topic is passed to ``SimBackend.stop()`` (a simulated command is over
  when it returns, so nothing else moves);
* the calibration is latched on the camera topic (sent to every new subscriber);
* anything published on another topic is relayed to its subscribers, as a bridge would;
* for the benchmark's judge only, the simulator's ground truth (tip, force, time, the number of
  commands executed) is latched on ``TRUTH_TOPIC`` (std_msgs/String holding JSON) before every
  acknowledgement. A real system has no such topic; the pilot's backend never subscribes to it.

With ``--task``, the wire is first brought from the femoral access into the task's field of
view by the ground-truth oracle, as the benchmark harness does before every trial.

Commands and frames run one at a time, in arrival order, on one worker thread, so the event
loop keeps answering while the simulator computes. Topic names and encodings come from a
:class:`~vp3d.backends.RosConfig` (``--config``). This is part of the composition root: it
imports ``vp3d.sim`` inside :func:`_run`.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from vp3d.backends.messages import (
    Ack,
    AckStatus,
    MessageError,
    decode_command,
    encode_ack,
    encode_calibration,
    encode_image,
)
from vp3d.backends.ros_config import RosConfig, load_ros_config
from vp3d.errors import InputError
from vp3d.geometry import Camera
from vp3d.interfaces import BackendError

__all__ = ["SimBridge", "bench_ros", "register", "TRUTH_TOPIC"]

TRUTH_TOPIC = "/vp3d/sim/truth"


class SimBridge:
    """The rosbridge v2 side of ``vp3d serve-sim`` over ``backend`` (a SimBackend) and
    ``world`` (its simulator, read only for the robot's own insertion count)."""

    def __init__(self, backend: Any, world: Any, camera: Camera, config: RosConfig,
                 log: Any = sys.stderr, setup_commands: int = 0):
        self.backend, self.world, self.config, self._log = backend, world, config, log
        self.setup_commands = setup_commands
        self._subs: dict[str, dict[Any, set[str]]] = {}
        self._latched: dict[str, str] = {config.camera_topic: self._publish_op(
            config.camera_topic, encode_calibration(camera))}
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="serve-sim")
        self._jobs: asyncio.Queue | None = None
        self._fault: str | None = None
        self.n_commands = self.n_frames = self.n_stops = 0
        self._latched[TRUTH_TOPIC] = self._truth_op()

    def _truth_op(self) -> str:
        """The judge's ground-truth message (not part of the hardware protocol)."""
        w = self.world
        tip = [float(x) for x in w.tip_mm]
        tip_px = [float(x) for x in w.camera.project(w.tip_mm[None])[0]]
        return self._publish_op(TRUTH_TOPIC, {"data": json.dumps({
            "n_commands": self.n_commands, "tip_mm": tip, "tip_px": tip_px,
            "max_force_n": float(getattr(getattr(w, "last", None), "max_force_n", 0.0)),
            "sim_time_s": float(w.sim_time_s), "setup_commands": self.setup_commands,
            "procedure_time_s": float(getattr(self.backend, "procedure_time_s", 0.0)),
            "fault": self._fault})})

    @staticmethod
    def _publish_op(topic: str, msg: dict[str, Any]) -> str:
        return json.dumps({"op": "publish", "topic": topic, "msg": msg})

    def _say(self, text: str) -> None:
        print(f"serve-sim: {text}", file=self._log, flush=True)

    # ------------------------------------------------------------------ connections
    async def handler(self, ws: Any) -> None:
        """One client connection: dispatch its rosbridge operations until it goes."""
        from websockets.exceptions import ConnectionClosed

        try:
            async for raw in ws:
                try:
                    op = json.loads(raw)
                    if not isinstance(op, dict):
                        raise ValueError("not a JSON object")
                    await self._dispatch(ws, op)
                except (ValueError, KeyError, TypeError, MessageError) as exc:
                    self._say(f"ignored a bad rosbridge message ({exc})")
        except ConnectionClosed:
            pass
        finally:
            for clients in self._subs.values():
                clients.pop(ws, None)

    async def _dispatch(self, ws: Any, op: dict[str, Any]) -> None:
        kind, topic = op.get("op"), op.get("topic")
        if kind == "subscribe":
            self._subs.setdefault(str(topic), {}).setdefault(ws, set()).add(str(op.get("id")))
            if topic in self._latched:
                await ws.send(self._latched[topic])
        elif kind == "unsubscribe":
            ids = self._subs.get(str(topic), {}).get(ws)
            if ids is not None:
                ids.discard(str(op.get("id")))
                if not ids or op.get("id") is None:
                    self._subs[str(topic)].pop(ws, None)
        elif kind in ("advertise", "unadvertise"):
            pass                                     # any client may publish on any topic
        elif kind == "publish":
            await self._on_publish(str(topic), op["msg"], latch=bool(op.get("latch")))
        elif kind == "call_service":
            await ws.send(json.dumps({"op": "service_response", "id": op.get("id"),
                                      "service": op.get("service"), "values": {},
                                      "result": False}))
        else:
            raise ValueError(f"unsupported op {kind!r}")

    async def _on_publish(self, topic: str, msg: dict[str, Any], latch: bool) -> None:
        c = self.config
        if topic == c.command_topic:
            await self._queue().put(("command", decode_command(msg, c.command_type)))
        elif topic == c.frame_request_topic and c.frame_request_topic:
            await self._queue().put(("frame", None))
        elif topic == c.estop_topic:
            if msg.get("data") is True:
                self.backend.stop()
                self.n_stops += 1
                self._say("e-stop received")
        else:
            text = self._publish_op(topic, msg)
            if latch:
                self._latched[topic] = text
            await self._broadcast(topic, text)

    async def _broadcast(self, topic: str, text: str) -> None:
        from websockets.exceptions import ConnectionClosed

        for ws in list(self._subs.get(topic, {})):
            try:
                await ws.send(text)
            except ConnectionClosed:
                self._subs[topic].pop(ws, None)

    # ------------------------------------------------------------------ the simulator
    def _queue(self) -> asyncio.Queue:
        if self._jobs is None:
            self._jobs = asyncio.Queue()
            asyncio.get_running_loop().create_task(self._worker())
        return self._jobs

    async def _worker(self) -> None:
        loop = asyncio.get_running_loop()
        c = self.config
        while True:
            kind, payload = await self._queue().get()
            if kind == "command":
                text = await loop.run_in_executor(self._executor, self._execute, payload)
                truth = self._truth_op()
                self._latched[TRUTH_TOPIC] = truth
                await self._broadcast(TRUTH_TOPIC, truth)
                await self._broadcast(c.ack_topic, text)
            if kind == "frame" or (kind == "command" and not c.frame_request_topic):
                text = await loop.run_in_executor(self._executor, self._render)
                await self._broadcast(c.image_topic, text)

    def _execute(self, command: Any) -> str:
        """Run one command on the worker thread; the acknowledgement's publish op."""
        status = AckStatus.FAULT
        if self._fault is None:
            try:
                self.backend.command(command.translate_mm, command.rotate_deg)
                status = AckStatus.DONE
                self.n_commands += 1
            except ValueError as exc:
                status = AckStatus.REJECTED
                self._say(f"command {command.seq} rejected: {exc}")
            except BackendError as exc:
                self._fault = str(exc)
                self._say(f"command {command.seq} failed, every later one will too: {exc}")
        insertion = float(getattr(self.world, "insertion_mm", 0.0))
        return self._publish_op(self.config.ack_topic,
                                encode_ack(Ack(command.seq, status, insertion)))

    def _render(self) -> str:
        frame = self.backend.frame()
        self.n_frames += 1
        return self._publish_op(self.config.image_topic, encode_image(
            frame.image, self.config.image_encoding, stamp=frame.t_s))

    def close(self) -> None:
        self._executor.shutdown(wait=True)


async def _serve(bridge: SimBridge, host: str, port: int, banner: str) -> None:
    from websockets.asyncio.server import serve

    # No per-message deflate: a 512 x 512 float frame is noise to zlib, and deflating it costs
    # more time than the loopback saves.
    async with serve(bridge.handler, host, port, compression=None,
                     max_size=64 * 2**20) as server:
        bound = server.sockets[0].getsockname()[1]
        print(f"{banner} on ws://{host}:{bound}", flush=True)
        await server.serve_forever()


def _run(args: argparse.Namespace) -> int:
    from vp3d.cli.phantom_cmd import resolve_phantom

    if not 0 <= args.port <= 65535:
        raise InputError(f"must be in 0..65535 (0: any free port), got {args.port}",
                         field="--port")
    if args.task is None and args.phantom is None:
        raise InputError("give --task K or --phantom P (or both)", field="--task")
    config = load_ros_config(args.config) if args.config else RosConfig()
    phantom = resolve_phantom(args.phantom or "default")
    task, view = phantom.task_view(args.task)
    camera = phantom.camera(view)

    from vp3d.sim import KinematicWorld, SimBackend, Simulator

    world = (KinematicWorld if args.kinematic else Simulator)(phantom, args.task, seed=args.seed)
    setup = 0
    if task is not None:
        from vp3d.cli.harness import HarnessConfig, advance_into_view

        setup = advance_into_view(world, phantom, task.target, HarnessConfig())
    bridge = SimBridge(SimBackend(world, seed=args.seed), world, camera, config,
                       setup_commands=setup)
    what = "kinematic world" if args.kinematic else "simulator"
    banner = (f"vp3d serve-sim: {what}, {phantom.name}"
              f"{f' task {args.task}' if task else ''}, view {view}")
    try:
        asyncio.run(_serve(bridge, args.host, args.port, banner))
    except OSError as exc:
        raise InputError(f"cannot listen on {args.host}:{args.port}: {exc.strerror or exc}",
                         field="--port") from None
    finally:
        bridge.close()
        world.close()
    return 0


def bench_ros(n_commands: int = 50, n_frames: int = 20) -> dict[str, dict[str, object]]:
    """Loopback timings of the ROS backend against ``vp3d serve-sim --kinematic`` (task 2) in a
    subprocess: ``ros_command_roundtrip_ms`` (median command -> acknowledgement, 2 mm and 5
    degrees back and forth; the kinematic world executes in microseconds),
    ``ros_frame_ms`` (median ``frame()``: request, render 512 x 512, 32FC1 encode, transfer,
    decode), and, in this process, ``ros_frame_encode_ms`` / ``ros_frame_decode_ms`` (median
    32FC1 JSON encode and decode of one 512 x 512 float32 frame)."""
    import re
    import statistics
    import subprocess
    import time

    import numpy as np

    from vp3d.backends.messages import decode_image
    from vp3d.backends.ros import RosBackend

    proc = subprocess.Popen([sys.executable, "-m", "vp3d.cli.main", "serve-sim", "--task", "2",
                             "--kinematic", "--port", "0"], stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True)
    try:
        url = next(m.group(1) for line in proc.stdout
                   if (m := re.search(r"serve-sim: .* on (ws://\S+)\s*$", line)))
        backend = RosBackend(url, RosConfig())
        try:
            backend.frame()                           # warm-up: builds the renderer
            command_s, frame_s = [], []
            for i in range(n_commands):
                t0 = time.perf_counter()
                backend.command(2.0 if i % 2 == 0 else -2.0, 5.0)
                command_s.append(time.perf_counter() - t0)
            for _ in range(n_frames):
                t0 = time.perf_counter()
                backend.frame()
                frame_s.append(time.perf_counter() - t0)
        finally:
            backend.close()
    finally:
        proc.kill()
        proc.wait()
        proc.stdout.close()
    image = np.random.default_rng(0).random((512, 512), dtype=np.float32)
    encode_s, decode_s = [], []
    for _ in range(n_frames):
        t0 = time.perf_counter()
        text = json.dumps({"op": "publish", "topic": "/t", "msg": encode_image(image)})
        t1 = time.perf_counter()
        decode_image(json.loads(text)["msg"])
        encode_s.append(t1 - t0)
        decode_s.append(time.perf_counter() - t1)

    def ms(values: list[float]) -> dict[str, object]:
        return {"value": round(1000 * statistics.median(values), 3), "unit": "ms"}

    return {"ros_command_roundtrip_ms": ms(command_s), "ros_frame_ms": ms(frame_s),
            "ros_frame_encode_ms": ms(encode_s), "ros_frame_decode_ms": ms(decode_s)}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("serve-sim", help="the simulator behind the hardware protocol "
                       "(a minimal rosbridge v2 server)")
    p.add_argument("--task", type=int, help="task number (the task's C-arm view)")
    p.add_argument("--phantom", help="phantom folder or 'default' (default: default)")
    p.add_argument("--port", type=int, required=True, help="TCP port (0: any free port; the "
                   "bound one is printed)")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on")
    p.add_argument("--seed", type=int, default=0, help="simulator seed")
    p.add_argument("--kinematic", action="store_true",
                   help="the fast kinematic fake instead of the PyBullet simulator")
    p.add_argument("--config", help="RosConfig JSON (topics, message types, encodings)")
    p.set_defaults(run=_run)

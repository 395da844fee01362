"""The pilot's ``Robot`` and ``Imager`` over ROS, through a rosbridge v2 server (roslibpy).

:class:`RosBackend` sends each command with a sequence number and returns when the robot
acknowledges that number; a *watchdog* stops the robot (e-stop topic) and raises
:class:`~vp3d.interfaces.BackendError` when no acknowledgement comes within
``RosConfig.watchdog_s``, or at once when the connection drops. Speed and travel limits are
checked before anything is sent. Frames come from the image topic, decoded to float32, with the
camera calibration from a file or a latched topic. Topics, message types and the handshake are
in docs/hardware.md.

The network sits behind a small :class:`Transport` (publish, subscribe, a disconnect callback,
close) so the backend's logic is tested with a fake; :class:`RoslibpyTransport` is the real one,
on roslibpy's asyncio transport: one background event-loop thread per process, started by the
first open transport and joined when the last one closes, so nothing is left running.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from typing import Any, Protocol
from urllib.parse import urlsplit

from vp3d.backends.messages import (
    Ack,
    AckStatus,
    Command,
    MessageError,
    decode_ack,
    decode_calibration,
    decode_image,
    encode_command,
    load_calibration,
)
from vp3d.backends.ros_config import RosConfig
from vp3d.geometry import Camera
from vp3d.interfaces import BackendError, Frame

__all__ = ["RosBackend", "RoslibpyTransport", "Transport", "parse_ws_url"]

_DEFAULT = RosConfig()
Callback = Callable[[dict[str, Any]], None]


class Transport(Protocol):
    """What the backend needs of a rosbridge connection. Callbacks may run on another thread."""

    def advertise(self, topic: str, msg_type: str) -> None: ...

    def publish(self, topic: str, msg_type: str, msg: dict[str, Any]) -> None: ...

    def subscribe(self, topic: str, msg_type: str, callback: Callback,
                  queue_length: int = 0) -> None: ...

    def on_disconnect(self, callback: Callable[[], None]) -> None: ...

    def close(self) -> None: ...


def parse_ws_url(url: str) -> tuple[str, int, bool]:
    """(host, port, secure) of ``ws://HOST:PORT`` or ``wss://HOST:PORT``; ValueError else."""
    parts = urlsplit(url)
    try:
        port = parts.port
    except ValueError:
        port = None
    if parts.scheme not in ("ws", "wss") or not parts.hostname or port is None:
        raise ValueError(f"backend URL must look like ws://HOST:PORT, got {url!r}")
    return parts.hostname, port, parts.scheme == "wss"


_LOOP_LOCK = threading.Lock()
_OPEN_TRANSPORTS = 0


class RoslibpyTransport:
    """A rosbridge connection through roslibpy's asyncio transport. Connecting takes at most
    ``connect_timeout_s`` (BackendError after); a dropped connection is not re-made (the
    backend reports it). :meth:`close` is safe twice and joins roslibpy's loop thread once no
    other transport of this process is open."""

    def __init__(self, url: str, connect_timeout_s: float):
        global _OPEN_TRANSPORTS
        host, port, secure = parse_ws_url(url)
        try:
            import roslibpy
            from roslibpy.core import RosTimeoutError
        except ImportError:
            raise BackendError("the ROS backend needs roslibpy (pip install roslibpy)") from None
        self._url, self._closed, self._ros, self._roslibpy = url, False, None, roslibpy
        self._topics: dict[str, Any] = {}
        self._callbacks: list[Callable[[], None]] = []
        self._gone = threading.Event()
        with _LOOP_LOCK:
            _OPEN_TRANSPORTS += 1
        try:
            self._ros = roslibpy.Ros(host, port, is_secure=secure, transport="asyncio")
            self._ros.run(timeout=connect_timeout_s)
        except RosTimeoutError:
            self.close()
            raise BackendError(f"cannot connect to {url} within {connect_timeout_s:g} s "
                               "(is a rosbridge server running there?)") from None
        except RuntimeError as exc:     # txaio already bound to Twisted in this process
            self.close()
            raise BackendError(f"cannot start roslibpy's asyncio transport: {exc}") from None
        except BaseException:
            self.close()
            raise
        self._ros.factory.maxRetries = 0    # a robot must not silently reconnect mid-procedure
        self._ros.on("close", self._on_close)

    def _on_close(self, _proto: object) -> None:
        # roslibpy emits "close" before it would schedule a reconnect; stand it down quietly
        # (maxRetries=0 alone makes it log a warning first).
        self._ros.factory._stop = True
        self._gone.set()
        for callback in list(self._callbacks):
            callback()

    def _topic(self, topic: str, msg_type: str, **kwargs: Any) -> Any:
        if topic not in self._topics:
            self._topics[topic] = self._roslibpy.Topic(self._ros, topic, msg_type,
                                                       reconnect_on_close=False, **kwargs)
        return self._topics[topic]

    def advertise(self, topic: str, msg_type: str) -> None:
        self._topic(topic, msg_type).advertise()

    def publish(self, topic: str, msg_type: str, msg: dict[str, Any]) -> None:
        self._topic(topic, msg_type).publish(self._roslibpy.Message(msg))

    def subscribe(self, topic: str, msg_type: str, callback: Callback,
                  queue_length: int = 0) -> None:
        self._topic(topic, msg_type, queue_length=queue_length).subscribe(callback)

    def on_disconnect(self, callback: Callable[[], None]) -> None:
        self._callbacks.append(callback)

    def close(self) -> None:
        global _OPEN_TRANSPORTS
        if self._closed:
            return
        self._closed = True
        self._callbacks.clear()
        ros = self._ros
        if ros is not None:
            ros.factory.maxRetries, ros.factory._stop = 0, True    # no reconnect after this
        if ros is not None and ros.is_connected:
            try:
                ros.close(timeout=1.0)
                self._gone.wait(1.0)    # let the close handshake finish before the loop stops
            except self._roslibpy.core.RosTimeoutError:
                pass
        with _LOOP_LOCK:
            _OPEN_TRANSPORTS -= 1
            last = _OPEN_TRANSPORTS == 0
        if last and ros is not None:
            ros.factory.manager.terminate()


class RosBackend:
    """``Robot`` and ``Imager`` over a rosbridge server at ``url`` (``ws://HOST:PORT``).

    Contract:

    * Construction connects (``transport`` replaces the roslibpy connection, for tests),
      subscribes to the acknowledgement, image and (without ``calibration_file``) camera
      topics, and waits up to ``connect_timeout_s`` for the calibration; BackendError if any
      of it fails (nothing is left open).
    * :meth:`command` raises ValueError, sending nothing, for NaN/inf, a command over
      ``max_translate_mm`` / ``max_rotate_deg``, or one that would take the insertion outside
      ``[0, max_travel_mm]``: the robot's own insertion as its last acknowledgement reported
      it (before the first one, the per-command limit only: the wire may already be in, from
      the operator's setup, and a first pull-back is legitimate). Otherwise it publishes the
      command with the next sequence number and returns when the robot acknowledges that number
      as done. A REJECTED acknowledgement raises ValueError (nothing moved); FAULT or STOPPED
      raise BackendError.
      No acknowledgement within ``watchdog_s``, or a dropped connection, sends the e-stop and
      raises BackendError; the robot's state is then unknown, so every later command raises
      BackendError too (close and reconnect).
    * :meth:`frame` asks for a frame (``frame_request_topic``; with none, it takes the first
      frame the imager streams after the last acknowledged command or the last frame) and
      returns it within ``frame_timeout_s`` or raises BackendError.
    * :meth:`stop` publishes the e-stop; :meth:`close` is safe twice and stops the
      connection's thread; afterwards every other call raises BackendError.
    """

    def __init__(self, url: str, config: RosConfig = _DEFAULT, *,
                 transport: Transport | None = None):
        self.url, self.config = url, config
        self._cond = threading.Condition()
        self._awaiting: int | None = None
        self._ack: Ack | None = None
        self._seq = 0
        self._insertion_mm = 0.0
        self._robot_insertion_mm: float | None = None
        self._fault: str | None = None
        self._lost = False
        self._closed = False
        self._n_images, self._image_msg, self._stream_mark = 0, None, 0
        self._bad: str | None = None
        self._camera: Camera | None = (load_calibration(config.calibration_file)
                                       if config.calibration_file else None)
        self._transport = transport if transport is not None else RoslibpyTransport(
            url, config.connect_timeout_s)
        try:
            t = self._transport
            t.on_disconnect(self._on_disconnect)
            # Advertised up front: a ROS 2 bridge may drop what is published on a publisher
            # it has only just created, and the e-stop must not be the first message.
            t.advertise(config.command_topic, config.command_type)
            t.advertise(config.estop_topic, "std_msgs/Bool")
            if config.frame_request_topic:
                t.advertise(config.frame_request_topic, "std_msgs/Empty")
            t.subscribe(config.ack_topic, "std_msgs/Float64MultiArray", self._on_ack)
            t.subscribe(config.image_topic, config.image_type, self._on_image, queue_length=1)
            if self._camera is None:
                t.subscribe(config.camera_topic, "std_msgs/String", self._on_camera)
                self._wait(lambda: self._camera is not None, config.connect_timeout_s,
                           f"no camera calibration on {config.camera_topic} within "
                           f"{config.connect_timeout_s:g} s")
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------------ callbacks (any thread)
    def _on_ack(self, msg: dict[str, Any]) -> None:
        try:
            ack = decode_ack(msg)
        except MessageError as exc:
            with self._cond:
                self._bad = f"malformed acknowledgement on {self.config.ack_topic}: {exc}"
            return
        with self._cond:
            if ack.seq == self._awaiting:
                self._ack = ack
                self._cond.notify_all()

    def _on_image(self, msg: dict[str, Any]) -> None:
        with self._cond:           # decoded in frame(), off the connection's thread
            self._image_msg = msg
            self._n_images += 1
            self._cond.notify_all()

    def _on_camera(self, msg: dict[str, Any]) -> None:
        try:
            camera = decode_calibration(msg)
        except MessageError as exc:
            with self._cond:
                self._bad = f"malformed calibration on {self.config.camera_topic}: {exc}"
            return
        with self._cond:
            self._camera = camera
            self._cond.notify_all()

    def _on_disconnect(self) -> None:
        with self._cond:
            self._lost = True
            self._cond.notify_all()

    # ------------------------------------------------------------------ Robot
    def command(self, translate_mm: float, rotate_deg: float) -> None:
        """Execute one command (advance > 0, retract < 0, roll in degrees); see the class
        contract for ValueError and BackendError."""
        self._check_open()
        if self._fault:
            raise BackendError(f"{self._fault}; the robot's state is unknown: close and "
                               "reconnect")
        mm, deg = self._check_limits(translate_mm, rotate_deg)
        c = self.config
        with self._cond:
            self._seq += 1
            seq = self._awaiting = self._seq
            self._ack = None
        self._transport.publish(c.command_topic, c.command_type, encode_command(
            Command(seq, mm, deg, c.translate_speed_mm_s, c.rotate_speed_deg_s), c.command_type,
            stamp=time.time()))
        with self._cond:
            self._cond.wait_for(lambda: self._ack is not None or self._lost, c.watchdog_s)
            ack, self._awaiting = self._ack, None
            self._stream_mark = self._n_images
        if ack is None:
            why = (f"connection to {self.url} lost while waiting for command {seq}"
                   if self._lost else
                   f"no acknowledgement of command {seq} on {c.ack_topic} within the "
                   f"{c.watchdog_s:g} s watchdog")
            self._fault = why
            self._send_estop()
            raise BackendError(f"{why}; e-stop sent")
        if ack.status in (AckStatus.DONE, AckStatus.REJECTED):
            self._robot_insertion_mm = float(ack.insertion_mm)
        if ack.status == AckStatus.REJECTED:
            raise ValueError(f"the robot rejected command {seq} ({mm} mm, {deg} deg); "
                             "nothing moved")
        if ack.status != AckStatus.DONE:
            self._fault = f"the robot reported {ack.status.name} for command {seq}"
            raise BackendError(self._fault)
        self._insertion_mm += mm

    def _check_limits(self, translate_mm: float, rotate_deg: float) -> tuple[float, float]:
        c = self.config
        for name, value, limit in (("translate_mm", translate_mm, c.max_translate_mm),
                                   ("rotate_deg", rotate_deg, c.max_rotate_deg)):
            if (isinstance(value, bool) or not isinstance(value, int | float)
                    or not math.isfinite(value)):
                raise ValueError(f"{name} must be a finite number, got {value!r}")
            if abs(value) > limit:
                raise ValueError(f"{name}={value} exceeds the per-command limit {limit}")
        if self._robot_insertion_mm is not None:
            after = self._robot_insertion_mm + float(translate_mm)
            if not 0.0 <= after <= c.max_travel_mm:
                raise ValueError(f"translate_mm={translate_mm} would take the insertion to "
                                 f"{after:.1f} mm, outside [0, {c.max_travel_mm:g}] mm")
        return float(translate_mm), float(rotate_deg)

    def stop(self) -> None:
        """Publish the e-stop (std_msgs/Bool true); BackendError if closed or disconnected."""
        self._check_open()
        if not self._send_estop():
            raise BackendError(f"could not send the e-stop to {self.url}: connection lost")

    def _send_estop(self) -> bool:
        if self._lost:
            return False
        try:
            self._transport.publish(self.config.estop_topic, "std_msgs/Bool", {"data": True})
        except Exception:     # noqa: BLE001 -- the e-stop is best effort on a failing link
            return False
        return True

    def close(self) -> None:
        """Release the connection and its thread; safe to call twice."""
        if self._closed:
            return
        self._closed = True
        transport = getattr(self, "_transport", None)
        if transport is not None:
            transport.close()

    def __enter__(self) -> RosBackend:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ Imager
    def frame(self) -> Frame:
        """The next frame (see the class contract), decoded to float32, with the current
        calibration; BackendError on a timeout, a bad message or a size mismatch."""
        self._check_open()
        c = self.config
        with self._cond:
            mark = self._n_images if c.frame_request_topic else self._stream_mark
        if c.frame_request_topic:
            self._transport.publish(c.frame_request_topic, "std_msgs/Empty", {})
        self._wait(lambda: self._n_images > mark, c.frame_timeout_s,
                   f"no frame on {c.image_topic} within {c.frame_timeout_s:g} s")
        with self._cond:
            msg, camera = self._image_msg, self._camera
            self._stream_mark = self._n_images
        try:
            image, t_s = decode_image(msg)
        except MessageError as exc:
            raise BackendError(f"bad frame on {c.image_topic}: {exc}") from None
        assert camera is not None
        if (image.shape[1], image.shape[0]) != camera.size_px:
            raise BackendError(f"frame on {c.image_topic} is {image.shape[1]}x{image.shape[0]} "
                               f"px but the calibration says {camera.size_px[0]}x"
                               f"{camera.size_px[1]}")
        return Frame(image=image, camera=camera, t_s=t_s)

    # ------------------------------------------------------------------ bookkeeping
    @property
    def insertion_mm(self) -> float:
        """The commanded insertion: the sum of all acknowledged translations (mm)."""
        return self._insertion_mm

    @property
    def robot_insertion_mm(self) -> float | None:
        """The robot's own insertion from its last acknowledgement (mm); None before one."""
        return self._robot_insertion_mm

    @property
    def camera(self) -> Camera | None:
        """The current calibration (None until one arrived)."""
        return self._camera

    @property
    def closed(self) -> bool:
        return self._closed

    def _check_open(self) -> None:
        if self._closed:
            raise BackendError(f"the ROS backend for {self.url} is closed")
        if self._lost:
            raise BackendError(f"connection to {self.url} lost")

    def _wait(self, ready: Callable[[], bool], timeout_s: float, why: str) -> None:
        with self._cond:
            ok = self._cond.wait_for(lambda: ready() or self._lost, timeout_s)
            if self._lost:
                raise BackendError(f"connection to {self.url} lost")
            if not ok:
                raise BackendError(why + (f" ({self._bad})" if self._bad else ""))

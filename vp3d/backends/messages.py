"""Pure encode/decode of the ROS messages the hardware backend exchanges, in the JSON form
rosbridge sends and receives (``uint8[]`` fields as base64 strings).

* sensor_msgs/Image (32FC1, mono16/16UC1, mono8/8UC1) and sensor_msgs/CompressedImage (PNG,
  JPEG, through OpenCV) <-> float32 images in ``[0, 1]`` for the integer encodings (the value
  divided by the type's maximum) and unchanged for 32FC1;
* the robot command (std_msgs/Float64MultiArray ``[seq, translate_mm, rotate_deg,
  translate_speed_mm_s, rotate_speed_deg_s]``, or geometry_msgs/TwistStamped with the sequence
  number in ``header.frame_id``), its acknowledgement (Float64MultiArray ``[seq, status,
  insertion_mm]``) and the e-stop (std_msgs/Bool);
* the camera calibration: the JSON form of :class:`~vp3d.geometry.Camera` (``K``,
  ``world_to_cam``, ``size_px``, ``ct_to_world``), as a file or inside a std_msgs/String.

Headers are written ROS 2 style (``stamp: {sec, nanosec}``) and read in either style (ROS 1
``{secs, nsecs}`` too). A malformed message raises :class:`MessageError`.
"""

from __future__ import annotations

import base64
import binascii
import json
import math
from dataclasses import dataclass
from enum import IntEnum
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from vp3d.errors import InputError
from vp3d.geometry import Camera
from vp3d.jsonfile import read_json

__all__ = ["Ack", "AckStatus", "Command", "MessageError", "camera_from_json", "camera_to_json",
           "decode_ack", "decode_calibration", "decode_command", "decode_image",
           "encode_ack", "encode_calibration", "encode_command", "encode_image",
           "header", "load_calibration", "stamp_s"]

# Raw encodings: numpy dtype (little endian) and the value that maps to 1.0 (None: unscaled).
_RAW = {"32FC1": (np.dtype("<f4"), None), "mono16": (np.dtype("<u2"), 65535.0),
        "16UC1": (np.dtype("<u2"), 65535.0), "mono8": (np.dtype("u1"), 255.0),
        "8UC1": (np.dtype("u1"), 255.0)}
_COMPRESSED = {"png": ".png", "jpeg": ".jpg"}
_SEQ_PREFIX = "vp3d_seq:"


class MessageError(ValueError):
    """A ROS message that does not have the expected form."""


class AckStatus(IntEnum):
    """What the robot reports for a command: done; refused before moving (bad values);
    a device fault (state unknown); aborted by the e-stop."""

    DONE = 0
    REJECTED = 1
    FAULT = 2
    STOPPED = 3


@dataclass(frozen=True)
class Command:
    """One robot command with its sequence number and the speed caps to execute it at."""

    seq: int
    translate_mm: float
    rotate_deg: float
    translate_speed_mm_s: float
    rotate_speed_deg_s: float


@dataclass(frozen=True)
class Ack:
    """The robot's acknowledgement of command ``seq``; ``insertion_mm`` as the robot counts it."""

    seq: int
    status: AckStatus
    insertion_mm: float


def _b64(data: bytes) -> str:
    return base64.b64encode(data).decode("ascii")


def _unb64(text: Any, what: str) -> bytes:
    if isinstance(text, list):          # some bridges send uint8[] as a list of ints
        return bytes(text)
    if not isinstance(text, str):
        raise MessageError(f"{what}: data must be a base64 string")
    try:
        return base64.b64decode(text, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise MessageError(f"{what}: data is not valid base64 ({exc})") from None


def header(stamp_s: float, frame_id: str = "") -> dict[str, Any]:
    """A std_msgs/Header (ROS 2 style) stamped ``stamp_s`` seconds."""
    sec, nanosec = divmod(int(round(float(stamp_s) * 1e9)), 10**9)
    return {"stamp": {"sec": sec, "nanosec": nanosec}, "frame_id": frame_id}


def stamp_s(msg_header: Any) -> float:
    """Seconds of a header's stamp, ROS 2 (sec, nanosec) or ROS 1 (secs, nsecs); 0 if absent."""
    stamp = msg_header.get("stamp", {}) if isinstance(msg_header, dict) else {}
    sec = stamp.get("sec", stamp.get("secs", 0))
    nsec = stamp.get("nanosec", stamp.get("nsecs", 0))
    try:
        return float(sec) + float(nsec) * 1e-9
    except (TypeError, ValueError):
        raise MessageError(f"header.stamp must hold numbers, got {stamp!r}") from None


# ---------------------------------------------------------------------------- images
def encode_image(image: NDArray, encoding: str = "32FC1", stamp: float = 0.0,
                 frame_id: str = "carm") -> dict[str, Any]:
    """sensor_msgs/Image (raw ``encoding``: 32FC1, mono16, 16UC1, mono8, 8UC1) or
    sensor_msgs/CompressedImage (``encoding`` png: 16 bit, jpeg: 8 bit) of a float image;
    integer encodings clip the image to [0, 1] and scale it to the type's range."""
    img = np.asarray(image, dtype=np.float32)
    if img.ndim != 2 or img.size == 0:
        raise ValueError(f"image must be a non-empty (H, W) array, got shape {img.shape}")
    h, w = img.shape
    if encoding in _COMPRESSED:
        import cv2  # lazily: only compressed images need OpenCV

        bits = np.uint16 if encoding == "png" else np.uint8
        scaled = np.round(np.clip(img, 0, 1) * np.iinfo(bits).max).astype(bits)
        ok, buf = cv2.imencode(_COMPRESSED[encoding], scaled)
        if not ok:
            raise ValueError(f"OpenCV could not encode a {encoding} image")
        return {"header": header(stamp, frame_id), "format": encoding, "data": _b64(buf.tobytes())}
    if encoding not in _RAW:
        raise ValueError(f"unknown image encoding {encoding!r} (known: "
                         f"{', '.join([*_RAW, *_COMPRESSED])})")
    dtype, full = _RAW[encoding]
    data = img if full is None else np.round(np.clip(img, 0, 1) * full)
    raw = np.ascontiguousarray(data.astype(dtype)).tobytes()
    return {"header": header(stamp, frame_id), "height": h, "width": w, "encoding": encoding,
            "is_bigendian": 0, "step": w * dtype.itemsize, "data": _b64(raw)}


def decode_image(msg: dict[str, Any]) -> tuple[NDArray[np.float32], float]:
    """(image float32 (H, W), stamp in s) of a sensor_msgs/Image or CompressedImage message
    (told apart by ``format`` vs ``encoding``); MessageError for anything malformed."""
    if not isinstance(msg, dict):
        raise MessageError("image message must be a JSON object")
    t = stamp_s(msg.get("header", {}))
    if "format" in msg and "encoding" not in msg:
        return _decode_compressed(msg), t
    try:
        h, w, step = int(msg["height"]), int(msg["width"]), int(msg["step"])
        encoding = str(msg["encoding"])
    except (KeyError, TypeError, ValueError) as exc:
        raise MessageError(f"sensor_msgs/Image needs height, width, step, encoding ({exc})") \
            from None
    if encoding not in _RAW:
        raise MessageError(f"unsupported image encoding {encoding!r} "
                           f"(supported: {', '.join(_RAW)})")
    dtype, full = _RAW[encoding]
    if msg.get("is_bigendian"):
        dtype = dtype.newbyteorder(">")
    row = w * dtype.itemsize
    data = _unb64(msg.get("data"), "sensor_msgs/Image")
    if h <= 0 or w <= 0 or step < row or len(data) < h * step:
        raise MessageError(f"sensor_msgs/Image of {h}x{w} {encoding} with step {step} needs "
                           f"{h * step} bytes, got {len(data)}")
    rows = np.frombuffer(data, np.uint8, count=h * step).reshape(h, step)[:, :row]
    img = np.ascontiguousarray(rows).view(dtype).reshape(h, w).astype(np.float32)
    return (img if full is None else img / np.float32(full)), t


def _decode_compressed(msg: dict[str, Any]) -> NDArray[np.float32]:
    import cv2

    fmt = str(msg.get("format", "")).lower()
    data = np.frombuffer(_unb64(msg.get("data"), "sensor_msgs/CompressedImage"), np.uint8)
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if img is None:
        raise MessageError(f"sensor_msgs/CompressedImage ({fmt or 'no format'}) could not be "
                           "decoded")
    if img.ndim == 3:                   # a colour JPEG/PNG of a grey frame: take one channel
        img = img[:, :, 0]
    if img.dtype not in (np.uint8, np.uint16):
        raise MessageError(f"sensor_msgs/CompressedImage has unsupported depth {img.dtype}")
    return img.astype(np.float32) / np.float32(np.iinfo(img.dtype).max)


# ---------------------------------------------------------------------------- commands
def _multiarray(values: list[float], label: str) -> dict[str, Any]:
    return {"layout": {"dim": [{"label": label, "size": len(values), "stride": len(values)}],
                       "data_offset": 0}, "data": [float(v) for v in values]}


def _numbers(msg: Any, n: int, what: str) -> list[float]:
    data = msg.get("data") if isinstance(msg, dict) else None
    if not isinstance(data, list) or len(data) < n:
        raise MessageError(f"{what} must be a Float64MultiArray with at least {n} values")
    try:
        values = [float(v) for v in data[:n]]
    except (TypeError, ValueError):
        raise MessageError(f"{what} must hold numbers, got {data[:n]!r}") from None
    if not all(math.isfinite(v) for v in values):
        raise MessageError(f"{what} must hold finite numbers, got {values!r}")
    return values


def _seq(value: float, what: str) -> int:
    if value != int(value) or value < 0:
        raise MessageError(f"{what}: sequence number must be a non-negative integer, got {value}")
    return int(value)


def encode_command(command: Command, msg_type: str = "std_msgs/Float64MultiArray",
                   stamp: float = 0.0) -> dict[str, Any]:
    """The command as ``msg_type`` (std_msgs/Float64MultiArray or geometry_msgs/TwistStamped:
    linear.x mm, angular.x degrees, linear.y / angular.y the speed caps)."""
    c = command
    if msg_type == "std_msgs/Float64MultiArray":
        return _multiarray([c.seq, c.translate_mm, c.rotate_deg, c.translate_speed_mm_s,
                            c.rotate_speed_deg_s],
                           "seq,translate_mm,rotate_deg,translate_speed_mm_s,rotate_speed_deg_s")
    if msg_type == "geometry_msgs/TwistStamped":
        return {"header": header(stamp, f"{_SEQ_PREFIX}{c.seq}"),
                "twist": {"linear": {"x": c.translate_mm, "y": c.translate_speed_mm_s, "z": 0.0},
                          "angular": {"x": c.rotate_deg, "y": c.rotate_speed_deg_s, "z": 0.0}}}
    raise ValueError(f"unknown command message type {msg_type!r}")


def decode_command(msg: dict[str, Any],
                   msg_type: str = "std_msgs/Float64MultiArray") -> Command:
    """The :class:`Command` in a message written by :func:`encode_command`."""
    if msg_type == "std_msgs/Float64MultiArray":
        seq, mm, deg, v_mm, v_deg = _numbers(msg, 5, "command")
        return Command(_seq(seq, "command"), mm, deg, v_mm, v_deg)
    if msg_type == "geometry_msgs/TwistStamped":
        try:
            frame_id = msg["header"]["frame_id"]
            lin, ang = msg["twist"]["linear"], msg["twist"]["angular"]
            values = [float(lin["x"]), float(ang["x"]), float(lin["y"]), float(ang["y"])]
            if not str(frame_id).startswith(_SEQ_PREFIX):
                raise ValueError(f"header.frame_id {frame_id!r} has no {_SEQ_PREFIX}N")
            seq = _seq(float(str(frame_id)[len(_SEQ_PREFIX):]), "command")
        except (KeyError, TypeError, ValueError) as exc:
            raise MessageError(f"malformed TwistStamped command ({exc})") from None
        if not all(math.isfinite(v) for v in values):
            raise MessageError(f"command must hold finite numbers, got {values!r}")
        return Command(seq, *values)
    raise ValueError(f"unknown command message type {msg_type!r}")


def encode_ack(ack: Ack) -> dict[str, Any]:
    """std_msgs/Float64MultiArray ``[seq, status, insertion_mm]``."""
    return _multiarray([ack.seq, int(ack.status), ack.insertion_mm], "seq,status,insertion_mm")


def decode_ack(msg: dict[str, Any]) -> Ack:
    """The :class:`Ack` in a message written by :func:`encode_ack`."""
    seq, status, insertion = _numbers(msg, 3, "acknowledgement")
    try:
        code = AckStatus(int(status))
    except ValueError:
        raise MessageError(f"acknowledgement: unknown status {status}") from None
    return Ack(_seq(seq, "acknowledgement"), code, insertion)


# ---------------------------------------------------------------------------- calibration
def camera_to_json(camera: Camera) -> dict[str, Any]:
    """The calibration file's JSON object of ``camera``."""
    return {"K": camera.K.tolist(), "world_to_cam": camera.world_to_cam.tolist(),
            "size_px": list(camera.size_px), "ct_to_world": camera.ct_to_world.tolist()}


def camera_from_json(doc: Any, file: str | Path | None = None) -> Camera:
    """The :class:`Camera` of a calibration JSON object (``ct_to_world`` optional, identity);
    InputError naming ``file`` and the field for anything missing or malformed."""
    if not isinstance(doc, dict):
        raise InputError("calibration must be a JSON object", file=file)
    missing = [k for k in ("K", "world_to_cam", "size_px") if k not in doc]
    if missing:
        raise InputError("missing", file=file, field=missing[0])
    unknown = sorted(set(doc) - {"K", "world_to_cam", "size_px", "ct_to_world"})
    if unknown:
        raise InputError("unknown key (known: K, world_to_cam, size_px, ct_to_world)",
                         file=file, field=unknown[0])
    size = doc["size_px"]
    if (not isinstance(size, list) or len(size) != 2
            or not all(isinstance(s, int) and not isinstance(s, bool) for s in size)):
        raise InputError(f"must be [width, height] integers, got {size!r}", file=file,
                         field="size_px")
    arrays = {}
    for key in ("K", "world_to_cam", "ct_to_world"):
        if key in doc:
            try:
                arrays[key] = np.array(doc[key], dtype=np.float64)
            except (TypeError, ValueError):
                raise InputError("must be a matrix of numbers", file=file, field=key) from None
    try:
        return Camera(size_px=(size[0], size[1]), **arrays)
    except InputError as exc:
        raise exc.at(file=file) from None


def load_calibration(path: str | Path) -> Camera:
    """The :class:`Camera` in a calibration JSON file (see :func:`camera_from_json`)."""
    return camera_from_json(read_json(path), file=path)


def encode_calibration(camera: Camera) -> dict[str, Any]:
    """std_msgs/String whose ``data`` is the calibration JSON."""
    return {"data": json.dumps(camera_to_json(camera))}


def decode_calibration(msg: dict[str, Any]) -> Camera:
    """The :class:`Camera` in a std_msgs/String written by :func:`encode_calibration`."""
    data = msg.get("data") if isinstance(msg, dict) else None
    if not isinstance(data, str):
        raise MessageError("calibration message must be a std_msgs/String")
    try:
        return camera_from_json(json.loads(data), file="calibration message")
    except json.JSONDecodeError as exc:
        raise MessageError(f"calibration message is not JSON ({exc.msg})") from None
    except InputError as exc:
        raise MessageError(str(exc)) from None

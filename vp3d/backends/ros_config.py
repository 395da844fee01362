"""Configuration of the ROS (rosbridge) backend: topic names, message types, the watchdog, the
speed and travel limits, and where the camera calibration comes from.

A :class:`RosConfig` is a frozen dataclass validated at construction; :func:`load_ros_config`
reads one from a JSON object whose keys are the field names (every key optional, unknown keys
are an error), and :meth:`RosConfig.to_json` writes it back. Problems raise
:class:`~vp3d.errors.InputError` naming the file and the field.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

from vp3d.errors import InputError
from vp3d.jsonfile import read_json

__all__ = ["COMMAND_TYPES", "IMAGE_ENCODINGS", "IMAGE_TYPES", "RosConfig", "load_ros_config"]

COMMAND_TYPES = ("std_msgs/Float64MultiArray", "geometry_msgs/TwistStamped")
IMAGE_TYPES = ("sensor_msgs/Image", "sensor_msgs/CompressedImage")
# Encodings per image type: raw images carry `encoding`, compressed ones `format`.
IMAGE_ENCODINGS = {"sensor_msgs/Image": ("32FC1", "mono16", "mono8"),
                   "sensor_msgs/CompressedImage": ("png", "jpeg")}

_TOPICS = ("command_topic", "ack_topic", "estop_topic", "image_topic", "camera_topic")


@dataclass(frozen=True)
class RosConfig:
    """How the pilot talks to a robot and a C-arm over rosbridge.

    Topics (``frame_request_topic`` empty: the imager streams frames on its own, see
    docs/hardware.md):

    * ``command_topic`` (``command_type``): one robot command with a sequence number;
    * ``ack_topic`` (std_msgs/Float64MultiArray ``[seq, status, insertion_mm]``): the robot's
      acknowledgement once the command with that sequence number is done (or refused);
    * ``estop_topic`` (std_msgs/Bool, ``true`` = stop now);
    * ``image_topic`` (``image_type`` with ``image_encoding``); ``frame_request_topic``
      (std_msgs/Empty) asks the imager for one frame;
    * ``camera_topic`` (std_msgs/String holding the calibration JSON, latched), used when
      ``calibration_file`` is empty.

    Timing: no acknowledgement within ``watchdog_s`` of sending a command stops the robot and
    fails the command; no frame within ``frame_timeout_s`` fails the frame; connecting (and
    receiving the calibration) must finish within ``connect_timeout_s``.

    Limits, checked before anything is sent: ``|translate_mm| <= max_translate_mm`` and
    ``|rotate_deg| <= max_rotate_deg`` per command; the commanded insertion (the sum of all
    completed translations) stays within ``[0, max_travel_mm]``. ``translate_speed_mm_s`` and
    ``rotate_speed_deg_s`` are the speed caps sent with every command; ``watchdog_s`` must exceed
    the longest command's duration at those speeds.
    """

    command_topic: str = "/vp3d/command"
    command_type: str = "std_msgs/Float64MultiArray"
    ack_topic: str = "/vp3d/command_ack"
    estop_topic: str = "/vp3d/estop"
    image_topic: str = "/vp3d/image"
    image_type: str = "sensor_msgs/Image"
    image_encoding: str = "32FC1"
    frame_request_topic: str = "/vp3d/frame_request"
    camera_topic: str = "/vp3d/camera_calibration"
    calibration_file: str = ""
    watchdog_s: float = 5.0
    frame_timeout_s: float = 5.0
    connect_timeout_s: float = 10.0
    max_translate_mm: float = 20.0
    max_rotate_deg: float = 180.0
    max_travel_mm: float = 1000.0
    translate_speed_mm_s: float = 35.0
    rotate_speed_deg_s: float = 180.0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.type == "str":
                if not isinstance(value, str):
                    raise InputError(f"must be a string, got {value!r}", field=f.name)
            elif (isinstance(value, bool) or not isinstance(value, int | float)
                  or not math.isfinite(value) or value <= 0):
                raise InputError(f"must be a positive finite number, got {value!r}",
                                 field=f.name)
            else:
                object.__setattr__(self, f.name, float(value))
        for name in _TOPICS:
            self._check_topic(name, getattr(self, name))
        if self.frame_request_topic:
            self._check_topic("frame_request_topic", self.frame_request_topic)
        if self.command_type not in COMMAND_TYPES:
            raise InputError(f"must be one of {', '.join(COMMAND_TYPES)}, got "
                             f"{self.command_type!r}", field="command_type")
        if self.image_type not in IMAGE_TYPES:
            raise InputError(f"must be one of {', '.join(IMAGE_TYPES)}, got {self.image_type!r}",
                             field="image_type")
        allowed = IMAGE_ENCODINGS[self.image_type]
        if self.image_encoding not in allowed:
            raise InputError(f"must be one of {', '.join(allowed)} for {self.image_type}, got "
                             f"{self.image_encoding!r}", field="image_encoding")
        if self.max_translate_mm > self.max_travel_mm:
            raise InputError(f"must not exceed max_travel_mm ({self.max_travel_mm}), got "
                             f"{self.max_translate_mm}", field="max_translate_mm")
        if self.watchdog_s <= self.longest_command_s:
            raise InputError(f"must exceed the longest command's duration "
                             f"({self.longest_command_s:.2f} s at the configured speeds), got "
                             f"{self.watchdog_s}", field="watchdog_s")

    @staticmethod
    def _check_topic(name: str, topic: str) -> None:
        if not topic.startswith("/") or any(c.isspace() for c in topic) or len(topic) < 2:
            raise InputError(f"must be a ROS topic name like /vp3d/command, got {topic!r}",
                             field=name)

    @property
    def longest_command_s(self) -> float:
        """Duration (s) of the largest allowed command at the configured speed caps."""
        return max(self.max_translate_mm / self.translate_speed_mm_s,
                   self.max_rotate_deg / self.rotate_speed_deg_s)

    def to_json(self) -> dict[str, Any]:
        """The JSON object :func:`load_ros_config` reads."""
        return asdict(self)

    @classmethod
    def from_json(cls, doc: Any, file: str | Path | None = None) -> RosConfig:
        """A config from a parsed JSON object (keys: field names, all optional); InputError
        for a non-object, an unknown key or a bad value, naming ``file`` and the field."""
        if not isinstance(doc, dict):
            raise InputError("must hold a JSON object", file=file)
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(doc) - known)
        if unknown:
            raise InputError(f"unknown key (known: {', '.join(sorted(known))})", file=file,
                             field=str(unknown[0]))
        try:
            return cls(**doc)
        except InputError as exc:
            raise exc.at(file=file) from None


def load_ros_config(path: str | Path) -> RosConfig:
    """Read a :class:`RosConfig` from a JSON file; a relative ``calibration_file`` is resolved
    against the config file's folder. InputError names the file and the field."""
    path = Path(path)
    config = RosConfig.from_json(read_json(path), file=path)
    if config.calibration_file and not Path(config.calibration_file).is_absolute():
        doc = config.to_json()
        doc["calibration_file"] = str(path.parent / config.calibration_file)
        config = RosConfig(**doc)
    return config

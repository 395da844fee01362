"""Hardware backends: the ``Imager`` and ``Robot`` protocols over ROS, through a rosbridge v2
server (roslibpy). See docs/hardware.md for the topics, the handshake and the watchdog."""

from vp3d.backends.messages import Ack, AckStatus, Command, MessageError, load_calibration
from vp3d.backends.ros import RosBackend, RoslibpyTransport, Transport, parse_ws_url
from vp3d.backends.ros_config import RosConfig, load_ros_config

__all__ = ["Ack", "AckStatus", "Command", "MessageError", "RosBackend", "RosConfig",
           "RoslibpyTransport", "Transport", "load_calibration", "load_ros_config",
           "parse_ws_url"]

"""The ROS backend without a network: message encode/decode round trips, config and calibration
errors, and the command handshake, limits and watchdog over a fake transport."""

import base64
import json
import threading

import numpy as np
import pytest

from vp3d.backends import RosBackend, RosConfig, load_ros_config
from vp3d.backends.messages import (
    Ack,
    AckStatus,
    Command,
    MessageError,
    camera_from_json,
    camera_to_json,
    decode_ack,
    decode_calibration,
    decode_command,
    decode_image,
    encode_ack,
    encode_calibration,
    encode_command,
    encode_image,
    load_calibration,
)
from vp3d.errors import InputError
from vp3d.geometry import Camera
from vp3d.interfaces import BackendError, Imager, Robot

CAMERA = Camera.from_carm(1100.0, 800.0, 0.4, (64, 48), 30.0, -15.0)


@pytest.fixture
def image():
    return np.random.default_rng(0).random((48, 64), dtype=np.float32)


# ---------------------------------------------------------------------------- images
def test_32fc1_round_trip_is_exact_and_rosbridge_shaped(image):
    msg = encode_image(image, "32FC1", stamp=12.25)
    assert set(msg) == {"header", "height", "width", "encoding", "is_bigendian", "step", "data"}
    assert (msg["height"], msg["width"], msg["step"], msg["is_bigendian"]) == (48, 64, 256, 0)
    assert msg["header"]["stamp"] == {"sec": 12, "nanosec": 250_000_000}
    assert len(base64.b64decode(msg["data"])) == 48 * 256
    back, t = decode_image(json.loads(json.dumps(msg)))
    assert back.dtype == np.float32 and t == 12.25
    np.testing.assert_array_equal(back, image)


@pytest.mark.parametrize("encoding,tol", [("mono16", 0.5 / 65535), ("16UC1", 0.5 / 65535),
                                          ("mono8", 0.5 / 255), ("png", 0.5 / 65535),
                                          ("jpeg", 0.1)])
def test_integer_and_compressed_round_trips(image, encoding, tol):
    msg = encode_image(image, encoding)
    if encoding in ("png", "jpeg"):
        assert msg["format"] == encoding and "encoding" not in msg
    back, _ = decode_image(msg)
    assert back.shape == image.shape and back.dtype == np.float32
    assert np.abs(back - image).max() <= tol + 1e-7
    if encoding == "jpeg":
        assert np.abs(back - image).mean() < 0.05


def test_decode_honours_big_endian_row_padding_and_ros1_stamps(image):
    rows = np.zeros((48, 64 * 4 + 8), np.uint8)        # 8 bytes of padding per row
    rows[:, :256] = image.astype(">f4").view(np.uint8).reshape(48, 256)
    msg = {"header": {"seq": 3, "stamp": {"secs": 2, "nsecs": 500_000_000}, "frame_id": "c"},
           "height": 48, "width": 64, "encoding": "32FC1", "is_bigendian": 1, "step": 264,
           "data": base64.b64encode(rows.tobytes()).decode()}
    back, t = decode_image(msg)
    np.testing.assert_array_equal(back, image)
    assert t == 2.5


@pytest.mark.parametrize("change,match", [
    ({"data": "not base64!"}, "base64"),
    ({"encoding": "rgb8"}, "unsupported image encoding"),
    ({"height": 49}, "needs"),
    ({"step": 10}, "needs"),
])
def test_malformed_images_raise_message_error(image, change, match):
    msg = {**encode_image(image), **change}
    with pytest.raises(MessageError, match=match):
        decode_image(msg)
    with pytest.raises(MessageError, match="could not be decoded"):
        decode_image({"format": "png", "data": base64.b64encode(b"garbage").decode()})


def test_header_stamp_never_rounds_to_a_full_second():
    msg = encode_image(np.zeros((2, 2)), stamp=0.9999999999)
    assert msg["header"]["stamp"] == {"sec": 1, "nanosec": 0}


# ---------------------------------------------------------------------------- commands
@pytest.mark.parametrize("msg_type", ["std_msgs/Float64MultiArray", "geometry_msgs/TwistStamped"])
def test_command_round_trip(msg_type):
    command = Command(41, -7.5, 33.0, 35.0, 180.0)
    msg = json.loads(json.dumps(encode_command(command, msg_type)))
    assert decode_command(msg, msg_type) == command


def test_ack_round_trip_and_errors():
    ack = Ack(7, AckStatus.REJECTED, 123.5)
    assert decode_ack(json.loads(json.dumps(encode_ack(ack)))) == ack
    with pytest.raises(MessageError, match="unknown status"):
        decode_ack({"data": [1, 9, 0]})
    with pytest.raises(MessageError, match="at least 3"):
        decode_ack({"data": [1, 0]})
    with pytest.raises(MessageError, match="non-negative integer"):
        decode_ack({"data": [1.5, 0, 0]})
    with pytest.raises(MessageError, match="finite"):
        decode_command({"data": [1, float("nan"), 0, 1, 1]})


# ---------------------------------------------------------------------------- calibration
def test_calibration_round_trips_through_file_and_message(tmp_path):
    path = tmp_path / "camera.json"
    path.write_text(json.dumps(camera_to_json(CAMERA)))
    for camera in (load_calibration(path), decode_calibration(encode_calibration(CAMERA))):
        assert camera.size_px == CAMERA.size_px
        for name in ("K", "world_to_cam", "ct_to_world"):
            np.testing.assert_array_equal(getattr(camera, name), getattr(CAMERA, name))


@pytest.mark.parametrize("change,field", [
    ({"K": None}, "K"), ({"size_px": [64]}, "size_px"), ({"world_to_cam": [[1, 0], [0, 1]]},
                                                         "world_to_cam"),
    ({"extra": 1}, "extra")])
def test_calibration_errors_name_file_and_field(tmp_path, change, field):
    doc = {**camera_to_json(CAMERA), **change}
    if change.get("K", 0) is None:
        del doc["K"]
    path = tmp_path / "camera.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(InputError) as exc:
        load_calibration(path)
    assert str(path) in str(exc.value) and field in str(exc.value)
    with pytest.raises(InputError, match="camera.json"):
        camera_from_json([1, 2], file=path)


# ---------------------------------------------------------------------------- config
def test_config_loads_and_resolves_the_calibration_path(tmp_path):
    path = tmp_path / "ros.json"
    path.write_text(json.dumps({"watchdog_s": 2, "calibration_file": "cam.json",
                                "image_type": "sensor_msgs/CompressedImage",
                                "image_encoding": "png", "frame_request_topic": ""}))
    config = load_ros_config(path)
    assert config.watchdog_s == 2.0 and isinstance(config.watchdog_s, float)
    assert config.calibration_file == str(tmp_path / "cam.json")
    assert RosConfig.from_json(config.to_json()) == config


@pytest.mark.parametrize("doc,field", [
    ({"watchdog_s": 0.1}, "watchdog_s"),              # shorter than the longest command
    ({"watchdog_s": "5"}, "watchdog_s"), ({"max_travel_mm": -1}, "max_travel_mm"),
    ({"max_translate_mm": float("nan")}, "max_translate_mm"), ({"watchdog_s": True}, "watchdog_s"),
    ({"command_topic": "vp3d/command"}, "command_topic"), ({"ack_topic": 3}, "ack_topic"),
    ({"image_encoding": "png"}, "image_encoding"), ({"command_type": "std_msgs/String"},
                                                    "command_type"),
    ({"max_translate_mm": 50, "max_travel_mm": 40}, "max_translate_mm"),
    ({"watchdog": 5}, "watchdog")])
def test_config_errors_name_file_and_field(tmp_path, doc, field):
    path = tmp_path / "ros.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(InputError) as exc:
        load_ros_config(path)
    assert f"{path}: {field}:" in str(exc.value) and "\n" not in str(exc.value)


def test_config_file_problems(tmp_path):
    with pytest.raises(InputError, match="file not found"):
        load_ros_config(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(InputError, match="malformed JSON"):
        load_ros_config(tmp_path / "bad.json")
    (tmp_path / "list.json").write_text("[]")
    with pytest.raises(InputError, match="JSON object"):
        load_ros_config(tmp_path / "list.json")


# ---------------------------------------------------------------------------- fake transport
class FakeRobot:
    """A Transport that answers like a robot and a C-arm would (or stays silent)."""

    def __init__(self, ack=AckStatus.DONE, camera=CAMERA, image_shape=(48, 64), silent=False,
                 insertion_mm=0.0):
        self.ack, self.camera, self.image_shape, self.silent = ack, camera, image_shape, silent
        self.insertion_mm = insertion_mm
        self.subs, self.sent, self.closed, self.disconnect = {}, [], 0, []
        self.advertised = {}
        self.t_s = 0.0

    def subscribe(self, topic, msg_type, callback, queue_length=0):
        self.subs[topic] = callback
        if topic == "/vp3d/camera_calibration" and self.camera is not None:
            callback(encode_calibration(self.camera))         # latched

    def advertise(self, topic, msg_type):
        self.advertised[topic] = msg_type

    def publish(self, topic, msg_type, msg):
        assert self.advertised.get(topic) == msg_type, f"{topic} published before advertised"
        self.sent.append((topic, msg_type, msg))
        if self.silent:
            return
        if topic == "/vp3d/command":
            c = decode_command(msg)
            self.t_s += 1.0
            self.subs["/vp3d/command_ack"](encode_ack(Ack(c.seq - 1, AckStatus.DONE, 0)))  # stale
            if self.ack == AckStatus.DONE:
                self.insertion_mm += c.translate_mm
            self.subs["/vp3d/command_ack"](encode_ack(Ack(c.seq, self.ack, self.insertion_mm)))
        elif topic == "/vp3d/frame_request":
            self.subs["/vp3d/image"](encode_image(np.full(self.image_shape, 0.5), stamp=self.t_s))

    def on_disconnect(self, callback):
        self.disconnect.append(callback)

    def close(self):
        self.closed += 1

    def topics(self):
        return [t for t, _, _ in self.sent]


def test_backend_is_a_robot_and_an_imager_and_frames_carry_the_calibration():
    fake = FakeRobot()
    backend = RosBackend("ws://robot:9090", transport=fake)
    assert isinstance(backend, Robot) and isinstance(backend, Imager)
    backend.command(5.0, 10.0)
    frame = backend.frame()
    assert frame.image.shape == (48, 64) and frame.image.dtype == np.float32
    assert frame.t_s == 1.0 and np.all(frame.image == 0.5)
    np.testing.assert_array_equal(frame.camera.K, CAMERA.K)
    np.testing.assert_array_equal(frame.camera.world_to_cam, CAMERA.world_to_cam)
    backend.close()
    backend.close()
    assert fake.closed == 1
    for call in (lambda: backend.command(1.0, 0.0), backend.frame, backend.stop):
        with pytest.raises(BackendError, match="closed"):
            call()


def test_commands_carry_increasing_sequence_numbers_and_speed_caps():
    fake = FakeRobot()
    config = RosConfig(translate_speed_mm_s=20.0, rotate_speed_deg_s=90.0)
    with RosBackend("ws://robot:9090", config, transport=fake) as backend:
        backend.command(5.0, 10.0)
        backend.command(-2.0, -45.0)
        assert backend.insertion_mm == 3.0
    commands = [decode_command(m) for t, _, m in fake.sent if t == "/vp3d/command"]
    assert commands == [Command(1, 5.0, 10.0, 20.0, 90.0), Command(2, -2.0, -45.0, 20.0, 90.0)]


@pytest.mark.parametrize("translate_mm,rotate_deg,match", [
    (20.5, 0.0, "per-command limit"), (0.0, -181.0, "per-command limit"),
    (float("nan"), 0.0, "finite"), (0.0, float("inf"), "finite"), ("5", 0.0, "finite")])
def test_limits_reject_before_sending(translate_mm, rotate_deg, match):
    fake = FakeRobot()
    with RosBackend("ws://robot:9090", transport=fake) as backend:
        with pytest.raises(ValueError, match=match):
            backend.command(translate_mm, rotate_deg)
        assert "/vp3d/command" not in fake.topics()
        backend.command(1.0, 0.0)                 # still usable


def test_travel_limit_follows_the_robots_own_insertion():
    """The wire is already 300 mm in when the pilot connects (the operator's setup): a first
    pull-back is allowed (the insertion is unknown until an acknowledgement reports it), and
    from then on the limits apply to the insertion the robot reports."""
    fake = FakeRobot(insertion_mm=300.0)
    with RosBackend("ws://r:1", RosConfig(max_travel_mm=320.0), transport=fake) as backend:
        assert backend.robot_insertion_mm is None
        backend.command(-10.0, 0.0)
        assert backend.robot_insertion_mm == 290.0 and backend.insertion_mm == -10.0
        backend.command(15.0, 0.0)
        with pytest.raises(ValueError, match=r"insertion to 320.5 mm, outside \[0, 320\]"):
            backend.command(15.5, 0.0)
    assert fake.topics().count("/vp3d/command") == 2


def test_travel_limit_counts_completed_commands():
    fake = FakeRobot()
    with RosBackend("ws://r:1", RosConfig(max_travel_mm=30.0), transport=fake) as backend:
        backend.command(20.0, 0.0)
        with pytest.raises(ValueError, match="outside"):
            backend.command(15.0, 0.0)
        backend.command(10.0, 0.0)
        assert backend.insertion_mm == 30.0
        backend.command(-20.0, 0.0)
        with pytest.raises(ValueError, match="outside"):
            backend.command(-15.0, 0.0)
    assert fake.topics().count("/vp3d/command") == 3


def test_rejected_ack_is_a_value_error_and_fault_latches():
    with RosBackend("ws://r:1", transport=FakeRobot(ack=AckStatus.REJECTED)) as backend:
        with pytest.raises(ValueError, match="rejected command 1"):
            backend.command(5.0, 0.0)
        assert backend.insertion_mm == 0.0
    fake = FakeRobot(ack=AckStatus.FAULT)
    with RosBackend("ws://r:1", transport=fake) as backend:
        with pytest.raises(BackendError, match="FAULT"):
            backend.command(5.0, 0.0)
        fake.ack = AckStatus.DONE
        with pytest.raises(BackendError, match="state is unknown"):
            backend.command(5.0, 0.0)


def _in_thread(call, limit_s):
    """Run ``call`` in a thread; the exception it raised (None) and whether it returned."""
    box = {}

    def run():
        try:
            call()
        except Exception as exc:  # noqa: BLE001
            box["exc"] = exc

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    thread.join(limit_s)
    return box.get("exc"), not thread.is_alive()


def test_watchdog_stops_the_robot_and_raises():
    fake = FakeRobot(silent=True)
    config = RosConfig(watchdog_s=0.7, max_translate_mm=5.0, max_rotate_deg=10.0)
    backend = RosBackend("ws://r:1", config, transport=fake)
    exc, returned = _in_thread(lambda: backend.command(5.0, 0.0), limit_s=30.0)
    assert returned, "the command hung past its watchdog"
    assert isinstance(exc, BackendError) and "0.7 s watchdog" in str(exc)
    assert "\n" not in str(exc)
    assert fake.sent[-1] == ("/vp3d/estop", "std_msgs/Bool", {"data": True})
    fake.silent = False
    with pytest.raises(BackendError, match="state is unknown"):
        backend.command(1.0, 0.0)
    backend.close()


def test_dropped_connection_fails_the_waiting_command_at_once():
    fake = FakeRobot(silent=True)
    backend = RosBackend("ws://r:1", RosConfig(watchdog_s=600.0), transport=fake)
    timer = threading.Timer(0.2, lambda: [cb() for cb in fake.disconnect])
    timer.start()
    exc, returned = _in_thread(lambda: backend.command(5.0, 0.0), limit_s=30.0)
    assert returned and isinstance(exc, BackendError) and "lost" in str(exc)
    with pytest.raises(BackendError, match="lost"):
        backend.frame()
    with pytest.raises(BackendError, match="lost"):
        backend.stop()
    backend.close()


def test_stop_publishes_the_estop():
    fake = FakeRobot()
    with RosBackend("ws://r:1", transport=fake) as backend:
        backend.stop()
        backend.command(1.0, 0.0)       # a stop between commands halts; it does not latch
    assert ("/vp3d/estop", "std_msgs/Bool", {"data": True}) in fake.sent


def test_frame_errors():
    with RosBackend("ws://r:1", transport=FakeRobot(image_shape=(10, 10))) as backend:
        with pytest.raises(BackendError, match="10x10 px but the calibration says 64x48"):
            backend.frame()
    config = RosConfig(frame_timeout_s=0.2)
    with RosBackend("ws://r:1", config, transport=FakeRobot(silent=True)) as backend:
        with pytest.raises(BackendError, match="no frame on /vp3d/image within 0.2 s"):
            backend.frame()


def test_stream_mode_takes_the_first_frame_after_the_last_ack():
    fake = FakeRobot()
    config = RosConfig(frame_request_topic="", frame_timeout_s=0.3)
    with RosBackend("ws://r:1", config, transport=fake) as backend:
        fake.subs["/vp3d/image"](encode_image(np.zeros((48, 64)), stamp=0.0))
        assert backend.frame().t_s == 0.0          # streamed since connecting
        with pytest.raises(BackendError, match="no frame"):
            backend.frame()                        # each frame is returned once
        backend.command(1.0, 0.0)
        fake.subs["/vp3d/image"](encode_image(np.zeros((48, 64)), stamp=1.0))
        assert backend.frame().t_s == 1.0
    assert "/vp3d/frame_request" not in fake.topics()


def test_calibration_from_a_file_or_none_at_all(tmp_path):
    path = tmp_path / "cam.json"
    other = Camera.from_carm(1000.0, 700.0, 0.3, (64, 48), 0.0, 0.0)
    path.write_text(json.dumps(camera_to_json(other)))
    fake = FakeRobot(camera=None)
    with RosBackend("ws://r:1", RosConfig(calibration_file=str(path)), transport=fake) as b:
        np.testing.assert_array_equal(b.frame().camera.K, other.K)
    assert "/vp3d/camera_calibration" not in fake.subs
    fake = FakeRobot(camera=None)
    with pytest.raises(BackendError, match="no camera calibration"):
        RosBackend("ws://r:1", RosConfig(connect_timeout_s=0.2), transport=fake)
    assert fake.closed == 1


def test_bad_url_is_a_value_error():
    from vp3d.backends import parse_ws_url

    assert parse_ws_url("ws://10.0.0.2:9090") == ("10.0.0.2", 9090, False)
    assert parse_ws_url("wss://robot.local:443") == ("robot.local", 443, True)
    for url in ("http://robot:9090", "ws://robot", "ws://:9090", "ws://robot:port"):
        with pytest.raises(ValueError, match="ws://HOST:PORT"):
            parse_ws_url(url)

"""End to end over real loopback sockets: ``vp3d serve-sim`` in a subprocess, the ROS backend
(roslibpy) connected to it; the server killed or frozen mid-run must make the backend raise
BackendError, not hang."""

import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np
import pytest

from vp3d.backends import RosBackend, RosConfig
from vp3d.cli.main import main
from vp3d.interfaces import BackendError, Imager, Robot

STARTUP_S = 120.0       # generous: the machine is shared


class Server:
    """``vp3d serve-sim`` on a free port, in a subprocess; :meth:`ready` waits for its banner
    and returns it (starting several first lets them load in parallel)."""

    def __init__(self, *args: str):
        self.log = tempfile.TemporaryFile("w+")     # a pipe nobody reads could fill up
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "vp3d.cli.main", "serve-sim", "--port", "0", *args],
            stdout=subprocess.PIPE, stderr=self.log, text=True)
        self.url = None

    def ready(self) -> "Server":
        if self.url is not None:
            return self
        found = {}

        def read_banner():       # PyBullet may print to stdout first
            for line in self.proc.stdout:
                found["m"] = re.search(r"serve-sim: .* on (ws://127\.0\.0\.1:\d+)\s*$", line)
                if found["m"]:
                    return

        reader = threading.Thread(target=read_banner, daemon=True)
        reader.start()
        reader.join(STARTUP_S)
        if not found.get("m"):
            if self.proc.poll() is None:
                self.proc.kill()
            self.proc.wait(30)
            self.log.seek(0)
            err = self.log.read()[-2000:]
            self.kill()
            pytest.fail(f"serve-sim did not start: {err}")
        self.url = found["m"].group(1)
        return self

    def kill(self) -> None:
        if self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGCONT)     # in case a test left it frozen
            self.proc.kill()
        self.proc.wait(30)
        self.proc.stdout.close()
        self.log.close()


@pytest.fixture(scope="module")
def servers():
    """One kinematic server per end-to-end test (each test changes or ends its server's
    state), all started at once."""
    started = {name: Server("--task", "2", "--kinematic", "--seed", "3")
               for name in ("replay", "kill", "freeze")}
    yield started
    for server in started.values():
        server.kill()


def _roslibpy_threads():
    return [t for t in threading.enumerate() if t.name.startswith("roslibpy")]


def _run_until_error(call):
    """Call ``call`` over and over in a thread until it raises; (thread, box) with the
    exception and its monotonic time in ``box`` once it did."""
    box = {}

    def run():
        try:
            while True:
                call()
        except Exception as exc:  # noqa: BLE001
            box["exc"], box["t"] = exc, time.monotonic()

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread, box


def test_commands_and_frames_match_the_simulated_world(servers, phantom):
    from vp3d.cli.harness import HarnessConfig, advance_into_view
    from vp3d.sim import KinematicWorld

    kinematic_server = servers["replay"].ready()
    # Generous timeouts: this test checks content, not latency (CI machines may be loaded).
    config = RosConfig(max_translate_mm=60.0, watchdog_s=10.0, frame_timeout_s=30.0)
    backend = RosBackend(kinematic_server.url, config)
    world = KinematicWorld(phantom, 2, seed=3)       # the server's world, replayed here
    # serve-sim --task first brings the wire into the task's view, as the harness does.
    advance_into_view(world, phantom, phantom.task(2).target, HarnessConfig(world="kinematic"))
    try:
        assert isinstance(backend, Robot) and isinstance(backend, Imager)
        expected = phantom.camera(phantom.task(2).view)
        for translate_mm, rotate_deg in [(10.0, 0.0), (15.0, 30.0), (-5.0, -20.0)]:
            backend.command(translate_mm, rotate_deg)
            world.command(translate_mm, rotate_deg)
            frame, truth = backend.frame(), world.frame()
            assert frame.image.dtype == np.float32 and frame.image.shape == (512, 512)
            np.testing.assert_array_equal(frame.image, truth.image)     # 32FC1 is lossless
            assert frame.t_s == pytest.approx(truth.t_s, abs=1e-9)
            assert frame.camera.size_px == expected.size_px
            np.testing.assert_allclose(frame.camera.K, expected.K)
            np.testing.assert_allclose(frame.camera.world_to_cam, expected.world_to_cam)
        assert backend.insertion_mm == 20.0
        with pytest.raises(ValueError, match="rejected"):
            backend.command(55.0, 0.0)        # within this config, over the simulator's 50 mm
        backend.stop()
        backend.command(1.0, 0.0)             # the server still answers after an e-stop
    finally:
        backend.close()
        backend.close()
    assert not _roslibpy_threads()


def test_killing_the_server_mid_run_raises_backend_error(servers, capsys):
    kinematic_server = servers["kill"].ready()
    watchdog_s = 2.0
    backend = RosBackend(kinematic_server.url, RosConfig(watchdog_s=watchdog_s))
    steps = iter(range(10**6))

    def step():
        # back and forth inside the travel limits, a frame every few commands
        backend.command(2.0 if next(steps) % 2 == 0 else -2.0, 5.0)
        if next(steps) % 3 == 0:
            backend.frame()

    thread, box = _run_until_error(step)
    time.sleep(1.0)                            # let it run
    assert thread.is_alive(), f"the loop stopped early: {box.get('exc')!r}"
    kinematic_server.proc.kill()
    killed = time.monotonic()
    thread.join(watchdog_s + 30.0)
    try:
        assert not thread.is_alive(), "the backend hung after the server was killed"
        assert isinstance(box["exc"], BackendError), box["exc"]
        assert "lost" in str(box["exc"])
        with capsys.disabled():
            print(f"\n[kill] BackendError {box['t'] - killed:.3f} s after the kill "
                  f"(watchdog_s={watchdog_s}): {box['exc']}")
    finally:
        backend.close()
    assert not _roslibpy_threads()


@pytest.mark.skipif(not hasattr(signal, "SIGSTOP"), reason="needs SIGSTOP")
def test_a_frozen_server_trips_the_watchdog(servers, capsys):
    """The socket stays open but nothing answers (a hung driver): only the watchdog helps."""
    kinematic_server = servers["freeze"].ready()
    watchdog_s = 1.5
    backend = RosBackend(kinematic_server.url, RosConfig(watchdog_s=watchdog_s))
    try:
        backend.command(5.0, 0.0)
        os.kill(kinematic_server.proc.pid, signal.SIGSTOP)
        frozen = time.monotonic()
        thread, box = _run_until_error(lambda: backend.command(5.0, 0.0))
        thread.join(watchdog_s + 30.0)
        assert not thread.is_alive(), "the backend hung past its watchdog"
        assert isinstance(box["exc"], BackendError)
        assert f"within the {watchdog_s:g} s watchdog; e-stop sent" in str(box["exc"])
        with capsys.disabled():
            print(f"\n[freeze] BackendError {box['t'] - frozen:.3f} s after SIGSTOP "
                  f"(watchdog_s={watchdog_s})")
        with pytest.raises(BackendError, match="state is unknown"):
            backend.command(1.0, 0.0)
    finally:
        os.kill(kinematic_server.proc.pid, signal.SIGCONT)
        backend.close()
    assert not _roslibpy_threads()


def test_connecting_to_nothing_fails_cleanly():
    import socket

    with socket.socket() as s:          # a port that nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(BackendError, match="cannot connect"):
        RosBackend(f"ws://127.0.0.1:{port}", RosConfig(connect_timeout_s=1.0))
    assert not _roslibpy_threads()


@pytest.mark.parametrize("argv,match", [
    (["serve-sim", "--port", "0"], "give --task K or --phantom P"),
    (["serve-sim", "--task", "9", "--port", "0", "--kinematic"], "unknown task 9"),
    (["serve-sim", "--task", "1", "--port", "70000"], "--port"),
])
def test_serve_sim_argument_errors(argv, match, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert match in err and err.count("\n") == 1


@pytest.mark.slow
def test_real_simulator_over_the_protocol(phantom):
    server = Server("--task", "2", "--seed", "0").ready()
    backend = RosBackend(server.url, RosConfig(watchdog_s=30.0))
    try:
        expected = phantom.camera(phantom.task(2).view)
        before = backend.frame()
        for _ in range(3):
            backend.command(10.0, 20.0)
        after = backend.frame()
        np.testing.assert_allclose(after.camera.K, expected.K)
        assert after.t_s > before.t_s
        assert np.abs(after.image - before.image).max() > 0.05     # the wire moved
        thread, box = _run_until_error(lambda: backend.command(5.0, 0.0))
        time.sleep(0.5)
        server.proc.kill()
        thread.join(60.0)
        assert not thread.is_alive() and isinstance(box["exc"], BackendError)
    finally:
        backend.close()
        server.kill()
    assert not _roslibpy_threads()

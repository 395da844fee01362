"""`vp3d navigate --backend ws://` against `vp3d serve-sim`: judged from the truth topic, and a
killed server ends the run with one line and a non-zero exit, without hanging."""

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "PYTHONPATH": str(ROOT / "experiments")}


def _serve(task=1):
    proc = subprocess.Popen([sys.executable, "-m", "vp3d.cli.main", "serve-sim", "--task",
                             str(task), "--kinematic", "--port", "0"], stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True, env=ENV)
    for line in proc.stdout:
        m = re.search(r"on (ws://\S+)\s*$", line)
        if m:
            return proc, m.group(1)
    raise AssertionError("serve-sim did not start")


def _navigate(url, out, loops=8):
    return subprocess.Popen([sys.executable, "-m", "vp3d.cli.main", "navigate", "--task", "1",
                             "--backend", url, "--method", "my_strategy:make", "--max-loops",
                             str(loops), "--json", str(out)], env=ENV, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def test_remote_episode_is_judged_like_a_local_one(tmp_path):
    server, url = _serve()
    try:
        nav = _navigate(url, tmp_path / "r.json")
        out, err = nav.communicate(timeout=120)
    finally:
        server.kill()
        server.wait()
    assert nav.returncode in (0, 1), err
    remote = json.loads((tmp_path / "r.json").read_text())
    local = subprocess.run([sys.executable, "-m", "vp3d.cli.main", "navigate", "--task", "1",
                            "--world", "kinematic", "--method", "my_strategy:make",
                            "--max-loops", "8", "--json", str(tmp_path / "l.json")], env=ENV,
                           capture_output=True, text=True)
    assert local.returncode in (0, 1), local.stderr
    local = json.loads((tmp_path / "l.json").read_text())
    assert remote["loops"] == local["loops"] and remote["commands"] == local["commands"]
    assert remote["setup_commands"] == local["setup_commands"] > 0
    assert abs(remote["final_error_mm"] - local["final_error_mm"]) < 1e-6


def test_killing_the_server_stops_navigate_within_the_watchdog(tmp_path):
    server, url = _serve()
    nav = _navigate(url, tmp_path / "k.json", loops=400)
    try:
        # Let a few loops run, then kill the server mid-run.
        deadline = time.time() + 60
        lines = 0
        while time.time() < deadline and lines < 3:
            if nav.stdout.readline().startswith("loop"):
                lines += 1
        server.kill()
        t0 = time.time()
        out, err = nav.communicate(timeout=30)
        elapsed = time.time() - t0
    finally:
        server.kill()
        server.wait()
        if nav.poll() is None:
            nav.kill()
    assert nav.returncode != 0
    assert elapsed < 10.0                           # the watchdog is 5 s by default
    final = [x for x in out.splitlines() if x.startswith("FAILED")]
    assert len(final) == 1 and "BackendError" in final[0]
    assert "Traceback" not in err

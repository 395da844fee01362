"""The harness, `vp3d bench` (resume, interruption) and `vp3d navigate`, in the kinematic
fake world with a user-supplied method (the factory interface)."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from vp3d.cli.harness import HarnessConfig, run_episode
from vp3d.cli.main import main
from vp3d.methods import Action

ROOT = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "PYTHONPATH": str(ROOT / "experiments")}


class Forward:
    name = "forward"

    def reset(self, briefing):
        self.briefing = briefing

    def act(self, frame):
        return Action(10.0, 0.0)


def test_episode_is_judged_from_ground_truth(phantom):
    rec = run_episode(phantom, 1, phantom.task(1).target, Forward(), 0,
                      HarnessConfig(world="kinematic", max_loops=40))
    assert rec.loops == len(rec.commands) <= 40
    assert len(rec.truth_tip_mm) == rec.loops + 1
    final = np.linalg.norm(np.array(rec.truth_tip_mm[-1]) - np.array(rec.target_mm))
    assert rec.final_error_mm == pytest.approx(final, abs=1e-2)
    assert rec.success == (rec.final_error_mm <= rec.r_th_mm)
    assert rec.setup_commands > 0       # the wire was brought into the view first
    again = run_episode(phantom, 1, phantom.task(1).target, Forward(), 0,
                        HarnessConfig(world="kinematic", max_loops=40))
    timed = ("compute_ms", "procedure_time_s")     # measured wall time, not simulated
    a, b = json.loads(again.to_json()), json.loads(rec.to_json())
    assert {k: v for k, v in a.items() if k not in timed} == {
        k: v for k, v in b.items() if k not in timed}


def _bench(out, *extra, env=ENV):
    return [sys.executable, "-m", "vp3d.cli.main", "bench", "--world", "kinematic",
            "--tasks", "1", "--methods", "my_strategy:make", "--workers", "1",
            "--max-loops", "15", "--out", str(out), *extra]


def test_bench_resume_and_sigint(tmp_path):
    n = 10     # trials of ~0.1 s: the run is still going when the signal comes
    full = tmp_path / "full"
    subprocess.run(_bench(full, "--trials", str(n)), env=ENV, check=True, capture_output=True)
    ref = (full / "table.md").read_text()
    rows = [json.loads(x) for x in (full / "episodes.jsonl").read_text().splitlines()]
    assert sorted(r["seed"] for r in rows) == list(range(n))

    part = tmp_path / "part"
    # A shell's background job inherits SIGINT ignored, and Python then leaves it ignored:
    # give the run the default disposition, as a terminal's Ctrl-C would find it.
    proc = subprocess.Popen(_bench(part, "--trials", str(n)), env=ENV, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    log = part / "episodes.jsonl"
    deadline = time.time() + 120
    while time.time() < deadline and not (log.exists() and log.read_text().count("\n") >= 1):
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    proc.wait(timeout=60)
    assert proc.returncode != 0
    done = log.read_text().count("\n")
    assert 1 <= done < n
    res = subprocess.run(_bench(part, "--trials", str(n), "--resume"), env=ENV,
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert f"{done} resumed" in res.stdout
    rows = [json.loads(x) for x in log.read_text().splitlines()]
    assert sorted(r["seed"] for r in rows) == list(range(n))
    assert (part / "table.md").read_text() == ref


def test_bench_kill_9_then_resume(tmp_path):
    out = tmp_path / "k"
    proc = subprocess.Popen(_bench(out, "--trials", "3"), env=ENV, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    log = out / "episodes.jsonl"
    deadline = time.time() + 120
    while time.time() < deadline and not (log.exists() and log.stat().st_size > 0):
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
    with open(log, "a") as f:            # as if killed in the middle of the next write
        f.write('{"phantom": "default-five-task", "ta')
    res = subprocess.run(_bench(out, "--trials", "3", "--resume"), env=ENV, capture_output=True,
                         text=True)
    assert res.returncode == 0, res.stderr
    rows = [json.loads(x) for x in log.read_text().splitlines()]
    assert sorted(r["seed"] for r in rows) == [0, 1, 2]


def test_bench_bad_arguments_exit_2(tmp_path, capsys):
    assert main(["bench", "--tasks", "9", "--out", str(tmp_path / "x")]) == 2
    assert main(["bench", "--methods", "nosuchmodule:make", "--out", str(tmp_path / "x")]) == 2
    assert main(["bench", "--methods", "vp3d", "--trials", "0", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(line.startswith("vp3d: error:") for line in err)
    assert not (tmp_path / "x").exists()


def test_navigate_writes_record_and_video(tmp_path):
    out, video = tmp_path / "ep.json", tmp_path / "ep.gif"
    res = subprocess.run([sys.executable, "-m", "vp3d.cli.main", "navigate", "--task", "1",
                          "--world", "kinematic", "--method", "my_strategy:make", "--max-loops",
                          "6", "--json", str(out), "--video", str(video)], env=ENV,
                         capture_output=True, text=True)
    assert res.returncode in (0, 1), res.stderr
    assert res.stdout.count("loop ") >= 1
    rec = json.loads(out.read_text())
    assert rec["method"] == "corkscrew" and rec["loops"] <= 6   # navigate: the method's name
    assert video.read_bytes()[:3] == b"GIF"


@pytest.mark.slow
def test_an_episode_in_a_reused_world_is_the_episode_in_a_fresh_one(phantom):
    """``vp3d bench`` resets one world per worker and task for every episode. This record
    parted from a fresh world's at loop 55: the simulator kept its ostium-chord cache (each
    fork's chord, decided by the first path through it) across episodes. A reset now starts
    from nothing the last episode left: fresh chords and a fresh PyBullet world."""
    from vp3d.cli.harness import make_world
    from vp3d.cli.registry import make_method, preop_map

    tree, target = preop_map(phantom, "vp3d"), phantom.task(3).target
    world = make_world(phantom, 3, 0, "sim")
    try:
        for seed in (0, 1, 2, 3):
            reused = run_episode(phantom, 3, target, make_method("vp3d", seed), seed,
                                 world=world, tree=tree)
    finally:
        world.close()
    fresh = run_episode(phantom, 3, target, make_method("vp3d", 3), 3, tree=tree)
    assert fresh.loops > 55
    for field in ("truth_tip_mm", "estimated_tip_mm", "commands", "max_force_n", "sim_time_s",
                  "final_error_mm", "success"):
        assert getattr(reused, field) == getattr(fresh, field), field

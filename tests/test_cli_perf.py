"""``vp3d perf --only sim``: in-process on a reduced size; JSON format, metric names, errors."""

import json

import pytest

from vp3d.cli.main import main

SIM_METRICS = {"sim_real_time_factor", "sim_commands_per_s", "fluoro_frames_per_s",
               "sim_setup_s", "sim_memory_mb"}


@pytest.fixture
def small(monkeypatch):
    monkeypatch.setenv("VP3D_PERF_SIM_COMMANDS", "4")
    monkeypatch.setenv("VP3D_PERF_SIM_FRAMES", "3")


def test_perf_sim_writes_json(small, tmp_path, capsys):
    path = tmp_path / "perf.json"
    assert main(["perf", "--only", "sim", "--json", str(path)]) == 0
    out = capsys.readouterr().out
    doc = json.loads(path.read_text())
    assert set(doc) == {"metrics", "machine"}
    assert set(doc["metrics"]) == SIM_METRICS
    for name, metric in doc["metrics"].items():
        assert set(metric) == {"value", "unit"}, name
        assert isinstance(metric["value"], int | float) and metric["value"] >= 0, name
        assert name in out
    assert doc["metrics"]["sim_real_time_factor"]["value"] > 0
    assert {"platform", "cpu_model", "cpus", "python", "numpy", "torch"} <= set(doc["machine"])


def test_simulation_error_is_an_error_line(small, monkeypatch, tmp_path, capsys):
    """A failing simulator (here the kinematic fake, failing at its second command) spoils the
    command metrics only; the command still succeeds."""
    from vp3d.sim import simulator
    from vp3d.sim.kinematic import KinematicWorld

    class Failing(KinematicWorld):
        def command(self, translate_mm, rotate_deg):
            if self.sim_time_s > 0:
                raise simulator.SimulationError("the wire left the lumen by 2.5 mm")
            return super().command(translate_mm, rotate_deg)

    monkeypatch.setattr(simulator, "Simulator", Failing)
    path = tmp_path / "perf.json"
    assert main(["perf", "--only", "sim", "--json", str(path)]) == 0
    metrics = json.loads(path.read_text())["metrics"]
    assert set(metrics) == SIM_METRICS
    for name in ("sim_real_time_factor", "sim_commands_per_s"):
        assert metrics[name]["value"] is None
        assert "left the lumen" in metrics[name]["error"] and "command 2 of 4" in metrics[name][
            "error"]
    assert metrics["fluoro_frames_per_s"]["value"] > 0
    assert "error" in capsys.readouterr().out


def test_bad_size_and_unknown_benchmark(monkeypatch, capsys):
    monkeypatch.setenv("VP3D_PERF_SIM_COMMANDS", "zero")
    assert main(["perf", "--only", "sim"]) == 2
    assert "VP3D_PERF_SIM_COMMANDS" in capsys.readouterr().err
    assert main(["perf", "--only", "nope"]) == 2
    err = capsys.readouterr().err
    assert "planning" in err and "sim" in err

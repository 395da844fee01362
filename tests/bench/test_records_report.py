"""Episode records (append, resume after a kill) and the Table I aggregator."""

import json

import numpy as np
import pytest

from vp3d import report
from vp3d.errors import InputError
from vp3d.records import EpisodeLog, EpisodeRecord, read_episodes


def _record(method="vp3d", task=1, seed=0, success=True, loops=10):
    return EpisodeRecord(
        phantom="p", task=task, target=f"t{task}", method=method, seed=seed, success=success,
        stop_reason="reached" if success else "loop_limit", loops=loops,
        final_error_mm=2.0 if success else 30.0, r_th_mm=5.0, target_mm=[0.0, 0.0, 0.0],
        truth_tip_mm=[[0.0, 0.0, 1.0]], estimated_tip_mm=[None], commands=[[1.0, 0.0]],
        max_force_n=0.1, compute_ms=[1.0], setup_commands=0, sim_time_s=1.0,
        procedure_time_s=10.0 * loops)


def test_log_appends_and_resumes(tmp_path):
    path = tmp_path / "episodes.jsonl"
    log = EpisodeLog(path)
    log.append(_record(seed=0))
    log.append(_record(seed=1))
    with pytest.raises(InputError, match="--resume"):
        EpisodeLog(path)
    again = EpisodeLog(path, resume=True)
    assert again.finished == {("p", 1, "t1", "vp3d", 0), ("p", 1, "t1", "vp3d", 1)}
    assert [r["seed"] for r in read_episodes(path)] == [0, 1]


def test_partial_last_line_from_a_kill_is_dropped_on_resume(tmp_path):
    path = tmp_path / "episodes.jsonl"
    EpisodeLog(path).append(_record(seed=0))
    with open(path, "a") as f:
        f.write(_record(seed=1).to_json()[:40])       # killed mid-write
    assert [r["seed"] for r in read_episodes(path)] == [0]
    log = EpisodeLog(path, resume=True)
    assert log.finished == {("p", 1, "t1", "vp3d", 0)}
    log.append(_record(seed=1))
    rows = [json.loads(line) for line in path.read_text().splitlines()]
    assert [r["seed"] for r in rows] == [0, 1]


def test_corrupt_middle_line_is_an_input_error(tmp_path):
    path = tmp_path / "episodes.jsonl"
    path.write_text(_record().to_json() + "\n{not json}\n" + _record(seed=2).to_json() + "\n")
    with pytest.raises(InputError, match="line 2"):
        read_episodes(path)


def test_table_marks_failures_like_the_paper():
    rows = [json.loads(_record("vp3d", 1, s, True, 10 + s).to_json()) for s in range(3)]
    rows += [json.loads(_record("operator", 1, s, s != 0, 20).to_json()) for s in range(3)]
    rows += [json.loads(_record("rl", 1, s, False).to_json()) for s in range(2)]
    cells = report.summarize(rows)
    assert cells[("vp3d", "1")].loops_mean == pytest.approx(11.0)
    assert cells[("vp3d", "1")].loops_std == pytest.approx(np.std([10, 11, 12], ddof=1))
    assert cells[("operator", "1")].successes == 2
    table = report.table_markdown(cells)
    assert "| vp3d | 11.00 | 1.00 |" in table
    assert "| operator | 20.00* | 0.00 |" in table
    assert "| rl | - | - |" in table
    assert report.loop_reduction(cells) == pytest.approx(100 * (1 - 11 / 20))
    assert "vp3d,1,3,3,1.0,11.0" in report.table_csv(cells)


def test_paper_table_is_printed_beside():
    text = report.paper_markdown()
    assert "31.14" in text and "| RL navigation (Behr et al.) | 53.67 | 31.04 | - | - |" in text


def test_bar_plot_writes_png(tmp_path):
    rows = [json.loads(_record("vp3d", t, 0, t != 3).to_json()) for t in (1, 2, 3)]
    out = report.save_bar_plot(report.summarize(rows), tmp_path / "loops.png")
    assert out.read_bytes()[:4] == b"\x89PNG"

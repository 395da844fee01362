"""The committed benchmark episodes are consistent with themselves and with the anatomy: each
success agrees with its own final error and r_th, and the true tip stays inside the lumen."""

import json
from pathlib import Path

import numpy as np
import pytest

from vp3d.records import read_episodes

RESULTS = Path(__file__).resolve().parents[2] / "results"
LOGS = sorted(RESULTS.glob("bench*/episodes.jsonl"))


@pytest.mark.parametrize("log", LOGS, ids=[p.parent.name for p in LOGS])
def test_success_agrees_with_final_error(log):
    rows = read_episodes(log)
    assert rows
    for r in rows:
        assert r["success"] == (r["error"] is None and r["final_error_mm"] <= r["r_th_mm"])
        final = np.linalg.norm(np.array(r["truth_tip_mm"][-1]) - np.array(r["target_mm"]))
        assert final == pytest.approx(r["final_error_mm"], abs=2e-3)
        assert r["loops"] == len(r["commands"])


@pytest.mark.parametrize("log", LOGS, ids=[p.parent.name for p in LOGS])
def test_true_tip_stays_in_the_lumen(log, phantom):
    for r in read_episodes(log):
        assert r["phantom"] == phantom.name
        tips = np.array(r["truth_tip_mm"])
        # The simulator's own bound (issue 3): distance to the centerline <= radius + 0.5 mm.
        assert phantom.tree.lumen_clearance_mm(tips).max() <= 0.5


def test_benchmark_records_are_the_fresh_world_records():
    """``vp3d bench`` reuses one world per worker and task; ``experiments/ws_tasks.py`` ran the
    same vp3d episodes (task, seed) with ``vp3d navigate``, a fresh world each. Reuse must not
    change an episode: the same loops and final error for every pair both files hold."""
    ws = [json.loads(line) for line in (RESULTS / "ws" / "runs.jsonl").read_text().splitlines()]
    bench = {(r["task"], r["seed"]): r for r in read_episodes(RESULTS / "bench" / "episodes.jsonl")
             if r["method"] == "vp3d"}
    pairs = [(w, bench[(w["task"], w["seed"])]) for w in ws if (w["task"], w["seed"]) in bench]
    assert len(pairs) == len(ws) >= 50
    for w, b in pairs:
        assert (b["loops"], b["success"]) == (w["sim_loops"], w["sim_success"]), (w["task"],
                                                                                  w["seed"])
        assert b["final_error_mm"] == pytest.approx(w["ws_final_error_mm"], abs=1e-3)

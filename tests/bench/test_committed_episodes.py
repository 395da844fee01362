"""The committed benchmark episodes are consistent with themselves and with the anatomy: each
success agrees with its own final error and r_th, and the true tip stays inside the lumen."""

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

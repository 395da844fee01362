"""The aggregator: the paper's Table I layout and the summary metrics, from episodes alone.

Everything here reads only the episode rows of ``episodes.jsonl`` (:func:`vp3d.records.
read_episodes`), so a committed table regenerates from the committed episodes. Layout as the
paper's Table I: mean and standard deviation of control loops per task and method over the
successful trials; "-" where every trial failed; "*" marks a method that failed some trials.
"""

from __future__ import annotations

import csv
import io
import math
import os
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["Cell", "summarize", "table_markdown", "summary_markdown", "table_csv",
           "loop_reduction", "save_bar_plot", "PAPER_TABLE_I", "paper_markdown"]

# VascularPilot3D, Table I (ex vivo, 5 trials per task): (mean, std) loops; None: all failed;
# std None with a mean: some trials failed ("*" in the paper).
PAPER_TABLE_I: dict[str, list[tuple[float, float | None] | None]] = {
    "VascularPilot3D": [(31.14, 25.98), (24.50, 10.91), (21.90, 6.75), (68.50, 43.15),
                        (30.65, 6.70)],
    "Surgeon": [(29.89, 11.70), (51.46, 20.93), (31.65, 11.46), (66.25, 23.00), (37.23, 11.56)],
    "RL navigation (Behr et al.)": [(53.67, 31.04), None, (40.67, 21.04), (57.00, None),
                                    (26.33, 8.11)],
}
PAPER_LOOP_REDUCTION_PCT = 18.38


@dataclass(frozen=True)
class Cell:
    """One (method, task) cell: trial counts and statistics over its episodes."""

    trials: int
    successes: int
    loops_mean: float | None      # over successful trials
    loops_std: float | None
    final_error_mm: float         # median over all trials
    max_force_n: float            # largest over all trials
    procedure_time_s: float | None   # mean over successful trials
    errors: int                   # episodes that ended in a world/backend error

    @property
    def success_rate(self) -> float:
        return self.successes / self.trials if self.trials else 0.0


def _key(row: dict[str, Any]) -> tuple[str, str]:
    task = row.get("task")
    return str(row["method"]), (str(task) if task is not None else str(row["target"]))


def summarize(rows: Sequence[dict[str, Any]]) -> dict[tuple[str, str], Cell]:
    """Group episodes by (method, task) into cells."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for row in rows:
        groups[_key(row)].append(row)
    cells = {}
    for key, group in groups.items():
        ok = [r for r in group if r["success"]]
        loops = np.array([r["loops"] for r in ok], float)
        times = [r.get("procedure_time_s") for r in ok if r.get("procedure_time_s") is not None]
        cells[key] = Cell(
            trials=len(group), successes=len(ok),
            loops_mean=float(loops.mean()) if len(ok) else None,
            loops_std=float(loops.std(ddof=1)) if len(ok) > 1 else (0.0 if ok else None),
            final_error_mm=float(np.median([r["final_error_mm"] for r in group])),
            max_force_n=float(max(r.get("max_force_n") or 0.0 for r in group)),
            procedure_time_s=float(np.mean(times)) if times else None,
            errors=sum(1 for r in group if r.get("error")))
    return cells


def _order(cells: dict[tuple[str, str], Cell]) -> tuple[list[str], list[str]]:
    methods = sorted({m for m, _ in cells}, key=lambda m: (
        ["vp3d", "vp3d-plus", "rl", "operator"].index(m)
        if m in ("vp3d", "vp3d-plus", "rl", "operator") else 9, m))
    tasks = sorted({t for _, t in cells}, key=lambda t: (not t.isdigit(), int(t) if t.isdigit()
                                                         else 0, t))
    return methods, tasks


def _loop_text(cell: Cell | None) -> tuple[str, str]:
    if cell is None:
        return "", ""
    if cell.successes == 0:
        return "-", "-"
    star = "*" if cell.successes < cell.trials else ""
    return f"{cell.loops_mean:.2f}{star}", f"{cell.loops_std:.2f}"


def table_markdown(cells: dict[tuple[str, str], Cell]) -> str:
    """Table I: mean/std control loops per task and method ("-": all failed, "*": some)."""
    methods, tasks = _order(cells)
    head = "| method | " + " | ".join(f"task {t} mean | std" for t in tasks) + " |"
    sep = "|---|" + "---:|---:|" * len(tasks)
    lines = [head, sep]
    for m in methods:
        parts = []
        for t in tasks:
            parts.extend(_loop_text(cells.get((m, t))))
        lines.append(f"| {m} | " + " | ".join(parts) + " |")
    return "\n".join(lines)


def summary_markdown(cells: dict[tuple[str, str], Cell]) -> str:
    """Success rate, median final error, largest force and mean procedure time per cell."""
    methods, tasks = _order(cells)
    lines = ["| method | task | success | loops mean ± std | final error (mm, median) | "
             "max force (N) | procedure time (s, mean) | world errors |",
             "|---|---|---:|---:|---:|---:|---:|---:|"]
    for m in methods:
        for t in tasks:
            c = cells.get((m, t))
            if c is None:
                continue
            mean, std = _loop_text(c)
            loops = "-" if mean == "-" else f"{mean} ± {std}"
            pt = "-" if c.procedure_time_s is None else f"{c.procedure_time_s:.0f}"
            lines.append(f"| {m} | {t} | {c.successes}/{c.trials} | {loops} | "
                         f"{c.final_error_mm:.1f} | {c.max_force_n:.3g} | {pt} | {c.errors} |")
    return "\n".join(lines)


def table_csv(cells: dict[tuple[str, str], Cell]) -> str:
    """One row per cell, machine-readable."""
    out = io.StringIO()
    w = csv.writer(out)
    w.writerow(["method", "task", "trials", "successes", "success_rate", "loops_mean",
                "loops_std", "final_error_mm_median", "max_force_n", "procedure_time_s_mean",
                "errors"])
    methods, tasks = _order(cells)
    for m in methods:
        for t in tasks:
            c = cells.get((m, t))
            if c is not None:
                w.writerow([m, t, c.trials, c.successes, round(c.success_rate, 4),
                            "" if c.loops_mean is None else round(c.loops_mean, 3),
                            "" if c.loops_std is None else round(c.loops_std, 3),
                            round(c.final_error_mm, 3), c.max_force_n,
                            "" if c.procedure_time_s is None else round(c.procedure_time_s, 2),
                            c.errors])
    return out.getvalue()


def loop_reduction(cells: dict[tuple[str, str], Cell], method: str = "vp3d",
                   reference: str = "operator") -> float | None:
    """Overall loop reduction of ``method`` versus ``reference`` (%), as the paper computes
    its 18.38 %: 1 - sum of mean loops / reference's sum, over tasks both solved at least once.
    None when no task qualifies."""
    _, tasks = _order(cells)
    a = b = 0.0
    for t in tasks:
        ca, cb = cells.get((method, t)), cells.get((reference, t))
        if ca and cb and ca.loops_mean is not None and cb.loops_mean is not None:
            a += ca.loops_mean
            b += cb.loops_mean
    return None if b == 0 else 100.0 * (1.0 - a / b)


def paper_markdown() -> str:
    """The paper's Table I, in the same layout, for printing beside ours."""
    lines = ["| method (paper, ex vivo, 5 trials) | " + " | ".join(
        f"task {t} mean | std" for t in range(1, 6)) + " |", "|---|" + "---:|---:|" * 5]
    for name, row in PAPER_TABLE_I.items():
        parts = []
        for cell in row:
            if cell is None:
                parts += ["-", "-"]
            else:
                parts += [f"{cell[0]:.2f}", "*" if cell[1] is None else f"{cell[1]:.2f}"]
        lines.append(f"| {name} | " + " | ".join(parts) + " |")
    return "\n".join(lines)


def save_bar_plot(cells: dict[tuple[str, str], Cell], path: str | os.PathLike,
                  title: str = "Control loops per task (mean ± std over successful trials)"
                  ) -> Path:
    """Grouped bars of mean loops with std error bars; a cross marks an all-failed cell."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods, tasks = _order(cells)
    fig, ax = plt.subplots(figsize=(1.6 + 1.3 * len(tasks), 3.6), dpi=120)
    width = 0.8 / max(len(methods), 1)
    x = np.arange(len(tasks))
    for i, m in enumerate(methods):
        means, stds, failed = [], [], []
        for t in tasks:
            c = cells.get((m, t))
            ok = c is not None and c.loops_mean is not None
            means.append(c.loops_mean if ok else 0.0)
            stds.append(c.loops_std if ok else 0.0)
            failed.append(c is not None and not ok)
        pos = x - 0.4 + width * (i + 0.5)
        ax.bar(pos, means, width, yerr=stds, capsize=2, label=m)
        for p, f in zip(pos, failed):
            if f:
                ax.plot(p, 1.0, "kx")
    ax.set_xticks(x, [f"task {t}" for t in tasks])
    ax.set_ylabel("control loops")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7, frameon=False)
    fig.tight_layout()
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(path)
    return path


def fmt_pct(x: float | None) -> str:
    return "n/a" if x is None or not math.isfinite(x) else f"{x:.2f} %"

"""The learning curve: training-episode success and return against environment steps.

Reads the ``episodes.csv`` that :func:`vp3d.baselines.rl.train.train` appends to (one row per
finished training episode: ``timesteps, task, return, length, success``) and plots a moving
average of success and return; also summarises how flat the curve is at the end.
"""

from __future__ import annotations

import csv
import os
from pathlib import Path

import numpy as np

__all__ = ["read_episodes", "moving_average", "flatness", "plot_curve"]


def read_episodes(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Columns of ``episodes.csv`` as arrays (empty arrays for a missing or empty file)."""
    cols: dict[str, list[float]] = {"timesteps": [], "task": [], "return": [], "length": [],
                                    "success": []}
    path = Path(path)
    if path.is_file():
        with open(path, newline="") as f:
            for row in csv.DictReader(f):
                for key in cols:
                    cols[key].append(float(row[key]))
    return {k: np.asarray(v) for k, v in cols.items()}


def moving_average(x: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over up to ``window`` values (same length as ``x``)."""
    if len(x) == 0:
        return x
    c = np.concatenate([[0.0], np.cumsum(x, dtype=float)])
    i = np.arange(1, len(x) + 1)
    lo = np.maximum(i - window, 0)
    return (c[i] - c[lo]) / (i - lo)


def flatness(episodes: dict[str, np.ndarray], fraction: float = 0.2) -> dict[str, float]:
    """Success rate and mean return over the first and second half of the last ``fraction``
    of the training steps: a flat curve has small differences."""
    t = episodes["timesteps"]
    if len(t) < 4:
        return {}
    start = t[-1] - fraction * t[-1]
    mid = (start + t[-1]) / 2
    a, b = (t >= start) & (t < mid), t >= mid
    if not a.any() or not b.any():
        return {}
    s, r = episodes["success"], episodes["return"]
    return {"window_steps": float(t[-1] - start), "success_first_half": float(s[a].mean()),
            "success_second_half": float(s[b].mean()), "return_first_half": float(r[a].mean()),
            "return_second_half": float(r[b].mean()), "episodes": int(a.sum() + b.sum())}


def plot_curve(episodes: dict[str, np.ndarray], path: str | os.PathLike, *,
               window: int = 100, title: str = "RL baseline") -> Path:
    """Write the learning-curve PNG (moving averages over ``window`` episodes)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = episodes["timesteps"]
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    if len(t):
        ax1.plot(t, episodes["success"], ".", ms=2, alpha=0.15, color="tab:blue")
        ax1.plot(t, moving_average(episodes["success"], window), color="tab:blue")
        ax2.plot(t, episodes["return"], ".", ms=2, alpha=0.15, color="tab:orange")
        ax2.plot(t, moving_average(episodes["return"], window), color="tab:orange")
    ax1.set_ylabel(f"success (mean of {window} episodes)")
    ax1.set_ylim(-0.05, 1.05)
    ax2.set_ylabel("episode return")
    ax2.set_xlabel("environment steps (RL fine-tuning, exploring)")
    ax1.set_title(title)
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path

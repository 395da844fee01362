"""Episode records: one JSON line per finished episode in ``DIR/episodes.jsonl`` (DESIGN §5).

A line is appended, flushed and synced when its episode ends, so an interrupted run loses at
most the episode in flight. A run killed in the middle of writing leaves a partial last line;
:class:`EpisodeLog` cuts it off before appending, so resuming never duplicates or corrupts an
episode. The aggregator reads these files only.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from vp3d.errors import InputError

__all__ = ["EpisodeRecord", "EpisodeLog", "read_episodes", "episode_key"]


@dataclass(frozen=True)
class EpisodeRecord:
    """One episode, as the harness saw it (ground truth from the world, estimates from the
    method). ``success``: the true tip within ``r_th_mm`` of the target when the episode ended."""

    phantom: str
    task: int | None
    target: str
    method: str
    seed: int
    success: bool
    stop_reason: str            # "reached" | "method_done" | "loop_limit" | "error"
    loops: int
    final_error_mm: float
    r_th_mm: float
    target_mm: list[float]
    truth_tip_mm: list[list[float]]
    estimated_tip_mm: list[list[float] | None]
    commands: list[list[float]]
    max_force_n: float
    compute_ms: list[float]
    setup_commands: int
    sim_time_s: float
    procedure_time_s: float
    error: str | None = None
    world: str = "sim"
    config: dict[str, Any] = field(default_factory=dict)
    version: str = ""

    def to_json(self) -> str:
        return json.dumps(asdict(self), separators=(",", ":"), allow_nan=False)


def episode_key(row: dict[str, Any]) -> tuple:
    """What makes an episode unique within a run: (phantom, task, target, method, seed)."""
    return (row["phantom"], row["task"], row["target"], row["method"], int(row["seed"]))


def _rows(path: Path) -> Iterator[tuple[int, dict[str, Any] | None, int]]:
    """(line number, parsed row or None for a partial last line, byte offset after the line)."""
    offset = 0
    with open(path, "rb") as f:
        lines = f.readlines()
    for i, raw in enumerate(lines, 1):
        offset += len(raw)
        text = raw.decode("utf-8", errors="replace").strip()
        if not text:
            continue
        complete = raw.endswith(b"\n")
        try:
            row = json.loads(text)
        except json.JSONDecodeError:
            if not complete and i == len(lines):
                yield i, None, offset - len(raw)
                return
            raise InputError(f"line {i} is not valid JSON", file=str(path)) from None
        if not isinstance(row, dict):
            raise InputError(f"line {i} is not a JSON object", file=str(path))
        missing = [k for k in ("phantom", "task", "target", "method", "seed", "success")
                   if k not in row]
        if missing:
            raise InputError(f"line {i} lacks {missing[0]!r}", file=str(path))
        yield i, row, offset


def read_episodes(path: str | os.PathLike) -> list[dict[str, Any]]:
    """Every complete episode in ``path`` (a partial last line, from a killed run, is left out)."""
    path = Path(path)
    if not path.is_file():
        raise InputError("no such file", file=str(path))
    return [row for _, row, _ in _rows(path) if row is not None]


class EpisodeLog:
    """Appends records to ``path``; with ``resume`` keeps the finished ones (and reports their
    keys), without it refuses to overwrite an existing non-empty log."""

    def __init__(self, path: str | os.PathLike, *, resume: bool = False):
        self.path = Path(path)
        self.finished: set[tuple] = set()
        if self.path.exists() and self.path.stat().st_size > 0:
            if not resume:
                raise InputError("already exists; pass --resume to continue it or choose "
                                 "another --out", file=str(self.path))
            good_end = 0
            for _, row, end in _rows(self.path):
                if row is None:
                    break
                self.finished.add(episode_key(row))
                good_end = end
            if good_end < self.path.stat().st_size:
                with open(self.path, "r+b") as f:   # drop a partial last line
                    f.truncate(good_end)
        self.path.parent.mkdir(parents=True, exist_ok=True)

    def append(self, record: EpisodeRecord) -> None:
        """Write one record as a line, flushed and synced before returning."""
        self.append_line(record.to_json())

    def append_line(self, line: str) -> None:
        """Write one record's JSON line (as :meth:`EpisodeRecord.to_json` gives it; episodes
        from worker processes arrive that way), flushed and synced before returning."""
        with open(self.path, "a", encoding="utf-8") as f:
            f.write(line + "\n")
            f.flush()
            os.fsync(f.fileno())
        self.finished.add(episode_key(json.loads(line)))

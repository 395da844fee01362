"""``vp3d bench``: the five-task benchmark, every episode on record.

Episodes (task x method x trial) run in a process pool; the parent appends each finished
episode to ``OUT/episodes.jsonl`` at once (flushed and synced), so an interrupted run loses at
most the episodes in flight, and ``--resume`` skips the finished ones. The tables are then
aggregated from ``episodes.jsonl`` alone (``vp3d.report``).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass
from pathlib import Path

from vp3d.errors import InputError
from vp3d.jsonfile import write_text_atomic

__all__ = ["BenchConfig", "run_bench", "write_tables", "register"]

QUICK = dict(tasks=(1, 2, 3, 4, 5), trials=1, methods=("vp3d",), max_loops=120)


@dataclass(frozen=True)
class BenchConfig:
    """A benchmark run: saved as ``OUT/config.json`` next to the episodes."""

    tasks: tuple[int, ...] = (1, 2, 3, 4, 5)
    trials: int = 20
    methods: tuple[str, ...] = ("vp3d", "vp3d-plus", "rl", "operator")
    seed: int = 0
    phantom: str = "default"
    world: str = "sim"
    r_th_mm: float = 5.0
    max_loops: int = 200
    workers: int = 2

    def jobs(self) -> list[tuple[int, str, int]]:
        """(task, method, episode seed) in a fixed order; trial i of every method and task
        uses seed ``seed + i``, so methods face the same worlds."""
        return [(t, m, self.seed + i) for i in range(self.trials) for t in self.tasks
                for m in self.methods]


_WORLDS: dict = {}   # per worker process: (phantom, task, world kind) -> a reusable world


def _episode(config: BenchConfig, task: int, method_name: str, seed: int) -> str:
    """Run one episode in a worker; returns its JSON line."""
    from vp3d.cli.harness import HarnessConfig, make_world, run_episode
    from vp3d.cli.phantom_cmd import resolve_phantom
    from vp3d.cli.registry import make_method, preop_map

    key = (config.phantom, task, config.world)
    if key not in _WORLDS:
        phantom = resolve_phantom(config.phantom)
        _WORLDS[key] = (phantom, make_world(phantom, task, seed, config.world))
    phantom, world = _WORLDS[key]
    method = make_method(method_name, seed)
    record = run_episode(phantom, task, phantom.task(task).target, method, seed,
                         HarnessConfig(config.world, config.r_th_mm, config.max_loops),
                         world=world, tree=preop_map(phantom, method_name), label=method_name)
    return record.to_json()


def _progress(total: int, done: int):
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn

    progress = Progress("[progress.description]{task.description}", BarColumn(),
                        MofNCompleteColumn(), TimeElapsedColumn(), transient=False)
    bar = progress.add_task("episodes", total=total, completed=done)
    return progress, bar


def run_bench(config: BenchConfig, out: Path, *, resume: bool = False) -> dict[str, int]:
    """Run every unfinished episode of ``config`` into ``out/episodes.jsonl``."""
    from vp3d.cli.registry import check_method
    from vp3d.records import EpisodeLog

    for m in config.methods:
        check_method(m)
    out.mkdir(parents=True, exist_ok=True)
    saved = out / "config.json"
    if resume and saved.exists():
        old = json.loads(saved.read_text())
        if {k: v for k, v in old.items() if k != "workers"} != {
                k: (list(v) if isinstance(v, tuple) else v)
                for k, v in asdict(config).items() if k != "workers"}:
            raise InputError("differs from this run's settings; --resume needs the same ones",
                             file=str(saved))
    log = EpisodeLog(out / "episodes.jsonl", resume=resume)
    write_text_atomic(saved, json.dumps(asdict(config), indent=1))
    from vp3d.cli.phantom_cmd import resolve_phantom

    phantom_name = resolve_phantom(config.phantom).name
    todo = [j for j in config.jobs() if (phantom_name, j[0], _target(config, j[0]), j[1],
                                         j[2]) not in log.finished]
    stats = {"skipped": len(config.jobs()) - len(todo), "run": 0, "failed": 0}
    progress, bar = _progress(len(config.jobs()), stats["skipped"])
    with progress, ProcessPoolExecutor(max_workers=max(1, config.workers)) as pool:
        pending: dict[Future, tuple] = {}
        queue = list(todo)
        try:
            while queue or pending:
                while queue and len(pending) < 2 * max(1, config.workers):
                    job = queue.pop(0)
                    pending[pool.submit(_episode, config, *job)] = job
                finished, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in finished:
                    pending.pop(fut)
                    line = fut.result()
                    log.append_line(line)
                    stats["run"] += 1
                    stats["failed"] += not json.loads(line)["success"]
                    progress.advance(bar)
        except BaseException:
            for fut in pending:
                fut.cancel()
            pool.shutdown(wait=False, cancel_futures=True)
            raise
    return stats


def _target(config: BenchConfig, task: int) -> str:
    from vp3d.cli.phantom_cmd import resolve_phantom

    return resolve_phantom(config.phantom).task(task).target


def write_tables(out: Path, title: str = "Five-task benchmark") -> Path:
    """Aggregate ``out/episodes.jsonl`` into ``table.md``, ``table.csv`` and ``loops.png``."""
    from vp3d import report
    from vp3d.records import read_episodes

    rows = read_episodes(out / "episodes.jsonl")
    cells = report.summarize(rows)
    reduction = report.loop_reduction(cells)
    text = "\n\n".join([
        f"# {title}", f"{len(rows)} episodes from `episodes.jsonl`.",
        "## Control loops (Table I layout)", report.table_markdown(cells),
        "'-': every trial failed; '*': some trials failed (mean and std over the successes).",
        "## The paper's Table I (ex vivo), for comparison", report.paper_markdown(),
        "## Success, error, force, time", report.summary_markdown(cells),
        f"Overall loop reduction of vp3d versus the operator model: "
        f"{report.fmt_pct(reduction)} (the paper: {report.PAPER_LOOP_REDUCTION_PCT} % versus "
        f"its surgeon)."])
    write_text_atomic(out / "table.csv", report.table_csv(cells))
    report.save_bar_plot(cells, out / "loops.png")
    return write_text_atomic(out / "table.md", text + "\n")


def _run(args: argparse.Namespace) -> int:
    def ints(text: str, field: str) -> tuple[int, ...]:
        try:
            return tuple(int(x) for x in text.split(","))
        except ValueError:
            raise InputError(f"expected comma-separated integers, got {text!r}",
                             field=field) from None

    if args.trials is not None and args.trials < 1:
        raise InputError(f"must be at least 1, got {args.trials}", field="--trials")
    if args.workers < 1:
        raise InputError(f"must be at least 1, got {args.workers}", field="--workers")
    base = QUICK if args.quick else {}
    tasks = ints(args.tasks, "--tasks") if args.tasks else base.get("tasks", (1, 2, 3, 4, 5))
    bad = [t for t in tasks if t not in range(1, 6)]
    if bad:
        raise InputError(f"no task {bad[0]} (tasks are 1-5)", field="--tasks")
    methods = (tuple(args.methods.split(",")) if args.methods
               else base.get("methods", BenchConfig.methods))
    config = BenchConfig(tasks=tasks, trials=args.trials or base.get("trials", 20),
                         methods=methods, seed=args.seed, phantom=args.phantom,
                         world=args.world, max_loops=args.max_loops or base.get("max_loops",
                                                                                200),
                         workers=args.workers)
    out = Path(args.out)
    t0 = time.perf_counter()
    stats = run_bench(config, out, resume=args.resume)
    table = write_tables(out)
    print(f"{stats['run']} episodes run ({stats['failed']} failed), {stats['skipped']} "
          f"resumed, {time.perf_counter() - t0:.0f} s -> {table}")
    print(table.read_text().split("## The paper")[0].split("## Control loops (Table I layout)")[1])
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="the five-task benchmark (Table I)")
    p.add_argument("--quick", action="store_true",
                   help="one trial per task, vp3d only (a few minutes on 2 cores)")
    p.add_argument("--tasks", help="comma-separated task numbers (default 1,2,3,4,5)")
    p.add_argument("--trials", type=int, help="trials per task and method (default 20)")
    p.add_argument("--methods", help="comma-separated: vp3d, vp3d-plus, rl, operator, or "
                   "package.module:factory for your own")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--phantom", default="default", help="'default' or a phantom folder")
    p.add_argument("--world", choices=("sim", "kinematic"), default="sim",
                   help="sim: the PyBullet simulator; kinematic: the fast test fake")
    p.add_argument("--max-loops", type=int, help="loop limit per episode (default 200)")
    p.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    p.add_argument("--out", default="bench-out", help="output folder (default bench-out)")
    p.add_argument("--resume", action="store_true", help="continue an interrupted run")
    p.set_defaults(run=_run)

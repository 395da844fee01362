"""VascularPilot3D over the hardware path: every task, N seeds, ``vp3d navigate --backend ws://``
against ``vp3d serve-sim`` (the PyBullet simulator behind a rosbridge-v2 server on loopback), and
the same episode in process (``--backend sim``) beside it.

Each pair runs as two command-line processes, exactly as a user would; the table says whether
each succeeded (judged from the simulator's truth, which the pilot never sees) and whether the
two records agree (the same commands, loops and final error: the socket path changes nothing).

    .venv/bin/python experiments/ws_tasks.py --seeds 10 --out results/ws
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from vp3d.jsonfile import write_text_atomic

CLI = [sys.executable, "-m", "vp3d.cli.main"]


def _serve(task: int, seed: int) -> tuple[subprocess.Popen, str]:
    proc = subprocess.Popen([*CLI, "serve-sim", "--task", str(task), "--seed", str(seed),
                             "--port", "0"], stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True)
    assert proc.stdout is not None
    for line in proc.stdout:
        m = re.search(r"on (ws://\S+)\s*$", line)
        if m:
            return proc, m.group(1)
    raise RuntimeError(f"serve-sim did not start for task {task} seed {seed}")


def _navigate(task: int, seed: int, backend: str, out: Path, max_loops: int) -> dict:
    run = subprocess.run([*CLI, "navigate", "--task", str(task), "--seed", str(seed),
                          "--backend", backend, "--max-loops", str(max_loops), "--json", str(out)],
                         capture_output=True, text=True)
    if run.returncode not in (0, 1) or not out.exists():
        raise RuntimeError(f"navigate task {task} seed {seed} {backend}: exit {run.returncode}: "
                           f"{run.stderr.strip().splitlines()[-1:]}")
    return json.loads(out.read_text())


def one(task: int, seed: int, out: Path, max_loops: int) -> dict:
    t0 = time.perf_counter()
    server, url = _serve(task, seed)
    try:
        remote = _navigate(task, seed, url, out / f"ws_t{task}_s{seed}.json", max_loops)
    finally:
        server.kill()
        server.wait()
    ws_s = time.perf_counter() - t0
    local = _navigate(task, seed, "sim", out / f"sim_t{task}_s{seed}.json", max_loops)
    same = (remote["commands"] == local["commands"] and remote["loops"] == local["loops"]
            and abs(remote["final_error_mm"] - local["final_error_mm"]) < 1e-6)
    return {"task": task, "seed": seed, "ws_success": remote["success"],
            "ws_loops": remote["loops"], "ws_final_error_mm": remote["final_error_mm"],
            "sim_success": local["success"], "sim_loops": local["loops"], "identical": same,
            "ws_wall_s": round(ws_s, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", default="1,2,3,4,5")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--max-loops", type=int, default=200)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default="results/ws")
    ap.add_argument("--records", default=None,
                    help="keep every episode record here (default: a temporary folder)")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    runs = Path(args.records or tempfile.mkdtemp(prefix="vp3d-ws-"))
    runs.mkdir(parents=True, exist_ok=True)
    jobs = [(int(t), s) for t in args.tasks.split(",") for s in range(args.seeds)]
    t0 = time.perf_counter()
    with ThreadPoolExecutor(args.workers) as ex:
        rows = list(ex.map(lambda j: one(j[0], j[1], runs, args.max_loops), jobs))
    wall = time.perf_counter() - t0
    lines = ["# vp3d over `--backend ws://` against `vp3d serve-sim` (physics)", "",
             f"`python experiments/ws_tasks.py --seeds {args.seeds}`: {len(rows)} pairs, "
             f"{wall / 60:.1f} min wall on {args.workers} workers.", "",
             "| task | ws success | ws loops (mean) | in-process success | identical records |",
             "|---|---:|---:|---:|---:|"]
    for task in sorted({r["task"] for r in rows}):
        rs = [r for r in rows if r["task"] == task]
        ok = [r["ws_loops"] for r in rs if r["ws_success"]]
        mean = f"{sum(ok) / len(ok):.1f}" if ok else "-"
        lines.append(f"| {task} | {sum(r['ws_success'] for r in rs)}/{len(rs)} | {mean} | "
                     f"{sum(r['sim_success'] for r in rs)}/{len(rs)} | "
                     f"{sum(r['identical'] for r in rs)}/{len(rs)} |")
    write_text_atomic(out / "runs.jsonl", "".join(json.dumps(r) + "\n" for r in rows))
    text = "\n".join(lines) + "\n"
    write_text_atomic(out / "table.md", text)
    print(text)


if __name__ == "__main__":
    main()

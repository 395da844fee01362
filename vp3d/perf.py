"""Benchmarks behind ``vp3d perf``: per-module latency, medians on one core.

Each benchmark returns metrics ``{NAME: {"value": number, "unit": str}}``; the command line
merges them into ``{"metrics": ..., "machine": ...}`` (the stable ``vp3d perf --json`` format).
Baselines (networkx for planning) are measured in the same run on the same data, so ratios are
meaningful on a shared, noisy machine.
"""

from __future__ import annotations

import os
import platform
import time
from collections.abc import Callable

import numpy as np

from vp3d.tree import VesselTree

__all__ = ["vessel_like_tree", "bench_planning", "machine_info", "BENCHMARKS"]

Metrics = dict[str, dict[str, float | str]]


def vessel_like_tree(n_nodes: int, rng: np.random.Generator, *,
                     chain_mm: tuple[int, int] = (20, 200),
                     spacing_mm: float = 1.0) -> VesselTree:
    """A random vessel-like tree: branches of ``chain_mm`` nodes (1 mm apart) that split in two.

    Branches are grown breadth-first from the root with smoothly turning directions, as a
    centerline tree of a real angiogram would be; the tree has exactly ``n_nodes`` nodes.
    """
    points = np.zeros((n_nodes, 3))
    parents = np.full(n_nodes, -1, np.int64)
    count = 1
    frontier = [(0, np.array([0.0, 0.0, 1.0]))]
    while count < n_nodes:
        next_frontier = []
        for start, direction in frontier:
            for _ in range(2 if start else 1):
                length = int(rng.integers(*chain_mm))
                length = min(length, n_nodes - count)
                if length <= 0:
                    break
                d = direction + rng.normal(scale=0.6, size=3)
                d /= np.linalg.norm(d)
                turn = rng.normal(scale=0.02, size=(length, 3))
                dirs = d + np.cumsum(turn, axis=0)
                dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
                idx = np.arange(count, count + length)
                points[idx] = points[start] + np.cumsum(dirs * spacing_mm, axis=0)
                parents[idx] = np.concatenate([[start], idx[:-1]])
                count += length
                next_frontier.append((int(idx[-1]), dirs[-1]))
        frontier = next_frontier or [(int(count - 1), np.array([0.0, 0.0, 1.0]))]
    return VesselTree.from_arrays(points, parents, np.full(n_nodes, 2.0))


def _median_us(fn: Callable[[int, int], object], pairs: np.ndarray) -> float:
    times = []
    for a, b in pairs.tolist():
        t0 = time.perf_counter()
        fn(a, b)
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e6)


def bench_planning(n_nodes: int = 100_000, n_queries: int = 2_000, n_baseline: int = 30,
                   seed: int = 0) -> Metrics:
    """Route query time on an ``n_nodes`` vessel-like tree: the tree's ancestor climb versus
    networkx's Dijkstra on the same graph and node pairs (edge length in mm as weight)."""
    import networkx as nx

    rng = np.random.default_rng(seed)
    tree = vessel_like_tree(n_nodes, rng)
    pairs = rng.integers(0, n_nodes, size=(n_queries, 2))
    tree.path(0, 1)  # warm the lazy parts
    ours = _median_us(tree.path, pairs)
    graph = nx.Graph()
    e = tree.edges
    w = np.linalg.norm(tree.points_mm[e[:, 0]] - tree.points_mm[e[:, 1]], axis=1)
    graph.add_weighted_edges_from(zip(e[:, 0].tolist(), e[:, 1].tolist(), w.tolist()))
    theirs = _median_us(lambda a, b: nx.dijkstra_path(graph, a, b), pairs[:n_baseline])
    return {
        "planning_query_us": {"value": round(ours, 2), "unit": "us"},
        "planning_dijkstra_query_us": {"value": round(theirs, 1), "unit": "us"},
        "planning_speedup_vs_dijkstra": {"value": round(theirs / ours, 1), "unit": "x"},
        "planning_tree_nodes": {"value": n_nodes, "unit": "nodes"},
    }


# The packages whose kernels set the loop's numbers (and, across machines, its records).
_PACKAGES = ("numpy", "scipy", "torch", "numba", "opencv-python-headless", "scikit-image",
             "pybullet")


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_info() -> dict[str, str | int]:
    """What the numbers were measured on: platform, CPU model, core count, Python and the
    versions of the numerical packages (absent ones left out)."""
    from importlib import metadata

    info: dict[str, str | int] = {"platform": platform.platform(),
                                  "processor": platform.processor() or platform.machine(),
                                  "cpu_model": _cpu_model(), "cpus": os.cpu_count() or 0,
                                  "python": platform.python_version()}
    for name in _PACKAGES:
        try:
            info[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
    return info


def _lazy(module: str, name: str) -> Callable[[], Metrics]:
    """A benchmark whose module is imported only when it runs (torch, skimage are slow)."""
    def run() -> Metrics:
        import importlib

        return getattr(importlib.import_module(module), name)()
    run.__name__ = name
    return run


BENCHMARKS: dict[str, Callable[[], Metrics]] = {
    "planning": bench_planning,
    "mapping": _lazy("vp3d.perception.mapping_bench", "bench_mapping"),
    "seg2d": _lazy("vp3d.perception.classic_bench", "bench_classic"),
    "guidewire": _lazy("vp3d.perception.guidewire_bench", "bench_guidewire"),
    "registration": _lazy("vp3d.registration.bench", "bench_registration"),
    "strategy": _lazy("vp3d.strategy", "bench_strategy"),
}

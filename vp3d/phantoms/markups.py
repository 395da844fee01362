"""Centerlines from 3D Slicer curve markups (``.mrk.json``), merged into one :class:`VesselTree`.

Slicer's Vascular Modeling Toolkit ("Extract centerline") writes one ``Curve`` markup per branch,
with a per-control-point ``Radius`` measurement. Branch curves usually run from the common inlet
and so overlap their parents, or start on (or inside the lumen of) another curve.
:func:`merge_curves` folds those overlaps onto shared nodes and roots the tree at the entry.
"""

from __future__ import annotations

import heapq
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from vp3d.errors import InputError
from vp3d.jsonfile import read_json
from vp3d.tree import VesselTree

__all__ = ["Curve", "merge_curves", "read_markups", "write_markups"]

SCHEMA = ("https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/"
          "Resources/Schema/markups-schema-v1.0.3.json#")
_UNITS_TO_MM = {"mm": 1.0, "um": 1e-3, "cm": 10.0, "m": 1e3}
FloatArray = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class Curve:
    """A named centerline polyline: ``points_mm`` (n, 3) in LPS mm, ``radii_mm`` (n,) > 0, n >= 2.

    Arrays are copied to read-only float64; bad shapes, NaN and non-positive radii raise
    :class:`InputError`.
    """

    name: str
    points_mm: FloatArray
    radii_mm: FloatArray

    def __post_init__(self) -> None:
        p = np.array(self.points_mm, dtype=np.float64)
        r = np.array(self.radii_mm, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3 or len(p) < 2:
            raise InputError(f"expected shape (n >= 2, 3), got {p.shape}", field="points_mm")
        if r.shape != (len(p),):
            raise InputError(f"expected shape ({len(p)},), got {r.shape}", field="radii_mm")
        if not (np.isfinite(p).all() and np.isfinite(r).all()):
            raise InputError("contains NaN or infinite values", field="points_mm/radii_mm")
        if (r <= 0).any():
            raise InputError(f"must be positive, got {r.min():g}", field="radii_mm")
        if not (p != p[0]).any():
            raise InputError("all points coincide", field="points_mm")
        for name, arr in (("points_mm", p), ("radii_mm", r)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)


# ---------------------------------------------------------------------------- reading / writing
def _number(value: Any, field: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(f"expected a number, got {json.dumps(value)[:40]}", field=field)
    if not math.isfinite(value):
        raise InputError(f"must be finite, got {value}", field=field)
    return float(value)


def _get(obj: Any, key: str, kind: type, field: str) -> Any:
    if not isinstance(obj, dict):
        raise InputError(f"expected a JSON object with key {key!r}", field=field or None)
    if key not in obj:
        raise InputError(f"missing key {key!r}", field=field or None)
    if not isinstance(obj[key], kind):
        what = {list: "array", dict: "object", str: "string"}[kind]
        raise InputError(f"expected a JSON {what}", field=f"{field}.{key}".lstrip("."))
    return obj[key]


def _scale(units: Any, field: str) -> float:
    code = units.get("codeValue") if isinstance(units, dict) else units  # UCUM coded entry or text
    if not isinstance(code, str) or code not in _UNITS_TO_MM:
        raise InputError(f"unknown units {json.dumps(units)}; expected one of "
                         f"{', '.join(_UNITS_TO_MM)}", field=field)
    return _UNITS_TO_MM[code]


def _read_curve(m: dict[str, Any], f: str) -> Curve:
    system = m.get("coordinateSystem", "LPS")  # Slicer's own default
    if system not in ("LPS", "RAS"):
        raise InputError(f"expected 'LPS' or 'RAS', got {json.dumps(system)}",
                         field=f"{f}.coordinateSystem")
    scale = _scale(m.get("coordinateUnits", "mm"), f"{f}.coordinateUnits")
    name = m.get("name", f)
    if not isinstance(name, str):
        raise InputError("expected a JSON string", field=f"{f}.name")
    cps = _get(m, "controlPoints", list, f)
    if len(cps) < 2:
        raise InputError(f"a centerline needs at least 2 control points, got {len(cps)}",
                         field=f"{f}.controlPoints")
    pts = []
    for j, cp in enumerate(cps):
        pos = _get(cp, "position", list, f"{f}.controlPoints[{j}]")
        pf = f"{f}.controlPoints[{j}].position"
        if len(pos) != 3:
            raise InputError(f"expected 3 coordinates, got {len(pos)}", field=pf)
        pts.append([_number(v, pf) for v in pos])
    points = np.asarray(pts) * scale
    if system == "RAS":
        points[:, :2] *= -1.0
    if np.linalg.norm(points - points[0], axis=1).max() == 0.0:
        raise InputError("all control points coincide", field=f"{f}.controlPoints")
    meas = m.get("measurements", [])
    if not isinstance(meas, list):
        raise InputError("expected a JSON array", field=f"{f}.measurements")
    k = next((k for k, x in enumerate(meas)
              if isinstance(x, dict) and str(x.get("name", "")).lower() == "radius"), None)
    if k is None:
        raise InputError("no 'Radius' measurement (export the centerline with radii)",
                         field=f"{f}.measurements")
    mf = f"{f}.measurements[{k}]"
    values = _get(meas[k], "controlPointValues", list, mf)
    if len(values) != len(cps):
        raise InputError(f"has {len(values)} values for {len(cps)} control points",
                         field=f"{mf}.controlPointValues")
    radii = np.array([_number(v, f"{mf}.controlPointValues[{j}]") for j, v in enumerate(values)])
    radii *= _scale(meas[k]["units"], f"{mf}.units") if "units" in meas[k] else scale
    if (radii <= 0).any():
        j = int(np.argmin(radii))
        raise InputError(f"radius must be positive, got {values[j]}",
                         field=f"{mf}.controlPointValues[{j}]")
    return Curve(name, points, radii)


def read_markups(path: str | Path) -> list[Curve]:
    """Every ``Curve`` markup in a Slicer ``.mrk.json`` file, in file order, in LPS mm.

    RAS files are converted (x and y negated); mm, um, cm and m are accepted. Other markup types
    (fiducials, planes, closed curves) are skipped. Any problem raises a one-line
    :class:`InputError` naming the file and the JSON field, e.g. ``markups[1].controlPoints[3]
    .position``; a file with no curve at all is an error.
    """
    doc = read_json(path)
    try:
        schema = doc.get("@schema", SCHEMA) if isinstance(doc, dict) else SCHEMA
        if not (isinstance(schema, str) and "markups-schema" in schema.lower()):
            raise InputError(f"not a Slicer markups schema: {json.dumps(schema)[:80]}",
                             field="@schema")
        markups = _get(doc, "markups", list, "")
        curves, types = [], []
        for i, m in enumerate(markups):
            kind = _get(m, "type", str, f"markups[{i}]")
            types.append(kind)
            if kind == "Curve":
                curves.append(_read_curve(m, f"markups[{i}]"))
    except InputError as err:
        raise err.at(file=path) from None
    if not curves:
        raise InputError(f"no 'Curve' markup (found: {', '.join(types) or 'none'})",
                         file=path, field="markups")
    return curves


def write_markups(path: str | Path, curves: Sequence[Curve]) -> None:
    """Write ``curves`` as Slicer curve markups (LPS, mm, one ``Radius`` measurement each).

    Floats are written at full precision, so :func:`read_markups` returns the same numbers.
    """
    markups = [{
        "type": "Curve", "coordinateSystem": "LPS", "coordinateUnits": "mm", "name": c.name,
        "controlPoints": [{"id": str(j + 1), "label": f"{c.name}-{j + 1}",
                           "position": [float(v) for v in p], "positionStatus": "defined"}
                          for j, p in enumerate(c.points_mm)],
        "measurements": [{"name": "Radius", "enabled": False, "units": "mm",
                          "controlPointValues": [float(r) for r in c.radii_mm]}],
    } for c in curves]
    Path(path).write_text(json.dumps({"@schema": SCHEMA, "markups": markups}, indent=1) + "\n",
                          encoding="utf-8")


# ---------------------------------------------------------------------------- merging
def _resample(c: Curve, spacing: float | None) -> tuple[FloatArray, FloatArray]:
    p, r = c.points_mm, c.radii_mm
    keep = np.concatenate([[True], np.linalg.norm(np.diff(p, axis=0), axis=1) > 1e-9])
    p, r = p[keep], r[keep]
    if spacing is None:
        return p, r
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    # Stations measured from the curve's start, so curves sharing a start share stations too.
    t = np.arange(0.0, s[-1], spacing)
    if len(t) > 1 and s[-1] - t[-1] < 0.5 * spacing:
        t = t[:-1]
    t = np.append(t, s[-1])
    return np.stack([np.interp(t, s, p[:, k]) for k in range(3)], axis=1), np.interp(t, s, r)


def _resolve_entry(curves: Sequence[Curve], entry: str | ArrayLike,
                   snap: float) -> tuple[int, bool]:
    """(curve index, whether the curve must be reversed so the entry is its first point)."""
    names = [c.name for c in curves]
    if isinstance(entry, str):
        name, reverse = entry, False
        base, _, end = entry.rpartition(":")
        if end in ("start", "end") and base in names:
            name, reverse = base, end == "end"
        if names.count(name) != 1:
            problem = "several curves are named" if name in names else "no curve named"
            raise InputError(f"{problem} {name!r} (curves: {', '.join(names)})", field="entry")
        return names.index(name), reverse
    q = np.asarray(entry, dtype=np.float64)
    if q.shape != (3,) or not np.isfinite(q).all():
        raise InputError("expected a curve name or a finite 3D point in mm", field="entry")
    ends = [(float(np.linalg.norm(q - c.points_mm[e])), i, e) for i, c in enumerate(curves)
            for e in (0, -1)]
    d, i, e = min(ends)
    tol = max(2.0 * curves[i].radii_mm[e], snap)
    if d > tol:
        raise InputError(f"point is {d:.3g} mm from the nearest curve end "
                         f"({names[i]}:{'end' if e else 'start'}), more than {tol:.3g} mm "
                         "(2x its radius)", field="entry")
    return i, e == -1


def _connected_within(adj: list[dict[int, float]], u: int, v: int, cutoff: float) -> bool:
    """Whether the graph joins ``u`` and ``v`` by a path no longer than ``cutoff`` mm."""
    best, heap = {u: 0.0}, [(0.0, u)]
    while heap:
        d, a = heapq.heappop(heap)
        if a == v:
            return True
        if d > best.get(a, math.inf):
            continue
        for b, w in adj[a].items():
            if d + w <= cutoff and d + w < best.get(b, math.inf):
                best[b] = d + w
                heapq.heappush(heap, (d + w, b))
    return False


def merge_curves(curves: Sequence[Curve], *, entry: str | ArrayLike, snap_mm: float = 1.0,
                 spacing_mm: float | None = 1.0) -> VesselTree:
    """One vessel tree from overlapping branch centerlines, rooted at ``entry``.

    Each curve is resampled every ``spacing_mm`` along its length (``None`` keeps its points).
    The entry curve is placed first; every other curve, taken in input order as soon as it
    touches what is placed, is walked point by point: a point within ``snap_mm`` of a placed node
    maps onto it (radii of merged points are averaged), the rest become new nodes. A new stretch
    hangs from the node its curve last mapped onto (divergence); a curve that starts or ends off
    the placed nodes but inside their lumen (within the nearest node's radius) hangs from that
    node. A new stretch that maps back onto placed nodes closes a loop, kept as a loop edge.

    ``entry`` is ``"NAME"`` or ``"NAME:start"`` (the curve's first point), ``"NAME:end"``, or a
    point in mm (the nearest curve end, within 2x its radius). Raises :class:`InputError` (field
    ``entry``, ``curves[i]``, ...) for a bad entry or a curve that never touches the others.
    """
    if not curves:
        raise InputError("no curves given", field="curves")
    if not (math.isfinite(snap_mm) and snap_mm >= 0):
        raise InputError(f"must be finite and >= 0, got {snap_mm}", field="snap_mm")
    if spacing_mm is not None and not (math.isfinite(spacing_mm) and spacing_mm > 0):
        raise InputError(f"must be finite and > 0, got {spacing_mm}", field="spacing_mm")
    first, reverse = _resolve_entry(curves, entry, snap_mm)
    sampled = [_resample(c, spacing_mm) for c in curves]
    if reverse:
        sampled[first] = (sampled[first][0][::-1], sampled[first][1][::-1])

    pts: list[FloatArray] = []
    rsum: list[float] = []
    count: list[int] = []
    adj: list[dict[int, float]] = []

    def link(a: int, b: int) -> None:
        adj[a][b] = adj[b][a] = float(np.linalg.norm(pts[a] - pts[b]))

    def walk(p: FloatArray, r: FloatArray, on: NDArray[np.bool_], near: NDArray[np.intp],
             start: int, end: int) -> None:
        prev, prev_on = start, start >= 0
        for i in range(len(p)):
            if on[i]:
                node = int(near[i])
                rsum[node] += float(r[i])
                count[node] += 1
            else:
                node = len(pts)
                pts.append(p[i]), rsum.append(float(r[i])), count.append(1), adj.append({})
            if prev >= 0 and prev != node:
                # Consecutive on-points may map onto nodes joined only far round the tree (the
                # curve brushes another vessel); link them to keep this curve's path continuous.
                gap = float(np.linalg.norm(pts[prev] - pts[node]))
                if not (on[i] and prev_on
                        and _connected_within(adj, prev, node, 2 * gap + 2 * snap_mm)):
                    link(prev, node)
            prev, prev_on = node, bool(on[i])
        if end >= 0:
            link(prev, end)

    p0 = sampled[first][0]
    walk(*sampled[first], np.zeros(len(p0), bool), np.zeros(len(p0), np.intp), -1, -1)
    pending = [i for i in range(len(curves)) if i != first]
    while pending:
        kd = cKDTree(np.asarray(pts))
        radii = np.asarray(rsum) / np.asarray(count)
        for k, ci in enumerate(pending):  # noqa: B007 (k is used after the loop)
            d, near = kd.query(sampled[ci][0])
            on = d <= snap_mm
            # A short excursion just past snap between two on-stretches is noise, not a loop.
            off_runs = np.flatnonzero(np.diff(np.concatenate([[1], on.view(np.int8), [1]])))
            for a, b in zip(off_runs[::2], off_runs[1::2]):
                if a > 0 and b < len(on) and d[a:b].max() <= 2 * snap_mm:
                    on[a:b] = True
            start = int(near[0]) if not on[0] and d[0] <= max(snap_mm, radii[near[0]]) else -1
            end = int(near[-1]) if not on[-1] and d[-1] <= max(snap_mm, radii[near[-1]]) else -1
            if on.any() or start >= 0 or end >= 0:
                break
        else:
            ci = pending[0]
            raise InputError(f"curve {curves[ci].name!r} never comes within {snap_mm:g} mm of "
                             "the other curves (nor inside their lumen)", field=f"curves[{ci}]")
        pending.pop(k)
        walk(*sampled[ci], on, near, start, end)

    edges = np.array([(a, b) for a in range(len(adj)) for b in adj[a] if a < b], np.int64)
    return VesselTree.from_graph(np.asarray(pts), edges, np.asarray(rsum) / np.asarray(count),
                                 root=0)

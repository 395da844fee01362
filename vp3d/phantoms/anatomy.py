"""A seeded procedural generator of arterial trees reached from a femoral/iliac access.

The anatomy is written as a handful of named vessels, each a smooth curve through control points
that carry a radius. A child vessel starts on its parent: its first control point is snapped to
the nearest node of the parent's centerline, so the tree is connected by construction. Variants
change the aortic arch type (I, II, III, bovine), the branch take-off angles, a global radius
scale and the tortuosity; :func:`build_anatomy` checks every variant (vessels of different
branches never touch in 3D away from their junctions) and redraws the random parts if one fails.

Coordinates are patient LPS in mm, with the aortic bifurcation near the origin. Radii follow the
population ranges in :data:`RADIUS_RANGES_MM`.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
from scipy.interpolate import make_interp_spline

from vp3d.errors import InputError
from vp3d.phantoms.overlap import arc_length_from_root
from vp3d.tree import VesselTree

__all__ = ["ArchType", "AnatomyParams", "Anatomy", "Vessel", "build_anatomy", "random_params",
           "RADIUS_RANGES_MM", "DEFAULT_VESSELS"]

ArchType = Literal["I", "II", "III", "bovine"]


@dataclass(frozen=True)
class Vessel:
    """One named vessel: control points (x, y, z, radius) in mm, from its origin on ``parent``."""

    name: str
    parent: str | None
    control: tuple[tuple[float, float, float, float], ...]


# Reference radii (mm) by vessel, from population anatomy studies: ascending aorta 34 +- 4 mm
# diameter, arch 29 -> 25 mm; CCA and subclavian radius about 4-5.5 mm; renal 5-6 mm diameter;
# SMA 6-8 mm; common iliac 8-10 mm. Smaller named branches (vertebral, hepatic, splenic, internal
# iliac) follow typical angiographic calibres.
RADIUS_RANGES_MM: dict[str, tuple[float, float]] = {
    "right_iliac": (3.5, 5.0), "left_iliac": (3.5, 5.0),
    "right_internal_iliac": (2.0, 3.5), "left_internal_iliac": (2.0, 3.5),
    "aorta": (8.0, 19.0),
    "right_renal": (2.5, 3.0), "left_renal": (2.5, 3.0),
    "superior_mesenteric": (3.0, 4.0), "celiac": (3.0, 4.0),
    "common_hepatic": (2.0, 3.0), "splenic": (2.0, 3.0),
    "brachiocephalic": (5.5, 7.0),
    "right_subclavian": (4.0, 5.5), "left_subclavian": (4.0, 5.5),
    "right_common_carotid": (3.5, 5.5), "left_common_carotid": (3.5, 5.5),
    "left_vertebral": (1.5, 2.2),
}

# The default anatomy. The tree is rooted at the right femoral access (the wire enters there),
# so the right iliac runs from the access up to the aortic bifurcation and everything else hangs
# below it. The SMA leaves the aorta anteriorly and then runs caudally in front of it: from the
# femoral side that is a reverse-angle turn.
DEFAULT_VESSELS: tuple[Vessel, ...] = (
    Vessel("right_iliac", None, ((-58, -18, -175, 4.0), (-52, -8, -125, 4.0), (-40, 2, -72, 4.3),
                                 (-20, 4, -28, 4.6), (0, 0, 0, 4.8))),
    Vessel("left_iliac", "right_iliac", ((0, 0, 0, 4.8), (20, 4, -28, 4.6), (40, 2, -72, 4.3),
                                         (52, -8, -125, 4.0), (58, -18, -170, 4.0))),
    Vessel("right_internal_iliac", "right_iliac", ((-40, 2, -72, 3.0), (-36, 18, -92, 2.8),
                                                   (-30, 30, -120, 2.5))),
    Vessel("left_internal_iliac", "left_iliac", ((40, 2, -72, 3.0), (36, 18, -92, 2.8),
                                                 (30, 30, -120, 2.5))),
    Vessel("aorta", "right_iliac", (
        (0, 0, 0, 8.5), (2, -2, 55, 9.0), (3, -3, 110, 10.0), (3, -1, 160, 10.5),
        (5, 10, 215, 11.0), (9, 22, 300, 11.5), (11, 27, 370, 12.0), (11, 24, 418, 12.5),
        (12, 12, 452, 13.0), (4, -10, 470, 13.5), (-10, -28, 458, 14.5), (-17, -36, 425, 15.5),
        (-16, -36, 380, 16.0), (-11, -31, 345, 16.0))),
    Vessel("right_renal", "aorta", ((3, -3, 108, 3.0), (-25, 4, 104, 2.8), (-52, 14, 95, 2.6))),
    Vessel("left_renal", "aorta", ((3, -3, 114, 3.0), (28, 5, 111, 2.8), (56, 15, 100, 2.6))),
    Vessel("superior_mesenteric", "aorta", (
        (3, -3, 135, 3.8), (3, -17, 130, 3.6), (2, -27, 112, 3.4), (0, -32, 82, 3.2),
        (-4, -34, 45, 3.0))),
    Vessel("celiac", "aorta", ((3, -2, 152, 3.8), (3, -17, 154, 3.6), (3, -25, 157, 3.4))),
    Vessel("common_hepatic", "celiac", ((3, -25, 157, 2.8), (-18, -28, 154, 2.6),
                                        (-40, -25, 150, 2.4))),
    Vessel("splenic", "celiac", ((3, -25, 157, 2.8), (25, -20, 162, 2.7), (52, -8, 165, 2.5))),
    Vessel("left_subclavian", "aorta", (
        (11, 13, 450, 5.0), (26, 15, 478, 5.0), (44, 15, 495, 4.8), (70, 10, 500, 4.6),
        (104, 4, 490, 4.4))),
    Vessel("left_vertebral", "left_subclavian", ((44, 15, 495, 2.0), (42, 24, 530, 1.9),
                                                 (38, 30, 580, 1.8))),
    Vessel("left_common_carotid", "aorta", (
        (4, -8, 468, 4.5), (8, -9, 500, 4.3), (17, -11, 560, 4.1), (24, -10, 622, 4.0))),
    Vessel("brachiocephalic", "aorta", ((-9, -22, 462, 6.5), (-18, -25, 490, 6.2),
                                        (-25, -25, 506, 6.0))),
    Vessel("right_subclavian", "brachiocephalic", (
        (-25, -25, 506, 5.0), (-45, -16, 516, 4.8), (-75, -6, 511, 4.6), (-105, 0, 496, 4.4))),
    Vessel("right_common_carotid", "brachiocephalic", (
        (-25, -25, 506, 4.5), (-28, -24, 545, 4.3), (-30, -20, 622, 4.0))),
)


@dataclass(frozen=True)
class AnatomyParams:
    """Parameters of one anatomical variant.

    ``arch_type``: "I" (great vessels from the top of the arch), "II" / "III" (the arch is
    elongated, so the brachiocephalic trunk leaves 1-2 / more than 2 carotid diameters below its
    top), "bovine" (the left common carotid leaves the brachiocephalic trunk). ``radius_scale``:
    multiplies every radius (0.7 to 1.3). ``tortuosity``: amplitude of the smooth random bends, 0
    (none) to 1 (marked). ``takeoff_jitter_deg``: the largest random change of a branch's take-off
    angle. ``spacing_mm``: centerline node spacing.
    """

    arch_type: ArchType = "I"
    radius_scale: float = 1.0
    tortuosity: float = 0.25
    takeoff_jitter_deg: float = 0.0
    spacing_mm: float = 1.0

    def __post_init__(self) -> None:
        if self.arch_type not in ("I", "II", "III", "bovine"):
            raise InputError(f"unknown arch type {self.arch_type!r}; use I, II, III or bovine",
                             field="arch_type")
        if not 0.7 <= self.radius_scale <= 1.3:
            raise InputError(f"must lie in [0.7, 1.3], got {self.radius_scale}",
                             field="radius_scale")
        if not 0.0 <= self.tortuosity <= 1.0:
            raise InputError(f"must lie in [0, 1], got {self.tortuosity}", field="tortuosity")
        if not 0.0 <= self.takeoff_jitter_deg <= 25.0:
            raise InputError(f"must lie in [0, 25], got {self.takeoff_jitter_deg}",
                             field="takeoff_jitter_deg")
        if not 0.25 <= self.spacing_mm <= 3.0:
            raise InputError(f"must lie in [0.25, 3], got {self.spacing_mm}", field="spacing_mm")


def random_params(rng: np.random.Generator) -> AnatomyParams:
    """Draw a variant: arch type, radius scale in [0.8, 1.2], tortuosity and take-off angles."""
    arch: ArchType = ("I", "II", "III", "bovine")[int(rng.integers(4))]
    return AnatomyParams(arch_type=arch, radius_scale=float(rng.uniform(0.8, 1.2)),
                         tortuosity=float(rng.uniform(0.0, 0.8)),
                         takeoff_jitter_deg=float(rng.uniform(0.0, 15.0)))


@dataclass(frozen=True, eq=False)
class Anatomy:
    """A generated vessel tree with the vessel each node belongs to."""

    tree: VesselTree
    vessel_of_node: tuple[str, ...]
    params: AnatomyParams
    vessel_nodes: dict[str, np.ndarray] = field(default_factory=dict)

    def point_along(self, vessel: str, fraction: float) -> np.ndarray:
        """The centerline node ``fraction`` (0..1) of the way along ``vessel``, by arc length."""
        if vessel not in self.vessel_nodes:
            raise InputError(f"unknown vessel {vessel!r}", field="vessel")
        nodes = self.vessel_nodes[vessel]
        pts = self.tree.points_mm[nodes]
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
        return pts[int(np.argmin(np.abs(s - fraction * s[-1])))].copy()


def _arch_variant(vessels: tuple[Vessel, ...], arch: ArchType) -> tuple[Vessel, ...]:
    """Reshape the arch for the arch type: lift its top (II, III) or re-root the LCCA (bovine)."""
    by_name = {v.name: v for v in vessels}
    if arch in ("II", "III"):
        # Everything above the arch rises (the arch elongates) but the brachiocephalic trunk
        # keeps its origin, which now lies on the ascending limb below the arch's top.
        lift = 12.0 if arch == "II" else 26.0

        # The great vessels also spread sideways so that they clear the taller arch.
        spread = {"brachiocephalic": (-10.0, -6.0), "right_subclavian": (-10.0, -6.0),
                  "right_common_carotid": (-10.0, -6.0), "left_subclavian": (8.0, 5.0),
                  "left_vertebral": (8.0, 5.0)}

        def lifted(v: Vessel) -> Vessel:
            keep = 1 if v.name == "brachiocephalic" else 0
            dx, dy = (lift / 26.0 * d for d in spread.get(v.name, (0.0, 0.0)))
            ctrl = [c if i < keep else
                    (c[0] + dx, c[1] + dy,
                     c[2] + lift * float(np.clip((c[2] - 440.0) / 30.0, 0, 1)), c[3])
                    for i, c in enumerate(v.control)]
            if v.name == "left_subclavian":  # its origin stays on the arch
                ctrl[0] = (v.control[0][0], v.control[0][1], ctrl[0][2], ctrl[0][3])
            return replace(v, control=tuple(ctrl))

        by_name = {name: lifted(v) for name, v in by_name.items()}
    elif arch == "bovine":
        bct, lcca = by_name["brachiocephalic"], by_name["left_common_carotid"]
        origin = bct.control[0]
        start = (origin[0] + 4.0, origin[1] + 2.0, origin[2] + 10.0, lcca.control[0][3])
        by_name["left_common_carotid"] = replace(
            lcca, parent="brachiocephalic", control=(start,) + lcca.control[1:])
    return tuple(by_name[v.name] for v in vessels)


def _smooth_curve(control: np.ndarray, spacing_mm: float) -> np.ndarray:
    """(n, 4) points + radius along a C2 spline through the control points, ``spacing_mm`` apart."""
    xyz = control[:, :3]
    chord = np.linalg.norm(np.diff(xyz, axis=0), axis=1)
    u = np.concatenate([[0.0], np.cumsum(chord)])
    k = min(3, len(control) - 1)
    spline = make_interp_spline(u, xyz, k=k, bc_type="natural" if k == 3 else None)
    dense_u = np.linspace(0.0, u[-1], max(int(u[-1] / (spacing_mm / 8)), 16))
    dense = spline(dense_u)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
    n = max(int(round(s[-1] / spacing_mm)), 1)
    targets = np.linspace(0.0, s[-1], n + 1)
    at_u = np.interp(targets, s, dense_u)
    out = np.column_stack([spline(at_u), np.interp(at_u, u, control[:, 3])])
    return out


def _perturb(control: np.ndarray, params: AnatomyParams, rng: np.random.Generator) -> np.ndarray:
    """Random take-off rotation about the origin, then smooth bends of the interior points."""
    ctrl = control.copy()
    if params.takeoff_jitter_deg > 0 and len(ctrl) > 1:
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = np.radians(rng.uniform(-1, 1) * params.takeoff_jitter_deg)
        K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        R = np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K
        # Only the take-off turns: the rotation fades out over the next two control points,
        # so the vessel's distal course (and its clearance from neighbours) stays.
        rotated = (ctrl[1:, :3] - ctrl[0, :3]) @ R.T + ctrl[0, :3]
        weight = np.array([1.0, 0.5] + [0.0] * max(len(ctrl) - 3, 0))[: len(ctrl) - 1, None]
        ctrl[1:, :3] = weight * rotated + (1 - weight) * ctrl[1:, :3]
    if params.tortuosity > 0 and len(ctrl) > 2:
        # Bend interior control points sideways; the origin and the first direction stay.
        seg = np.linalg.norm(np.diff(ctrl[:, :3], axis=0), axis=1)
        amp = params.tortuosity * np.minimum(0.12 * seg[1:], 6.0)
        tangent = ctrl[2:, :3] - ctrl[1:-1, :3]
        tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
        offset = rng.normal(size=(len(ctrl) - 2, 3))
        offset -= (offset * tangent).sum(1, keepdims=True) * tangent
        offset /= np.maximum(np.linalg.norm(offset, axis=1, keepdims=True), 1e-9)
        ctrl[2:, :3] += offset * amp[:, None]
    return ctrl


def _parents_first(vessels: tuple[Vessel, ...]) -> list[Vessel]:
    placed: set[str] = set()
    ordered: list[Vessel] = []
    pending = list(vessels)
    while pending:
        ready = [v for v in pending if v.parent is None or v.parent in placed]
        if not ready:
            raise InputError(f"vessels {[v.name for v in pending]} have no placed parent",
                             field="vessels")
        for v in ready:
            ordered.append(v)
            placed.add(v.name)
            pending.remove(v)
    return ordered


def _assemble(vessels: tuple[Vessel, ...], params: AnatomyParams,
              rng: np.random.Generator) -> Anatomy:
    points: list[np.ndarray] = []
    radii: list[np.ndarray] = []
    parents: list[np.ndarray] = []
    labels: list[str] = []
    nodes_of: dict[str, np.ndarray] = {}
    count = 0
    for vessel in _parents_first(vessels):
        ctrl = np.asarray(vessel.control, dtype=np.float64)
        ctrl = _perturb(ctrl, params, rng) if vessel.parent is not None else ctrl
        if vessel.parent is None:
            origin_node = -1
        else:
            parent_nodes = nodes_of[vessel.parent]
            all_pts = np.concatenate(points)
            d = np.linalg.norm(all_pts[parent_nodes] - ctrl[0, :3], axis=1)
            origin_node = int(parent_nodes[int(np.argmin(d))])
            ctrl[0, :3] = all_pts[origin_node]
        curve = _smooth_curve(ctrl, params.spacing_mm)
        if origin_node >= 0:
            curve = curve[1:]  # the first sample is the parent's node itself
        n = len(curve)
        idx = np.arange(count, count + n)
        par = idx - 1
        par[0] = origin_node
        points.append(curve[:, :3])
        radii.append(curve[:, 3] * params.radius_scale)
        parents.append(par)
        labels.extend([vessel.name] * n)
        nodes_of[vessel.name] = idx if origin_node < 0 else np.concatenate([[origin_node], idx])
        count += n
    tree = VesselTree.from_arrays(np.concatenate(points), np.concatenate(parents),
                                  np.concatenate(radii))
    return Anatomy(tree=tree, vessel_of_node=tuple(labels), params=params, vessel_nodes=nodes_of)


def clearance_violations(anatomy: Anatomy, margin_mm: float = 0.5) -> list[tuple[str, str]]:
    """Pairs of vessels whose lumens come closer than ``margin_mm`` away from their junctions.

    Two nodes are compared when their path along the tree is longer than three times the sum of
    their radii plus 10 mm (near a junction lumens merge by design).
    """
    tree = anatomy.tree
    pts, r = tree.points_mm, tree.radii_mm
    from scipy.spatial import cKDTree

    pairs = cKDTree(pts).query_pairs(2 * r.max() + margin_mm, output_type="ndarray")
    if len(pairs) == 0:
        return []
    i, j = pairs[:, 0], pairs[:, 1]
    gap = np.linalg.norm(pts[i] - pts[j], axis=1) - r[i] - r[j]
    close = gap < margin_mm
    i, j = i[close], j[close]
    arc = arc_length_from_root(tree)
    bad: set[tuple[str, str]] = set()
    for a, b in zip(i.tolist(), j.tolist()):
        lca = tree.lowest_common_ancestor(a, b)
        along = arc[a] + arc[b] - 2 * arc[lca]
        if along > 3 * (r[a] + r[b]) + 10.0:
            bad.add(tuple(sorted((anatomy.vessel_of_node[a], anatomy.vessel_of_node[b]))))
    return sorted(bad)


def build_anatomy(params: AnatomyParams = AnatomyParams(), *, seed: int = 0,
                  max_tries: int = 50) -> Anatomy:
    """Build the variant ``params`` with random bends and take-offs from ``seed``.

    Raises RuntimeError if no valid draw was found in ``max_tries`` (does not happen within the
    documented parameter ranges; the tests sweep them).
    """
    vessels = _arch_variant(DEFAULT_VESSELS, params.arch_type)
    base = np.random.default_rng(seed)
    for _ in range(max_tries):
        rng = np.random.default_rng(base.integers(2**63))
        anatomy = _assemble(vessels, params, rng)
        if not clearance_violations(anatomy):
            return anatomy
    raise RuntimeError(f"no valid anatomy for {params} after {max_tries} draws (seed {seed})")

"""Slicer curve markups: reading, writing, and merging VMTK-style branch curves into one tree."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import networkx as nx
import numpy as np
import pytest
from scipy.spatial import cKDTree

from vp3d.errors import InputError
from vp3d.phantoms.markups import Curve, merge_curves, read_markups, write_markups


def polyline(*corners, step: float = 2.0) -> np.ndarray:
    """Points along straight segments between corners, about ``step`` mm apart."""
    out = [np.asarray(corners[0], float)]
    for a, b in itertools.pairwise(corners):
        a, b = np.asarray(a, float), np.asarray(b, float)
        n = max(int(np.ceil(np.linalg.norm(b - a) / step)), 1)
        out += [a + (b - a) * k / n for k in range(1, n + 1)]
    return np.array(out)


def curve(name: str, *corners, radius: float = 2.0, step: float = 2.0) -> Curve:
    p = polyline(*corners, step=step)
    return Curve(name, p, np.linspace(radius + 1.0, radius, len(p)))


def dist_to_polyline(q: np.ndarray, pts: np.ndarray) -> np.ndarray:
    a, b = pts[:-1], pts[1:]
    seg = b - a
    t = np.clip(((q[:, None] - a) * seg).sum(-1) / (seg * seg).sum(-1), 0, 1)
    return np.linalg.norm(q[:, None] - (a + t[..., None] * seg), axis=-1).min(axis=1)


INLET, BIF = (0.0, 0.0, 0.0), (0.0, 0.0, 40.0)
LEFT, RIGHT = (-20.0, 0.0, 70.0), (20.0, 0.0, 70.0)


def y_curves() -> list[Curve]:
    """Two VMTK-style curves from the common inlet; the second trunk wobbles and is denser."""
    left = curve("left", INLET, BIF, LEFT)
    right = curve("right", INLET, BIF, RIGHT, step=0.7)
    z = right.points_mm[:, 2]
    wobble = 0.3 * np.sin(z * np.pi / 40)[:, None] * [1.0, 0.5, 0.0] * (z <= 40)[:, None]
    return [left, Curve("right", right.points_mm + wobble, right.radii_mm)]


def five_curves() -> list[Curve]:
    """Trunk with a side branch C at z=20, splitting at z=40 into A and B, each splitting again."""
    a, b = (-15.0, 0.0, 60.0), (15.0, 0.0, 60.0)
    return [
        curve("B2", INLET, BIF, b, (25.0, 5.0, 80.0)),
        curve("A1", INLET, BIF, a, (-25.0, 5.0, 80.0)),
        curve("C", INLET, (0.0, 0.0, 20.0), (0.0, 25.0, 35.0)),
        curve("A2", INLET, BIF, a, (-10.0, -5.0, 85.0)),
        curve("B1", INLET, BIF, b, (10.0, -5.0, 85.0)),
    ]


def assert_follows(tree, curves: list[Curve], snap: float) -> None:
    """The root-to-end path of each curve stays within snap of it and covers its length."""
    for c in curves:
        end = tree.nearest_node(c.points_mm[-1])
        assert np.linalg.norm(tree.points_mm[end] - c.points_mm[-1]) < snap
        path = tree.path(tree.root, end)
        pts = tree.points_mm[path]
        assert dist_to_polyline(pts, c.points_mm).max() < snap, c.name
        length = np.linalg.norm(np.diff(c.points_mm, axis=0), axis=1).sum()
        assert tree.path_length_mm(path) == pytest.approx(length, rel=0.03), c.name


def assert_no_duplicates(tree, spacing: float) -> None:
    assert not cKDTree(tree.points_mm).query_pairs(spacing / 2)


# ---------------------------------------------------------------------------- files
def test_round_trip_is_exact(tmp_path: Path) -> None:
    curves = five_curves()
    curves[0] = Curve("B2", curves[0].points_mm + np.pi * 1e-3, curves[0].radii_mm / 3)
    write_markups(tmp_path / "c.mrk.json", curves)
    back = read_markups(tmp_path / "c.mrk.json")
    assert [c.name for c in back] == [c.name for c in curves]
    for a, b in zip(back, curves):
        np.testing.assert_allclose(a.points_mm, b.points_mm, rtol=0, atol=1e-9)
        np.testing.assert_allclose(a.radii_mm, b.radii_mm, rtol=0, atol=1e-9)
    doc = json.loads((tmp_path / "c.mrk.json").read_text())
    assert "markups-schema" in doc["@schema"]
    assert doc["markups"][0]["coordinateSystem"] == "LPS"


def test_ras_units_and_non_curves(tmp_path: Path) -> None:
    lps = y_curves()
    write_markups(tmp_path / "lps.mrk.json", lps)
    doc = json.loads((tmp_path / "lps.mrk.json").read_text())
    for m in doc["markups"]:
        m["coordinateSystem"] = "RAS"
    doc["markups"].insert(0, {"type": "Fiducial", "controlPoints": []})
    (tmp_path / "ras.mrk.json").write_text(json.dumps(doc))
    ras = read_markups(tmp_path / "ras.mrk.json")
    assert len(ras) == 2
    np.testing.assert_allclose(ras[1].points_mm, lps[1].points_mm * [-1, -1, 1], atol=1e-12)
    t_lps = merge_curves(read_markups(tmp_path / "lps.mrk.json"), entry="left")
    t_ras = merge_curves(ras, entry="left")
    np.testing.assert_allclose(t_ras.points_mm, t_lps.points_mm * [-1, -1, 1], atol=1e-9)
    np.testing.assert_array_equal(t_ras.parents, t_lps.parents)

    for m in doc["markups"][1:]:
        m["coordinateUnits"] = {"codeValue": "um", "codingSchemeDesignator": "UCUM"}
        m["measurements"][0].pop("units")
    (tmp_path / "um.mrk.json").write_text(json.dumps(doc))
    um = read_markups(tmp_path / "um.mrk.json")
    np.testing.assert_allclose(um[1].points_mm, ras[1].points_mm * 1e-3)
    np.testing.assert_allclose(um[1].radii_mm, ras[1].radii_mm * 1e-3)


def _edit(doc, path, value):
    *keys, last = path
    for k in keys:
        doc = doc[k]
    if value is KeyError:
        del doc[last]
    else:
        doc[last] = value


P3 = "markups[1].controlPoints[3]"
R0 = "markups[0].measurements[0]"
BAD = [  # (edit path, new value or KeyError to delete, field expected, words expected)
    (("markups",), KeyError, "", "missing key 'markups'"),
    (("markups", 1, "controlPoints"), KeyError, "markups[1]", "'controlPoints'"),
    (("markups", 1, "controlPoints", 3), 5, P3, "expected a JSON object"),
    (("markups", 1, "controlPoints", 3, "position", 2), "NaN", f"{P3}.position", "finite"),
    (("markups", 1, "controlPoints", 3, "position", 0), float("inf"), f"{P3}.position", "finite"),
    (("markups", 1, "controlPoints", 3, "position", 1), "abc", f"{P3}.position", "a number"),
    (("markups", 1, "controlPoints", 3, "position", 1), True, f"{P3}.position", "a number"),
    (("markups", 1, "controlPoints", 3, "position"), [1.0, 2.0], f"{P3}.position", "3 coord"),
    (("markups", 1, "controlPoints", 3, "position"), KeyError, P3, "'position'"),
    (("markups", 0, "controlPoints"), [{"position": [0, 0, 0]}], "markups[0].controlPoints",
     "at least 2"),
    (("markups", 0, "measurements"), [], "markups[0].measurements", "Radius"),
    (("markups", 0, "measurements", 0, "controlPointValues", 5), -1.0,
     f"{R0}.controlPointValues[5]", "positive"),
    (("markups", 0, "measurements", 0, "controlPointValues"), [1.0, 2.0],
     f"{R0}.controlPointValues", "2 values"),
    (("markups", 0, "measurements", 0, "units"), "furlong", f"{R0}.units", "unknown units"),
    (("markups", 1, "coordinateUnits"), "furlong", "markups[1].coordinateUnits", "unknown units"),
    (("markups", 1, "coordinateUnits"), [1], "markups[1].coordinateUnits", "unknown units"),
    (("markups", 1, "coordinateSystem"), "XYZ", "markups[1].coordinateSystem", "RAS"),
    (("markups", 1, "type"), 7, "markups[1].type", "string"),
    (("@schema",), "https://example.org/other.json", "@schema", "markups schema"),
]


@pytest.mark.parametrize(("path", "value", "field", "words"), BAD,
                         ids=[".".join(map(str, b[0])) + f"={b[1]!r}"[:20] for b in BAD])
def test_bad_files_name_file_and_field(tmp_path: Path, path, value, field, words) -> None:
    write_markups(tmp_path / "good.mrk.json", y_curves())
    doc = json.loads((tmp_path / "good.mrk.json").read_text())
    _edit(doc, path, value)
    bad = tmp_path / "bad.mrk.json"
    text = json.dumps(doc, indent=1)
    bad.write_text(text.replace('"NaN"', "NaN").replace("Infinity", "1e999"))
    with pytest.raises(InputError) as info:
        read_markups(bad)
    msg = str(info.value)
    assert "\n" not in msg
    assert msg.startswith(f"{bad}: {field}")
    assert words in msg
    assert info.value.field == (field or None)


def test_malformed_json_and_no_curve(tmp_path: Path) -> None:
    bad = tmp_path / "broken.mrk.json"
    bad.write_text('{\n "markups": [\n  {"type": "Curve",,}\n ]\n}\n')
    with pytest.raises(InputError, match=r"broken\.mrk\.json: malformed JSON at line 3"):
        read_markups(bad)
    bad.write_text(json.dumps({"markups": [{"type": "Fiducial"}, {"type": "Plane"}]}))
    with pytest.raises(InputError, match=r"broken\.mrk\.json: markups: no 'Curve' markup "
                                         r"\(found: Fiducial, Plane\)"):
        read_markups(bad)
    with pytest.raises(InputError, match="missing.mrk.json: file not found"):
        read_markups(tmp_path / "missing.mrk.json")


# ---------------------------------------------------------------------------- merging
def test_y_tree_merges_the_shared_trunk() -> None:
    curves = y_curves()
    tree = merge_curves(curves, entry="left", snap_mm=1.0, spacing_mm=1.0)
    # 40 mm trunk + two 36.06 mm branches at 1 mm: 113 nodes; no merge would give ~153.
    assert abs(len(tree) - 113) <= 3
    assert_no_duplicates(tree, 1.0)
    assert len(tree.bifurcations) == 1 and len(tree.leaves) == 2 and not tree.has_loops
    assert np.linalg.norm(tree.points_mm[tree.bifurcations[0]] - BIF) < 1.5
    np.testing.assert_allclose(tree.points_mm[tree.root], INLET)
    assert_follows(tree, curves, 1.0)
    trunk = tree.path(tree.root, tree.bifurcations[0])
    # Both curves taper alike along the trunk, so the merged (averaged) radii match either one.
    left = curves[0]
    r_left = np.interp(tree.points_mm[trunk, 2], left.points_mm[:22, 2], left.radii_mm[:22])
    assert np.all(np.abs(tree.radii_mm[trunk] - r_left) < 0.05)


def test_a_brief_wobble_past_snap_is_not_a_loop() -> None:
    left, right = y_curves()
    z = right.points_mm[:, 2]
    bump = 1.5 * np.exp(-(((z - 20.0) / 1.5) ** 2))[:, None] * [1.0, 0.0, 0.0]
    tree = merge_curves([left, Curve("right", right.points_mm + bump, right.radii_mm)],
                        entry="left")
    assert not tree.has_loops and len(tree.bifurcations) == 1 and abs(len(tree) - 113) <= 3


def test_unresampled_curves_of_different_density_merge_without_loops() -> None:
    dense, coarse = y_curves()[1], y_curves()[0]  # 0.7 mm and 2 mm between points
    tree = merge_curves([coarse, dense], entry="right", spacing_mm=None)
    assert not tree.has_loops and len(tree.bifurcations) == 1 and len(tree.leaves) == 2
    assert_follows(tree, [coarse, dense], 1.0)


def test_five_curves_in_any_order_and_entry_forms() -> None:
    curves = five_curves()
    tree = merge_curves(curves, entry=np.array([0.3, 0.2, -0.4]))
    assert len(tree.leaves) == 5 and len(tree.bifurcations) == 4 and not tree.has_loops
    assert_no_duplicates(tree, 1.0)
    assert_follows(tree, curves, 1.0)
    g = nx.Graph(tree.edges.tolist())
    assert nx.is_tree(g) and g.number_of_nodes() == len(tree)
    shuffled = [curves[k] for k in (3, 0, 4, 2, 1)]
    again = merge_curves(shuffled, entry="C:start")
    assert len(again) == len(tree) and len(again.leaves) == 5

    from_end = merge_curves(curves, entry="C:end")
    np.testing.assert_allclose(from_end.points_mm[from_end.root], curves[2].points_mm[-1])
    assert len(from_end.leaves) == 5  # the inlet is now a leaf, C's outlet the root


def test_branches_starting_on_their_parent_or_reversed() -> None:
    """Non-overlapping branch curves: one starts inside the parent lumen, one is drawn backwards."""
    trunk = curve("trunk", INLET, (0.0, 0.0, 60.0), radius=4.0)
    side = curve("side", (1.5, 0.0, 20.0), (25.0, 0.0, 40.0))
    back = curve("back", (0.0, -25.0, 55.0), (0.0, -2.0, 40.0))
    tree = merge_curves([side, back, trunk], entry="trunk")
    assert len(tree.leaves) == 3 and len(tree.bifurcations) == 2 and not tree.has_loops
    lengths = [np.linalg.norm(np.diff(c.points_mm, axis=0), axis=1).sum()
               for c in (trunk, side, back)]
    assert abs(len(tree) - (sum(lengths) + 3)) <= 3


def test_collateral_closes_a_loop() -> None:
    curves = y_curves()[:1] + [curve("right", INLET, BIF, RIGHT)]
    bridge = curve("bridge", (-10.0, 0.0, 55.0), (0.0, 8.0, 55.0), (10.0, 0.0, 55.0))
    tree = merge_curves(curves + [bridge], entry="left")
    assert tree.has_loops and len(tree.loop_edges) == 1
    g = nx.Graph(tree.edges.tolist())
    assert len(nx.cycle_basis(g)) == 1


def test_curve_hopping_between_touching_vessels_stays_continuous() -> None:
    """Vessels 1.5 mm apart fuse where a curve hops across; its own path must not detour."""
    a = curve("a", INLET, (0.0, 0.0, 60.0), radius=0.5)
    b = curve("b", INLET, (20.0, 0.0, 0.0), (20.0, 0.0, 30.0), (1.5, 0.0, 30.0), (1.5, 0.0, 60.0),
              radius=0.5)
    c = curve("c", INLET, (0.0, 0.0, 45.0), (1.5, 0.0, 47.0), (1.5, 0.0, 60.0))
    tree = merge_curves([a, b, c], entry="a")
    assert tree.has_loops and len(tree.loop_edges) == 1
    assert_follows(tree, [a, c], 1.0)  # (b's end is now reached the short way, through c)


def test_merge_errors() -> None:
    curves = y_curves()
    with pytest.raises(InputError, match=r"^entry: no curve named 'aorta' \(curves: left, righ"):
        merge_curves(curves, entry="aorta")
    with pytest.raises(InputError, match=r"^entry: point is .* mm from the nearest curve end "
                                         r"\(left:start\)"):
        merge_curves(curves, entry=[0.0, 0.0, -9.0])
    with pytest.raises(InputError, match=r"^entry: several curves are named 'left'"):
        merge_curves(curves + [curves[0]], entry="left:end")
    far = curve("island", (100.0, 0.0, 0.0), (100.0, 0.0, 30.0))
    with pytest.raises(InputError, match=r"^curves\[2\]: curve 'island' never comes within 1 mm"):
        merge_curves(curves + [far], entry="left")
    with pytest.raises(InputError, match="spacing_mm"):
        merge_curves(curves, entry="left", spacing_mm=0.0)
    with pytest.raises(InputError, match="radii_mm"):
        Curve("x", np.zeros((3, 3)) + np.arange(3)[:, None], np.ones(2))

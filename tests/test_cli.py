"""The command line: phantom commands work end to end and user errors are one line, exit 2."""

import json
import subprocess
import sys

import numpy as np
import pytest
import trimesh

from vp3d.cli.main import main
from vp3d.phantoms import default_phantom, load_phantom
from vp3d.phantoms.markups import Curve, write_markups


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_help_lists_commands(capsys):
    with pytest.raises(SystemExit) as info:
        main(["--help"])
    assert info.value.code == 0
    out = capsys.readouterr().out
    assert "phantom" in out and "perf" in out


def test_show_writes_png(tmp_path, capsys):
    out = tmp_path / "show.png"
    code, text, _ = run(capsys, "phantom", "show", "--out", str(out))
    assert code == 0 and "vp3d-default" in text
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def byo_anatomy(tmp_path_factory):
    """A user's anatomy: root-to-leaf curves of the default tree (as VMTK writes them, each from
    the common inlet) in two markups files, plus a mesh that encloses them."""
    folder = tmp_path_factory.mktemp("byo")
    tree = default_phantom().tree
    leaves = tree.leaves
    curves = []
    for k, leaf in enumerate(leaves[:6]):
        path = tree.path(tree.root, int(leaf))[::3]
        curves.append(Curve(f"branch{k}", tree.points_mm[path], tree.radii_mm[path]))
    write_markups(folder / "a.mrk.json", curves[:3])
    write_markups(folder / "b.mrk.json", curves[3:])
    lo, hi = tree.points_mm.min(0) - 20, tree.points_mm.max(0) + 20
    box = trimesh.creation.box(extents=hi - lo)
    box.apply_translation((lo + hi) / 2)
    box.apply_scale(0.001)  # written in metres, as many STL exports are
    box.export(folder / "lumen.stl")
    return folder


def test_import_round_trip(byo_anatomy, tmp_path, capsys):
    out = tmp_path / "imported"
    code, text, err = run(capsys, "phantom", "import", "--mesh", str(byo_anatomy / "lumen.stl"),
                          "--centerlines", str(byo_anatomy / "a.mrk.json"),
                          str(byo_anatomy / "b.mrk.json"), "--entry", "branch0:start",
                          "--out", str(out))
    assert code == 0, err
    assert "metres" in text
    loaded = load_phantom(out)
    from vp3d.phantoms.importer import import_phantom

    direct = import_phantom(byo_anatomy / "lumen.stl",
                            [byo_anatomy / "a.mrk.json", byo_anatomy / "b.mrk.json"],
                            entry="branch0:start").phantom
    assert np.allclose(loaded.tree.points_mm, direct.tree.points_mm, atol=1e-6)
    assert np.array_equal(loaded.tree.parents, direct.tree.parents)
    assert np.allclose(loaded.tree.radii_mm, direct.tree.radii_mm, atol=1e-6)
    assert len(direct.tree.bifurcations) >= 4
    assert np.allclose(loaded.lumen.bounds, direct.lumen.bounds, atol=1e-3)
    assert sorted(loaded.targets) == [f"branch{k}" for k in range(6)]
    # the tree's root is the femoral entry of the source anatomy
    src = default_phantom().tree
    assert np.allclose(loaded.tree.points_mm[loaded.tree.root], src.points_mm[src.root])


def test_import_of_a_mesh_without_vessels_is_a_clear_error(tmp_path, capsys):
    import trimesh

    blob = tmp_path / "blob.stl"
    trimesh.creation.icosphere(subdivisions=2, radius=20.0).export(blob)
    code, _, err = run(capsys, "phantom", "import", "--mesh", str(blob),
                       "--out", str(tmp_path / "x"))
    assert code == 2 and "blob.stl" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x").exists()


def test_generate_writes_a_loadable_variant(tmp_path, capsys):
    out = tmp_path / "v"
    code, _, err = run(capsys, "phantom", "generate", "--seed", "4", "--no-lumen",
                       "--out", str(out))
    assert code == 0, err
    assert sorted(load_phantom(out).tasks) == [1, 2, 3, 4, 5]


@pytest.mark.parametrize("argv, expected", [
    (["phantom", "show", "--phantom", "/no/such", "--out", "x.png"], "not a phantom folder"),
    (["phantom", "show", "--out", "x.jpg"], "--out: must end in .png"),
    (["phantom", "export-cta", "--out", "x.nrrd"], "--out: must end in .nii.gz"),
    (["phantom", "import", "--mesh", "m.stl", "--centerlines", "missing.mrk.json", "--out", "o"],
     "missing.mrk.json: file not found"),
    (["phantom", "bogus"], "invalid choice"),
    (["perf", "--only", "nothing"], "--only: unknown benchmark 'nothing'"),
])
def test_user_errors_are_one_line_exit_2(tmp_path, capsys, monkeypatch, argv, expected):
    monkeypatch.chdir(tmp_path)
    code, out, err = run(capsys, *argv)
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vp3d: error: ") and expected in lines[0]
    assert list(tmp_path.iterdir()) == []  # nothing partial written


def test_bad_phantom_file_through_the_real_console_script(tmp_path):
    """A subprocess, as a user runs it: exit 2, one line on stderr, no traceback."""
    folder = tmp_path / "p"
    folder.mkdir()
    (folder / "phantom.json").write_text("{ not json")
    (folder / "centerline.json").write_text(json.dumps(
        {"points_mm": [[0, 0, 0], [0, 0, 1]], "parents": [-1, 0], "radii_mm": [1, 1]}))
    proc = subprocess.run([sys.executable, "-m", "vp3d.cli.main", "phantom", "show", "--phantom",
                           str(folder), "--out", str(tmp_path / "o.png")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr
    assert "phantom.json: malformed JSON at line 1" in proc.stderr
    assert not (tmp_path / "o.png").exists()


def test_export_cta_writes_a_nifti_of_the_phantom(tmp_path, capsys):
    import nibabel as nib

    out = tmp_path / "cta.nii.gz"
    code, text, err = run(capsys, "phantom", "export-cta", "--spacing-mm", "3", "--out", str(out))
    assert code == 0, err
    image = nib.load(out)
    volume = np.asarray(image.dataobj)
    assert volume.dtype == np.int16 and volume.ndim == 3
    # a centerline point of the iliac (LPS) maps, through the RAS affine, to contrast
    tree = default_phantom().tree
    point_lps = tree.points_mm[tree.path(tree.root, int(tree.leaves[0]))[40]]
    ras = point_lps * np.array([-1, -1, 1])
    ijk = np.round(np.linalg.inv(image.affine) @ np.append(ras, 1))[:3].astype(int)
    assert volume[tuple(ijk)] > 200

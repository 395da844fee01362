"""The phantom folder format: round trips and one clear error per bad file."""

import json
import shutil

import numpy as np
import pytest
import trimesh

from vp3d.errors import InputError
from vp3d.phantoms import default_phantom, load_phantom, save_phantom


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """The default phantom written without its lumen (fast), with a small stand-in mesh."""
    folder = tmp_path_factory.mktemp("p") / "default"
    save_phantom(default_phantom(), folder, with_lumen=False)
    return folder


@pytest.fixture
def folder(saved, tmp_path):
    copy = tmp_path / "phantom"
    shutil.copytree(saved, copy)
    return copy


def edit(path, fn):
    data = json.loads(path.read_text())
    fn(data)
    path.write_text(json.dumps(data))


def test_round_trip_is_identical(folder):
    original = default_phantom()
    loaded = load_phantom(folder)
    assert np.allclose(loaded.tree.points_mm, original.tree.points_mm, atol=1e-6)
    assert np.array_equal(loaded.tree.parents, original.tree.parents)
    assert np.allclose(loaded.tree.radii_mm, original.tree.radii_mm, atol=1e-6)
    assert loaded.tasks == original.tasks
    assert loaded.views == original.views
    assert set(loaded.targets) == set(original.targets)
    assert np.allclose(loaded.entry.direction, original.entry.direction)


def test_mesh_is_loaded_when_present(folder):
    trimesh.creation.box(extents=(10, 10, 10)).export(folder / "lumen.stl")
    assert len(load_phantom(folder).lumen.faces) == 12


def test_existing_output_is_refused(folder):
    with pytest.raises(InputError, match="already exists"):
        save_phantom(default_phantom(), folder, with_lumen=False)


def _nan_point(d):
    d["points_mm"][5][1] = float("nan")


BAD_CASES = {
    "units": ("phantom.json", lambda d: d.update(units="m"), "phantom.json: units: only 'mm'"),
    "nan": ("centerline.json", _nan_point, "centerline.json: points_mm: contains NaN"),
    "empty": ("centerline.json", lambda d: d.update(points_mm=[], parents=[], radii_mm=[]),
              "centerline.json: points_mm"),
    "disconnected": ("centerline.json", lambda d: d["parents"].__setitem__(100, -1),
                     "centerline.json: parents: need exactly one root"),
    "cycle": ("centerline.json", lambda d: d["parents"].__setitem__(50, 60),
              "centerline.json: parents: parent pointers hold a cycle"),
    "entry_outside": ("phantom.json", lambda d: d["entry"].update(point=[500.0, 0.0, 0.0]),
                      "phantom.json: entry.point"),
    "target_outside": ("phantom.json", lambda d: d["targets"].update(celiac=[0.0, 200.0, 150.0]),
                       "phantom.json: targets.celiac: point"),
    "unknown_target": ("phantom.json", lambda d: d["tasks"]["1"].update(target="spleen"),
                       "phantom.json: tasks.1.target: unknown target 'spleen'"),
    "unknown_view": ("phantom.json", lambda d: d["tasks"]["2"].update(view="oblique"),
                     "phantom.json: tasks.2.view: unknown view 'oblique'"),
    "missing_entry": ("phantom.json", lambda d: d.pop("entry"), "phantom.json: entry: missing"),
    "bad_view": ("phantom.json", lambda d: d["views"]["ap"].update(sod_mm=2000.0),
                 "phantom.json: views.ap.sod_mm"),
    "negative_radius": ("centerline.json", lambda d: d["radii_mm"].__setitem__(3, -1.0),
                        "centerline.json: radii_mm: must be positive"),
}


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_file_gives_one_line_naming_file_and_field(folder, case):
    name, mutate, expected = BAD_CASES[case]
    edit(folder / name, mutate)
    with pytest.raises(InputError) as info:
        load_phantom(folder)
    message = str(info.value)
    assert expected in message
    assert str(folder / name) in message
    assert "\n" not in message


def test_malformed_json_names_line(folder):
    (folder / "phantom.json").write_text('{"name": "x",\n "units": "mm",\n oops}')
    with pytest.raises(InputError, match=r"phantom.json: malformed JSON at line 3"):
        load_phantom(folder)


def test_mesh_without_faces(folder):
    (folder / "lumen.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    with pytest.raises(InputError, match=r"lumen.obj: mesh has no faces"):
        load_phantom(folder)


def test_missing_folder_and_file(tmp_path):
    with pytest.raises(InputError, match="not a phantom folder"):
        load_phantom(tmp_path / "nope")
    with pytest.raises(InputError, match="phantom.json: file not found"):
        load_phantom(tmp_path)


def test_unknown_target_name_lookup():
    with pytest.raises(InputError, match="unknown target 'aorta_root'.*known: celiac"):
        default_phantom().target_mm("aorta_root")

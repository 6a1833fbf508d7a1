"""The native scene format: its published JSON Schema, validation, and the loader."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from mltfarm.services.render.scene import loader
from mltfarm.services.render.scene.compile import SceneError
from mltfarm.services.render.scene.loader import (
    builtin_names,
    load_compiled,
    load_scene,
    read_scene,
    scene_schema_json,
)
from mltfarm.services.render.scene.model import Diffuse, SceneDescription, Shape

REPO = Path(__file__).resolve().parents[1]
XML_DATA = Path(__file__).parent / "data" / "xml"


def _minimal() -> dict:
    return {
        "name": "tiny",
        "film": {"width": 8, "height": 6},
        "materials": {"white": {"type": "diffuse", "reflectance": [0.5, 0.5, 0.5]}},
        "shapes": [
            {"type": "rectangle", "material": "white", "emission": [1, 1, 1]},
            {"type": "file", "material": "white", "filename": "meshes/quad.obj"},
        ],
    }


def test_schema_file_is_current() -> None:
    """docs/scene-schema.json must equal the model's schema. Regenerate with:

    .venv/bin/python -c "import pathlib; from mltfarm.services.render.scene.loader import scene_schema_json as s; pathlib.Path('docs/scene-schema.json').write_text(s())"
    """  # noqa: E501
    assert (REPO / "docs" / "scene-schema.json").read_text() == scene_schema_json()


def test_schema_describes_the_root() -> None:
    schema = json.loads(scene_schema_json())
    assert schema["title"] == "SceneDescription"
    assert {"materials", "shapes"} <= set(schema["required"])


# -- model validation ---------------------------------------------------------------------


@pytest.mark.parametrize(
    ("patch", "fragment"),
    [
        ({"shapes": [{"type": "cube", "material": "nope"}]}, "unknown material 'nope'"),
        ({"materials": {"white": {"type": "diffuse", "reflectance": [2, 0, 0]}}}, "[0,1]"),
        ({"film": {"width": 8192, "height": 8192}}, "more than"),
        ({"max_depth": 0}, "max_depth"),
        ({"shapes": [{"type": "mesh", "material": "white", "vertices": [[0, 0, 0]],
                      "indices": [[0, 1, 2]]}]}, "out of range"),
        ({"shapes": [{"type": "file", "material": "white"}]}, "needs 'filename'"),
        ({"camera": {"fov": 180}}, "fov"),
        ({"colour": 1}, "colour"),
    ],
)  # fmt: skip
def test_model_rejects(patch: dict, fragment: str) -> None:
    with pytest.raises(ValueError) as info:
        SceneDescription.model_validate({**_minimal(), **patch})
    assert fragment in str(info.value)


# -- loader ---------------------------------------------------------------------------------


def _write_json(tmp_path: Path, data: dict) -> Path:
    shutil.copytree(XML_DATA / "meshes", tmp_path / "meshes")
    path = tmp_path / "tiny.json"
    path.write_text(json.dumps(data))
    return path


def test_load_json_path(tmp_path: Path) -> None:
    path = _write_json(tmp_path, _minimal())
    desc, base = load_scene(path)
    assert base == tmp_path and desc.name == "tiny"
    assert desc.materials["white"] == Diffuse()
    desc2, _ = load_scene(str(path))
    assert desc2 == desc
    compiled = load_compiled(path)  # resolves the mesh file against the JSON's folder
    assert compiled.n_triangles == 4 and compiled.warnings == []


def test_base_dir_override(tmp_path: Path) -> None:
    path = _write_json(tmp_path, _minimal())
    moved = tmp_path / "elsewhere"
    moved.mkdir()
    shutil.move(str(path), moved / path.name)
    with pytest.raises(SceneError, match=r"^tiny.json: shapes\[1\]: cannot load mesh"):
        load_compiled(moved / path.name)
    assert load_compiled(moved / path.name, base_dir=tmp_path).n_triangles == 4


def test_invalid_json_lists_one_line_per_error(tmp_path: Path) -> None:
    data = _minimal()
    data["camera"] = {"fov": -1}
    data["materials"]["white"]["reflectance"] = [0.5, 0.5]
    path = _write_json(tmp_path, data)
    with pytest.raises(SceneError) as info:
        load_scene(path)
    lines = str(info.value).splitlines()
    assert lines[0] == "tiny.json: invalid scene (2 errors):"
    assert lines[1].startswith("  camera.fov: Input should be greater than 0")
    assert lines[2].startswith("  materials.white.diffuse.reflectance")


def test_malformed_json(tmp_path: Path) -> None:
    path = tmp_path / "bad.json"
    path.write_text("{ not json")
    with pytest.raises(SceneError, match=r"^bad.json: invalid scene \(1 error\):\n  \(root\)"):
        load_scene(path)


@pytest.mark.parametrize(
    ("source", "fragment"),
    [
        ("missing.json", "scene file not found"),
        ("no_such_builtin", "unknown scene 'no_such_builtin'"),
        ("../etc/passwd", "unknown scene"),
    ],
)
def test_bad_sources(source: str, fragment: str) -> None:
    with pytest.raises(SceneError, match=fragment):
        load_scene(source)


def test_unsupported_extension(tmp_path: Path) -> None:
    (tmp_path / "scene.yaml").write_text("x: 1")
    with pytest.raises(SceneError, match="unsupported scene format"):
        load_scene(tmp_path / "scene.yaml")


def test_builtin_lookup_prefers_repo_then_package_data(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    repo, pkg = tmp_path / "examples", tmp_path / "builtin"
    repo.mkdir()
    pkg.mkdir()
    one = SceneDescription(name="a", materials={"m": Diffuse()},
                           shapes=[Shape(type="cube", material="m")])  # fmt: skip
    (repo / "one.json").write_text(one.model_dump_json())
    (pkg / "one.json").write_text(one.model_copy(update={"name": "b"}).model_dump_json())
    (pkg / "two.json").write_text(one.model_copy(update={"name": "c"}).model_dump_json())
    monkeypatch.setattr(loader, "BUILTIN_DIRS", (repo, pkg))
    assert builtin_names() == ["one", "two"]
    assert load_scene("one") == (one, repo)
    desc, base = load_scene("two")
    assert (desc.name, base) == ("c", pkg)
    with pytest.raises(SceneError, match=r"built-in \(one, two\)"):
        load_scene("three")


def test_repo_examples_are_builtins() -> None:
    names = builtin_names()
    if not names:
        pytest.skip("no examples/*.json yet")
    desc, base = load_scene(names[0])
    assert base == REPO / "examples" and desc.shapes


def test_load_xml_through_loader() -> None:
    loaded = read_scene(XML_DATA / "full.xml", params={"spp": "3"})
    assert loaded.sample_count == 3 and loaded.base_dir == XML_DATA
    assert loaded.shape_origins[0].startswith("full.xml:")
    desc, base = load_scene(str(XML_DATA / "full.xml"))
    assert base == XML_DATA and len(desc.shapes) == 7
    compiled = load_compiled(XML_DATA / "full.xml")
    assert compiled.warnings and compiled.warnings[0].startswith("full.xml:14:")

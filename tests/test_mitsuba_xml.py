"""The Mitsuba 3 XML importer and exporter (services/render/scene/mitsuba_*.py).

Numbers are checked against hand-computed values; where ``import mitsuba`` works,
the same scenes are also checked against Mitsuba's own parser.
"""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from mltfarm.services.render.scene.compile import SceneError, compile_scene
from mltfarm.services.render.scene.loader import load_compiled
from mltfarm.services.render.scene.meshes import load_mesh_file
from mltfarm.services.render.scene.mitsuba_export import export_mitsuba_xml, write_ply
from mltfarm.services.render.scene.mitsuba_parse import Context, Node, parse_transform
from mltfarm.services.render.scene.mitsuba_xml import (
    SUBDIVISIONS,
    import_mitsuba_xml,
    load_mitsuba_xml,
)
from mltfarm.services.render.scene.model import (
    MAX_DEPTH,
    Camera,
    Conductor,
    ConstantLight,
    Dielectric,
    Diffuse,
    Film,
    PointLight,
    RoughConductor,
    SceneDescription,
    Shape,
    SpotLight,
)

DATA = Path(__file__).parent / "data" / "xml"
FULL = DATA / "full.xml"
SENSOR = (
    '<sensor type="perspective"><float name="fov" value="45"/>'
    '<film type="hdrfilm"><rfilter type="box"/></film></sensor>'
)
I4 = np.eye(4)
_S = math.sqrt(0.5)
_SHAPE = '<shape type="cube"/>'


def write_scene(tmp_path: Path, body: str, sensor: str = SENSOR, version: str = "3.0.0") -> Path:
    """A scene.xml with one element per line (so tests can find an element's line)."""
    text = f'<scene version="{version}">\n{sensor}\n{body}\n</scene>\n'
    path = tmp_path / "scene.xml"
    path.write_text(text)
    return path


def line_of(path: Path, needle: str) -> int:
    for i, line in enumerate(path.read_text().splitlines(), start=1):
        if needle in line:
            return i
    raise AssertionError(f"{needle!r} not in {path}")


def load_body(tmp_path: Path, body: str, **kw: object) -> tuple[SceneDescription, list[str]]:
    return load_mitsuba_xml(write_scene(tmp_path, body, **kw))  # type: ignore[arg-type]


# -- the full scene ---------------------------------------------------------------------


def test_full_scene_camera_film_integrator() -> None:
    imp = import_mitsuba_xml(FULL)
    d = imp.description
    # lookat (0,1,5) -> (0,1,0), up +y: left = up x dir = -x; then translate x by 0.5.
    expect = [[-1, 0, 0, 0.5], [0, 1, 0, 1], [0, 0, -1, 5], [0, 0, 0, 1]]
    np.testing.assert_allclose(d.camera.to_world, expect, atol=1e-15)
    assert (d.camera.fov, d.camera.fov_axis) == (40.0, "y")
    assert (d.film.width, d.film.height, d.max_depth) == (64, 48, 6)
    assert imp.sample_count == 16  # from $spp
    assert d.name == "full"
    assert imp.warnings == [
        'full.xml:14: <float name="shutter_close"> is ignored: the scene has no motion'
    ]  # and Mitsuba's near_clip 0.01 hides nothing of this scene


def test_full_scene_materials() -> None:
    m = import_mitsuba_xml(FULL).description.materials
    assert m["red"] == Diffuse(reflectance=(0.6, 0.1, 0.1))  # "$red, 0.1, 0.1"
    assert m["white"] == Diffuse(reflectance=(0.8, 0.8, 0.8), twosided=True)
    assert m["mirror"] == Conductor()
    assert m["metal"] == Conductor(
        eta=(0.2, 0.9, 1.1), k=(3.9, 2.4, 2.2), specular_reflectance=(0.9, 0.9, 0.9)
    )
    assert m["brushed"] == RoughConductor(distribution="ggx", alpha=0.3)
    assert m["rough_default"] == RoughConductor(distribution="beckmann", alpha=0.1)
    assert m["glass"] == Dielectric(int_ior=1.5046, ext_ior=1.000277)
    assert m["water"] == Dielectric(int_ior=1.333, ext_ior=1.0)
    assert m["twosided_ref"] == Diffuse(reflectance=(0.6, 0.1, 0.1), twosided=True)
    assert m["shape4_bsdf"] == Diffuse(reflectance=(0.2, 0.3, 0.4))  # nested, unnamed
    assert m["quad_metal"] == RoughConductor(alpha=0.2)  # alpha_u == alpha_v
    assert m["default_diffuse"] == Diffuse()  # shapes without a BSDF
    assert m["default_emitter_diffuse"] == Diffuse(reflectance=(0, 0, 0))  # lamps without one


def test_full_scene_shapes() -> None:
    imp = import_mitsuba_xml(FULL)
    s = imp.description.shapes
    assert [x.type for x in s] == ["rectangle", "cube", "sphere", "disk", "file", "file", "file"]
    # scale 2, then rotate -90 deg about x: M = R @ S
    np.testing.assert_allclose(
        s[0].to_world, [[2, 0, 0, 0], [0, 0, 2, 0], [0, -2, 0, 0], I4[3]], atol=1e-15
    )
    assert s[0].material == "white"
    # scale (0.5, 1, 0.5), then translate (1, 1, 0): M = T @ S
    np.testing.assert_allclose(s[1].to_world, [[0.5, 0, 0, 1], [0, 1, 0, 1], [0, 0, 0.5, 0], I4[3]])
    assert s[1].face_normals and s[1].material == "red"
    # sphere: to_world @ translate(center) @ scale(radius) = T(-1,0,0) T(0,1,0) S(0.5)
    np.testing.assert_allclose(
        s[2].to_world, [[0.5, 0, 0, -1], [0, 0.5, 0, 1], [0, 0, 0.5, 0], I4[3]]
    )
    assert s[2].material == "glass"
    np.testing.assert_allclose(
        s[3].to_world, [[0.5, 0, 0, 0], [0, 0.5, 0, 2], [0, 0, 0.5, 0], I4[3]]
    )
    assert s[3].emission == (10.0, 9.0, 8.0) and s[3].flip_normals
    assert s[3].material == "default_emitter_diffuse"  # Mitsuba: an emitter reflects nothing
    assert [(x.filename, x.material, x.face_normals) for x in s[4:]] == [
        ("meshes/tri.ply", "shape4_bsdf", False),
        ("meshes/quad.obj", "quad_metal", True),
        ("meshes/quad.obj", "default_diffuse", False),
    ]
    assert all(x.to_world == Shape(type="cube", material="m").to_world for x in s[4:])
    lines = FULL.read_text().splitlines()
    assert imp.shape_lines == [
        i for i, t in enumerate(lines, 1) if t.lstrip().startswith("<shape ")
    ]


def test_full_scene_lights() -> None:
    lights = import_mitsuba_xml(FULL).description.lights
    assert lights[0] == PointLight(position=(1, 3, 1), intensity=(5, 5, 5))
    assert lights[1] == PointLight(position=(-2, 3, 0), intensity=(1, 1, 1))  # from to_world
    # lookat (0,4,0) -> 0, up +z: dir = -y, left = z x -y = +x, up' = +z
    spot = lights[2]
    assert isinstance(spot, SpotLight)
    np.testing.assert_allclose(
        spot.to_world, [[1, 0, 0, 0], [0, 0, -1, 4], [0, 1, 0, 0], I4[3]], atol=1e-15
    )
    assert (spot.intensity, spot.cutoff_angle, spot.beam_width) == ((20, 20, 20), 30.0, None)
    assert lights[3] == SpotLight(intensity=(1, 1, 1), cutoff_angle=20.0, beam_width=10.0)
    assert lights[4] == ConstantLight(radiance=(0.1, 0.2, 0.3))


def test_full_scene_compiles_with_meshes() -> None:
    compiled = load_compiled(FULL)
    assert compiled.width == 64 and compiled.n_triangles > 100
    assert compiled.warnings == import_mitsuba_xml(FULL).warnings != []


# -- transforms -------------------------------------------------------------------------


def _ops(xml_ops: list[tuple[str, dict[str, str]]]) -> np.ndarray:
    node = Node(
        "transform",
        {"name": "to_world"},
        1,
        [Node(tag, attrs, 2 + i) for i, (tag, attrs) in enumerate(xml_ops)],
    )
    return parse_transform(Context(Path("t.xml")), node)


def _rot(axis: str, deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    i, j = {"x": (1, 2), "y": (2, 0), "z": (0, 1)}[axis]
    m = np.eye(4)
    m[i, i], m[i, j], m[j, i], m[j, j] = c, -s, s, c
    return m


# fmt: off
TRANSFORM_CASES = [
    ([("translate", {"x": "1", "y": "2", "z": "3"})],
     [[1, 0, 0, 1], [0, 1, 0, 2], [0, 0, 1, 3], I4[3]]),
    ([("translate", {"value": "2"})], [[1, 0, 0, 2], [0, 1, 0, 2], [0, 0, 1, 2], I4[3]]),
    ([("translate", {"z": "-1"})], [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, -1], I4[3]]),
    ([("scale", {"x": "2"})], np.diag([2, 1, 1, 1])),
    ([("scale", {"value": "2, 3, 4"})], np.diag([2, 3, 4, 1])),
    ([("scale", {"value": "3"})], np.diag([3, 3, 3, 1])),
    ([("rotate", {"y": "1", "angle": "90"})],
     [[0, 0, 1, 0], [0, 1, 0, 0], [-1, 0, 0, 0], I4[3]]),
    ([("rotate", {"value": "0, 0, 1", "angle": "30"})], _rot("z", 30)),
    ([("rotate", {"x": "1", "angle": "-45"})], _rot("x", -45)),
    ([("matrix", {"value": "1 0 0 5  0 1 0 6  0 0 1 7  0 0 0 1"})],
     [[1, 0, 0, 5], [0, 1, 0, 6], [0, 0, 1, 7], I4[3]]),
    ([("matrix", {"value": "1,0,0, 0,2,0, 0,0,3"})], np.diag([1, 2, 3, 1])),
    # Mitsuba's look_at without up uses coordinate_system(dir).first (checked against 3.9.1)
    ([("lookat", {"origin": "0,0,1", "target": "0,0,0"})],
     [[0, 1, 0, 0], [1, 0, 0, 0], [0, 0, -1, 1], I4[3]]),
    # dir = (s, 0, s): sign +1, a = -1/(1+s), up = (1 + x^2 a, 0, -x) = (s, 0, -s)
    ([("lookat", {"origin": "0,0,0", "target": "1,0,1"})],
     [[0, _S, _S, 0], [-1, 0, 0, 0], [0, -_S, _S, 0], I4[3]]),
    ([("lookat", {"origin": "0 0 1", "target": "0 0 0", "up": "0 1 0"})],
     [[-1, 0, 0, 0], [0, 1, 0, 0], [0, 0, -1, 1], I4[3]]),
    # document order, each op pre-multiplying: translate, then rotate, then scale
    ([("translate", {"x": "1", "y": "2", "z": "3"}), ("rotate", {"y": "1", "angle": "90"}),
      ("scale", {"value": "2"})],
     [[0, 0, 2, 6], [0, 2, 0, 4], [-2, 0, 0, -2], I4[3]]),
    ([("rotate", {"z": "1", "angle": "90"}), ("translate", {"x": "1"})],
     [[0, -1, 0, 1], [1, 0, 0, 0], [0, 0, 1, 0], I4[3]]),
]
# fmt: on


@pytest.mark.parametrize(("ops", "expect"), TRANSFORM_CASES)
def test_transform_ops(ops: list, expect: object) -> None:
    np.testing.assert_allclose(_ops(ops), np.asarray(expect, dtype=float), atol=1e-12)


def test_lookat_hand_computed_general() -> None:
    o, t, up = np.array([1.0, 2, 3]), np.zeros(3), np.array([0.0, 1, 0])
    m = _ops([("lookat", {"origin": "1, 2, 3", "target": "0, 0, 0", "up": "0, 1, 0"})])
    d = (t - o) / np.linalg.norm(t - o)
    left = np.cross(up, d) / np.linalg.norm(np.cross(up, d))
    np.testing.assert_allclose(m[:3, :3], np.stack([left, np.cross(d, left), d], axis=1))
    np.testing.assert_allclose(m[:3, 3], o)
    np.testing.assert_allclose(m[:3, :3].T @ m[:3, :3], np.eye(3), atol=1e-12)


# -- defaults and parameters ------------------------------------------------------------


def test_mitsuba_defaults(tmp_path: Path) -> None:
    body = """<shape type="cube"><bsdf type="diffuse"/></shape>
<shape type="cube"><bsdf type="dielectric"/></shape>
<shape type="cube"><bsdf type="roughconductor"/></shape>
<shape type="cube"><bsdf type="conductor"/></shape>
<emitter type="spot"/>
<emitter type="point"/>
<emitter type="constant"/>
<shape type="rectangle"><emitter type="area"/></shape>"""
    d, warnings = load_body(tmp_path, body, sensor='<sensor type="perspective"/>')
    mats = [d.materials[s.material] for s in d.shapes]
    assert mats[:4] == [
        Diffuse(reflectance=(0.5,) * 3),
        Dielectric(int_ior=1.5046, ext_ior=1.000277),
        RoughConductor(distribution="beckmann", alpha=0.1),
        Conductor(),
    ]
    assert mats[3].eta is None  # material="none": a perfect mirror
    assert d.lights == [
        SpotLight(intensity=(1, 1, 1), cutoff_angle=20.0, beam_width=None),
        PointLight(position=(0, 0, 0), intensity=(1, 1, 1)),
        ConstantLight(radiance=(1, 1, 1)),
    ]
    assert d.shapes[4].emission == (1.0, 1.0, 1.0)
    assert (d.film.width, d.film.height) == (768, 576)
    # no fov: Mitsuba's 50mm focal length on a 36x24 mm film, diagonal
    assert d.camera.fov_axis == "diagonal"
    assert d.camera.fov == pytest.approx(2 * math.degrees(math.atan(math.hypot(36, 24) / 100)))
    assert d.max_depth == MAX_DEPTH
    assert any("has no <integrator>" in w for w in warnings)
    assert any("has no <film>" in w for w in warnings)


def test_emitter_without_bsdf_reflects_nothing(tmp_path: Path) -> None:
    """Mitsuba 3: diffuse 0.5 for a shape without a BSDF, 0 for an emitter without one."""
    body = """<shape type="rectangle"/>
<shape type="rectangle"><emitter type="area"/></shape>
<shape type="rectangle"><bsdf type="diffuse"/><emitter type="area"/></shape>"""
    d, _ = load_body(tmp_path, body)
    mats = [d.materials[s.material] for s in d.shapes]
    assert mats == [Diffuse(), Diffuse(reflectance=(0, 0, 0)), Diffuse()]
    taken = '<bsdf type="diffuse" id="default_emitter_diffuse"/>\n' + body
    with pytest.raises(SceneError, match="reserved for the default"):
        load_body(tmp_path, taken)


@pytest.mark.parametrize(
    ("shape", "turned"),
    [
        ('<shape type="sphere">{m}</shape>', True),
        ('<shape type="ply"><string name="filename" value="bare.ply"/>{m}</shape>', True),
        ('<shape type="obj"><string name="filename" value="meshes/quad.obj"/>{m}</shape>', True),
        ('<shape type="ply"><string name="filename" value="meshes/tri.ply"/>{m}</shape>', False),
        (
            '<shape type="ply"><string name="filename" value="meshes/tri.ply"/>{m}'
            '<boolean name="face_normals" value="true"/></shape>',
            True,
        ),
        ('<shape type="rectangle">{m}</shape>', False),
        ('<shape type="cube">{m}</shape>', False),
        ('<shape type="disk">{m}</shape>', False),
    ],
)
def test_mirroring_turns_shapes_like_mitsuba(tmp_path: Path, shape: str, turned: bool) -> None:
    """A negative-determinant to_world turns meshes without normals and spheres inward
    in Mitsuba 3 (measured; tests/test_mitsuba_defaults.py renders it): so do we."""
    shutil.copytree(DATA / "meshes", tmp_path / "meshes")  # tri.ply has normals
    v, f, _, _ = load_mesh_file(DATA / "meshes" / "tri.ply", face_normals=True)
    write_ply(tmp_path / "bare.ply", v, f)
    mirror = '<transform name="to_world"><scale x="-1"/></transform>'
    for m, flips in (("", False), (mirror, turned)):
        d, warnings = load_body(tmp_path, shape.format(m=m))
        assert d.shapes[0].flip_normals == flips
        assert any("mirroring to_world" in w for w in warnings) == flips


_CLIP_SENSOR = (
    '<sensor type="perspective"><float name="fov" value="40"/>{clip}'
    '<transform name="to_world"><lookat origin="0, 0, 2.5" target="0, 0, 0" up="0, 1, 0"/>'
    '</transform><film type="hdrfilm"><rfilter type="box"/></film></sensor>'
)
_NEAR_QUAD = (
    '<shape type="rectangle"><transform name="to_world"><translate z="2.2"/></transform></shape>'
)
_FLOOR = ('<shape type="rectangle"><transform name="to_world"><scale value="5"/>'
          '<rotate x="1" angle="-90"/><translate y="-1"/></transform></shape>')  # fmt: skip
_FAR_MESH = '<shape type="ply"><string name="filename" value="meshes/tri.ply"/></shape>'


@pytest.mark.parametrize(
    ("clip", "body", "warning"),
    [
        ("", f"{_SHAPE}\n{_FLOOR}", None),  # the floor passes under the camera's tip
        ('<float name="near_clip" value="0.5"/>', f"{_SHAPE}\n{_NEAR_QUAD}",
         ("scene.xml:4:", "comes within near_clip=0.5")),
        ('<float name="far_clip" value="3.6"/>', f"{_SHAPE}\n{_FLOOR}",  # the cube ends at 3.5
         ("scene.xml:4:", "reaches beyond far_clip=3.6")),
        ('<float name="far_clip" value="20"/>', f"{_SHAPE}\n{_FLOOR}", None),
        ('<float name="far_clip" value="1"/>', _FAR_MESH, ("scene.xml:3:", "far_clip=1")),
    ],
)  # fmt: skip
def test_clip_planes_warn_where_mitsuba_hides_geometry(
    tmp_path: Path, clip: str, body: str, warning: tuple[str, str] | None
) -> None:
    """Mitsuba's camera hides geometry before near_clip and behind far_clip; ours does
    not clip, so the import names each shape that may lie there."""
    shutil.copytree(DATA / "meshes", tmp_path / "meshes")
    _, warnings = load_body(tmp_path, body, sensor=_CLIP_SENSOR.format(clip=clip))
    warnings = [w for w in warnings if "<integrator>" not in w]
    if warning is None:
        assert warnings == []
    else:
        assert len(warnings) == 1 and warnings[0].startswith(warning[0]), warnings
        assert warning[1] in warnings[0] and "mltfarm does not clip" in warnings[0]
        assert warnings[0] in load_compiled(tmp_path / "scene.xml").warnings  # reach the job


def test_clip_planes_must_be_ordered(tmp_path: Path) -> None:
    sensor = _CLIP_SENSOR.format(clip='<float name="near_clip" value="5"/>'
                                 '<float name="far_clip" value="2"/>')  # fmt: skip
    with pytest.raises(SceneError, match="needs 0 < near_clip < far_clip, got 5 and 2"):
        load_body(tmp_path, _SHAPE, sensor=sensor)


def test_conductor_eta_without_k_uses_mitsuba_k_1(tmp_path: Path) -> None:
    body = '<bsdf type="conductor" id="c"><rgb name="eta" value="0.5"/></bsdf>'
    d, _ = load_body(tmp_path, body + '\n<shape type="cube"><ref id="c"/></shape>')
    assert d.materials["c"] == Conductor(eta=(0.5, 0.5, 0.5), k=(1.0, 1.0, 1.0))


def test_named_iors_and_focal_length(tmp_path: Path) -> None:
    body = """<bsdf type="dielectric" id="d">
<string name="int_ior" value="diamond"/>
<string name="ext_ior" value="Water"/>
</bsdf>
<shape type="cube"><ref id="d"/></shape>"""
    sensor = '<sensor type="perspective"><string name="focal_length" value="35mm"/></sensor>'
    d, _ = load_body(tmp_path, body, sensor=sensor)
    assert d.materials["d"] == Dielectric(int_ior=2.419, ext_ior=1.333)
    assert d.camera.fov == pytest.approx(2 * math.degrees(math.atan(math.hypot(36, 24) / 70)))


def test_defaults_and_params(tmp_path: Path) -> None:
    body = """<default name="refl" value="0.25"/>
<default name="w" value="32"/>
<shape type="cube">
<bsdf type="diffuse"><rgb name="reflectance" value="$refl, $refl, 0.5"/></bsdf>
</shape>"""
    sensor = (
        '<sensor type="perspective"><film type="hdrfilm"><integer name="width" value="$w"/>'
        '<rfilter type="box"/></film></sensor>'
    )
    path = write_scene(tmp_path, body, sensor=sensor)
    d, _ = load_mitsuba_xml(path)
    assert d.materials["shape0_bsdf"].reflectance == (0.25, 0.25, 0.5)  # type: ignore[union-attr]
    assert d.film.width == 32
    d, _ = load_mitsuba_xml(path, {"refl": "0.75", "w": "16"})
    assert d.materials["shape0_bsdf"].reflectance == (0.75, 0.75, 0.5)  # type: ignore[union-attr]
    assert d.film.width == 16


@pytest.mark.parametrize(
    ("xml", "depth", "warning"),
    [
        (
            '<integrator type="path"><integer name="max_depth" value="-1"/></integrator>',
            MAX_DEPTH,
            "max_depth=-1 is clamped",
        ),
        (
            '<integrator type="path"><integer name="max_depth" value="1000"/></integrator>',
            MAX_DEPTH,
            "max_depth=1000 is clamped",
        ),
        ('<integrator type="path"/>', MAX_DEPTH, "max_depth=-1 is clamped"),
        (
            '<integrator type="volpath"><integer name="max_depth" value="3"/></integrator>',
            3,
            "is rendered with mltfarm's MLT",
        ),
        (
            '<integrator type="path"><integer name="max_depth" value="1"/>'
            '<integer name="rr_depth" value="3"/></integrator>',
            1,
            None,
        ),
    ],
)
def test_integrator_depth(tmp_path: Path, xml: str, depth: int, warning: str | None) -> None:
    d, warnings = load_body(tmp_path, xml + '\n<shape type="cube"/>')
    assert d.max_depth == depth
    if warning is None:
        assert warnings == []
    else:
        assert len(warnings) == 1 and warning in warnings[0] and "scene.xml:3:" in warnings[0]


@pytest.mark.parametrize(
    ("film", "warning"),
    [
        ("", "has no <rfilter>: Mitsuba's default is gaussian"),
        (
            '<rfilter type="gaussian"><float name="stddev" value="0.5"/></rfilter>',
            '<rfilter type="gaussian"> is replaced by a box filter',
        ),
        ('<rfilter type="box"/>', None),
    ],
)
def test_rfilter_fallback(tmp_path: Path, film: str, warning: str | None) -> None:
    sensor = f'<sensor type="perspective"><film type="hdrfilm">{film}</film></sensor>'
    integrator = '<integrator type="path"><integer name="max_depth" value="4"/></integrator>'
    _, warnings = load_body(tmp_path, f"{_SHAPE}\n{integrator}", sensor=sensor)
    if warning is None:
        assert warnings == []
    else:
        assert len(warnings) == 1 and warnings[0].startswith("scene.xml:2: <")
        assert warning in warnings[0]


# -- unsupported input: each error names file, line, element and what is supported ------

# fmt: off
ERROR_CASES = [
    # (scene body, text on the offending line, fragments the message must contain)
    ('<bsdf type="plastic" id="p"/>', "plastic",
     ['<bsdf type="plastic"> is not supported',
      "supported bsdf types: diffuse, twosided, conductor, roughconductor, dielectric"]),
    ('<bsdf type="roughdielectric" id="p"/>', "roughdielectric", ["supported bsdf types"]),
    ('<shape type="cylinder"/>', "cylinder",
     ["supported shape types: obj, ply, rectangle, cube, disk, sphere"]),
    ('<shape type="serialized"/>', "serialized", ['<shape type="serialized"> is not supported']),
    ('<emitter type="envmap"/>', "envmap", ["supported emitter types: point, spot, constant"]),
    ('<emitter type="directional"/>', "directional", ["supported emitter types"]),
    ('<emitter type="area"/>', "area", ["must be nested inside the <shape>"]),
    ('<shape type="cube"><emitter type="point"/></shape>', "point", ['only type="area"']),
    ('<integrator type="direct"/>', "direct", ["supported integrator types", "path"]),
    ('<integrator type="aov"/>', "aov", ["supported integrator types"]),
    ('<include filename="other.xml"/>', "include",
     ["<include> is not supported in <scene>", "supported elements: default, bsdf"]),
    ('<texture type="bitmap" id="t"/>', "bitmap", ['<texture type="bitmap"> is not supported']),
    ('<medium type="homogeneous" id="m"/>', "homogeneous", ["is not supported in <scene>"]),
    ('<shape type="cube"><bsdf type="diffuse">\n'
     '<spectrum name="reflectance" value="0.5"/>\n</bsdf></shape>', "spectrum",
     ["is not supported: mltfarm has no spectra", "<rgb>"]),
    ('<shape type="cube"><bsdf type="diffuse">\n'
     '<texture name="reflectance" type="bitmap"/>\n</bsdf></shape>', "bitmap",
     ["mltfarm has no textures"]),
    ('<bsdf type="conductor" id="c">\n<string name="material" value="Au"/>\n</bsdf>', "Au",
     ['material "Au"', 'material="none"', 'explicit <rgb name="eta">']),
    ('<bsdf type="roughconductor" id="c">\n<float name="alpha_u" value="0.1"/>'
     '<float name="alpha_v" value="0.3"/></bsdf>', "roughconductor", ["anisotropic"]),
    ('<bsdf type="roughconductor" id="c">\n'
     '<string name="distribution" value="phong"/>\n</bsdf>', "phong",
     ["supported: ggx, beckmann"]),
    ('<bsdf type="twosided" id="t">\n<bsdf type="diffuse"/><bsdf type="diffuse"/></bsdf>',
     "twosided", ["exactly one <bsdf>", "different front and back"]),
    ('<bsdf type="twosided" id="t">\n<bsdf type="dielectric"/></bsdf>', "twosided",
     ["cannot wrap a dielectric"]),
    ('<bsdf type="diffuse" id="d">\n<float name="roughness" value="0.1"/>\n</bsdf>',
     "roughness",
     ['<float name="roughness"> is not a supported parameter of <bsdf type="diffuse">',
      "supported parameters: reflectance"]),
    ('<bsdf type="diffuse" id="d">\n<rgb name="reflectance" value="1.5"/>\n</bsdf>', "<bsdf",
     ["invalid values", "reflectance must lie in [0,1]"]),
    ('<bsdf type="dielectric" id="d">\n<string name="int_ior" value="glass"/>\n</bsdf>',
     "glass", ['unknown IOR "glass"', "bk7"]),
    ('<shape type="sphere">\n<transform name="to_world"><scale x="1" y="2" z="1"/>'
     "</transform></shape>", "scale", ["scales a sphere non-uniformly", "a mesh for an ellipsoid"]),
    ('<shape type="sphere">\n<boolean name="face_normals" value="true"/>\n</shape>',
     "face_normals", ["not a supported parameter", "center, flip_normals, radius, to_world"]),
    ('<shape type="cube"><transform name="to_world">\n<skew value="1"/>\n</transform></shape>',
     "skew", ["<skew> is not supported inside <transform>", "translate, rotate, scale"]),
    ('<shape type="cube"><transform name="to_world">\n<rotate x="1" y="1" angle="9"/>\n'
     "</transform></shape>", "rotate", ["axis of length 1.41421", "does not normalize"]),
    ('<shape type="cube"><transform name="to_world">\n<rotate angle="9"/>\n'
     "</transform></shape>", "rotate", ["non-zero rotation axis"]),
    ('<shape type="cube"><transform name="to_world">\n<matrix value="1 0 0"/>\n'
     "</transform></shape>", "matrix", ["needs 16 or 9 numbers"]),
    ('<shape type="cube">\n<transform name="to_world"><matrix value="1 0 0 0 0 1 0 0 0 0 1 0 '
     '0 0 1 1"/>\n</transform></shape>', "to_world", ["is projective"]),
    ('<shape type="cube"><transform name="to_world">\n<translate x="1" w="2"/>\n'
     "</transform></shape>", "translate", ['unsupported attribute "w"']),
    ('<shape type="cube"><bsdf type="diffuse">\n'
     '<rgb name="reflectance" value="a, b, c"/>\n</bsdf></shape>', "a, b, c",
     ["invalid number"]),
    ('<shape type="cube"><bsdf type="diffuse">\n'
     '<rgb name="reflectance" value="0.1, 0.2"/>\n</bsdf></shape>', "0.1, 0.2",
     ["needs 1 or 3 numbers"]),
    ('<shape type="cube">\n<boolean name="flip_normals" value="yes"/>\n</shape>', "yes",
     ['"true" or "false"']),
    ('<shape type="cube">\n<float name="flip_normals" value="1"/>\n</shape>', "flip_normals",
     ["wrong type", "<boolean>"]),
    ('<shape type="cube">\n<ref id="nope"/>\n</shape>', "nope", ["unknown bsdf id 'nope'"]),
    ('<bsdf type="diffuse" id="a"/>\n<bsdf type="dielectric" id="a"/>', "dielectric",
     ["reuses id 'a'", "first defined on line"]),
    ('<shape type="cube"><bsdf type="diffuse">\n'
     '<rgb name="reflectance" value="$undefined"/>\n</bsdf></shape>', "$undefined",
     ["undefined parameter $undefined", "<default"]),
    ('<shape type="cube">\n<bsdf type="diffuse"/><bsdf type="diffuse"/>\n</shape>', "<bsdf",
     ["second BSDF"]),
    ('<emitter type="point">\n<point name="position" value="1,2,3"/>\n'
     '<transform name="to_world"><translate x="1"/></transform></emitter>',
     '<emitter type="point">', ["both 'position' and 'to_world'"]),
    ('<emitter type="spot">\n<float name="cutoff_angle" value="100"/>\n</emitter>',
     '<emitter type="spot">', ["invalid values", "cutoff_angle"]),
    ('<integrator type="path">\n<integer name="max_depth" value="0"/>\n</integrator>',
     "max_depth", ["max_depth=0 is not supported"]),
    ('<integrator type="path">\n<boolean name="hide_emitters" value="true"/>\n</integrator>',
     "hide_emitters", ["hide_emitters=true is not supported"]),
    ('<integrator type="path">\n<float name="max_depth" value="3"/>\n</integrator>',
     "max_depth", ["must be <integer>"]),
    ('<shape type="ply">\n<string name="filename" value="missing.ply"/>\n</shape>',
     "missing.ply", ['missing mesh file "missing.ply"']),
    ('<shape type="obj">\n<string name="filename" value="mesh.ply"/>\n</shape>', "mesh.ply",
     ["not a .obj file"]),
    ('<shape type="ply"/>', "ply", ['needs <string name="filename"']),
    ('<shape type="cube"><bsdf type="diffuse">\n'
     '<float name="reflectance" value="1" unit="x"/>\n</bsdf></shape>', "unit",
     ['unsupported attribute "unit"']),
    ('<shape type="cube">\nhello\n</shape>', "hello", ["unexpected text"]),
    ('<shape type="cube">\n<shape type="cube"/>\n</shape>', '<shape type="cube"/>',
     ['<shape type="cube"> is not supported inside <shape type="cube">', "<ref>"]),
]
SENSOR_ERROR_CASES = [
    ('<sensor type="orthographic"/>', "orthographic", ["supported sensor types: perspective"]),
    ('<sensor type="thinlens"/>', "thinlens", ["supported sensor types: perspective"]),
    ('<sensor type="perspective"><transform name="to_world">\n<scale value="2"/>\n'
     "</transform></sensor>", "to_world", ["scale, shear or projection"]),
    ('<sensor type="perspective">\n<float name="fov" value="30"/>'
     '<string name="focal_length" value="35mm"/></sensor>', "<sensor",
     ["both 'fov' and 'focal_length'"]),
    ('<sensor type="perspective">\n<float name="principal_point_offset_x" value="0.1"/>'
     "</sensor>", "principal", ["must be 0"]),
    ('<sensor type="perspective">\n<string name="fov_axis" value="z"/>'
     '<float name="fov" value="3"/></sensor>', "fov_axis",
     ['fov_axis "z"', "x, y, smaller, larger, diagonal"]),
    ('<sensor type="perspective"><float name="fov" value="200"/></sensor>', "<sensor",
     ["invalid values", "fov"]),
    ('<sensor type="perspective"><film type="specfilm"/></sensor>', "specfilm",
     ["supported film types: hdrfilm"]),
    ('<sensor type="perspective"><film type="hdrfilm">\n'
     '<integer name="crop_width" value="8"/></film></sensor>', "crop_width",
     ["must cover the full film"]),
    ('<sensor type="perspective"><film type="hdrfilm">\n'
     '<float name="width" value="8"/></film></sensor>', "width", ["wrong type"]),
    ('<sensor type="perspective"><emitter type="point"/></sensor>', "emitter",
     ["is not supported inside <sensor", "<film>, <sampler>"]),
]
# fmt: on


def _check_error(path: Path, at: str, fragments: list[str]) -> None:
    with pytest.raises(SceneError) as info:
        load_mitsuba_xml(path)
    msg = str(info.value)
    assert msg.startswith(f"scene.xml:{line_of(path, at)}: <"), msg
    for frag in fragments:
        assert frag in msg, msg


@pytest.mark.parametrize(("body", "at", "fragments"), ERROR_CASES)
def test_unsupported_input_errors(tmp_path: Path, body: str, at: str, fragments: list[str]) -> None:
    (tmp_path / "mesh.ply").write_bytes((DATA / "meshes" / "tri.ply").read_bytes())
    _check_error(write_scene(tmp_path, body), at, fragments)


@pytest.mark.parametrize(("sensor", "at", "fragments"), SENSOR_ERROR_CASES)
def test_unsupported_sensor_errors(
    tmp_path: Path, sensor: str, at: str, fragments: list[str]
) -> None:
    _check_error(write_scene(tmp_path, _SHAPE, sensor=sensor), at, fragments)


@pytest.mark.parametrize(
    ("text", "fragments"),
    [
        ('<scene version="0.6.0">\n</scene>', ["scene.xml:1:", "Mitsuba 0.6.0 syntax", "3.0.0"]),
        ("<scene>\n</scene>", ["scene.xml:1: <scene>", 'missing the required attribute "version"']),
        ('<bsdf version="3.0.0" type="diffuse"/>', ["scene.xml:1:", "expected <scene>"]),
        (
            '<scene version="3.0.0">\n<shape type="cube">\n</scene>',
            ["scene.xml:3:", "malformed XML"],
        ),
        (
            '<?xml version="1.0"?>\n<!DOCTYPE scene [<!ENTITY a "b">]>\n<scene version="3.0.0"/>',
            ["scene.xml:2:", "DOCTYPE"],
        ),
        (
            '<scene version="3.0.0">\n<shape type="cube"/>\n</scene>',
            ["scene.xml:1: <scene>", 'no <sensor type="perspective">'],
        ),
    ],
)
def test_document_errors(tmp_path: Path, text: str, fragments: list[str]) -> None:
    path = tmp_path / "scene.xml"
    path.write_text(text)
    with pytest.raises(SceneError) as info:
        load_mitsuba_xml(path)
    for frag in fragments:
        assert frag in str(info.value), str(info.value)


def test_missing_scene_file(tmp_path: Path) -> None:
    with pytest.raises(SceneError, match="cannot read the scene file"):
        load_mitsuba_xml(tmp_path / "absent.xml")


def test_corrupt_mesh_file_names_the_shape_line(tmp_path: Path) -> None:
    shutil.copytree(DATA / "meshes", tmp_path / "meshes")
    body = '<shape type="ply">\n<string name="filename" value="meshes/corrupt.ply"/>\n</shape>'
    path = write_scene(tmp_path, body)
    load_mitsuba_xml(path)  # the import only checks that the file exists
    with pytest.raises(SceneError) as info:
        load_compiled(path)
    msg = str(info.value)
    assert msg.startswith(f"scene.xml:{line_of(path, '<shape')}: shapes[0]: cannot load mesh"), msg
    assert "corrupt.ply" in msg


# -- export -----------------------------------------------------------------------------


def _roundtrip_scene() -> SceneDescription:
    tilt = ((1.0, 0.0, 0.0, 0.25), (0.0, 0.8, -0.6, 1.0), (0.0, 0.6, 0.8, 4.0), (0, 0, 0, 1.0))
    return SceneDescription(
        name="roundtrip",
        camera=Camera(to_world=tilt, fov=37.5, fov_axis="smaller"),
        film=Film(width=40, height=30),
        max_depth=7,
        materials={
            "white": Diffuse(reflectance=(0.7, 0.7, 0.7), twosided=True),
            "red": Diffuse(reflectance=(0.5, 0.1, 0.05)),
            "mirror": Conductor(specular_reflectance=(0.9, 0.9, 0.9)),
            "gold": Conductor(eta=(0.14, 0.37, 1.44), k=(3.98, 2.38, 1.6), twosided=True),
            "rough": RoughConductor(
                distribution="ggx", alpha=0.25, eta=(0.2, 0.9, 1.1), k=(3.9, 2.4, 2.2)
            ),
            "rough_mirror": RoughConductor(alpha=0.05),
            "glass": Dielectric(int_ior=1.33, ext_ior=1.0, specular_transmittance=(0.9, 1.0, 0.9)),
        },
        shapes=[
            Shape(
                type="rectangle",
                material="white",
                face_normals=True,
                to_world=((2, 0, 0, 0), (0, 0, 2, 0), (0, -2, 0, 0), (0, 0, 0, 1)),
            ),
            Shape(type="cube", material="red", flip_normals=True),
            Shape(
                type="disk",
                material="white",
                emission=(4.0, 3.5, 3.0),
                to_world=((1, 0, 0, 0), (0, -1, 0, 2), (0, 0, -1, 0), (0, 0, 0, 1)),
            ),
            Shape(
                type="sphere",
                material="glass",
                to_world=((0.5, 0, 0, 1), (0, 0.5, 0, 0.5), (0, 0, 0.5, 0), (0, 0, 0, 1)),
            ),
            Shape(type="sphere", material="gold", face_normals=True, subdivisions=8),
            Shape(
                type="mesh",
                material="rough",
                vertices=[(0, 0, 0), (1, 0, 0), (0, 1, 0), (1, 1, 0.5)],
                indices=[(0, 1, 2), (1, 3, 2)],
                normals=[(0, 0, 1), (0, 0.6, 0.8), (0, 0, 1), (0.6, 0, 0.8)],
                uvs=[(0, 0), (1, 0), (0, 1), (1, 1)],
            ),
            Shape(
                type="mesh",
                material="rough_mirror",
                vertices=[(0, 0, 1), (1, 0, 1), (0, 1, 1)],
                indices=[(0, 1, 2)],
                face_normals=True,
            ),
            Shape(type="file", material="mirror", filename="meshes/quad.obj", face_normals=True),
            Shape(type="file", material="red", filename="meshes/tri.ply"),
        ],
        lights=[
            PointLight(position=(0.5, 2.0, 1.0), intensity=(3.0, 2.0, 1.0)),
            SpotLight(to_world=tilt, intensity=(10, 10, 10), cutoff_angle=25.0),
            SpotLight(intensity=(1, 2, 3), cutoff_angle=40.0, beam_width=12.5),
            ConstantLight(radiance=(0.05, 0.06, 0.07)),
        ],
    )


def _compare_roundtrip(orig: SceneDescription, back: SceneDescription, out_dir: Path) -> None:
    """Equal except that meshes become files; mesh contents are compared instead."""
    assert back.model_dump(exclude={"shapes"}) == orig.model_dump(exclude={"shapes"})
    assert len(back.shapes) == len(orig.shapes)
    mesh_fields = {"type", "filename", "vertices", "indices", "normals", "uvs", "subdivisions"}
    for a, b in zip(orig.shapes, back.shapes, strict=True):
        assert b.model_dump(exclude=mesh_fields) == a.model_dump(exclude=mesh_fields)
        if a.type == "mesh" or (a.type == "sphere" and a.face_normals):
            assert b.type == "file" and b.filename is not None
            v, f, n, uv = load_mesh_file(out_dir / b.filename, face_normals=False)
            if a.type == "mesh":
                np.testing.assert_array_equal(v, a.vertices)
                np.testing.assert_array_equal(f, a.indices)
                if a.normals is not None:
                    np.testing.assert_array_equal(n, a.normals)
                if a.uvs is not None:
                    np.testing.assert_array_equal(uv, a.uvs)
        elif a.type == "file":
            assert b.type == "file" and b.filename is not None
            assert (out_dir / b.filename).read_bytes() == (DATA / a.filename).read_bytes()  # type: ignore[operator]
        else:
            assert b.type == a.type
    assert not any(s.type == "mesh" for s in back.shapes)


def test_export_import_roundtrip(tmp_path: Path) -> None:
    desc = _roundtrip_scene()
    out = tmp_path / "out" / "roundtrip.xml"
    export_mitsuba_xml(desc, out, DATA)
    back, warnings = load_mitsuba_xml(out)
    assert warnings == []
    _compare_roundtrip(desc, back, out.parent)
    assert import_mitsuba_xml(out).sample_count == 64


def test_export_compiles_to_the_same_arrays(tmp_path: Path) -> None:
    # Mitsuba's disk and sphere are analytic: the import tessellates them this finely
    shapes = [s.model_copy(update={"subdivisions": SUBDIVISIONS[s.type]})
              if s.type in SUBDIVISIONS and not s.face_normals else s
              for s in _roundtrip_scene().shapes]  # fmt: skip
    desc = _roundtrip_scene().model_copy(update={"shapes": shapes})
    export_mitsuba_xml(desc, tmp_path / "a.xml", DATA)
    a, b = compile_scene(desc, DATA), load_compiled(tmp_path / "a.xml")
    # per-triangle data: trimesh drops unreferenced vertices of the faceted sphere's PLY
    for name in ("vertices", "normals", "uvs"):
        np.testing.assert_array_equal(getattr(b, name)[b.indices], getattr(a, name)[a.indices])
    for name in ("tri_material", "tri_light", "tri_flat"):
        np.testing.assert_array_equal(getattr(b, name), getattr(a, name))
    smooth = desc.model_copy(update={"shapes": [s for s in desc.shapes if not s.face_normals]})
    export_mitsuba_xml(smooth, tmp_path / "b.xml", DATA)
    assert (
        load_compiled(tmp_path / "b.xml").content_hash == compile_scene(smooth, DATA).content_hash
    )


def test_full_scene_export_roundtrip(tmp_path: Path) -> None:
    desc = import_mitsuba_xml(FULL).description
    out = tmp_path / "full.xml"
    export_mitsuba_xml(desc, out, FULL.parent)
    _compare_roundtrip(desc, load_mitsuba_xml(out)[0], tmp_path)


def test_export_missing_mesh_file(tmp_path: Path) -> None:
    desc = SceneDescription(
        materials={"m": Diffuse()}, shapes=[Shape(type="file", material="m", filename="gone.ply")]
    )
    with pytest.raises(SceneError, match=r"shapes\[0\]: mesh file not found"):
        export_mitsuba_xml(desc, tmp_path / "x.xml", tmp_path)


def test_export_rejects_scaled_camera(tmp_path: Path) -> None:
    scaled = ((2.0, 0, 0, 0), (0, 2.0, 0, 0), (0, 0, 2.0, 0), (0, 0, 0, 1.0))
    desc = _roundtrip_scene().model_copy(update={"camera": Camera(to_world=scaled)})
    with pytest.raises(SceneError, match="camera.to_world has scale"):
        export_mitsuba_xml(desc, tmp_path / "x.xml", DATA)


# -- against Mitsuba itself (skipped when the reference extra is missing) ---------------


@pytest.fixture(scope="module")
def mi():  # type: ignore[no-untyped-def]
    from mitsuba_audit import import_mitsuba  # skips without Mitsuba, except under CI=true

    return import_mitsuba()


@pytest.mark.mitsuba
def test_mitsuba_loads_exported_xml(mi, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    out = tmp_path / "roundtrip.xml"
    export_mitsuba_xml(_roundtrip_scene(), out, DATA)
    scene = mi.load_file(str(out), spp=4)
    assert len(scene.shapes()) == len(_roundtrip_scene().shapes)
    assert len(scene.emitters()) == 5  # one area light plus four others


@pytest.mark.mitsuba
def test_import_matches_mitsuba_parser(mi) -> None:  # type: ignore[no-untyped-def]
    """Camera, fov and analytic shape transforms agree with Mitsuba's own parsing."""
    desc = import_mitsuba_xml(FULL).description
    scene = mi.load_file(str(FULL))
    sensor = scene.sensors()[0]
    np.testing.assert_allclose(
        np.array(sensor.world_transform().matrix), desc.camera.to_world, atol=1e-6
    )
    fov_x = math.degrees(compile_scene(desc, FULL.parent).fov_x)
    assert mi.traverse(sensor)["x_fov"] == pytest.approx(fov_x, rel=1e-6)
    by_id = {s.id(): s for s in scene.shapes()}
    np.testing.assert_allclose(
        np.array(mi.traverse(by_id["floor"])["to_world"].matrix), desc.shapes[0].to_world, atol=1e-6
    )
    spheres = [s for s in scene.shapes() if "Sphere" in str(s)]
    np.testing.assert_allclose(
        np.array(mi.traverse(spheres[0])["to_world"].matrix), desc.shapes[2].to_world, atol=1e-6
    )
    for origin, target in [("1,2,3", "0,0,0"), ("0,0,-1", "0.3,0.5,2"), ("2,-1,0.5", "-1,3,0.2")]:
        op = f'<lookat origin="{origin}" target="{target}"/>'
        xml = f'<scene version="3.0.0"><shape type="rectangle"><transform name="to_world">{op}'
        xml += "</transform></shape></scene>"
        ref = np.array(mi.traverse(mi.load_string(xml).shapes()[0])["to_world"].matrix)
        mine = _ops([("lookat", {"origin": origin, "target": target})])
        np.testing.assert_allclose(mine, ref, atol=1e-6)
    positions = [mi.traverse(e)["position"] for e in scene.emitters() if "PointLight" in str(e)]
    assert [tuple(p) for p in positions] == [tuple(x.position) for x in desc.lights[:2]]  # type: ignore[union-attr]

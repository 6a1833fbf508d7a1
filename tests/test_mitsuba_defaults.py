"""Issue 19: every default of the Mitsuba XML importer is Mitsuba 3's, checked
against Mitsuba 3 itself (the ``reference`` extra; under CI=true a missing Mitsuba
fails instead of skipping).

* ``test_default_matches_mitsuba``: one small scene per default (tests/mitsuba_cases.py)
  rendered by Mitsuba (scalar_rgb) and by our ``pt``; image means within 0.2 %, and
  the comparison must be decisive (Sidak-corrected t quantile times the measured
  sigma within 0.2 %; see tests/mitsuba_audit.py).
* ``test_flipped_default_is_detected`` (slow; a subset in CI): the same scenes with a
  plausible wrong default written into mltfarm's copy must fail that comparison.
* The parameter tests compare the values themselves with what Mitsuba's parser makes
  of the same XML (exactly, no rendering): they pin down defaults whose effect on an
  image mean is below the render tests' resolution (e.g. ext_ior "air" = 1.000277).

What is not reproduced is listed in docs/mitsuba-import.md. Run with ``-s`` for numbers.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from mitsuba_audit import TOL, import_mitsuba, run_case
from mitsuba_cases import CASES, FAMILY
from mltfarm.services.render.scene.compile import compile_scene
from mltfarm.services.render.scene.mitsuba_xml import import_mitsuba_xml

# Cases too slow for the default suite (seconds, measured side by side on 2 cores).
SLOW = {"max_depth": "mirror corridor with Russian roulette noise, ~20 s"}
# Flips that CI runs (make test-ci-extra): the lamp and the BSDF defaults.
CI_FLIPS = {"emitter_bsdf", "lamp_over_plane", "shape_bsdf", "max_depth"}


@pytest.fixture(scope="module")
def mi():  # type: ignore[no-untyped-def]
    return import_mitsuba()


def _case_params() -> list:
    out = []
    for c in CASES:
        marks = [pytest.mark.slow, pytest.mark.ci] if c.name in SLOW else []
        out.append(pytest.param(c, id=c.name, marks=marks))
    return out


def _flip_params() -> list:
    out = []
    for c in CASES:
        marks = [pytest.mark.ci] if c.name in CI_FLIPS else []
        out += [pytest.param(c, f, id=f"{c.name}: {f}", marks=marks) for f in c.flips]
    return out


@pytest.mark.mitsuba
@pytest.mark.parametrize("case", _case_params())
def test_default_matches_mitsuba(mi, case, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    a = run_case(mi, case, tmp_path, FAMILY)
    print(f"\n{case.name}: {a.summary()}")
    assert a.decisive, f"too noisy to decide at {TOL:.1%}: {a.summary()}"
    assert abs(a.rel) < TOL, a.summary()


@pytest.mark.slow
@pytest.mark.mitsuba
@pytest.mark.parametrize("case,flip", _flip_params())
def test_flipped_default_is_detected(mi, case, flip: str, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    a = run_case(mi, case, tmp_path, FAMILY, flip)
    print(f"\n{case.name} with {flip}: {a.summary()}")
    assert abs(a.rel) > TOL + a.t_crit * a.sigma, a.summary()


# -- the film: no <film> is 768x576 with a gaussian filter ------------------------------------

_NO_FILM = """<scene version="3.0.0">
<integrator type="path"><integer name="max_depth" value="2"/></integrator>
<sensor type="perspective"><float name="fov" value="40"/>
<transform name="to_world"><lookat origin="0, 0, 2.5" target="0, 0, 0" up="0, 1, 0"/></transform>
<sampler type="multijitter"/></sensor>
<shape type="rectangle"><transform name="to_world"><scale value="2"/></transform></shape>
<emitter type="point"><point name="position" value="0.3, 0.4, 1.5"/>
<rgb name="intensity" value="2"/></emitter>
</scene>
"""


@pytest.mark.mitsuba
def test_default_film_matches_mitsuba(mi, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    """Mitsuba's image is 768x576, and so is ours (the gaussian filter: the rfilter case)."""
    from mltfarm.services.render import kernel

    path = tmp_path / "no_film.xml"
    path.write_text(_NO_FILM)
    img = np.array(mi.render(mi.load_file(str(path)), spp=1))
    scene = kernel.load_job_scene(path)
    assert img.shape[:2] == (scene.height, scene.width) == (576, 768)
    assert any("has no <film>" in w for w in scene.warnings)


# -- parameters, exactly ------------------------------------------------------------------------


def _scene(tmp_path: Path, body: str, sensor: str = "") -> tuple:
    """(Mitsuba scene, our import) of the same XML."""
    path = tmp_path / "scene.xml"
    sensor = sensor or '<sensor type="perspective"/>'
    path.write_text(f'<scene version="3.0.0">{sensor}{body}</scene>')
    return path, import_mitsuba_xml(path).description


@pytest.mark.mitsuba
def test_bsdf_parameters_match_mitsuba(mi, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    body = """<shape type="cube" id="d"><bsdf type="dielectric"/></shape>
<shape type="cube" id="w"><bsdf type="dielectric"><string name="int_ior" value="water"/>
<string name="ext_ior" value="vacuum"/></bsdf></shape>
<shape type="cube" id="c"><bsdf type="conductor"/></shape>
<shape type="cube" id="r"><bsdf type="roughconductor"/></shape>
<shape type="cube" id="p"/>
<shape type="cube" id="l"><emitter type="area"/></shape>"""
    path, desc = _scene(tmp_path, body)
    scene = mi.load_file(str(path))  # keep alive: it owns the shapes
    shapes = {s.id(): s for s in scene.shapes()}
    mats = {i: desc.materials[s.material] for i, s in zip("dwcrpl", desc.shapes, strict=True)}
    for i in "dw":  # Mitsuba keeps only the ratio of the named media
        eta = mi.traverse(shapes[i].bsdf())["eta"]
        assert mats[i].int_ior / mats[i].ext_ior == pytest.approx(eta, rel=1e-6)
    assert mats["d"].int_ior / mats["d"].ext_ior != pytest.approx(1.5, rel=1e-4)  # bk7 / air
    for i in "cr":  # material "none": eta 0, k 1 is a perfect mirror; ours has eta None
        params = mi.traverse(shapes[i].bsdf())
        assert (params["eta.value"], params["k.value"]) == (0.0, 1.0)
        assert mats[i].eta is None and mats[i].specular_reflectance == (1, 1, 1)
    rough = shapes["r"].bsdf()
    assert mi.traverse(rough)["alpha.value"] == pytest.approx(mats["r"].alpha)
    assert "distribution = beckmann" in str(rough) and mats["r"].distribution == "beckmann"
    assert "sample_visible = 1" in str(rough)  # a sampling strategy: no effect on images
    for i, r in (("p", 0.5), ("l", 0.0)):  # shapes without a BSDF; emitters reflect nothing
        assert mi.traverse(shapes[i].bsdf())["reflectance.value"] == r
        assert mats[i].reflectance == (r, r, r) and not mats[i].twosided


@pytest.mark.mitsuba
def test_emitter_parameters_match_mitsuba(mi, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    body = """<shape type="rectangle"><emitter type="area"/></shape>
<emitter type="point"/><emitter type="spot"/><emitter type="constant"/>"""
    path, desc = _scene(tmp_path, body)
    scene = mi.load_file(str(path))  # keep alive: it owns the emitters
    ems = {str(e).split("[")[0]: mi.traverse(e) for e in scene.emitters()}
    assert ems["AreaLight"]["radiance.value"] == 1.0 and desc.shapes[0].emission == (1, 1, 1)
    point, spot, const = desc.lights
    assert ems["PointLight"]["intensity.value"] == 1.0 and point.intensity == (1, 1, 1)
    assert list(ems["PointLight"]["position"]) == list(point.position) == [0, 0, 0]
    assert ems["SpotLight"]["cutoff_angle"] == spot.cutoff_angle == 20.0
    # our beam_width None means Mitsuba's 3/4 of the cutoff (compile.py)
    assert ems["SpotLight"]["beam_width"] == 0.75 * spot.cutoff_angle and spot.beam_width is None
    assert ems["ConstantBackgroundEmitter"]["radiance.value"] == 1.0
    assert const.radiance == (1, 1, 1)


FOVS = [
    "",
    '<float name="fov" value="50"/>',
    '<string name="focal_length" value="28mm"/>',
    '<float name="fov" value="50"/><string name="fov_axis" value="y"/>',
]


@pytest.mark.mitsuba
@pytest.mark.parametrize("fov", FOVS)
def test_sensor_parameters_match_mitsuba(mi, tmp_path: Path, fov: str) -> None:  # type: ignore[no-untyped-def]
    film = '<film type="hdrfilm"><integer name="width" value="90"/></film>'
    path, desc = _scene(tmp_path, '<shape type="cube"/>',
                        f'<sensor type="perspective">{fov}{film}</sensor>')  # fmt: skip
    scene = mi.load_file(str(path))  # keep alive: it owns the sensor
    sensor = scene.sensors()[0]
    params = mi.traverse(sensor)
    fov_x = math.degrees(compile_scene(desc, tmp_path).fov_x)
    assert params["x_fov"] == pytest.approx(fov_x, rel=1e-6)
    assert tuple(params["film.size"]) == (desc.film.width, desc.film.height) == (90, 576)
    assert "GaussianFilter[stddev=0.50, radius=2.00]" in str(sensor.film())  # we: box (docs)
    assert (params["near_clip"], params["far_clip"]) == pytest.approx((0.01, 1e4))  # see docs


@pytest.mark.mitsuba
def test_integrator_parameters_match_mitsuba(mi, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    path, desc = _scene(tmp_path, '<integrator type="path"/><shape type="cube"/>')
    text = str(mi.load_file(str(path)).integrator())
    assert f"max_depth = {2**32 - 1}" in text  # -1: unbounded; we clamp to 64 (docs)
    assert "rr_depth = 5" in text  # ours starts Russian roulette at depth 5 as well
    assert desc.max_depth == 64


@pytest.mark.mitsuba
@pytest.mark.parametrize("kind", ["rectangle", "cube", "disk", "sphere"])
def test_primitive_extent_matches_mitsuba(mi, tmp_path: Path, kind: str) -> None:  # type: ignore[no-untyped-def]
    """Surface area and bounds of the primitives under a transform (ours tessellated)."""
    scale = '<scale value="1.3"/>' if kind == "sphere" else '<scale x="0.7" y="1.3" z="0.9"/>'
    move = (
        f'<transform name="to_world">{scale}<rotate x="1" angle="30"/>'
        '<translate x="0.2" y="-0.3" z="0.5"/></transform>'
    )  # sphere: uniform scale only
    path, desc = _scene(tmp_path, f'<shape type="{kind}">{move}</shape>')
    mscene = mi.load_file(str(path))  # keep alive: it owns the shape
    shape = mscene.shapes()[0]
    scene = compile_scene(desc, tmp_path)
    p = scene.vertices[scene.indices]
    area = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1).sum()
    # tessellation: the disk's 256-gon is 1.0e-4 short, the 128-segment sphere 5.0e-4
    rel = {"disk": 1.1e-4, "sphere": 5.5e-4}.get(kind, 1e-6)
    assert area == pytest.approx(shape.surface_area(), rel=rel)
    box = shape.bbox()
    np.testing.assert_allclose(scene.bounds, [list(box.min), list(box.max)], atol=1e-3)


# -- camera clip planes: reproduced where they hide nothing, warned about where they do ---------


@pytest.mark.mitsuba
@pytest.mark.parametrize("near,clipped", [(0.3, False), (0.6, True)])
def test_clip_warning_where_mitsuba_differs(mi, tmp_path: Path, near: float, clipped: bool) -> None:  # type: ignore[no-untyped-def]
    """A dim lamp filling the view at depth 0.5 before the split scene: hidden by
    Mitsuba's near clip plane at 0.6 (the images differ, and the import says so), not
    at 0.3 (they agree)."""
    from mitsuba_audit import Case, sensor
    from mitsuba_cases import BACK, LEFT, RIGHT, area, split, tf

    clip = f'<float name="fov" value="40"/><float name="near_clip" value="{near}"/>'
    lamp = '<shape type="rectangle">' + tf('<translate z="2"/>') + area(0.2) + "</shape>"
    case = Case(f"near_{near}", split(tf(LEFT), tf(BACK, RIGHT)) + f"\n{lamp}",
                sensor=sensor(fov=clip))  # fmt: skip
    a = run_case(mi, case, tmp_path, FAMILY)
    warnings = import_mitsuba_xml(case.write(tmp_path)).warnings
    print(f"\nnear_clip {near}: {a.summary()}")
    assert a.decisive
    assert (abs(a.rel) > TOL + a.t_crit * a.sigma) == clipped, a.summary()
    assert [w for w in warnings if "near_clip=" in w] == (
        ['near_0.6.xml:7: <shape type="rectangle"> comes within near_clip=0.6 of the camera'
         " (depth): Mitsuba 3 hides that part from camera rays, mltfarm does not clip them,"
         " so the images differ there"] if clipped else [])  # fmt: skip

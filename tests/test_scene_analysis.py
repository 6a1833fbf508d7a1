"""Scene analysis (issue 18, item 1): what each bench and reference scene is made of, what
its camera sees and what it prunes, checked against how the scenes were built."""

from __future__ import annotations

import pytest
from mltfarm.services.render import analysis, kernel
from reference_tools import REFERENCE_DIR


def _analyze(name: str) -> analysis.SceneAnalysis:
    src = name if "/" not in name else str(REFERENCE_DIR / name.split("/")[1])
    scene = kernel.load_job_scene(src)
    return analysis.analyze(kernel.context(scene, kernel.RenderSettings(width=48, height=32)))


def test_a_diffuse_box_under_a_large_light_is_mostly_lit_and_has_no_caustics():
    a = _analyze("cornell")
    assert a.surfaces == ("diffuse",) and a.lights == {"area": 1}
    assert not a.caustics and not a.specular and a.specular_seen == 0.0
    assert a.lit > 0.5 and a.light_solid_angle > 1e-3
    pruned = analysis.prune(a)
    assert set(pruned) == {"mlt:caustic", "mlt:multichain"}


def test_a_door_ajar_is_almost_unlit_directly():
    a, box = _analyze("door"), _analyze("cornell")
    assert a.lit < 0.1 and a.light_solid_angle < 0.01 * box.light_solid_angle
    assert a.emitters_seen == 0.0  # the lamp is in the other room


def test_a_spot_light_through_glass_prunes_the_path_tracer():
    a = _analyze("egg")
    assert "glass" in a.surfaces and a.lights == {"spot": 1}
    assert a.caustics and a.delta_caustics and a.only_delta_lights
    pruned = analysis.prune(a)
    assert "pt" in pruned and "separate_direct=off" in pruned and "mlt:caustic" not in pruned


def test_an_environment_prunes_the_bidirectional_family():
    a = _analyze("ref/rough.xml")
    assert a.lights.get("environment") == 1 and "glossy" in a.surfaces
    assert a.emitters_seen > 0.1  # the sky, above the floor
    assert {"bdpt", "pssmlt", "mmlt", "mlt"} <= set(analysis.prune(a))


def test_glass_and_a_mirror_under_an_area_light_prune_nothing():
    a = _analyze("ref/glass_mirror.xml")
    assert {"mirror", "glass", "diffuse"} <= set(a.surfaces)
    assert a.caustics and not a.delta_caustics and a.specular_seen > 0.1
    assert analysis.prune(a) == {}


@pytest.mark.parametrize("name", ["door", "ref/specular.xml"])
def test_the_analysis_is_deterministic_and_goes_into_the_exr_metadata(name):
    assert _analyze(name) == _analyze(name)
    src = name if "/" not in name else str(REFERENCE_DIR / name.split("/")[1])
    scene = kernel.load_job_scene(src)
    s = kernel.RenderSettings(width=16, height=8, spp=1)
    r = kernel.run_unit(scene, s, 0, None)
    _, meta = kernel.assemble(scene, s, r, None, 1)
    assert meta["analysis"] == analysis.analyze(kernel.context(scene, s)).to_dict()
    assert meta["pruned"] == analysis.prune(analysis.analyze(kernel.context(scene, s)))

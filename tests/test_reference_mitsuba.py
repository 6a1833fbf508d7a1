"""Agreement with Mitsuba 3 (issue 2): our PT against checked-in references, and pointwise
checks of the conventions against Mitsuba's own plugins.

The references (tests/reference/, made by scripts/make_references.py; see the README
there) are Mitsuba 3 ``llvm_ad_rgb`` ``path`` renders of the XML scenes in the same
folder, stored as the mean EXR plus the 8x8-pixel block means of 32 independent passes.
``reference_tools.check_against_mitsuba`` renders the same XML with our integrators
over several seeds and checks

* the image mean: within 1 % of Mitsuba's and within its statistical error (Welch t
  test per channel, Sidak over the three channels);
* every 8x8 block: z = (ours - ref) / sqrt(se_ours^2 + se_ref^2), both standard
  errors *measured* (our seeds, Mitsuba's passes), a two-sided t test with
  Welch-Satterthwaite dof; the smallest p-value must exceed the Sidak-corrected level
  of a 1 % family-wise error over all blocks and channels; and the chi-square of the
  (normal-equivalent) luminance z-scores over the blocks must have p > 1e-3.

Scenes: ``box_diffuse`` (diffuse, one-sided and two-sided, point light and an area
light without a ``<bsdf>``, which Mitsuba makes reflect nothing: issue 19),
``specular`` (perfect mirror, glass sphere, smooth gold conductor, spot + area light),
``rough`` (GGX gold sphere, Beckmann copper block, GGX mirror panel, constant
environment + area + point light; 96x64, fov_axis y): here our PT only. Every
integrator on ``box_diffuse``, ``glass_mirror`` and ``rough_area`` is in
test_reference_integrators.py. The default suite runs a fast subset; ``-m slow`` runs
the full-strength comparisons. Run with ``-s`` for the numbers.
"""

from __future__ import annotations

import numpy as np
import pytest
from mltfarm.services.render import kernel
from reference_tools import REFERENCE_DIR, check_against_mitsuba


# pt on the two scenes that only a path tracer can be compared on (the bidirectional
# integrators refuse `rough`'s constant environment; `specular`'s spot light lights the
# floor through the glass sphere, a caustic no path tracer can find, so Mitsuba's
# reference lacks it: measured mmlt +4.5 % brighter than Mitsuba, block z up to 15).
# Every integrator on box_diffuse, glass_mirror and rough_area: test_reference_integrators.
@pytest.mark.parametrize("name,integrator,spp,seeds",
                         [("specular", "pt", 8, 12), ("rough", "pt", 8, 12)])  # fmt: skip
def test_matches_mitsuba(name, integrator, spp, seeds):
    check_against_mitsuba(name, integrator, spp, seeds, seed0=100)


@pytest.mark.slow
@pytest.mark.parametrize("name,integrator,spp,seeds",
                         [("specular", "pt", 24, 64), ("rough", "pt", 24, 64)])  # fmt: skip
def test_matches_mitsuba_full(name, integrator, spp, seeds):
    check_against_mitsuba(name, integrator, spp, seeds, seed0=1000)


# -- pointwise semantics against Mitsuba's own plugins (scalar_rgb; skipped without it) --
# These pin down the conventions the image comparisons depend on, exactly rather than
# statistically: raster orientation and fov_axis, BSDF values (Fresnel of conductors,
# GGX/Beckmann), and the delta lights' falloff.


@pytest.fixture(scope="module")
def mi():  # type: ignore[no-untyped-def]
    from mitsuba_audit import import_mitsuba  # skips without Mitsuba, except under CI=true

    return import_mitsuba()


def _context(name: str):
    scene = kernel.load_job_scene(REFERENCE_DIR / f"{name}.xml")
    from mltfarm.services.render.kernel import RenderSettings, context

    return scene, context(scene, RenderSettings())


@pytest.mark.mitsuba
@pytest.mark.parametrize("name", ["box_diffuse", "specular", "rough", "rough_area"])
def test_camera_rays_match_mitsuba(mi, name):  # type: ignore[no-untyped-def]
    scene, ctx = _context(name)
    sensor = mi.load_file(str(REFERENCE_DIR / f"{name}.xml")).sensors()[0]
    rng = np.random.default_rng(1)
    pos = rng.random((64, 2)) * [scene.width, scene.height]
    pos[:4] = [[0, 0], [scene.width, 0], [0, scene.height], [scene.width, scene.height]]
    _, d = ctx.camera.rays_from_raster(pos[:, 0], pos[:, 1])
    for (px, py), ours in zip(pos, d, strict=True):
        ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f(px / scene.width, py / scene.height),
                                   mi.Point2f(0.5, 0.5))  # fmt: skip
        np.testing.assert_allclose(ours, np.array(ray.d), atol=2e-6)
        # Mitsuba starts the ray on its near clip plane (near_clip = 0.01), which the
        # importer ignores: same ray, origin moved 0.01 / cos along it
        t = 0.01 / float(ours @ ctx.camera.forward)
        np.testing.assert_allclose(ctx.camera.o + t * ours, np.array(ray.o), atol=1e-5)


# Beckmann: our G1 uses the exact Smith Lambda, Mitsuba Walter's rational fit (< 0.35 %
# per G1; a deliberate deviation documented in bsdfs/microfacet.py), so G = G1 G1 may
# differ by up to 0.7 %. Everything else agrees to float32 precision.
BSDF_CASES = [("rough", "gold_ball", 2e-4), ("rough", "copper_block", 7e-3),
              ("rough", "panel", 2e-4), ("box_diffuse", "left", 2e-4),
              ("box_diffuse", "back", 2e-4)]  # fmt: skip


@pytest.mark.mitsuba
@pytest.mark.parametrize("name,shape,rtol", BSDF_CASES)
def test_bsdf_values_match_mitsuba(mi, name, shape, rtol):  # type: ignore[no-untyped-def]
    """f * |cos wi| of our BSDF vs Mitsuba's ``eval`` (which includes the cosine), both
    sides of the surface, in the local frame. Mitsuba's si.wi is our wo."""
    from mltfarm.services.render import bsdfs

    scene, _ = _context(name)
    mscene = mi.load_file(str(REFERENCE_DIR / f"{name}.xml"))  # keep alive: owns the shapes
    shapes = {s.id(): s for s in mscene.shapes()}
    bsdf = shapes[shape].bsdf()
    tri = [i for i, s in enumerate(import_shape_ids(name)) if s == shape][0]
    mid = int(scene.tri_material[np.nonzero(shape_triangles(scene, name) == tri)[0][0]])
    rng = np.random.default_rng(2)
    v = rng.normal(size=(2, 400, 3))
    wo, wi = v / np.linalg.norm(v, axis=2, keepdims=True)
    wo[:300, 2], wi[:300, 2] = np.abs(wo[:300, 2]), np.abs(wi[:300, 2])  # mostly front
    ours = bsdfs.eval(scene.materials, np.full(len(wo), mid), wo, wi) * np.abs(wi[:, 2:3])
    si = mi.SurfaceInteraction3f()
    si.p, si.n = [0, 0, 0], [0, 0, 1]
    si.sh_frame = mi.Frame3f(mi.Vector3f(0, 0, 1))
    ref = np.zeros_like(ours)
    for j in range(len(wo)):
        si.wi = mi.Vector3f(*wo[j])
        ref[j] = np.array(bsdf.eval(mi.BSDFContext(), si, mi.Vector3f(*wi[j])))
    err = np.abs(ours - ref) / np.maximum(np.abs(ref), 1e-3)
    print(f"{name}/{shape}: max relative difference {err.max():.2e}")
    np.testing.assert_allclose(ours, ref, rtol=rtol, atol=1e-6)
    assert ref[:300].min() >= 0 and ref.max() > 0
    if not scene.materials.twosided[mid]:
        assert np.all(ours[300:][(wo[300:, 2] < 0) | (wi[300:, 2] < 0)] == 0)  # one-sided


def import_shape_ids(name: str) -> list[str]:
    """Shape ids of an XML in document order (our importer keeps that order)."""
    import xml.etree.ElementTree as ET

    root = ET.parse(REFERENCE_DIR / f"{name}.xml").getroot()
    return [el.get("id", "") for el in root if el.tag == "shape"]


def shape_triangles(scene, name: str) -> np.ndarray:
    """(F,) shape index of every triangle of the compiled scene."""
    from mltfarm.services.render.scene.compile import _shape_mesh  # noqa: PLC2701
    from mltfarm.services.render.scene.loader import read_scene

    loaded = read_scene(REFERENCE_DIR / f"{name}.xml")
    counts = [len(_shape_mesh(s, loaded.base_dir, i)[1]) for i, s in
              enumerate(loaded.description.shapes)]  # fmt: skip
    assert sum(counts) == scene.n_triangles
    return np.repeat(np.arange(len(counts)), counts)


@pytest.mark.mitsuba
@pytest.mark.parametrize("name", ["specular", "rough", "rough_area"])
def test_delta_light_values_match_mitsuba(mi, name):  # type: ignore[no-untyped-def]
    """Radiance arriving from the spot / point light at random points, incl. the spot's
    beam edge and cutoff: our intensity(-wi) / r^2 vs Mitsuba's sample_direction."""
    from mltfarm.services.render.scene.compiled import LIGHT_POINT, LIGHT_SPOT

    scene, ctx = _context(name)
    ids = np.nonzero((scene.lights.kind == LIGHT_POINT) | (scene.lights.kind == LIGHT_SPOT))[0]
    mscene = mi.load_file(str(REFERENCE_DIR / f"{name}.xml"))  # keep alive: owns the emitters
    emitters = [e for e in mscene.emitters() if "Spot" in str(e) or "PointLight" in str(e)]
    assert len(ids) == len(emitters) == 1
    light, emitter = int(ids[0]), emitters[0]
    rng = np.random.default_rng(3)
    p = rng.uniform(-1, 1, size=(2000, 3))
    w = scene.lights.position[light] - p
    r = np.linalg.norm(w, axis=1)
    ours = ctx.lights.emitted_intensity(np.full(len(p), light), -w / r[:, None]) / (r**2)[:, None]
    ref = np.zeros_like(ours)
    for j in range(len(p)):
        it = mi.Interaction3f()
        it.p = mi.Point3f(*p[j])
        _, spec = emitter.sample_direction(it, mi.Point2f(0.5, 0.5))
        ref[j] = np.array(spec)
    np.testing.assert_allclose(ours, ref, rtol=2e-4, atol=1e-6)
    lit = ref.max(axis=1) > 0
    assert lit.mean() > 0.02 and (name != "specular" or lit.mean() < 0.5)  # cone edges seen

"""Numerical robustness of the renderers: no NaN or Inf in any film, every rejection
counted in counts["nonfinite"].

* Zero-contribution proposals (a band of primary sample space, or every proposal).
* Injected NaN and Inf proposals (the contribution function is wrapped so that some
  lanes come back non-finite): counted exactly, never splatted, never accepted.
* Geometry scaled by 1e-3 and 1e4 (shapes, camera): statistically the same image.
* Radiance scaled by 1e-6 and 1e8: the image scales linearly.
* A scene whose bootstrap finds no light: kernel.NoLightError with a clear message.
"""

from __future__ import annotations

import mlt_helpers as mh
import numpy as np
import pytest
from mltfarm.services.render import kernel
from mltfarm.services.render.integrators import bdpt, mlt_common
from mltfarm.services.render.integrators import path as pt_module
from mltfarm.services.render.scene.builtin_geometry import look_at, scale, to_matrix4
from mltfarm.services.render.scene.model import Camera, Diffuse, Film, SceneDescription, Shape

TINY = dict(width=16, height=16, max_depth=3)
SMALL = dict(width=32, height=32, max_depth=4)
MLT = dict(mpp=16, chains=1024, bootstrap=20_000)


def mlt_settings(integrator: str, seed: int = 3, **kw) -> kernel.RenderSettings:
    base = dict(mpp=8, chains=512, bootstrap=8192, seed=seed, **TINY)
    base.update(kw)
    return kernel.RenderSettings(integrator=integrator, **base)


def assert_finite_render(r: mh.Render) -> None:
    assert np.all(np.isfinite(r.film)) and np.all(np.isfinite(r.img))
    assert r.meta["nonfinite_rejected"] == int(r.counts.get("nonfinite", 0))


# -- wrapped contribution functions --------------------------------------------------------
class Injector:
    """Wraps a chain contribution (pixel, C, I, verts) = f(ctx, X, depth, M).

    From the second call of each run_chains on (the first evaluates the start states),
    lanes whose X[:, -1] falls in a band are made non-finite (``kind``) or zero. The
    poisoned C is consistent with I, as in the real functions (I = luminance of C).
    """

    def __init__(self, fn, kind: str, bands=((0.0, 0.05), (0.4, 0.43))):
        self.fn, self.kind, self.bands = fn, kind, bands
        self.calls = 0
        self.injected = 0
        self.accepted_bad = 0

    def __call__(self, ctx, X, depth, M):
        pixel, C, I, verts = self.fn(ctx, X, depth, M)
        self.calls += 1
        if self.calls == 1:
            return pixel, C, I, verts
        u = X[:, -1]
        hit = np.zeros(u.shape, bool)
        for lo, hi in self.bands:
            hit |= (u >= lo) & (u < hi)
        C = C.copy()
        if self.kind == "zero":
            C[hit] = 0.0
            pixel = np.where(hit[:, None], -1, pixel)
        else:
            bad = {"nan": np.nan, "inf": np.inf, "-inf": -np.inf}
            mixed = np.where(np.arange(u.size) % 2 == 0, np.nan, np.inf)
            val = mixed if self.kind == "mixed" else np.full(u.size, bad[self.kind])
            C[hit, 0, 0] = val[hit]  # one channel of the first splat
        I = (C @ mh.LUMINANCE).sum(axis=1)
        self.injected += int(np.count_nonzero(hit))
        return pixel, C, I, verts


def patch_contribution(monkeypatch, kind: str, bands=((0.0, 0.05), (0.4, 0.43))) -> dict:
    holder: dict = {}
    orig = mlt_common._chain

    def patched(s):
        fn, dims = orig(s)
        inj = Injector(fn, kind, bands)
        holder.setdefault("injectors", []).append(inj)
        return inj, dims

    monkeypatch.setattr(mlt_common, "_chain", patched)
    return holder


def run_with(monkeypatch, integrator: str, kind: str, **kw):
    """Bootstrap unpatched, then run the (single) unit with the contribution wrapped."""
    cs = mh.scene("cornell")
    s = mlt_settings(integrator, **kw)
    pl = kernel.plan(cs, s)
    assert pl.n_units == 1
    parts = [kernel.run_bootstrap(cs, s, a, b) for a, b in pl.bootstrap_ranges]
    norm = kernel.finish_bootstrap(cs, s, parts)
    clean = kernel.run_unit(cs, s, 0, norm)
    with monkeypatch.context() as m:
        holder = patch_contribution(m, kind)
        res = kernel.run_unit(cs, s, 0, norm)
    img, meta = kernel.assemble(cs, s, res, norm, 1)
    (inj,) = holder["injectors"]
    return res, img, meta, inj, clean


# -- zero-contribution proposals ------------------------------------------------------------
@pytest.mark.parametrize("integrator", ["mmlt", "pssmlt"])
def test_zero_contribution_proposals_are_rejected_cleanly(monkeypatch, integrator):
    res, img, meta, inj, clean = run_with(monkeypatch, integrator, "zero")
    c = res.counts
    print(f"\n{integrator}: {inj.injected} of {c['mutations']:.0f} proposals zeroed; "
          f"acceptance {c['accepted'] / c['mutations']:.3f} (clean "
          f"{clean.counts['accepted'] / clean.counts['mutations']:.3f})")  # fmt: skip
    assert inj.injected > 0.05 * c["mutations"]
    assert c["nonfinite"] == 0 and meta["nonfinite_rejected"] == 0
    assert np.all(np.isfinite(res.film)) and np.all(np.isfinite(img))
    assert c["accepted"] < clean.counts["accepted"]


@pytest.mark.parametrize("integrator", ["mmlt", "pssmlt"])
def test_chains_whose_every_proposal_is_zero_stay_put(monkeypatch, integrator):
    cs = mh.scene("cornell")
    s = mlt_settings(integrator)
    pl = kernel.plan(cs, s)
    norm = kernel.finish_bootstrap(cs, s, [kernel.run_bootstrap(cs, s, a, b)
                                           for a, b in pl.bootstrap_ranges])  # fmt: skip
    with monkeypatch.context() as m:
        holder = patch_contribution(m, "zero", bands=((0.0, 1.0),))
        res = kernel.run_unit(cs, s, 0, norm)
    c = res.counts
    assert holder["injectors"][0].injected == c["mutations"]
    assert c["accepted"] == 0 and c["nonfinite"] == 0
    assert np.all(np.isfinite(res.film))
    # Each mutation still deposits the current state with weight 1 (luminance 1).
    lum = float((res.film @ mh.LUMINANCE).sum())
    assert lum == pytest.approx(c["mutations"], rel=1e-9)


def test_synthetic_target_zero_region_gets_nothing():
    f, counts = mh.run_fake_chains(5, p_large=0.3)
    assert f[mh.FAKE_DARK] == 0.0 and counts["nonfinite"] == 0
    assert counts["zero_start"] == 0


# -- injected NaN / Inf proposals ------------------------------------------------------------
@pytest.mark.parametrize("integrator", ["mmlt", "pssmlt"])
@pytest.mark.parametrize("kind", ["nan", "inf", "mixed"])
def test_injected_nonfinite_proposals_are_counted_and_rejected(monkeypatch, integrator, kind):
    res, img, meta, inj, clean = run_with(monkeypatch, integrator, kind)
    c = res.counts
    print(f"\n{integrator}/{kind}: injected {inj.injected}, counted {c['nonfinite']:.0f}, "
          f"of {c['mutations']:.0f} mutations")  # fmt: skip
    assert inj.injected > 0.05 * c["mutations"]
    assert c["nonfinite"] == inj.injected  # every rejection counted, exactly once
    assert meta["nonfinite_rejected"] == inj.injected
    assert np.all(np.isfinite(res.film)) and np.all(np.isfinite(img))
    assert img.max() > 0
    assert c["accepted"] < clean.counts["accepted"]


def test_pt_film_rejects_and_counts_injected_nonfinite_radiance(monkeypatch):
    orig = pt_module.trace_paths
    injected = [0]

    def poisoned(ctx, s0, n, key, max_depth):
        L, nv = orig(ctx, s0, n, key, max_depth)
        L = L.copy()
        sample = np.arange(s0, s0 + n)
        bad = sample % 7 == 0
        L[bad, 1] = np.where(sample[bad] % 2 == 0, np.nan, np.inf)
        injected[0] += int(bad.sum())
        return L, nv

    monkeypatch.setattr(pt_module, "trace_paths", poisoned)
    cs = mh.scene("cornell")
    r = mh.run_pipeline(cs, kernel.RenderSettings(integrator="pt", spp=8, seed=1, **TINY))
    assert r.counts["nonfinite"] == injected[0] > 0
    assert_finite_render(r)


def test_bdpt_film_rejects_and_counts_injected_nonfinite_splats(monkeypatch):
    orig = bdpt.contributions
    injected = [0]

    def poisoned(ctx, raster, X, lay, max_depth):
        pix, C, nv = orig(ctx, raster, X, lay, max_depth)
        C = C.copy()
        live = pix >= 0
        first = live.argmax(axis=1)  # one splat per poisoned lane, on a real pixel
        bad = (X[:, lay.connect] < 0.1) & live.any(axis=1)
        C[np.nonzero(bad)[0], first[bad], 2] = np.inf
        injected[0] += int(bad.sum())
        return pix, C, nv

    monkeypatch.setattr(bdpt, "contributions", poisoned)
    cs = mh.scene("cornell")
    r = mh.run_pipeline(cs, kernel.RenderSettings(integrator="bdpt", spp=4, seed=1, **TINY))
    assert r.counts["nonfinite"] == injected[0] > 0
    assert_finite_render(r)


# -- scale of the world -----------------------------------------------------------------------
for _k in (1e-3, 1e4):
    mh.register(f"cornell@x{_k:g}", lambda k=_k: mh.scaled_geometry(mh.description("cornell"), k))


def test_scaled_scene_is_really_scaled():
    a, b = mh.scene("cornell"), mh.scene("cornell@x0.001")
    np.testing.assert_allclose(b.vertices, a.vertices * 1e-3, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(b.cam_to_world[:3, 3], a.cam_to_world[:3, 3] * 1e-3)
    np.testing.assert_allclose(b.lights.area, a.lights.area * 1e-6, rtol=1e-9)


@pytest.mark.parametrize("k", [1e-3, 1e4])
def test_scaled_geometry_gives_the_same_image(k):
    key = f"cornell@x{k:g}"
    ref = mh.runs("cornell", "pt", range(1, 17), spp=64, **SMALL)  # shared with test_mlt
    test = mh.runs(key, "pt", range(601, 605), spp=64, **SMALL)
    ag = mh.agreement(test, ref)
    print("\n" + ag.summary(f"pt at scale {k:g}"))
    mh.assert_sidak(ag)
    ref = mh.runs("cornell", "mmlt", range(201, 209), **SMALL, **MLT)  # shared with test_mlt
    test = mh.runs(key, "mmlt", range(501, 507), **SMALL, **MLT)
    ag = mh.agreement(test, ref)
    print(ag.summary(f"mmlt at scale {k:g}"))
    assert abs(ag.rel_mean) < 0.01
    mh.assert_k_sigma(ag.mean)
    mh.assert_k_sigma(ag.blocks)
    r = mh.render(key, "mmlt", seed=501, **SMALL, **MLT)
    assert_finite_render(r)
    assert r.counts["nonfinite"] == 0


@pytest.mark.slow
@pytest.mark.parametrize("integrator, k", [
    pytest.param("bdpt", 1e-3, marks=pytest.mark.ci), ("bdpt", 1e4),
    ("pssmlt", 1e-3), ("pssmlt", 1e4),
])  # fmt: skip
def test_scaled_geometry_gives_the_same_image_slow(integrator, k):
    key = f"cornell@x{k:g}"
    kw = dict(spp=16) if integrator == "bdpt" else MLT
    ref = mh.runs("cornell", integrator, range(701, 709), **SMALL, **kw)
    test = mh.runs(key, integrator, range(801, 809), **SMALL, **kw)
    ag = mh.agreement(test, ref)
    print("\n" + ag.summary(f"{integrator} at scale {k:g}"))
    assert abs(ag.rel_mean) < 0.01
    mh.assert_k_sigma(ag.blocks)
    assert all(mh.render(key, integrator, seed=sd, **SMALL, **kw).counts["nonfinite"] == 0
               for sd in range(801, 809))  # fmt: skip


# -- radiance scale -----------------------------------------------------------------------------
for _name in ("cornell", "egg"):
    for _k in (1e-6, 1e8):
        mh.register(f"{_name}@L{_k:g}",
                   lambda n=_name, k=_k: mh.scaled_radiance(mh.description(n), k))  # fmt: skip

RADIANCE_CASES = [("cornell", "pt", dict(spp=8)), ("cornell", "bdpt", dict(spp=4)),
                  ("cornell", "mmlt", dict(mpp=8, chains=512, bootstrap=8192)),
                  ("cornell", "pssmlt", dict(mpp=4, chains=512, bootstrap=8192)),
                  ("egg", "bdpt", dict(spp=4)),
                  ("egg", "mmlt", dict(mpp=8, chains=512, bootstrap=8192))]  # fmt: skip


@pytest.mark.parametrize("name, integrator, kw", RADIANCE_CASES,
                         ids=[f"{n}-{i}" for n, i, _ in RADIANCE_CASES])  # fmt: skip
def test_radiance_scale_is_linear(name, integrator, kw):
    base = mh.render(name, integrator, seed=9, **TINY, **kw)
    assert_finite_render(base)
    assert base.img.max() > 0
    for k in (1e-6, 1e8):
        r = mh.render(f"{name}@L{k:g}", integrator, seed=9, **TINY, **kw)
        assert_finite_render(r)
        assert r.counts.get("nonfinite", 0) == 0
        np.testing.assert_allclose(r.img / np.float32(k), base.img, rtol=2e-5,
                                   atol=float(base.img.max()) * 1e-6)  # fmt: skip
        if base.norm is not None:
            assert r.norm.b == pytest.approx(base.norm.b * k, rel=1e-9)
            np.testing.assert_array_equal(r.norm.chain_start, base.norm.chain_start)


# -- no light ---------------------------------------------------------------------------------
def _boxed() -> SceneDescription:
    """An emitter sealed inside a one-sided cube (black from inside): light never
    leaves, so no path from the camera can carry any."""
    return SceneDescription(
        name="boxed",
        camera=Camera(to_world=look_at((0, 0, 5), (0, 0, 0), (0, 1, 0)), fov=40),
        film=Film(width=16, height=16), max_depth=4, materials={"w": Diffuse()},
        shapes=[Shape(type="cube", material="w"),
                Shape(type="rectangle", material="w", emission=(10.0, 10.0, 10.0),
                      to_world=to_matrix4(scale(0.5)))],
    )  # fmt: skip


def _away() -> SceneDescription:
    """A light panel facing away from the only geometry, which the camera sees."""
    d = _boxed()
    behind = np.diag([1.0, 1.0, -1.0, 1.0])  # normal -z: facing away from cube and camera
    behind[2, 3] = -3.0
    panel = Shape(type="rectangle", material="w", emission=(5.0, 5.0, 5.0),
                  to_world=to_matrix4(behind))  # fmt: skip
    return d.model_copy(update={"shapes": [Shape(type="cube", material="w"), panel]})


def _dark() -> SceneDescription:
    """No emitter at all (the cornell box with its light switched off)."""
    d = mh.description("cornell")
    return d.model_copy(update={"shapes": [s.model_copy(update={"emission": None})
                                           for s in d.shapes]})  # fmt: skip


mh.register("boxed", _boxed)
mh.register("away", _away)
mh.register("dark", _dark)


@pytest.mark.parametrize("key", ["boxed", "away"])
@pytest.mark.parametrize("integrator", ["mmlt", "pssmlt"])
def test_bootstrap_without_light_raises_no_light_error(key, integrator):
    cs = mh.scene(key)
    s = mlt_settings(integrator, width=16, height=16, max_depth=4)
    with pytest.raises(kernel.NoLightError, match="no light-carrying path") as e:
        mh.run_pipeline(cs, s)
    assert "8192 samples" in str(e.value)


@pytest.mark.parametrize("key", ["boxed", "away"])
@pytest.mark.parametrize("integrator", ["pt", "bdpt"])
def test_unbiased_integrators_render_such_scenes_black(key, integrator):
    s = kernel.RenderSettings(integrator=integrator, spp=2, seed=1, width=16, height=16,
                              max_depth=4)  # fmt: skip
    r = mh.run_pipeline(mh.scene(key), s)
    assert_finite_render(r)
    assert r.img.max() == 0.0


@pytest.mark.parametrize("integrator", ["mmlt", "pssmlt"])
def test_scene_without_any_emitter_raises_no_light_error(integrator):
    with pytest.raises(kernel.NoLightError):
        mh.run_pipeline(mh.scene("dark"), mlt_settings(integrator, width=16, height=16))


def test_bdpt_renders_a_scene_without_emitters_black():
    r = mh.run_pipeline(mh.scene("dark"), kernel.RenderSettings(integrator="bdpt", spp=2, seed=1,
                                                              **TINY))  # fmt: skip
    assert r.img.max() == 0.0


# -- beyond the specification (stress suite) ---------------------------------------------------
for _k in (1e-30, 1e30):
    mh.register(f"cornell@L{_k:g}", lambda k=_k: mh.scaled_radiance(mh.description("cornell"), k))
for _k in (1e-5, 1e6):
    mh.register(f"cornell@x{_k:g}", lambda k=_k: mh.scaled_geometry(mh.description("cornell"), k))
STRESS_CASES = [("pt", dict(spp=8)), ("bdpt", dict(spp=4)),
                ("mmlt", dict(mpp=8, chains=512, bootstrap=8192)),
                ("pssmlt", dict(mpp=4, chains=512, bootstrap=8192))]  # fmt: skip


@pytest.mark.stress
@pytest.mark.ci
@pytest.mark.parametrize("integrator, kw", STRESS_CASES, ids=[i for i, _ in STRESS_CASES])
def test_extreme_radiance_and_scale_stay_finite(integrator, kw):
    """Radiance 1e-30 / 1e30 still scales linearly; worlds 1e-5 / 1e6 in size still
    render finite images of about the same brightness (same seed)."""
    base = mh.render("cornell", integrator, seed=9, **TINY, **kw)
    for k in (1e-30, 1e30):
        r = mh.render(f"cornell@L{k:g}", integrator, seed=9, **TINY, **kw)
        assert_finite_render(r)
        assert r.counts.get("nonfinite", 0) == 0
        np.testing.assert_allclose(r.img.astype(np.float64) / k, base.img, rtol=1e-4,
                                   atol=float(base.img.max()) * 1e-6)  # fmt: skip
    for k in (1e-5, 1e6):
        r = mh.render(f"cornell@x{k:g}", integrator, seed=9, **TINY, **kw)
        assert_finite_render(r)
        assert r.counts.get("nonfinite", 0) == 0
        assert float(r.img.mean()) == pytest.approx(float(base.img.mean()), rel=0.05)

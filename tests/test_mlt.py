"""BDPT and the Metropolis integrators against the path tracer, and farm determinism.

Statistics (helpers in ``mlt_helpers``): every configuration is rendered K times with
different seeds; the image mean luminance and the 8 x 8 grid of block means (per RGB
channel, 192 cells) are compared with Welch's t test, sigma measured from the runs.

* BDPT vs PT: all 193 cells at an overall 1 % level, Sidak-corrected.
* pssmlt / mmlt vs the PT (or BDPT) reference: the image mean within 1 %, and every
  block within "4 sigma": |t| below the Student-t quantile whose tail equals a 4-sigma
  normal deviation (with sigma from 8 runs, |t| < 4 itself would fail 1 block in 200).

``egg`` has only a spot light and a glass egg: paths light -> glass -> ... -> diffuse
-> camera (the caustic, most of the egg's light) cannot be sampled by a path tracer
(a delta light can only be reached by next-event estimation, which a glass vertex
cannot do). PT and BDPT are therefore compared on ``egg`` at max_depth 2, where no
such path exists, and on ``egg`` with a diffuse egg at depth 4 and 6; the Metropolis
integrators are compared with BDPT on the real egg.

Run with ``-s`` to see the numbers.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import multiprocessing as mp

import mlt_helpers as mh
import numpy as np
import pytest
from mltfarm.services.render import integrators, kernel
from mltfarm.services.render.integrators import mlt_common
from mltfarm.services.render.scene.model import (
    Conductor,
    ConstantLight,
    Diffuse,
    PointLight,
    RoughConductor,
)

SMALL = dict(width=32, height=32, max_depth=4)
K = 8
K_REF = 16  # PT reference runs: the reference's own error must stay well below 1 %
SEEDS = {"pt": range(1, 51), "bdpt": range(101, 151),
         "mmlt": range(201, 251), "pssmlt": range(301, 351), "mlt": range(401, 451)}  # fmt: skip
PT = dict(spp=64)
BDPT = dict(spp=16)
MLT = dict(mpp=16, chains=1024, bootstrap=20_000)
PSSMLT = dict(mpp=8, chains=1024, bootstrap=20_000)


def _cornell() -> object:
    return mh.description("cornell")


GRAY = Diffuse(reflectance=(0.7, 0.7, 0.7))
mh.register("egg-diffuse", lambda: mh.with_material(mh.description("egg"), "glass", GRAY))
mh.register("cornell-glossy", lambda: mh.with_material(
    mh.with_material(_cornell(), "red", RoughConductor(alpha=0.2, distribution="ggx")),
    "green", Conductor()))  # fmt: skip


def _cornell_point():
    d = _cornell()
    shapes = [s.model_copy(update={"emission": None}) for s in d.shapes]
    light = PointLight(position=(0.0, 0.8, 0.2), intensity=(5.0, 4.0, 3.0))
    return d.model_copy(update={"shapes": shapes, "lights": [light]})


mh.register("cornell-point", _cornell_point)
mh.register("cornell-env", lambda: _cornell().model_copy(
    update={"lights": [ConstantLight(radiance=(0.5, 0.5, 0.5))]}))  # fmt: skip


def runs(key: str, integrator: str, k: int = K, seed0: int = 0, **kw) -> np.ndarray:
    seeds = [sd + seed0 for sd in list(SEEDS[integrator])[:k]]
    return mh.runs(key, integrator, seeds, **kw)


# -- BDPT agrees with PT -------------------------------------------------------------------
def check_bdpt_vs_pt(key, size, pt=PT, bdpt=BDPT, k=K):
    ref = runs(key, "pt", K_REF if pt is PT else k, **size, **pt)
    test = runs(key, "bdpt", k, **size, **bdpt)
    ag = mh.agreement(test, ref)
    print("\n" + ag.summary(f"bdpt vs pt on {key} {size}"))
    assert np.all(np.isfinite(test))
    mh.assert_sidak(ag)


@pytest.mark.parametrize("key, size", [
    ("cornell", SMALL),
    ("egg", dict(width=32, height=32, max_depth=2)),
])  # fmt: skip
def test_bdpt_agrees_with_pt(key, size):
    check_bdpt_vs_pt(key, size)


CI = pytest.mark.ci


@pytest.mark.slow
@pytest.mark.parametrize("key, size", [
    ("cornell", dict(width=64, height=64, max_depth=8)),
    pytest.param("egg-diffuse", dict(width=32, height=32, max_depth=4), marks=CI),
    ("egg-diffuse", dict(width=32, height=32, max_depth=6)),
    ("cornell-glossy", dict(width=32, height=32, max_depth=5)),
    ("cornell-point", dict(width=32, height=32, max_depth=4)),
    ("door", dict(width=48, height=32, max_depth=6)),
    ("pool", dict(width=48, height=32, max_depth=5)),
])  # fmt: skip
def test_bdpt_agrees_with_pt_slow(key, size):
    big = size["width"] * size["height"] > 2048
    check_bdpt_vs_pt(key, size, pt=dict(spp=64 if big else 128), bdpt=dict(spp=16 if big else 32))


@pytest.mark.slow
@pytest.mark.ci
def test_bdpt_renders_the_egg_caustic_that_pt_cannot():
    """Why egg is compared at depth 2: at depth 4 BDPT (light tracing, t = 1) finds the
    caustic of the spot light through the glass, PT does not."""
    size = dict(width=32, height=32, max_depth=4)
    ag = mh.agreement(runs("egg", "bdpt", **size, **BDPT), runs("egg", "pt", **size, **PT))
    print("\n" + ag.summary("bdpt vs pt on egg, depth 4"))
    assert ag.rel_mean > 0.1 and ag.mean.z.item() > 10


def test_bidirectional_integrators_refuse_environment_lights_or_render_them():
    """BDPT/MLT had no infinite-light vertices: a constant environment came out black
    (BDPT: 0.036 instead of PT's 0.88 on a test scene). Now plan() refuses it with a
    clear error; should support arrive, the image must match PT instead."""
    size = dict(width=32, height=32, max_depth=3)
    cs = mh.scene("cornell-env")
    for integ in ("bdpt", "mmlt", "pssmlt"):
        s = kernel.RenderSettings(integrator=integ, spp=8, mpp=8, chains=1024,
                                  bootstrap=8192, seed=1, **size)  # fmt: skip
        try:
            kernel.plan(cs, s)
        except ValueError as e:
            assert "environment" in str(e)
            continue
        ref = mh.runs("cornell-env", "pt", range(1, 5), spp=64, **size)
        kw = dict(spp=16) if integ == "bdpt" else dict(mpp=16, chains=1024, bootstrap=20000)
        test = mh.runs("cornell-env", integ, range(11, 15), **kw, **size)
        mh.assert_sidak(mh.agreement(test, ref))


# -- pssmlt and mmlt converge to the reference ----------------------------------------------
def check_mlt(key, integrator, size, ref_integrator="pt", ref_kw=PT, mlt_kw=MLT, k=K,
              mean_tol=0.01):  # fmt: skip
    ref = runs(key, ref_integrator, K_REF if ref_kw is PT else k, **size, **ref_kw)
    test = runs(key, integrator, k, **size, **mlt_kw)
    ag = mh.agreement(test, ref)
    r = mh.render(key, integrator, seed=list(SEEDS[integrator])[0], **size, **mlt_kw)
    c = r.counts
    w, h = size["width"], size["height"]
    print("\n" + ag.summary(f"{integrator} vs {ref_integrator} on {key} {size} {mlt_kw}"))
    m = c["mutations"]
    large = c.get("large_steps", 0) / m
    print(f"   b={r.norm.b:.6g} acceptance={c['accepted'] / m:.3f} "
          f"large steps={large:.3f} nonfinite={c['nonfinite']:.0f}")  # fmt: skip
    assert np.all(np.isfinite(test))
    n_chains = mlt_kw["chains"]
    per_chain = int(np.ceil(mlt_kw["mpp"] * w * h / n_chains))
    assert c["mutations"] == n_chains * per_chain
    if mean_tol is not None:
        # The 1 % criterion only means something if the runs resolve 1 %.
        assert ag.rel_se < mean_tol / 2, f"runs too noisy for a {mean_tol:.0%} test"
        assert abs(ag.rel_mean) < mean_tol, ag.summary(integrator)
    mh.assert_k_sigma(ag.mean)
    mh.assert_k_sigma(ag.blocks)


@pytest.mark.parametrize("integrator", ["mmlt", "pssmlt", "mlt"])
def test_mlt_converges_to_pt(integrator):
    # pssmlt costs ~4x more per mutation (every strategy): half the mutations.
    check_mlt("cornell", integrator, SMALL, mlt_kw=MLT if integrator == "mmlt" else PSSMLT)


def test_mmlt_gaussian_small_steps_converge_to_pt():
    check_mlt("cornell", "mmlt", SMALL, mlt_kw=dict(MLT, options={"sigma": 0.01}))


def test_mmlt_kelemen_weights_converge_to_pt():
    check_mlt("cornell", "mmlt", SMALL, mlt_kw=dict(MLT, options={"kelemen_weights": True}))


@pytest.mark.parametrize("integrator", ["mmlt", "mlt"])
def test_separate_direct_converges_to_pt(integrator):
    """Paths of 1-2 edges from the direct-lighting units, the rest from the chains."""
    opts = {"separate_direct": True, "direct_spp": 128}  # its own noise must stay < 1 %
    check_mlt("cornell", integrator, SMALL, mlt_kw=dict(MLT, options=opts))
    r = mh.render("cornell", integrator, seed=7, **SMALL, **dict(MLT, options=opts))
    w, h = SMALL["width"], SMALL["height"]
    assert r.counts["direct_samples"] == 128 * w * h
    full = mh.render("cornell", integrator, seed=7, **SMALL, **MLT)
    # b is then the chains' share only: paths of 3+ edges
    assert 0 < r.norm.b < 0.8 * full.norm.b


def test_separate_direct_keeps_each_part_whole_when_units_are_dropped():
    """A time budget may drop units of either kind: the chains' part is normalized by
    the mutations done and the direct part by the samples done, independently."""
    cs = mh.scene("cornell")
    s = mh.settings("mmlt", seed=3, mpp=8, chains=2048, bootstrap=20_000,
                    options={"separate_direct": True, "direct_spp": 4}, **SMALL)  # fmt: skip
    pl = kernel.plan(cs, s)
    n_chain = 2
    assert pl.n_units == n_chain + 1  # 4 * 32 * 32 direct samples fit one unit
    norm = kernel.finish_bootstrap(cs, s, [kernel.run_bootstrap(cs, s, a, b)
                                           for a, b in pl.bootstrap_ranges])  # fmt: skip
    res = [kernel.run_unit(cs, s, u, norm) for u in range(pl.n_units)]
    assert all(r.film.shape == (2, 32, 32, 3) for r in res)
    lum = np.array([0.2126, 0.7152, 0.0722])

    def image(units):
        tot = kernel.merge_films([res[u] for u in units])
        return kernel.assemble(cs, s, tot, norm, len(units))[0].astype(np.float64)

    direct = image([2])
    for units in ([0, 1, 2], [0, 2], [1, 2]):
        chains = image(units) - direct
        # every mutation splats luminance weight exactly 1: the chains' part has mean b
        assert (chains @ lum).mean() == pytest.approx(norm.b, rel=1e-5)
    only_chains = image([0, 1])
    np.testing.assert_allclose(only_chains, image([0, 1, 2]) - direct, rtol=1e-5, atol=1e-6)


def test_mmlt_pbrt_chain_starts_converge_to_pt():
    check_mlt("cornell", "mmlt", SMALL, mlt_kw=dict(MLT, options={"chain_starts": "pbrt"}))


@pytest.mark.slow
@pytest.mark.parametrize("key, integrator, size, ref, k", [
    ("cornell", "mmlt", dict(width=64, height=64, max_depth=6), "pt", 8),
    ("cornell", "pssmlt", dict(width=64, height=64, max_depth=6), "pt", 8),
    pytest.param("egg", "mmlt", dict(width=32, height=32, max_depth=5), "bdpt", 12, marks=CI),
    ("egg", "pssmlt", dict(width=32, height=32, max_depth=5), "bdpt", 8),
    # mlt's caustic block (4, 5) was 11 % dark (z = -7 at 256 mutations per pixel) until
    # f~ lost a spurious cosine at the end of the spot light's glass chain (mlt_path).
    ("egg", "mlt", dict(width=32, height=32, max_depth=5), "bdpt", 8),
])  # fmt: skip
def test_mlt_converges_slow(key, integrator, size, ref, k):
    ref_kw = dict(spp=128) if ref == "pt" else dict(spp=32)
    # Fewer, longer chains (64-256 mutations): with 16 mutations per chain, dark blocks
    # that only rare paths reach have heavy-tailed run means (egg: a corner block 3.7x
    # too dark in 12 runs, z = -6.0), which a t test on a few runs cannot handle.
    mlt_kw = dict(mpp=32, chains=512, bootstrap=100_000)
    check_mlt(key, integrator, size, ref_integrator=ref, ref_kw=ref_kw, mlt_kw=mlt_kw, k=k)


@pytest.mark.slow
def test_mmlt_converges_on_door():
    """door's light arrives through a slit: with 2048 chains of 24 mutations, a block
    lit at depths 5-6 is 0 in 9 of 48 runs and its run means are far from normal
    (48 runs: mean 0.0243 +- 0.0044 against PT's 0.0251, but median 0.011), so a
    Welch test on 8 runs fails. Longer chains (384 mutations) fix the statistics."""
    size = dict(width=48, height=32, max_depth=6)
    mlt_kw = dict(mpp=64, chains=256, bootstrap=40_000)
    # door's image mean is only known to ~2 % at this budget (12 runs each side: PT
    # 1.4 %, mmlt 1.7 %): the mean is tested at 4 sigma, not against 1 %.
    check_mlt("door", "mmlt", size, ref_kw=dict(spp=128), mlt_kw=mlt_kw, k=12, mean_tol=None)


@pytest.mark.slow
@pytest.mark.parametrize("integrator", ["mmlt", "mlt"])
def test_mlt_converges_on_pool(integrator):
    """pool's caustic is seen through the water (L S D S E). Its image mean is only
    known to ~2 % at this budget (8 runs each: mmlt 2.1 %, mlt 1.4 %, BDPT alike), so
    the mean is tested at 4 sigma, not against 1 %; the 8x8 blocks as everywhere."""
    size = dict(width=32, height=32, max_depth=5)
    mlt_kw = dict(mpp=32, chains=512, bootstrap=100_000)
    check_mlt("pool", integrator, size, ref_integrator="bdpt", ref_kw=dict(spp=32),
              mlt_kw=mlt_kw, k=8, mean_tol=None)  # fmt: skip


@pytest.mark.slow
def test_mlt_converges_on_door():
    """Veach's MLT on door, same statistics as mmlt's door test."""
    size = dict(width=48, height=32, max_depth=6)
    mlt_kw = dict(mpp=64, chains=256, bootstrap=40_000)
    check_mlt("door", "mlt", size, ref_kw=dict(spp=128), mlt_kw=mlt_kw, k=12, mean_tol=None)


@pytest.mark.slow
def test_pssmlt_kelemen_weights_converge():
    check_mlt("cornell", "pssmlt", SMALL, mlt_kw=dict(PSSMLT, options={"kelemen_weights": True}))


# -- the chain loop samples its target (synthetic contribution) -----------------------------
@pytest.mark.parametrize("cfg", [
    dict(p_large=0.3), dict(p_large=0.0), dict(p_large=1.0),
    dict(p_large=0.3, sigma=0.01), dict(p_large=0.3, kelemen_weights=True),
], ids=["default", "small-only", "large-only", "gaussian", "kelemen-weights"])  # fmt: skip
def test_chains_sample_a_known_target(cfg):
    """run_chains on g(x) = (1 + 4 x0) (1 or 1/4 by x1), zero in one pixel: the film of
    8 pixels converges to g's integral over each pixel (Metropolis-Hastings with the
    symmetric proposal, backup/restore on rejection, expected-value splats)."""
    exact = mh.fake_pixel_integrals()
    res = [mh.run_fake_chains(seed, n_mut=48, **cfg) for seed in range(1, 13)]
    f = np.stack([r[0] for r in res])
    m, se = f.mean(axis=0), f.std(axis=0, ddof=1) / np.sqrt(len(f))
    live = exact > 0
    z = (m[live] - exact[live]) / se[live]
    c = res[0][1]
    print(f"\n{cfg}: z per pixel {np.round(z, 2)}, acceptance {c['accepted'] / c['mutations']:.3f}")
    assert np.all(f[:, ~live] == 0.0)  # never a splat where the target is zero
    assert np.all(np.abs(z) < mh.t_limit(mh.sidak(1e-3, 5 * 7), len(f) - 1))
    assert c["nonfinite"] == 0
    total = c["mutations"]
    assert total == 4096 * 48
    p = cfg["p_large"]
    if 0 < p < 1:
        assert abs(c["large_steps"] - p * total) < 5 * np.sqrt(total * p * (1 - p))
    else:
        assert c["large_steps"] == p * total


# -- determinism across processes and unit orders -------------------------------------------
MP = dict(width=32, height=32, max_depth=4, mpp=6, bootstrap=2 * 4096 + 100, seed=7)


def test_units_in_any_order_and_in_two_processes_give_a_bitwise_identical_image():
    results = {}
    ctx = mp.get_context("spawn")
    with cf.ProcessPoolExecutor(max_workers=2, mp_context=ctx) as pool:
        for integ in ("mmlt", "pssmlt"):
            cs = mh.scene("cornell")
            chains = 3 * integrators.get(integ).traits.chains_per_unit + 100
            s = kernel.RenderSettings(integrator=integ, chains=chains, **MP)
            pl = kernel.plan(cs, s)
            assert pl.n_units >= 4 and len(pl.bootstrap_ranges) >= 3
            canonical = mh.run_pipeline(cs, s)
            order = [2, 0, *range(3, pl.n_units), 1]
            by_unit = {u: kernel.run_unit(cs, s, u, canonical.norm) for u in order}
            tot = kernel.merge_films([by_unit[u] for u in range(pl.n_units)])
            shuffled = mh.Render(*kernel.assemble(cs, s, tot, canonical.norm, pl.n_units),
                                tot.counts, tot.film, canonical.norm)  # fmt: skip
            # The farm: bootstrap parts and units on two worker processes, as bytes.
            norm, tot, img, meta = mh.farm_render(pool, "cornell", s, pl)
            assert norm.b == canonical.norm.b
            assert norm.chain_start.tobytes() == canonical.norm.chain_start.tobytes()
            for other_img, other_film in ((shuffled.img, shuffled.film), (img, tot.film)):
                assert other_film.tobytes() == canonical.film.tobytes()
                assert other_img.tobytes() == canonical.img.tobytes()
            assert meta == canonical.meta
            results[integ] = canonical
    print(
        f"\nmmlt image mean {results['mmlt'].img.mean():.6g}, "
        f"pssmlt {results['pssmlt'].img.mean():.6g}: bitwise equal across orders/processes"
    )


def test_separate_direct_is_on_by_default_for_mlt_with_only_delta_lights():
    from mltfarm.services.render.integrators.mlt_common import separate_direct

    egg, pool = mh.scene("egg"), mh.scene("pool")  # a spot light; an area light
    assert separate_direct(kernel.RenderSettings(integrator="mlt"), egg)
    assert not separate_direct(kernel.RenderSettings(integrator="mlt"), pool)
    assert not separate_direct(kernel.RenderSettings(integrator="mmlt"), egg)
    off = kernel.RenderSettings(integrator="mlt", options={"separate_direct": False})
    on = kernel.RenderSettings(integrator="mlt", options={"separate_direct": True})
    assert not separate_direct(off, egg) and separate_direct(on, pool)
    assert kernel.plan(egg, kernel.RenderSettings(integrator="mlt", mpp=1)).n_units > 2


def test_time_fit_gives_separate_direct_a_share_of_the_budget():
    """With separate_direct and no direct_spp, the direct units get DIRECT_SHARE of a
    time budget (at least 16 spp), so their noise falls with the budget too."""

    egg = mh.scene("egg")  # a spot light: separate_direct is on by default
    s = kernel.RenderSettings(integrator="mlt", width=16, height=16, bootstrap=8192)
    short = kernel.fit_to_time(egg, s, seconds=2.0, probe_seconds=0.2)
    long = kernel.fit_to_time(egg, s, seconds=40.0, probe_seconds=0.2)
    assert mlt_common.DIRECT_SPP <= short.options["direct_spp"] < long.options["direct_spp"]
    explicit = dataclasses.replace(s, options={"direct_spp": 3})
    assert kernel.fit_to_time(egg, explicit, seconds=40.0, probe_seconds=0.2).options == {
        "direct_spp": 3
    }
    pool = kernel.fit_to_time(mh.scene("pool"), dataclasses.replace(s, max_depth=4), 2.0, 1, 0.2)
    assert "direct_spp" not in pool.options  # area light: no separate direct lighting


def test_one_acceptance_rule_for_every_chain_integrator():
    """pssmlt, mmlt and mlt accept and weight their splats through one lane; its edge
    cases are the semantics every chain relies on."""
    from mltfarm.services.render.integrators.acceptance import acceptance, splat_weights

    assert acceptance(2.0, 1.0, 1.0, True) == (0.5, 1.0, False)
    assert acceptance(2.0, 1.0, 3.0, True) == (1.0, 1.0, False)  # Veach's T ratio counts
    assert acceptance(2.0, 4.0, 0.25, True) == (0.5, 4.0, False)
    assert acceptance(0.0, 1e-30, 1.0, True)[0] == 1.0  # a dark start takes any light
    assert acceptance(1.0, 5.0, 1.0, False) == (0.0, 0.0, False)  # an invalid proposal
    assert acceptance(1.0, 0.0, 1.0, True)[0] == 0.0
    for nan_case in ((1.0, float("nan"), 1.0), (1.0, float("inf"), 1.0), (1.0, 2.0, float("nan"))):
        a, I_y, bad = acceptance(*nan_case, True)
        assert (a, I_y, bad) == (0.0, 0.0, True)  # counted and rejected, never splatted
    assert splat_weights(0.5, 2.0, 1.0) == (0.5, 0.25)
    assert splat_weights(0.0, 0.0, 0.0) == (0.0, 0.0)

"""Veach's path-space MLT (``--integrator mlt``): detailed balance per mutation,
convergence to the BDPT/PT reference, and numerics on the caustic scenes.

Detailed balance: on a 4x4-pixel scene (a diffuse floor and back wall lit by a small
area light, optionally with a mirror or a glass sheet, paths of up to 3 edges),
8192 chains start from paths distributed as f (or the renderer's bootstrap) and run
200 steps of one mutation (plus the bidirectional mutation, for ergodicity). The
histogram of their final states over (pixel, path length) must match the distribution
implied by f, which we compute with BDPT, split by path length, under a chi^2 test.
test_power shows this test's power: each mutation's ratio made wrong fails it at these
sizes.
"""

from __future__ import annotations

from functools import cache
from pathlib import Path

import numpy as np
import pytest
from mltfarm.services.render import kernel as K  # noqa: N812
from mltfarm.services.render.film import Film
from mltfarm.services.render.integrators import bdpt, mlt
from mltfarm.services.render.integrators.layout import all_strategies, camera_dims
from mltfarm.services.render.scene import builtin
from mltfarm.services.render.scene.builtin_geometry import look_at, rect
from mltfarm.services.render.scene.compile import compile_scene
from mltfarm.services.render.scene.model import (
    Camera,
    Conductor,
    Dielectric,
    Diffuse,
    PointLight,
    SceneDescription,
    SpotLight,
)
from mltfarm.services.render.scene.model import Film as FilmDesc
from scipy.stats import chi2

LUM = np.array([0.2126, 0.7152, 0.0722])
M = 3
OFF = {"bidir": 0.0, "lens": 0.0, "caustic": 0.0, "multichain": 0.0, "lens_subpath": 0.0}


@cache
def tiny(kind: str = "diffuse", M: int = M):
    hl = 0.35 if kind == "glass4" else 0.15  # a big lamp: BDPT finds L S D S E paths
    shapes = [
        rect("white", (0, 0, 0), (1, 0, 0), (0, 0, -1)),
        rect("white", (0, 0.75, -1), (1, 0, 0), (0, 0.75, 0)),
    ]
    lights = []
    if kind == "point":  # in view, and seen in the mirror: L E and L S E are Diracs
        lights.append(PointLight(position=(0.1, 0.45, -0.5), intensity=(1.0, 1.0, 1.0)))
    elif kind in ("spot", "spot_diffuse"):  # through a glass sheet onto the floor: L S D E caustics
        lights.append(
            SpotLight(
                to_world=look_at((0.2, 1.2, -0.2), (0.0, 0.0, -0.3), (0, 0, 1)),
                intensity=(3.0, 3.0, 3.0),
                cutoff_angle=35.0,
                beam_width=25.0,
            )
        )
    elif kind == "lamp":  # an area lamp in view and seen in the mirror: E L and E S L
        shapes.append(rect("lamp", (-0.4, 0.4, -0.8), (0.3, 0, 0), (0, 0.3, 0),
                           emission=(10, 10, 10)))  # fmt: skip
    else:
        shapes.append(rect("lamp", (0.2, 1.2, -0.2), (hl, 0, 0), (0, 0, hl),
                           emission=(10, 10, 10)))  # fmt: skip
    mats = {"white": Diffuse(reflectance=(0.7, 0.7, 0.7)), "lamp": Diffuse(reflectance=(0, 0, 0))}
    if kind in ("mirror", "mirror4", "point", "lamp"):
        shapes.append(rect("spec", (-0.7, 0.5, -0.3), (0, 0.5, 0), (0, 0, 0.6)))
        mats["spec"] = Conductor()
    if kind in ("glass", "glass4", "spot"):
        shapes.append(rect("spec", (0.0, 0.6, -0.2), (0.6, 0, 0), (0, 0, 0.5)))
        mats["spec"] = Dielectric(int_ior=1.5, ext_ior=1.0)
    desc = SceneDescription(
        name=f"tiny-{kind}",
        camera=Camera(to_world=look_at((0, 1.4, 2.5), (0, 0.3, -0.3), (0, 1, 0)), fov=50.0),
        film=FilmDesc(width=8, height=8) if kind == "lamp" else FilmDesc(width=4, height=4),
        max_depth=M,
        materials=mats,
        shapes=shapes,
        lights=lights,
    )
    return compile_scene(desc, Path("."))


@cache
def reference_bins(kind: str, M: int = M, n_samples: int = 1 << 20) -> np.ndarray:
    """(pixels, path length) luminance of f, by BDPT with every strategy split by length.
    The chi^2 takes it as exact: at 2^20 samples its noise (batch means) adds about 1 %
    (glass) to 3.5 % (lamp) to the chi^2 against BALANCE_CHAINS chains."""
    cs = tiny(kind, M)
    ctx = K.context(cs, K.RenderSettings(integrator="bdpt", max_depth=M))
    s_, t_ = bdpt.strategy_table(ctx, M)
    length = s_ + t_ - 1
    lay = all_strategies(M)
    rng = np.random.default_rng(12345)
    acc = np.zeros((ctx.camera.n_pixels, M))
    batch = 1 << 15
    for b0 in range(0, n_samples, batch):
        n = min(batch, n_samples - b0)
        # the camera, light and connection blocks drawn one after the other (as before
        # the named layout), so the reference keeps its random numbers
        X = np.hstack([rng.random((n, lay.light)), rng.random((n, lay.connect - lay.light)),
                       rng.random((n, lay.dims - lay.connect))])  # fmt: skip
        raster = np.column_stack([X[:, 0] * ctx.camera.width, X[:, 1] * ctx.camera.height])
        pix, C, _ = bdpt.contributions(ctx, raster, X, lay, M)
        for j in range(pix.shape[1]):
            ok = pix[:, j] >= 0
            np.add.at(acc[:, length[j] - 1], pix[ok, j], C[ok, j] @ LUM)
    return acc / n_samples


@cache
def exact_starts(kind: str, M: int, n_chains: int, seed: int, pool: int = 1 << 22):
    """Start paths distributed as f: camera random walks that hit the lamp (every path
    of the tiny scenes can be made so), resampled by f / p = beta Le. Independent of
    the renderer's bootstrap, so a chain that starts here is stationary from step 0
    and any drift of its histogram is the kernel's error."""
    from mltfarm.services.render.integrators.mlt_path import Paths
    from mltfarm.services.render.integrators.subpath import camera_subpaths

    cs = tiny(kind, M)
    ctx = K.context(cs, K.RenderSettings(integrator="mlt", max_depth=M))
    rng = np.random.default_rng(1000 + seed)
    paths, weights = [], []
    batch = 1 << 17
    for _ in range(pool // batch):
        U = rng.random((batch, camera_dims(M)))
        raster = np.column_stack([U[:, 0] * ctx.camera.width, U[:, 1] * ctx.camera.height])
        cam = camera_subpaths(ctx, raster, U, np.full(batch, M + 1))
        for t in range(2, M + 2):
            sel = np.nonzero((cam.count >= t) & (cam.light[:, t - 1] >= 0))[0]
            if sel.size == 0:
                continue
            li = cam.light[sel, t - 1].astype(np.int64)
            Le = ctx.lights.le_area(li, cam.ng[sel, t - 1], cam.wo[sel, t - 1])
            w = (cam.beta[sel, t - 1] * Le) @ LUM
            P = Paths.empty(sel.size, M + 1)
            for j in range(t):
                P.p[:, t - 1 - j], P.ng[:, t - 1 - j] = cam.p[sel, j], cam.ng[sel, j]
                P.ns[:, t - 1 - j], P.mid[:, t - 1 - j] = cam.ns[sel, j], cam.mid[sel, j]
                P.light[:, t - 1 - j] = cam.light[sel, j]
            P.ng[:, t - 1] = 0.0
            P.L[:] = t
            paths.append(P)
            weights.append(w)
    w = np.concatenate(weights)
    pick = rng.choice(w.size, n_chains, p=w / w.sum())
    allp = Paths(*(np.concatenate([getattr(p, f) for p in paths]) for f in
                   ("L", "p", "ng", "ns", "mid", "light")))  # fmt: skip
    ess = float(w.sum() ** 2 / np.sum(w**2))
    return allp.rows(pick), ess


def bootstrap_starts(kind: str, M: int, n_chains: int, seed: int, n_boot: int = 1 << 18):
    """Start paths from the renderer's own resampled bootstrap (for scenes whose paths
    cannot all be made by camera walks that hit a lamp: a point light), and the
    effective sample size of its weights."""
    cs = tiny(kind, M)
    s = K.RenderSettings(integrator="mlt", seed=seed, max_depth=M, chains=n_chains,
                         bootstrap=n_boot, options={"separate_direct": False})  # fmt: skip
    part = K.run_bootstrap(cs, s, 0, n_boot)
    norm = K.finish_bootstrap(cs, s, [part])
    assert norm is not None
    w = part.weights
    ess = float(w.sum() ** 2 / np.sum(w**2))
    return mlt.start_paths_of(K.context(cs, s), s, norm.chain_start, M), ess


def chain_histogram(kind: str, weights: dict[str, float], steps: int, n_chains: int = 8192,
                    seed: int = 1, opts: dict | None = None, M: int = M
                    ) -> tuple[np.ndarray, dict]:  # fmt: skip
    cs = tiny(kind, M)
    s = K.RenderSettings(integrator="mlt", seed=seed, max_depth=M, chains=n_chains,
                         options={"mlt_mutations": {**OFF, **weights}, "separate_direct": False,
                                  **(opts or {})})  # fmt: skip
    ctx = K.context(cs, s)
    if kind in ("point", "spot", "spot_diffuse"):
        X0, ess = bootstrap_starts(kind, M, n_chains, seed)
    else:
        X0, ess = exact_starts(kind, M, n_chains, seed, 1 << 21 if n_chains <= 4096 else 1 << 23)
    final: dict = {}
    counts = mlt.run_chains(ctx, s, np.arange(n_chains), np.zeros(n_chains, np.int64), steps,
                            Film(ctx.camera.width, ctx.camera.height), M, final=final,
                            start_paths=X0)  # fmt: skip
    X, m = final["X"], final["m"]
    ok = m.pixel >= 0
    h = np.zeros((ctx.camera.n_pixels, M))  # M: this histogram's max_depth
    np.add.at(h, (m.pixel[ok], X.L[ok] - 2), 1)
    # Resampling n starts with replacement from a pool of effective size ess inflates
    # the variance of the counts by about 1 + n / ess.
    counts["chi2_inflation"] = 1.0 + n_chains / ess
    return h, counts


def chi2_pvalue(h: np.ndarray, ref: np.ndarray, inflation: float = 1.0
                ) -> tuple[float, float, int]:  # fmt: skip
    p = np.maximum(ref, 0.0)
    E = h.sum() * p / p.sum()
    m = E > 5
    # pool the sparse bins into one
    obs = np.append(h[m], h[~m].sum())
    exp = np.append(E[m], E[~m].sum())
    keep = exp > 0
    stat = float(((obs - exp)[keep] ** 2 / exp[keep]).sum()) / inflation
    dof = int(keep.sum()) - 1
    return stat, float(chi2.sf(stat, dof)), dof


CASES = [
    ("bidir", "glass", {"bidir": 1.0}),
    ("lens", "glass", {"bidir": 0.3, "lens": 1.0}),
    ("caustic", "glass", {"bidir": 0.3, "caustic": 1.0}),
    ("lens_subpath", "glass", {"bidir": 0.3, "lens_subpath": 1.0}),
    ("multichain", "glass4", {"bidir": 0.3, "multichain": 1.0}),
    # A point light in view and in a mirror: before measure() gave point-to-point
    # paths (L E, L S E) f = 0, the chains piled onto them (box_diffuse: z = +236).
    ("bidir", "point", {"bidir": 1.0}),
    ("lens", "point", {"bidir": 0.3, "lens": 1.0}),
    # A spot light through glass (L S D E): f~ had a spurious cos at D (chi2 53 / 13
    # dof with bidir alone; egg mlt's caustic block was 11 % dark, z = -7).
    ("bidir", "spot", {"bidir": 1.0}),
    ("caustic", "spot", {"bidir": 0.3, "caustic": 1.0}),
    # An area lamp seen directly and in a mirror (E L, E S L): the lens perturbation
    # moves these too, its lens subpath then being the whole path (before, chains on
    # them could only leave by a bidirectional mutation: pool's fireflies).
    ("bidir", "lamp", {"bidir": 1.0}),
    ("lens", "lamp", {"bidir": 0.3, "lens": 1.0}),
]
SLOW_CASES = [
    ("bidir", "diffuse", {"bidir": 1.0}),
    ("bidir", "mirror", {"bidir": 1.0}),
    ("lens", "mirror", {"bidir": 0.3, "lens": 1.0}),
    ("lens", "diffuse", {"bidir": 0.3, "lens": 1.0}),
    ("caustic", "mirror", {"bidir": 0.3, "caustic": 1.0}),
    ("lens_subpath", "mirror", {"bidir": 0.3, "lens_subpath": 1.0}),
    ("multichain", "mirror", {"bidir": 0.3, "multichain": 1.0}),
    ("bidir", "mirror4", {"bidir": 1.0}),
    ("lens", "mirror4", {"bidir": 0.3, "lens": 1.0}),
    ("caustic", "mirror4", {"bidir": 0.3, "caustic": 1.0}),
    (
        "all",
        "glass",
        {"bidir": 1.0, "lens": 1.0, "caustic": 1.0, "multichain": 1.0, "lens_subpath": 0.5},
    ),
]


# The default cases' sizes, which test_power's companions (a wrong ratio must fail) use
# too. At 60 steps of 4096 chains three wrong ratios passed: bidir's and caustic's x1.5
# on half the pixels (chi2 41.6 and 52.8 / 29 dof) and the lens perturbation's dropped
# T ratio (19.4 / 29, below).
BALANCE_STEPS, BALANCE_CHAINS = 200, 8192


def _check_balance(name: str, kind: str, weights: dict[str, float], steps: int,
                   n_chains: int) -> None:  # fmt: skip
    depth = 4 if name == "multichain" or kind.endswith("4") else M  # L S D S E: 4 edges
    # Lens moves of up to 4 pixels (default: 0.5, 5 % of the image): the lens T ratio
    # j(x) / j(y), j = d raster / dA at the moved vertex, varies 2.7x across the glass
    # image (f-weighted mean of j per row, directly seen paths: 1.0, 0.85, 0.65, 1.67),
    # but a 0.5 pixel move changes it by 5 % (mean |log ratio|): with the ratio dropped
    # the chains drift to f j too slowly to show (chi2 35.4 / 29 dof at 200 steps of 8192
    # chains; 165 / 29 with these moves).
    opts = {"mlt_caustic_theta2": 0.5, "mlt_multichain_theta2": 0.5, "mlt_lens_r2": 4.0}
    h, counts = chain_histogram(kind, weights, steps, n_chains, opts=opts, M=depth)
    stat, pval, dof = chi2_pvalue(h, reference_bins(kind, depth), counts["chi2_inflation"])
    print(f"{name} on {kind}: chi2 {stat:.1f} dof {dof} p {pval:.3g}; "
          f"accepted {counts.get(name + '_accepted', 0):.0f} / "
          f"{counts.get(name + '_proposed', 0):.0f}")  # fmt: skip
    if name != "all":
        assert counts[f"{name}_accepted"] > 0.05 * counts[f"{name}_proposed"]
    assert counts["nonfinite"] == 0
    assert pval > 1e-3, f"{name} on {kind}: chi2 {stat:.1f} for {dof} dof (p {pval:.2g})"


@pytest.mark.parametrize("name,kind,weights", CASES, ids=[f"{c[0]}-{c[1]}" for c in CASES])
def test_detailed_balance(name: str, kind: str, weights: dict[str, float]) -> None:
    _check_balance(name, kind, weights, steps=BALANCE_STEPS, n_chains=BALANCE_CHAINS)


@pytest.mark.slow
@pytest.mark.parametrize("name,kind,weights", SLOW_CASES,
                         ids=[f"{c[0]}-{c[1]}" for c in SLOW_CASES])  # fmt: skip
def test_detailed_balance_slow(name: str, kind: str, weights: dict[str, float]) -> None:
    _check_balance(name, kind, weights, steps=200, n_chains=8192)


@pytest.mark.slow
def test_balance_detects_a_wrong_ratio(monkeypatch) -> None:
    """The chi^2 test has power: doubling the lens perturbation's T ratio fails it."""
    from mltfarm.services.render.integrators import mlt_perturb

    orig = mlt_perturb.lens

    def wrong(*a, **k):
        draft = orig(*a, **k)
        right = draft.ratio_of

        def ratio_of(my):
            ratio, ok = right(my)
            return ratio * np.where(my.pixel % 4 < 2, 3.0, 1.0), ok

        draft.ratio_of = ratio_of
        return draft

    monkeypatch.setattr(mlt_perturb, "lens", wrong)
    h, c = chain_histogram("glass", {"bidir": 0.3, "lens": 1.0}, 60, 4096)
    _, pval, _ = chi2_pvalue(h, reference_bins("glass"), c["chi2_inflation"])
    assert pval < 1e-6


# ---- whole renders -------------------------------------------------------------------------
def _render(cs, integrator: str, **kw):
    s = K.RenderSettings(integrator=integrator, **kw)
    plan = K.plan(cs, s)
    parts = [K.run_bootstrap(cs, s, a, b) for a, b in plan.bootstrap_ranges]
    norm = K.finish_bootstrap(cs, s, parts)
    res = K.merge_films([K.run_unit(cs, s, u, norm) for u in range(plan.n_units)])
    img, meta = K.assemble(cs, s, res, norm, plan.n_units)
    return img.astype(np.float64), res.counts, meta


@cache
def builtin_scene(name: str):
    return compile_scene(builtin.SCENES[name](), Path("."))


def test_tiny_image_matches_bdpt() -> None:
    """The whole pipeline (bootstrap, chain starts, all mutations, splats, assemble)
    on the glass scene: every pixel within 4 sigma of BDPT's, sigma measured from 6
    independent runs (a single run's dim pixels are heavy-tailed: seed 3 alone has
    pixel 1 12 % low, seed 4 3 % high)."""
    import mlt_helpers as mh

    cs = tiny("glass")
    imgs, nonfinite = [], 0.0
    for seed in range(1, 7):
        img, counts, _ = _render(cs, "mlt", mpp=8192, chains=2048, bootstrap=1 << 16, seed=seed)
        imgs.append(img.reshape(-1, 3) @ LUM)
        nonfinite += counts["nonfinite"]
    lum = np.array(imgs)  # (runs, pixels)
    ref = reference_bins("glass").sum(axis=1) * lum.shape[1]  # per-pixel luminance
    assert nonfinite == 0
    assert abs(lum.mean() / ref.mean() - 1) < 0.02
    se = lum.std(axis=0, ddof=1) / np.sqrt(lum.shape[0])
    z = (lum.mean(axis=0) - ref) / se
    lim = mh.t_limit(mh.P_4SIGMA, np.full(z.shape, lum.shape[0] - 1.0))
    assert np.all(np.abs(z) < lim), np.round(z, 2)


@pytest.mark.parametrize("scene", ["egg", "pool"])
def test_no_nonfinite_on_caustic_scenes(scene: str) -> None:
    """TIR in the egg, grazing refractions on the pool, rays escaping the open sky."""
    cs = builtin_scene(scene)
    img, counts, meta = _render(cs, "mlt", mpp=4, chains=1024, bootstrap=1 << 14, width=24,
                                height=24 * cs.height // cs.width)  # fmt: skip
    assert np.isfinite(img).all()
    assert counts["nonfinite"] == 0 and meta["nonfinite_rejected"] == 0
    for k in ("bidir", "lens", "caustic", "multichain"):
        assert counts[f"{k}_proposed"] > 0
    assert counts["accepted"] > 0


@pytest.mark.slow
def test_cornell_converges_to_pt() -> None:
    """6 seeds x 64 mutations per chain: the image mean within 1 % of PT's and every 8x8
    block within 4 sigma (Student t, sigma from the runs). One run against a fixed 10 %
    was luck: seed 0 has a dark floor block 19 % low, seeds 1 and 2 are within 10 %."""
    import mlt_helpers as mh

    cs = builtin_scene("cornell")
    kw = {"width": 32, "height": 32}
    ref, _, _ = _render(cs, "pt", spp=4096, **kw)
    lr = ref.reshape(-1, 3) @ LUM
    br = lr.reshape(4, 8, 4, 8).mean(axis=(1, 3))
    runs = []
    for seed in range(6):
        img, _, _ = _render(cs, "mlt", mpp=256, chains=4096, bootstrap=1 << 17, seed=seed, **kw)
        runs.append((img.reshape(-1, 3) @ LUM).reshape(4, 8, 4, 8).mean(axis=(1, 3)))
    bi = np.stack(runs)
    assert abs(bi.mean() / br.mean() - 1) < 0.01
    z = (bi.mean(axis=0) - br) / (bi.std(axis=0, ddof=1) / np.sqrt(len(runs)))
    lim = mh.t_limit(mh.P_4SIGMA, np.full(z.shape, len(runs) - 1.0))
    assert np.all(np.abs(z) < lim), np.round(z, 2)


def test_units_are_pure_and_mutations_switch_off() -> None:
    cs = tiny("glass")
    s = K.RenderSettings(integrator="mlt", mpp=64, chains=512, bootstrap=1 << 13, seed=7,
                         options={"mlt_mutations": {"lens": 0.0, "lens_subpath": 0.0}})  # fmt: skip
    plan = K.plan(cs, s)
    norm = K.finish_bootstrap(
        cs, s, [K.run_bootstrap(cs, s, a, b) for a, b in plan.bootstrap_ranges]
    )
    r1, r2 = K.run_unit(cs, s, 0, norm), K.run_unit(cs, s, 0, norm)
    assert np.array_equal(r1.film, r2.film)
    assert r1.counts["lens_proposed"] == 0 and r1.counts["lens_subpath_proposed"] == 0
    assert r1.counts["bidir_proposed"] > 0 and r1.counts["caustic_proposed"] > 0


def test_lens_subpath_points_are_stratified_across_chains_and_uniform_per_chain() -> None:
    from mltfarm.services.render.integrators.mlt_mutations import stratified_raster
    from mltfarm.services.render.integrators.pss import stream_keys

    n, W, H = 1000, 64, 40
    key = stream_keys(3, 6, np.array([0]))
    rng = np.random.default_rng(0)
    gx = round(np.sqrt(n * W / H))
    gy = -(-n // gx)
    # at one step: n chains in n distinct cells of the gx x gy grid
    p = stratified_raster(key, 5, rng.random((n, 2)), W, H)
    cells = np.floor(p[:, 0] * gx) + gx * np.floor(p[:, 1] * gy)
    assert np.unique(cells).size == n and np.all((p >= 0) & (p < 1))
    # one chain over many steps: uniform over the image (chi^2 on a 10 x 10 grid)
    steps = 20_000
    pts = np.array([stratified_raster(key, k, rng.random((n, 2)), W, H)[17] for k in range(steps)])
    h = np.histogram2d(pts[:, 0], pts[:, 1], bins=10, range=[[0, 1], [0, 1]])[0].ravel()
    stat = float(((h - steps / 100) ** 2 / (steps / 100)).sum())
    assert chi2.sf(stat, 99) > 1e-3, stat

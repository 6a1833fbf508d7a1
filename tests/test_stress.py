"""Numerical stress suite (issue 6, item 4): PT/BDPT, primary sample space, bootstrap
resampling, film merging and film precision.

Every case asserts that no NaN or Inf reaches an image, reports what was rejected
(``nonfinite`` counts, printed with ``-s``) and checks an invariant or a reference.
MLT at extreme scale/radiance is covered by tests/test_numerics.py; this file covers
PT and BDPT there. ``make test-stress`` runs all; CI runs the ``ci`` subset.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from mltfarm.services.bench.metrics import relmse
from mltfarm.services.render import kernel
from mltfarm.services.render.integrators.pss import propose, stream_keys
from mltfarm.services.render.job import UnsupportedError
from mltfarm.services.render.sampling import AliasTable
from mltfarm.services.render.scene.compile import SceneError, compile_scene
from mltfarm.services.render.scene.loader import read_scene
from mltfarm.services.render.scene.model import SceneDescription
from scipy import stats

pytestmark = pytest.mark.stress
ci = pytest.mark.ci

LUM = np.array([0.2126, 0.7152, 0.0722])


# -- helpers ----------------------------------------------------------------------------
def render(scene, integ: str, spp: int, seed: int = 1, w: int | None = None,
           h: int | None = None) -> tuple[np.ndarray, dict[str, float]]:  # fmt: skip
    s = kernel.RenderSettings(integrator=integ, spp=spp, seed=seed, width=w, height=h)
    pl = kernel.plan(scene, s)
    tot = kernel.merge_films([kernel.run_unit(scene, s, u, None) for u in range(pl.n_units)])
    img, _ = kernel.assemble(scene, s, tot, None, pl.n_units)
    return img, tot.counts


def assert_finite(img: np.ndarray, counts: dict[str, float], what: str) -> None:
    assert np.isfinite(img).all(), f"{what}: non-finite pixels"
    assert (img >= 0).all(), f"{what}: negative pixels"
    print(f"{what}: rejected non-finite samples {int(counts.get('nonfinite', 0))}, "
          f"samples {int(counts.get('samples', 0))}")  # fmt: skip


def mean_and_se(imgs: list[np.ndarray]) -> tuple[float, float]:
    m = np.array([float(np.mean(i)) for i in imgs])
    return float(m.mean()), float(m.std(ddof=1) / math.sqrt(m.size))


K_SEEDS = 8  # runs per side of a Welch comparison (dof >= 7)


def t4(se_a: float, se_b: float, k: int = K_SEEDS) -> float:
    """|t| a Student-t exceeds as rarely as a normal exceeds 4 sigma, at the
    Welch-Satterthwaite dof of two k-run means with standard errors se_a, se_b
    (|t| < 4 at dof 7 would fail 1 comparison in 200, not 1 in 16 000)."""
    num = (se_a**2 + se_b**2) ** 2
    den = (se_a**4 + se_b**4) / (k - 1)
    df = min(2 * k - 2, max(k - 1, num / den)) if den > 0 else 2 * k - 2
    return float(stats.t.isf(stats.norm.sf(4.0), df))


def scaled_cornell(k: float) -> SceneDescription:
    """The Cornell box with every length multiplied by k (radiance is scale-invariant)."""
    d = read_scene("cornell").description.model_dump()
    S = np.diag([k, k, k, 1.0])
    for shape in d["shapes"]:
        shape["to_world"] = (S @ np.array(shape["to_world"])).tolist()
    cam = np.array(d["camera"]["to_world"])
    cam[:3, 3] *= k
    d["camera"]["to_world"] = cam.tolist()
    return SceneDescription.model_validate(d)


def rect(material: str, to_world: list[list[float]], **kw) -> dict:
    return {"type": "rectangle", "material": material, "to_world": to_world, **kw}


def translate_scale(t: tuple[float, float, float], s: float) -> list[list[float]]:
    return [[s, 0, 0, t[0]], [0, s, 0, t[1]], [0, 0, s, t[2]], [0, 0, 0, 1]]


def look_at(origin, target, up=(0, 1, 0)) -> list[list[float]]:
    o, t, u = (np.asarray(v, dtype=float) for v in (origin, target, up))
    d = (t - o) / np.linalg.norm(t - o)
    left = np.cross(u, d)
    left /= np.linalg.norm(left)
    new_up = np.cross(d, left)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = left, new_up, d, o
    return m.tolist()


# -- scale and radiance (PT, BDPT) -------------------------------------------------------
@pytest.mark.parametrize("integ", ["pt", "bdpt"])
@pytest.mark.parametrize(
    "k", [pytest.param(1e-4, marks=ci), 1e-2, 1e2, pytest.param(1e5, marks=ci)]
)
def test_scene_scale_invariance(integ: str, k: float) -> None:
    """Radiance does not depend on the scene's length unit: the same seed at scale k
    traces the same paths, so the image matches scale 1 up to float32 traversal noise."""
    spp = 8 if integ == "pt" else 2
    ref, _ = render(compile_scene(scaled_cornell(1.0)), integ, spp, w=24, h=24)
    img, counts = render(compile_scene(scaled_cornell(k)), integ, spp, w=24, h=24)
    assert_finite(img, counts, f"{integ} scale {k:g}")
    other, _ = render(compile_scene(scaled_cornell(1.0)), integ, spp, seed=2, w=24, h=24)
    ratio = float(img.mean() / ref.mean())
    # Same random numbers; only paths that float32 rounding (or ray offsets) send
    # elsewhere differ. An absolute ray epsilon shows up as a black (1e5) or leaking
    # (1e-4) image; a correct render differs from scale 1 by less than another seed does.
    assert abs(ratio - 1) < 0.03, f"scale {k:g}: image mean ratio {ratio:.4f}"
    d_scale, d_seed = relmse(img, ref), relmse(other, ref)
    print(f"scale {k:g}: relMSE to scale 1 {d_scale:.3g}, seed-to-seed {d_seed:.3g}")
    assert d_scale < d_seed


@pytest.mark.parametrize("integ", ["pt", "bdpt"])
@pytest.mark.parametrize(
    "k", [pytest.param(1e-5, marks=ci), 1e-2, 1e3, pytest.param(1e7, marks=ci)]
)
def test_radiance_linearity(integ: str, k: float) -> None:
    """Emission x k gives the image x k (same seed, same paths) to float32 rounding.
    The pool (caustics through water); test_numerics covers cornell/egg at 1e-6, 1e8."""
    d = read_scene("pool").description.model_dump()
    ref, _ = render(compile_scene(SceneDescription.model_validate(d)), integ, 2, w=16, h=16)
    for shape in d["shapes"]:
        if shape.get("emission"):
            shape["emission"] = [k * e for e in shape["emission"]]
    img, counts = render(compile_scene(SceneDescription.model_validate(d)), integ, 2, w=16, h=16)
    assert_finite(img, counts, f"{integ} radiance x{k:g}")
    np.testing.assert_allclose(img / k, ref, rtol=1e-5, atol=1e-6 * float(ref.max()))


# -- degenerate geometry ---------------------------------------------------------------
def _floor_scene(extra: list[dict], emit_degenerate: bool = False) -> SceneDescription:
    floor = rect("white", [[2, 0, 0, 0], [0, 0, 2, 0], [0, -2, 0, 0], [0, 0, 0, 1]])  # y=0, +y up
    light = rect("black", [[0.3, 0, 0, 0], [0, 0, -0.3, 1.0], [0, 0.3, 0, 0], [0, 0, 0, 1]],
                 emission=[10.0, 10.0, 10.0])  # facing down at y=1  # fmt: skip
    shapes = [floor, light, *extra]
    if emit_degenerate:  # a zero-area emitter: its pdf would be 1/0
        shapes.append({"type": "mesh", "material": "black", "emission": [1e3, 1e3, 1e3],
                       "vertices": [[0, 0.5, 0], [0.1, 0.5, 0], [0.2, 0.5, 0]],
                       "indices": [[0, 1, 2]]})  # fmt: skip
    return SceneDescription.model_validate({
        "name": "floor", "camera": {"to_world": look_at((0, 1.5, -2.5), (0, 0, 0)), "fov": 50},
        "film": {"width": 24, "height": 24}, "max_depth": 4,
        "materials": {"white": {"type": "diffuse", "reflectance": [0.5, 0.5, 0.5]},
                      "red": {"type": "diffuse", "reflectance": [0.5, 0.5, 0.5]},
                      "black": {"type": "diffuse", "reflectance": [0.0, 0.0, 0.0]}},
        "shapes": shapes,
    })  # fmt: skip


DEGENERATE = [
    # collinear, repeated-vertex and sub-float32-area triangles on and above the floor
    {"type": "mesh", "material": "white",
     "vertices": [[0, 0.2, 0], [0.5, 0.2, 0], [1.0, 0.2, 0], [0.3, 0.3, 0.3], [0.3, 0.3, 0.3],
                  [0.1, 0.1, 0.1], [0.1 + 1e-12, 0.1, 0.1], [0.1, 0.1 + 1e-12, 0.1]],
     "indices": [[0, 1, 2], [3, 3, 3], [3, 4, 0], [5, 6, 7], [0, 0, 1]]},
    # the floor again, coincident (same material: the image must not change)
    rect("red", [[2, 0, 0, 0], [0, 0, 2, 0], [0, -2, 0, 0], [0, 0, 0, 1]]),
]  # fmt: skip


@ci
@pytest.mark.parametrize("integ", ["pt", "bdpt"])
def test_degenerate_triangles_and_coincident_faces(integ: str) -> None:
    """Zero-area triangles and a coincident duplicate floor of the same reflectance leave
    the image unchanged within the measured seed-to-seed error."""
    spp = 16 if integ == "pt" else 4
    base = compile_scene(_floor_scene([]))
    bad = compile_scene(_floor_scene(DEGENERATE))
    a = [render(base, integ, spp, seed=s)[0] for s in range(K_SEEDS)]
    runs = [render(bad, integ, spp, seed=s) for s in range(K_SEEDS)]
    for img, counts in runs:
        assert_finite(img, counts, f"{integ} degenerate")
    ma, sa = mean_and_se(a)
    mb, sb = mean_and_se([i for i, _ in runs])
    print(f"{integ}: degenerate {mb:.5g} +- {sb:.2g}, clean {ma:.5g} +- {sa:.2g}")
    assert ma > 0
    # no fixed slack: the measured error only (the same seeds see the same paths, but a
    # coincident face may change which triangle a ray hits, so the runs differ)
    assert abs(mb - ma) <= t4(sa, sb) * math.hypot(sa, sb), (ma, sa, mb, sb)


@ci
def test_zero_area_emitter_is_a_clear_error() -> None:
    """An emitter whose area is zero (its sampling pdf would be 1/0) is refused at
    compile time with a message, never rendered as NaN."""
    with pytest.raises(SceneError, match="zero area"):
        compile_scene(_floor_scene([], emit_degenerate=True))


# -- grazing rays ----------------------------------------------------------------------
# BDPT once rendered the constant sky black (escaped camera rays got 0, the plane ~0.007
# instead of 0.5); it now refuses environment lights. Strict, with raises=: the day bdpt
# renders them, this XPASSes and fails, and the mark must go; any other error fails now.
BDPT_ENV_BUG = pytest.mark.xfail(
    reason="bdpt refuses constant environment lights (UnsupportedError: render with pt)",
    raises=UnsupportedError,
    strict=True,
)


@ci
@pytest.mark.parametrize("integ", ["pt", pytest.param("bdpt", marks=BDPT_ENV_BUG)])
def test_grazing_rays_furnace(integ: str) -> None:
    """A huge diffuse plane (albedo 0.5) under a constant sky of radiance 1, seen from
    1e-3 above it at grazing angles, max_depth 2: a pixel is 0.5 (plane) or 1 (sky),
    so every pixel lies in [0.5, 1]; self-intersection would darken the plane."""
    d = SceneDescription.model_validate({
        "name": "grazing",
        "camera": {"to_world": look_at((0, 1e-3, 0), (0, -2e-3, 10.0)), "fov": 20},
        "film": {"width": 32, "height": 16}, "max_depth": 2,
        "materials": {"white": {"type": "diffuse", "reflectance": [0.5, 0.5, 0.5]}},
        "shapes": [rect("white", [[1e4, 0, 0, 0], [0, 0, 1e4, 0], [0, -1e4, 0, 0], [0, 0, 0, 1]])],
        "lights": [{"type": "constant", "radiance": [1.0, 1.0, 1.0]}],
    })  # fmt: skip
    img, counts = render(compile_scene(d), integ, 64 if integ == "pt" else 16)
    assert_finite(img, counts, f"{integ} grazing")
    lum = img @ LUM
    plane = lum[lum < 0.75]
    assert plane.size > 0.3 * lum.size, "the camera should see the plane in most pixels"
    # 64 spp of a [0,1]-bounded cosine estimate: 5 sigma ~ 0.1 per pixel.
    assert lum.min() > 0.35 and lum.max() < 1.1, (lum.min(), lum.max())
    assert abs(float(plane.mean()) - 0.5) < 0.03, float(plane.mean())


# -- a light inside a closed glass shell -----------------------------------------------
def _shell_scene(glass: bool) -> SceneDescription:
    def sph(r: float, mat: str, **kw) -> dict:
        return {"type": "sphere", "material": mat, "to_world": translate_scale((0, 1.5, 0), r),
                **kw}  # fmt: skip

    shapes = [rect("white", [[20, 0, 0, 0], [0, 0, 20, 0], [0, -20, 0, 0], [0, 0, 0, 1]]),
              sph(0.3, "black", emission=[5.0, 5.0, 5.0])]  # fmt: skip
    if glass:
        shapes.append(sph(1.0, "glass"))
    return SceneDescription.model_validate({
        "name": "shell",
        "camera": {"to_world": look_at((3.0, 4.0, -3.0), (3.0, 0.0, 0.0), up=(0, 0, 1)),
                   "fov": 40},
        "film": {"width": 24, "height": 24}, "max_depth": 3,
        "materials": {"white": {"type": "diffuse", "reflectance": [0.5, 0.5, 0.5]},
                      "black": {"type": "diffuse", "reflectance": [0.0, 0.0, 0.0]},
                      "glass": {"type": "dielectric", "int_ior": 1.5, "ext_ior": 1.0}},
        "shapes": shapes,
    })  # fmt: skip


@pytest.mark.parametrize("integ", ["pt", "bdpt"])
def test_light_inside_glass_shell(integ: str) -> None:
    """A black emitting sphere (r 0.3) at the centre of a glass ball (r 1, ior 1.5) lights
    a floor the camera sees (the ball is out of view). Light leaves the ball near normal
    incidence, so the floor gets (1 - F) ~ 0.96 of the bare emitter's light (F = 0.04 at
    0 deg, < 0.045 up to asin(0.3) = 17 deg; reflections go back into the black emitter).
    PT must find it through the specular interface; no NaN/Inf either way."""
    spp = 128 if integ == "pt" else 32
    bare = compile_scene(_shell_scene(False))
    shell = compile_scene(_shell_scene(True))
    # the bare emitter is 5x (pt) / 2x (bdpt) less noisy per run: a quarter of the samples
    b = [render(bare, integ, spp // 4, seed=s)[0] for s in range(K_SEEDS)]
    runs = [render(shell, integ, spp, seed=s) for s in range(K_SEEDS)]
    for img, counts in runs:
        assert_finite(img, counts, f"{integ} glass shell")
    mb, sb = mean_and_se(b)
    ms, ss = mean_and_se([i for i, _ in runs])
    ratio, se = ms / mb, ms / mb * math.hypot(ss / ms, sb / mb)
    lim = t4(ss / ms, sb / mb) * se
    print(f"{integ}: floor through glass / bare = {ratio:.4f} +- {se:.4f} "
          f"(expect 0.955-0.960; limit +- {lim:.4f})")  # fmt: skip
    # The band is the docstring's: 1 - F for F between 0.04 (normal) and 0.045; the
    # concentric ball magnifies the emitter n times and divides its radiance by n^2, so
    # nothing else changes the floor's irradiance. Only the measured error widens it.
    assert 0.955 - lim < ratio < 0.960 + lim


# -- primary sample space: 1e8 mutations stay in [0, 1) ----------------------------------
@pytest.mark.parametrize("n_mut", [pytest.param(10**7, marks=ci), 10**8])
def test_pss_mutations_stay_in_unit_interval(n_mut: int) -> None:
    """Chains of always-accepted Kelemen mutations (p_large 0.3 and 0: small steps only)
    never leave [0, 1), never produce NaN, and the uniform distribution they preserve
    does not drift: after n_mut mutations the marginal histogram is still uniform."""
    n, D = 20_000, 4
    steps = n_mut // n
    # Small steps are where drift would come from; the long run uses only those.
    for p_large in (0.3, 0.0) if n_mut <= 10**7 else (0.0,):
        keys = stream_keys(123, 2, np.arange(n))
        X = np.random.default_rng(5).random((n, D))
        lo, hi, t0 = 1.0, 0.0, time.perf_counter()
        for step in range(steps):
            X, _, _ = propose(X, keys, step, p_large)
            lo, hi = min(lo, float(X.min())), max(hi, float(X.max()))
        assert np.isfinite(X).all()
        assert lo >= 0.0 and hi < 1.0, (lo, hi)
        counts = np.histogram(X.ravel(), bins=32, range=(0, 1))[0]
        expected = X.size / 32
        chi2 = float(np.sum((counts - expected) ** 2 / expected))
        # chi2 with 31 dof: mean 31, P(chi2 > 70) ~ 1e-4 (values within a chain are
        # correlated across steps but the chains are independent).
        assert chi2 < 70, f"p_large {p_large}: marginal drifted (chi2 {chi2:.1f})"
        print(f"p_large {p_large}: {steps * n:.2e} mutations in {time.perf_counter() - t0:.1f}s"
              f", range [{lo:.3g}, {hi!r}], chi2 {chi2:.1f}")  # fmt: skip


# -- bootstrap: one bright path among 1e6 dark ones --------------------------------------
@ci
def test_bootstrap_one_bright_path_among_a_million() -> None:
    """b is the exact mean (checked against math.fsum), the alias table's implied
    probabilities equal the weights' pmf, and chain starts pick the bright path at its
    share (binomial 5 sigma), the dark ones uniformly."""
    n = 1_000_000
    w = np.full(n, 1e-3)
    bright = 777_777
    w[bright] = 1e-3 * n * 0.3 / 0.7  # 30% of the total weight
    part = kernel.BootstrapPart(start=0, weights=w, estimates=w.copy())
    chains = 100_000
    s = kernel.RenderSettings(integrator="pssmlt", chains=chains, bootstrap=n, seed=3)
    scene = compile_scene(_floor_scene([]))
    norm = kernel.finish_bootstrap(scene, s, [part])
    assert norm is not None
    exact = math.fsum(w) / n
    # b's sum is sequential (bincount): its error bound for n positive terms is
    # gamma_{n-1} = (n-1)u/(1-(n-1)u) ~ 1.1e-10 relative; pairwise/fsum would give ~1e-16.
    gamma = (n - 1) * 2.0**-53 / (1 - (n - 1) * 2.0**-53)
    print(f"b relative error vs fsum: {abs(norm.b - exact) / exact:.2e} (bound {gamma:.2e})")
    assert abs(norm.b - exact) <= gamma * exact, (norm.b, exact)
    # the table's own probabilities: P(i) = (prob_i + sum over j aliased to i of 1-prob_j)/n
    table = AliasTable(w)
    implied = table.prob.copy()
    np.add.at(implied, table.alias, 1.0 - table.prob)
    implied /= n
    pmf = w / w.sum()
    rel = float((np.abs(implied - pmf) / pmf).max())
    print(f"alias table: worst relative probability error {rel:.2e}")
    # Vose's loop subtracts from the bright entry's q a million times (error ~n u).
    assert rel < 1e-8
    start = np.asarray(norm.chain_start)
    assert start.min() >= 0 and start.max() < n
    k = int(np.count_nonzero(start == bright))
    p = 0.3
    assert abs(k - p * chains) < 5 * math.sqrt(chains * p * (1 - p)), k
    dark = start[start != bright]
    hist = np.histogram(dark, bins=20, range=(0, n))[0]
    e = dark.size / 20
    assert float(np.sum((hist - e) ** 2 / e)) < 60  # chi2, 19 dof
    # extreme contrast: 1e12 vs 1e-300 weights still sample in range, no NaN
    w2 = np.full(n, 1e-300)
    w2[bright] = 1e12
    t2 = AliasTable(w2)
    idx = t2.sample(np.random.default_rng(1).random(100_000))
    assert idx.min() >= 0 and idx.max() < n and np.all(idx == bright)


# -- 10 000 films merged in random orders --------------------------------------------------
@ci
def test_ten_thousand_films_merge_order() -> None:
    """Merging in canonical (unit) order is bitwise reproducible whatever order results
    arrive in; merging in arrival order differs by at most the float64 bound
    gamma_{n-1} * sum|x| per pixel (Higham), shown against math.fsum."""
    n, rng = 10_000, np.random.default_rng(42)
    # heavy-tailed unit films: most tiny, a few fireflies (1e-8 .. 1e8)
    films = np.exp(rng.normal(0, 6, size=(n, 4, 4, 3))) * (rng.random((n, 1, 1, 1)) < 0.5)
    results = [kernel.UnitResult(film=films[i], counts={"samples": 1.0, "unit": float(i)})
               for i in range(n)]  # fmt: skip
    canonical = kernel.merge_films(results).film
    exact = np.array([math.fsum(v) for v in films.reshape(n, -1).T]).reshape(4, 4, 3)
    bound = (n - 1) * 2.0**-53 / (1 - (n - 1) * 2.0**-53) * np.abs(films).sum(axis=0)
    worst = 0.0
    for _trial in range(5):
        order = rng.permutation(n)
        arrived = [results[i] for i in order]
        again = kernel.merge_films(sorted(arrived, key=lambda r: r.counts["unit"]))
        assert np.array_equal(again.film, canonical)  # canonical order: bitwise
        shuffled = kernel.merge_films(arrived)
        assert shuffled.counts["samples"] == n
        err = np.abs(shuffled.film - exact)
        assert np.all(err <= bound), "order effect above the float64 summation bound"
        worst = max(worst, float((err / np.maximum(np.abs(exact), 1e-300)).max()))
    assert np.all(np.abs(canonical - exact) <= bound)
    print(
        f"worst relative order effect over 5 random orders: {worst:.2e} "
        f"(bound {float((bound / np.abs(exact)).max()):.2e})"
    )


# -- float32 against float64 films ----------------------------------------------------------
@ci
def test_float32_vs_float64_films() -> None:
    """The film accumulates in float64: 2^24 + 1e6 splats into one pixel keep every
    splat (float32 accumulation would stall at 2^24), and the float32 EXR image is the
    float64 film divided by spp to float32 rounding (2^-24 relative)."""
    from mltfarm.services.render.film import Film

    film = Film(2, 1)
    big = 1 << 24
    film.add(np.zeros(1, np.int64), np.full((1, 3), float(big)))
    m = 1_000_000
    film.add(np.zeros(m, np.int64), np.ones((m, 3)))
    assert film.data[0, 0, 0] == big + m  # exact in float64
    acc32 = np.float32(big)
    for _ in range(1000):  # float32 would lose every one of these
        acc32 = np.float32(acc32 + np.float32(1.0))
    assert acc32 == np.float32(big)
    scene = compile_scene(_floor_scene([]))
    s = kernel.RenderSettings(integrator="pt", spp=8, seed=2)
    pl = kernel.plan(scene, s)
    tot = kernel.merge_films([kernel.run_unit(scene, s, u, None) for u in range(pl.n_units)])
    img, _ = kernel.assemble(scene, s, tot, None, pl.n_units)
    assert tot.film.dtype == np.float64 and img.dtype == np.float32
    w, h, _ = s.resolved(scene)
    f64 = tot.film / (tot.counts["samples"] / (w * h))
    np.testing.assert_allclose(img, f64, rtol=2.0**-24, atol=0)
    assert_finite(img, tot.counts, "float32 image")
    # the float32 image loses nothing measurable: its relMSE against float64 is ~1e-15
    assert relmse(img, f64) < 1e-13

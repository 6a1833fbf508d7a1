"""Shared helpers for the Metropolis / BDPT test suites (issue 3).

* Scene variants built in code from the built-in descriptions (scaled geometry,
  scaled radiance, swapped materials), compiled once per process.
* ``render``: the in-process job pipeline (plan, bootstrap, units, merge, assemble),
  cached per (scene, settings) so several tests can share the same runs.
* Statistics: 8 x 8 block means per channel over independent runs (one seed each),
  and Welch's two-sample t test per block with Sidak-corrected or "k sigma" limits.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache

import numpy as np
from mltfarm.services.render import integrators, kernel
from mltfarm.services.render.scene.compile import compile_scene
from mltfarm.services.render.scene.compiled import CompiledScene
from mltfarm.services.render.scene.loader import load_scene
from mltfarm.services.render.scene.model import SceneDescription
from scipy import stats

LUMINANCE = np.array([0.2126, 0.7152, 0.0722])
GRID = 8  # block means on an 8 x 8 grid of blocks


# -- scenes -------------------------------------------------------------------------------
@cache
def description(name: str) -> SceneDescription:
    desc, _ = load_scene(name)
    return desc


def _scale_matrix(m, k: float):
    """k * (linear part and translation) of a 4x4 Mitsuba to_world: S(k) @ m."""
    a = np.array(m, dtype=np.float64)
    a[:3, :] *= k
    return tuple(tuple(float(x) for x in row) for row in a)


def scaled_geometry(desc: SceneDescription, k: float) -> SceneDescription:
    """The scene with every to_world (shapes, camera, spot lights) and point light
    position multiplied by k: the same image, in a world k times larger."""
    shapes = [s.model_copy(update={"to_world": _scale_matrix(s.to_world, k)}) for s in desc.shapes]
    lights = []
    for light in desc.lights:
        if light.type == "point":
            pos = tuple(k * float(x) for x in light.position)
            lights.append(light.model_copy(update={"position": pos}))
        elif light.type == "spot":
            lights.append(light.model_copy(update={"to_world": _scale_matrix(light.to_world, k)}))
        else:
            lights.append(light)
    cam = desc.camera.model_copy(update={"to_world": _scale_matrix(desc.camera.to_world, k)})
    return desc.model_copy(update={"shapes": shapes, "lights": lights, "camera": cam})


def scaled_radiance(desc: SceneDescription, k: float) -> SceneDescription:
    """Every emitter (area emission, point/spot intensity, constant radiance) times k."""

    def mul(rgb):
        return tuple(k * float(c) for c in rgb)

    shapes = [
        s if s.emission is None else s.model_copy(update={"emission": mul(s.emission)})
        for s in desc.shapes
    ]
    lights = []
    for light in desc.lights:
        field = "radiance" if light.type == "constant" else "intensity"
        lights.append(light.model_copy(update={field: mul(getattr(light, field))}))
    return desc.model_copy(update={"shapes": shapes, "lights": lights})


def with_material(desc: SceneDescription, name: str, material) -> SceneDescription:
    mats = dict(desc.materials)
    mats[name] = material
    return desc.model_copy(update={"materials": mats})


SceneFactory = Callable[[], SceneDescription]
_VARIANTS: dict[str, SceneFactory] = {}


def register(key: str, factory: SceneFactory) -> str:
    """Name a scene variant so renders of it can be cached by key."""
    _VARIANTS[key] = factory
    return key


@cache
def scene(key: str) -> CompiledScene:
    """A built-in scene by name, or a variant registered with :func:`register`."""
    if key in _VARIANTS:
        return compile_scene(_VARIANTS[key]())
    return kernel.load_job_scene(key)


# -- rendering ----------------------------------------------------------------------------
@dataclass
class Render:
    img: np.ndarray  # (H, W, 3) float32, as assembled
    meta: dict
    counts: dict[str, float]
    film: np.ndarray  # (H, W, 3) float64 merged unit sums
    norm: kernel.Normalization | None


def settings(integrator: str, **kw) -> kernel.RenderSettings:
    return kernel.RenderSettings(integrator=integrator, **kw)


def run_pipeline(cs: CompiledScene, s: kernel.RenderSettings, unit_order=None) -> Render:
    """The whole job in this process; units run in ``unit_order`` (default: 0..n-1)
    and are merged in canonical order, as the farm does."""
    pl = kernel.plan(cs, s)
    norm = None
    if integrators.traits(s).metropolis:
        parts = [kernel.run_bootstrap(cs, s, a, b) for a, b in pl.bootstrap_ranges]
        norm = kernel.finish_bootstrap(cs, s, parts)
    order = list(range(pl.n_units)) if unit_order is None else list(unit_order)
    results = {u: kernel.run_unit(cs, s, u, norm) for u in order}
    tot = kernel.merge_films([results[u] for u in range(pl.n_units)])
    img, meta = kernel.assemble(cs, s, tot, norm, pl.n_units)
    return Render(img, meta, tot.counts, tot.film, norm)


@cache
def _render_cached(key: str, settings_json: str) -> Render:
    return run_pipeline(scene(key), kernel.RenderSettings(**json.loads(settings_json)))


def render(key: str, integrator: str, **kw) -> Render:
    """Cached render of scene ``key`` (same arguments: the same Render object)."""
    return _render_cached(key, json.dumps({"integrator": integrator, **kw}, sort_keys=True))


def runs(key: str, integrator: str, seeds, **kw) -> np.ndarray:
    """(K, H, W, 3) float64 images of independent runs, one per seed."""
    return np.stack([render(key, integrator, seed=int(sd), **kw).img for sd in seeds]).astype(
        np.float64
    )


# -- statistics ---------------------------------------------------------------------------
def block_means(imgs: np.ndarray, grid: int = GRID) -> np.ndarray:
    """(..., H, W, 3) -> (..., grid, grid, 3) means over a grid of equal blocks."""
    *lead, H, W, C = imgs.shape
    assert H % grid == 0 and W % grid == 0, "image size must be a multiple of the grid"
    x = imgs.reshape(*lead, grid, H // grid, grid, W // grid, C)
    return x.mean(axis=(-4, -2))


def luminance_mean(imgs: np.ndarray) -> np.ndarray:
    """(..., H, W, 3) -> (...,) mean luminance."""
    return (imgs @ LUMINANCE).mean(axis=(-2, -1))


def sidak(alpha: float, m: int) -> float:
    """Per-test level so that m independent tests have family-wise level alpha."""
    return 1.0 - (1.0 - alpha) ** (1.0 / m)


@dataclass
class Comparison:
    z: np.ndarray  # Welch t statistic per cell
    df: np.ndarray  # Welch-Satterthwaite degrees of freedom per cell
    p: np.ndarray  # two-sided p-value per cell
    mean_a: np.ndarray
    mean_b: np.ndarray
    se: np.ndarray  # standard error of the difference

    @property
    def max_abs_z(self) -> float:
        return float(np.max(np.abs(self.z)))

    @property
    def min_p(self) -> float:
        return float(np.min(self.p))

    def worst(self) -> str:
        i = np.unravel_index(int(np.argmin(self.p)), self.p.shape)
        return (
            f"worst cell {tuple(int(j) for j in i)}: a={self.mean_a[i]:.6g} b={self.mean_b[i]:.6g} "
            f"se={self.se[i]:.3g} z={self.z[i]:+.2f} df={self.df[i]:.1f} p={self.p[i]:.2e}"
        )


def welch(a: np.ndarray, b: np.ndarray) -> Comparison:
    """Welch's t test per cell between samples a (Ka, ...) and b (Kb, ...).

    Cells where both samples have zero variance and equal means get z = 0, p = 1
    (e.g. pixels no light reaches); zero variance with different means gets p = 0.
    """
    ka, kb = a.shape[0], b.shape[0]
    ma, mb = a.mean(axis=0), b.mean(axis=0)
    va, vb = a.var(axis=0, ddof=1) / ka, b.var(axis=0, ddof=1) / kb
    se2 = va + vb
    se = np.sqrt(se2)
    diff = ma - mb
    pos = se2 > 0
    z = np.where(pos, diff / np.where(pos, se, 1.0), np.where(diff == 0, 0.0, np.inf))
    num = se2**2
    den = np.where(va > 0, va**2 / (ka - 1), 0.0) + np.where(vb > 0, vb**2 / (kb - 1), 0.0)
    df = np.where(den > 0, num / np.where(den > 0, den, 1.0), float(ka + kb - 2))
    df = np.clip(df, min(ka, kb) - 1, ka + kb - 2)
    p = np.where(
        np.isfinite(z), 2.0 * stats.t.sf(np.abs(np.where(np.isfinite(z), z, 0.0)), df), 0.0
    )
    return Comparison(z, df, p, ma, mb, se)


P_4SIGMA = 2.0 * stats.norm.sf(4.0)  # two-sided tail of a 4 sigma normal deviation


def t_limit(p_two_sided: float, df: np.ndarray) -> np.ndarray:
    """|t| that a Student-t with df degrees of freedom exceeds with probability p."""
    return stats.t.isf(p_two_sided / 2.0, df)


def z_summary(name: str, c: Comparison) -> str:
    return f"{name}: max|z|={c.max_abs_z:.2f} min p={c.min_p:.2e}; {c.worst()}"


def rel(a: float, b: float) -> float:
    return (a - b) / b if b else math.inf


# -- a synthetic target for the chain loop -------------------------------------------------
FAKE_W = 8  # film of FAKE_W x 1 pixels; pixel = floor(x0 * FAKE_W)
FAKE_DARK = 2  # pixel whose region has zero contribution


def fake_target(x: np.ndarray) -> np.ndarray:
    """g(x) = (1 + 4 x0) (1 if x1 < 1/2 else 1/4), zero for x0 in pixel FAKE_DARK."""
    g = (1.0 + 4.0 * x[:, 0]) * np.where(x[:, 1] < 0.5, 1.0, 0.25)
    dark = np.floor(x[:, 0] * FAKE_W) == FAKE_DARK
    return np.where(dark, 0.0, g)


def fake_pixel_integrals() -> np.ndarray:
    """(FAKE_W,) exact integrals of g over each pixel's region of [0, 1)^D."""
    a = np.arange(FAKE_W) / FAKE_W
    b = a + 1.0 / FAKE_W
    out = ((b - a) + 2.0 * (b**2 - a**2)) * (0.5 * 1.0 + 0.5 * 0.25)
    out[FAKE_DARK] = 0.0
    return out


def fake_contribution(ctx, X, depth, max_depth):
    """A contribution function with run_chains' contract: pixel (n, 1), C (n, 1, 3),
    I (n,) and a vertex count; gray splats of luminance g(X)."""
    g = fake_target(X)
    pixel = np.where(g > 0, np.minimum((X[:, 0] * FAKE_W).astype(np.int64), FAKE_W - 1), -1)
    C = g[:, None, None] * np.ones((1, 1, 3))
    return pixel[:, None], C, (C @ LUMINANCE)[:, 0], 0


def run_fake_chains(seed: int, p_large: float = 0.3, n_chains: int = 4096, n_mut: int = 64,
                    D: int = 3, contrib=fake_contribution, **options):  # fmt: skip
    """Run mlt_common.run_chains on the synthetic target, started from an alias-table
    resampling of 16384 bootstrap samples (as the real bootstrap does).

    Returns (film (FAKE_W,) per-pixel luminance * b / mutations, counts); its
    expectation is fake_pixel_integrals().
    """
    from mltfarm.services.render.film import Film
    from mltfarm.services.render.integrators import mlt_common
    from mltfarm.services.render.integrators.pss import stream_keys, uniforms
    from mltfarm.services.render.sampling import AliasTable

    s = kernel.RenderSettings(integrator="pssmlt", seed=seed, p_large=p_large,
                              chains=n_chains, options=options)  # fmt: skip
    n_boot = 16384
    Xb = mlt_common.bootstrap_samples(s, np.arange(n_boot), D, 1)
    w = fake_target(Xb)
    b = float(w.mean())
    u = uniforms(stream_keys(seed, 99, np.arange(1)), 0, n_chains)[0]
    start = AliasTable(w).sample(u).astype(np.int64)
    film = Film(FAKE_W, 1)
    chains = np.arange(n_chains)
    counts = mlt_common.run_chains(None, s, chains, start, np.zeros(n_chains, np.int64), n_mut,
                                   film, contrib, D, 1, b=b)  # fmt: skip
    counts["nonfinite"] += film.nonfinite
    lum = film.data[0] @ LUMINANCE
    return lum * b / counts["mutations"], counts


# -- comparisons used by several suites ------------------------------------------------------
@dataclass
class Agreement:
    mean: Comparison  # image mean luminance
    blocks: Comparison  # 8 x 8 block means, per channel
    rel_mean: float  # (mean_test - mean_ref) / mean_ref

    @property
    def rel_se(self) -> float:
        """Standard error of rel_mean (from the runs of both sides)."""
        return float(self.mean.se.item() / self.mean.mean_b.item())

    def summary(self, name: str) -> str:
        return (
            f"{name}: mean {self.mean.mean_a.item():.6g} vs ref {self.mean.mean_b.item():.6g} "
            f"(rel {self.rel_mean * 100:+.3f}% +- {self.rel_se * 100:.3f}%, "
            f"z={self.mean.z.item():+.2f}); blocks "
            f"max|z|={self.blocks.max_abs_z:.2f} min p={self.blocks.min_p:.2e}; "
            f"{self.blocks.worst()}"
        )


def agreement(test: np.ndarray, ref: np.ndarray) -> Agreement:
    """Compare independent runs test (K, H, W, 3) with ref (K', H, W, 3)."""
    m = welch(luminance_mean(test)[:, None], luminance_mean(ref)[:, None])
    blocks = welch(block_means(test), block_means(ref))
    return Agreement(m, blocks, rel(float(m.mean_a.item()), float(m.mean_b.item())))


def pixel_blocks(imgs: np.ndarray, block: int) -> np.ndarray:
    """(..., H, W, 3) -> (..., H/block, W/block, 3) means over block x block pixels
    (the Mitsuba references' blocks, tests/reference/README.md)."""
    *lead, H, W, C = imgs.shape
    x = imgs.reshape(*lead, H // block, block, W // block, block, C)
    return x.mean(axis=(-4, -2))


def reference_agreement(test: np.ndarray, ref) -> Agreement:
    """Compare independent runs test (K, H, W, 3) with a Mitsuba reference
    (reference_tools.Reference: its passes' image means and block means), both sides'
    errors measured from their own spread."""
    m = welch(luminance_mean(test)[:, None], (ref.pass_means @ LUMINANCE)[:, None])
    blocks = welch(pixel_blocks(test, ref.block), ref.pass_blocks)
    return Agreement(m, blocks, rel(float(m.mean_a.item()), float(m.mean_b.item())))


def assert_sidak(ag: Agreement, alpha: float = 0.01) -> None:
    """Every cell (image mean + 8x8x3 blocks) passes at a Sidak-corrected level."""
    level = sidak(alpha, 1 + ag.blocks.p.size)
    assert ag.mean.min_p > level, f"image mean: p={ag.mean.min_p:.2e} < {level:.2e}"
    assert ag.blocks.min_p > level, f"{ag.blocks.worst()} (level {level:.2e})"


def assert_k_sigma(c: Comparison, p_tail: float = P_4SIGMA) -> None:
    """|t| below the Student-t quantile with the tail of a 4-sigma normal deviation
    (sigma estimated from a handful of runs: a plain |z| < 4 would be too strict)."""
    lim = t_limit(p_tail, c.df)
    bad = np.abs(c.z) >= lim
    assert not np.any(bad), f"{int(bad.sum())} cells beyond 4 sigma; {c.worst()}"


# -- farm-style workers (top level, so a spawned process can import them) --------------------
def mp_bootstrap(key: str, settings_dict: dict, a: int, b: int) -> bytes:
    s = kernel.RenderSettings.from_dict(settings_dict)
    return kernel.run_bootstrap(scene(key), s, a, b).to_bytes()


def mp_unit(key: str, settings_dict: dict, unit: int, norm_bytes: bytes | None) -> bytes:
    s = kernel.RenderSettings.from_dict(settings_dict)
    norm = None if norm_bytes is None else kernel.Normalization.from_bytes(norm_bytes)
    return kernel.run_unit(scene(key), s, unit, norm).to_bytes()


def farm_render(pool, key: str, s: kernel.RenderSettings, pl: kernel.Plan):
    """What the farm does, on ``pool``'s worker processes and as bytes: the bootstrap
    parts and then the units, each submitted in reverse order, reduced in unit order.
    Returns (norm, merged UnitResult, image, metadata)."""
    cs, sd = scene(key), s.to_dict()
    boot = [pool.submit(mp_bootstrap, key, sd, a, b) for a, b in reversed(pl.bootstrap_ranges)]
    parts = [kernel.BootstrapPart.from_bytes(f.result()) for f in boot]
    norm = kernel.finish_bootstrap(cs, s, parts)
    futs = {u: pool.submit(mp_unit, key, sd, u, norm.to_bytes())
            for u in reversed(range(pl.n_units))}  # fmt: skip
    tot = kernel.merge_films([kernel.UnitResult.from_bytes(futs[u].result())
                              for u in range(pl.n_units)])  # fmt: skip
    img, meta = kernel.assemble(cs, s, tot, norm, pl.n_units)
    return norm, tot, img, meta

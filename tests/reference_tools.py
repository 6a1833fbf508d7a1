"""Helpers for the issue-2 correctness tests: rendering replicas in-process, block
statistics, and comparisons of our renders with analytic images and Mitsuba references.

Statistics used throughout:

* An *independent replica* is one render with its own seed. ``K`` replicas give a sample
  mean and a measured standard error ``s / sqrt(K)`` with ``K - 1`` degrees of freedom.
* Two independent means (ours, reference) are compared with Welch's t statistic
  ``z = (a - b) / sqrt(se_a^2 + se_b^2)`` whose degrees of freedom follow from the
  Welch-Satterthwaite formula. Each z is turned into a two-sided p-value with the t
  distribution of that many dof and into an equivalent normal score (``z_normal``), so
  that the sum of squared normal scores over independent blocks is a chi-square.
* Many z-scores are tested together with a Sidak-corrected level: the family of
  ``m`` tests fails with probability ``alpha`` when everything is right.
* Pixels without any Monte Carlo noise (e.g. camera rays that escape to a constant
  environment) have a measured error of 0 in both renders, so any float difference
  would give |z| = inf. :func:`welch` therefore adds a float-precision floor of
  ``rel_floor * max(|a|, |b|)`` (default 1e-5, i.e. ~100 float32 ulps) in quadrature.
  Mitsuba 3.9.1 (llvm_ad_rgb), for one, accumulates its film in float32: a sky pixel
  of a constant emitter of radiance 0.15 reads 0.15 exactly at 1 spp but 0.15000103 in
  the 32 x 1024 spp reference (7e-6 relative). The floor is 1000x below the 1 % mean
  tolerance, so it cannot hide a real difference.

Pure numpy + scipy; the render helpers go through ``mltfarm.services.render.kernel``
exactly as a farm would (plan, run_unit, merge_films in unit order, assemble).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import stats

REFERENCE_DIR = Path(__file__).resolve().parent / "reference"
LUMINANCE = np.array([0.2126, 0.7152, 0.0722])


# -- rendering ----------------------------------------------------------------------------
def render(
    scene,
    integrator: str = "pt",
    spp: int = 16,
    seed: int = 0,
    width: int | None = None,
    height: int | None = None,
    max_depth: int | None = None,
    order: list[int] | None = None,
) -> np.ndarray:
    """One render as a farm would do it: (H, W, 3) float32.

    ``scene`` is a CompiledScene or anything ``kernel.load_job_scene`` accepts.
    ``order`` runs the units in that order (a permutation of the plan's units), as
    out-of-order workers would; the films are always merged in canonical unit order.
    """
    from mltfarm.services.render import kernel

    if not hasattr(scene, "content_hash"):
        scene = kernel.load_job_scene(scene)
    s = kernel.RenderSettings(integrator=integrator, spp=spp, seed=seed, width=width,
                              height=height, max_depth=max_depth)  # fmt: skip
    pl = kernel.plan(scene, s)
    units = list(range(pl.n_units)) if order is None else list(order)
    assert sorted(units) == list(range(pl.n_units)), "order must be a permutation of the units"
    done = {u: kernel.run_unit(scene, s, u, None) for u in units}
    tot = kernel.merge_films([done[u] for u in range(pl.n_units)])
    img, _ = kernel.assemble(scene, s, tot, None, pl.n_units)
    return img


def n_units(scene, integrator: str, spp: int, width: int, height: int) -> int:
    from mltfarm.services.render import kernel

    s = kernel.RenderSettings(integrator=integrator, spp=spp, width=width, height=height)
    return kernel.plan(scene, s).n_units


def replicas(scene, integrator: str, spp: int, seeds, **kw) -> np.ndarray:
    """(K, H, W, 3) float64: one independent render per seed."""
    return np.stack([render(scene, integrator, spp, int(s), **kw) for s in seeds]).astype(
        np.float64
    )


def render_bytes_job(args: tuple) -> bytes:
    """Picklable entry point for multiprocessing: render and return the float32 bytes.

    args = (scene source (str path or builtin name), integrator, spp, seed, width,
    height, max_depth, order).
    """
    source, integrator, spp, seed, width, height, max_depth, order = args
    img = render(str(source), integrator, spp, seed, width, height, max_depth, order)
    assert img.dtype == np.float32
    return img.tobytes()


# -- block statistics ---------------------------------------------------------------------
def block_means(img: np.ndarray, block: int = 8) -> np.ndarray:
    """Means over block x block pixel tiles: (..., H, W, C) -> (..., H/b, W/b, C)."""
    *lead, h, w, c = img.shape
    if h % block or w % block:
        raise ValueError(f"image {w}x{h} is not a multiple of the {block}-pixel block")
    x = np.asarray(img, dtype=np.float64).reshape(*lead, h // block, block, w // block, block, c)
    return x.mean(axis=(-4, -2))


@dataclass
class MeanSE:
    """Mean, standard error and degrees of freedom of independent replicas."""

    mean: np.ndarray
    se: np.ndarray
    dof: float

    @staticmethod
    def of(reps: np.ndarray) -> MeanSE:
        """Over axis 0 of (K, ...) replicas."""
        reps = np.asarray(reps, dtype=np.float64)
        k = reps.shape[0]
        if k < 2:
            raise ValueError("need at least two replicas to measure a standard error")
        return MeanSE(reps.mean(axis=0), reps.std(axis=0, ddof=1) / math.sqrt(k), k - 1.0)


def welch(a: MeanSE, b: MeanSE, rel_floor: float = 1e-5) -> tuple[np.ndarray, np.ndarray]:
    """Welch's statistic and Welch-Satterthwaite dof for a - b (elementwise), with a
    float-precision floor ``rel_floor * max(|a|, |b|)`` on the standard error (its
    variance counts as known exactly: it adds no dof term)."""
    va, vb = a.se**2, b.se**2
    vf = (rel_floor * np.maximum(np.abs(a.mean), np.abs(b.mean))) ** 2
    var = va + vb + vf
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(var > 0, (a.mean - b.mean) / np.sqrt(var), 0.0)
        dof = np.where(va + vb > 0, var**2 / (va**2 / a.dof + vb**2 / b.dof), np.inf)
    z = np.where((var == 0) & (a.mean != b.mean), np.inf, z)
    return z, np.nan_to_num(dof, nan=np.inf, posinf=np.inf)


def sidak(alpha: float, m: int) -> float:
    return 1.0 - (1.0 - alpha) ** (1.0 / m)


@dataclass
class Comparison:
    """Result of :func:`compare`: everything a test asserts and reports."""

    z: np.ndarray  # Welch statistics
    p: np.ndarray  # two-sided p-values (t distribution with Welch dof)
    z_normal: np.ndarray  # equivalent standard-normal scores
    dof: np.ndarray
    max_abs_z: float
    min_p: float
    level: float  # Sidak-corrected per-test level
    threshold: float  # |z| threshold at the smallest dof (for reporting)
    chi2: float  # sum of z_normal^2 over the chi2 elements
    chi2_dof: int
    chi2_p: float

    def summary(self) -> str:
        return (
            f"max|z| = {self.max_abs_z:.2f} (Sidak threshold {self.threshold:.2f} at dof "
            f"{float(np.min(self.dof)):.0f}), min p = {self.min_p:.3g} vs level "
            f"{self.level:.3g}; chi2 = {self.chi2:.1f} / {self.chi2_dof} dof, "
            f"p = {self.chi2_p:.3g}"
        )


def compare(
    a: MeanSE, b: MeanSE, alpha: float = 0.01, chi2_mask: np.ndarray | None = None
) -> Comparison:
    """z-score a against b elementwise; Sidak over all elements, chi2 over ``chi2_mask``
    (default: all) — pass a mask selecting statistically independent elements."""
    z, dof = welch(a, b)
    p = 2.0 * stats.t.sf(np.abs(z), np.maximum(dof, 1.0))
    z_normal = np.where(np.isfinite(z), -stats.norm.ppf(np.clip(p / 2, 1e-300, 0.5)), np.inf)
    z_normal = np.copysign(z_normal, z)
    m = int(z.size)
    level = sidak(alpha, m)
    thr = float(stats.t.isf(level / 2, max(float(np.min(dof)), 1.0)))
    sel = np.ones(z.shape, bool) if chi2_mask is None else chi2_mask
    c2 = float(np.sum(z_normal[sel] ** 2))
    k = int(np.count_nonzero(sel))
    return Comparison(z, p, z_normal, dof, float(np.max(np.abs(z))), float(np.min(p)), level,
                      thr, c2, k, float(stats.chi2.sf(c2, k)))  # fmt: skip


def luminance(img: np.ndarray) -> np.ndarray:
    return np.asarray(img, dtype=np.float64) @ LUMINANCE


# -- references ---------------------------------------------------------------------------
@dataclass
class Reference:
    """A checked-in Mitsuba reference: the mean image and per-pass block means."""

    name: str
    image: np.ndarray  # (H, W, 3) float32 mean over all passes
    pass_blocks: np.ndarray  # (P, H/8, W/8, 3) float64 block means of each pass
    pass_means: np.ndarray  # (P, 3) float64 image mean of each pass
    block: int
    meta: dict

    @property
    def blocks(self) -> MeanSE:
        return MeanSE.of(self.pass_blocks)

    @property
    def mean(self) -> MeanSE:
        return MeanSE.of(self.pass_means)


def load_reference(name: str, directory: Path = REFERENCE_DIR) -> Reference:
    from mltfarm.services.render.imageio import read_exr

    img, _ = read_exr(directory / f"{name}.exr")
    with np.load(directory / f"{name}_blocks.npz", allow_pickle=False) as z:
        blocks = z["pass_blocks"].astype(np.float64)
        means = z["pass_means"].astype(np.float64)
        meta = {k: z[k].item() for k in z.files if z[k].ndim == 0}
    return Reference(name, img[..., :3], blocks, means, int(meta.get("block", 8)), meta)


# -- our integrators against a reference --------------------------------------------------
@dataclass
class MitsubaCheck:
    """What :func:`check_against_mitsuba` measured (for the assertions and reports)."""

    rel: np.ndarray  # (3,) ours / Mitsuba - 1, image mean per channel
    rel_se: float  # largest standard error of rel over the channels (both sides' errors)
    mean: Comparison  # image mean per channel
    blocks: Comparison  # 8x8 blocks, every channel
    lum: Comparison  # 8x8 blocks, luminance (for the chi-square)

    def line(self) -> str:
        b, lum = self.blocks, self.lum
        return (f"mean rel {np.array2string(self.rel * 100, precision=2)} % "
                f"(+- {self.rel_se * 100:.2f} %), mean max|z| {self.mean.max_abs_z:.2f}, "
                f"blocks max|z| {b.max_abs_z:.2f} (limit {b.threshold:.2f}), "
                f"lum chi2 {lum.chi2:.0f}/{lum.chi2_dof} p {lum.chi2_p:.2g}")  # fmt: skip


def our_replicas(name: str, integrator: str, seeds, spp: int = 0,
                 mlt_kw: dict | None = None) -> np.ndarray:  # fmt: skip
    """(K, H, W, 3) float64: our renders of tests/reference/<name>.xml, one per seed;
    the MLT family (``mlt_kw``: mpp, chains, bootstrap) through the whole bootstrap ->
    chains -> assemble pipeline."""
    from mltfarm.services.render import kernel

    if mlt_kw is None:
        return replicas(kernel.load_job_scene(REFERENCE_DIR / f"{name}.xml"), integrator, spp,
                        seeds)  # fmt: skip
    import mlt_helpers as mh

    return mh.runs(str(REFERENCE_DIR / f"{name}.xml"), integrator, seeds, **mlt_kw)


def check_against_mitsuba(name: str, integrator: str, spp: int, n_seeds: int, seed0: int,
                          mlt_kw: dict | None = None, alpha: float = 0.01,
                          mean_tol: float | None = 0.01,
                          chi2_level: float = 1e-3) -> MitsubaCheck:  # fmt: skip
    """Our ``integrator`` on reference scene ``name`` over ``n_seeds`` seeds against the
    checked-in Mitsuba passes, both sides' standard errors measured (the Welch tests of
    :func:`compare`):

    * the image mean per channel at a Sidak level ``alpha`` over the 3 channels, and
      within ``mean_tol`` of Mitsuba's (if given: then the runs must resolve it, with a
      standard error below ``mean_tol / 2`` in every channel, or the test says so and
      fails);
    * every 8x8 block and channel at a family-wise level ``alpha`` (Sidak);
    * the chi-square of the luminance block z-scores: p > ``chi2_level``.
    """
    ref = load_reference(name)
    seeds = range(seed0, seed0 + n_seeds)
    cpu = time.process_time()
    reps = our_replicas(name, integrator, seeds, spp, mlt_kw)  # (K, H, W, 3)
    cpu = time.process_time() - cpu
    assert reps.shape[1:3] == ref.image.shape[:2]
    ours_mean = MeanSE.of(reps.mean(axis=(1, 2)))
    m = compare(ours_mean, ref.mean, alpha)
    # per channel, as the tolerance applies (the MLT family's colour balance is noisier
    # than its luminance, which is b)
    rel_se = float(np.max(np.hypot(ours_mean.se, ref.mean.se) / ref.mean.mean))
    ours_blocks = block_means(reps, ref.block)
    blocks = compare(MeanSE.of(ours_blocks), ref.blocks, alpha)
    lum = compare(MeanSE.of(luminance(ours_blocks)), MeanSE.of(luminance(ref.pass_blocks)),
                  alpha)  # fmt: skip
    res = MitsubaCheck(ours_mean.mean / ref.mean.mean - 1, rel_se, m, blocks, lum)
    budget = f"{spp} spp" if mlt_kw is None else str(mlt_kw)
    extra = "" if mlt_kw is None else "\n  " + _chain_report(name, integrator, seed0, mlt_kw)
    print(f"\n{name} {integrator} ({n_seeds} seeds x {budget} vs Mitsuba "
          f"{ref.meta.get('mitsuba_version')} {ref.meta.get('passes')} x "
          f"{ref.meta.get('spp_per_pass')} spp)\n"
          f"  mean ours {ours_mean.mean} +- {ours_mean.se}\n"
          f"  mean ref  {ref.mean.mean} +- {ref.mean.se}\n"
          f"  rel. diff {res.rel}, z {m.z}, p {m.p}\n"
          f"  blocks (all channels): {blocks.summary()}; worst block (row, col, ch) "
          f"{np.unravel_index(np.argmax(np.abs(blocks.z)), blocks.z.shape)}\n"
          f"  blocks (luminance):    {lum.summary()}{extra}\n"
          f"  {res.line()}; our renders {cpu:.1f} CPU-s")  # fmt: skip
    assert np.all(np.isfinite(reps)), "non-finite pixels in our renders"
    # the stored mean image is the mean of the stored passes
    np.testing.assert_allclose(ref.image.mean(axis=(0, 1)), ref.mean.mean, rtol=1e-5)
    if mean_tol is not None:
        # a tolerance on the mean only means something if the runs resolve it
        assert rel_se < mean_tol / 2, f"runs too noisy for a {mean_tol:.0%} test: {res.line()}"
        assert np.all(np.abs(res.rel) < mean_tol), f"image mean differs by {res.rel}"
    assert m.min_p > sidak(alpha, 3), f"image mean: z = {m.z}; {res.line()}"
    assert blocks.min_p > blocks.level, blocks.summary()
    assert lum.chi2_p > chi2_level, lum.summary()
    return res


def _chain_report(name: str, integrator: str, seed: int, mlt_kw: dict) -> str:
    """b's own relative standard error and the acceptance rate of one MLT run (cached:
    the run is one of the replicas)."""
    import mlt_helpers as mh

    r = mh.render(str(REFERENCE_DIR / f"{name}.xml"), integrator, seed=seed, **mlt_kw)
    return (f"b = {r.norm.b:.6g} (relative standard error {r.norm.b_se / r.norm.b:.2%} per "
            f"run), acceptance {r.counts['accepted'] / r.counts['mutations']:.3f}")  # fmt: skip

"""Every integrator against Mitsuba 3 on three scenes (issue 17).

pt, bdpt, pssmlt, mmlt and mlt each render, over independent seeds, the checked-in
reference scenes (tests/reference/README.md; Mitsuba 3 ``path``, 32 passes):

* ``box_diffuse``: diffuse walls and cube, an area light and a point light;
* ``glass_mirror``: a closed box lit by a small area light, a mirror cube and a glass
  sphere (views through glass, the caustic under it, both seen in the mirror);
* ``rough_area``: GGX and Beckmann conductors and a GGX glossy panel on diffuse walls,
  an area light and a point light (no environment, so the bidirectional integrators
  run it too).

Each case is judged by ``reference_tools.check_against_mitsuba``: the image mean per
channel and every 8x8 block and channel by Welch tests whose sigma is measured on both
sides (our seeds, Mitsuba's passes), Sidak-corrected to a family-wise ``ALPHA`` per
case, and the chi-square of the luminance block z-scores. ``ALPHA`` is 1e-3 because the
table has 15 cases: at 0.01 a correct renderer would fail some CI run one time in four.

``TABLE`` holds every case's budget, one row per case: ``ci`` (CI runs it; cheap rows
also run in the default suite) and ``long`` (``slow``: more seeds and samples, with the
image mean within 1 % of Mitsuba's in every channel, which needs runs that resolve
1 %). Retune the budgets there when the integrators get faster; each row's comment
says what its ci budget cost when it was set, so that the sum stays near 10 minutes.
The MLT family's image mean is b's (every mutation splats luminance weight 1), and b
is its noisiest number, with heavy tails where caustics carry the light: per run at
100k bootstrap samples, 0.3 % (box_diffuse) but about 2.4 % (glass_mirror) for mlt
and mmlt, which share their bootstrap; pssmlt's is 2-3x smaller at a 3x higher cost.
So the ci rows of the MLT family (and of bdpt) test the mean by its z only, and only
the long rows also within 1 %.

This table replaced test_mlt_glass.py's cases (issue 16) and test_reference_mitsuba's
box_diffuse pt/bdpt and MLT-family cases; test_reference_mitsuba keeps the other
scenes (``specular``, ``rough``: an environment and a spot caustic that only PT can
be compared on) and the pointwise checks of Mitsuba's plugins. Run with ``-s`` for the
numbers.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import pytest
from reference_tools import (
    REFERENCE_DIR,
    MeanSE,
    block_means,
    check_against_mitsuba,
    compare,
    load_reference,
    sidak,
)

ALPHA = 1e-3
CHI2_LEVEL = 1e-4


@dataclass(frozen=True)
class Budget:
    """One run of a case: ``seeds`` independent renders, each of ``spp`` samples per
    pixel (pt, bdpt) or of ``mpp`` mutations per pixel on ``chains`` chains after a
    ``bootstrap`` of that many samples (the MLT family)."""

    seeds: int
    spp: int = 0
    mpp: int = 0
    chains: int = 0
    bootstrap: int = 0
    mean_tol: float | None = None  # image mean within this of Mitsuba's (None: z only)

    def mlt_kw(self) -> dict | None:
        if not self.mpp:
            return None
        return dict(mpp=self.mpp, chains=self.chains, bootstrap=self.bootstrap)


@dataclass(frozen=True)
class Case:
    scene: str
    integrator: str
    ci: Budget
    long: Budget
    default_suite: bool = False  # the ci budget is cheap enough for every `make test`
    xfail: str | None = None  # a measured discrepancy: strict xfail with this reason


def pt(seeds: int, spp: int, tol: float | None = None) -> Budget:
    return Budget(seeds, spp=spp, mean_tol=tol)


def mc(seeds: int, mpp: int, chains: int, bootstrap: int, tol: float | None = None) -> Budget:
    return Budget(seeds, mpp=mpp, chains=chains, bootstrap=bootstrap, mean_tol=tol)


# The comment of each row: CPU-s of its ci renders, measured 2026-12-21 in one pytest
# process (bdpt and the chains in numba lane kernels, the bootstraps not yet); 409 CPU-s
# in all, 17 min wall on the 2-core machine shared at load 7-9.
# fmt: off
TABLE = [  # scene, integrator, ci budget, long (slow) budget, default suite
    Case("box_diffuse", "pt", pt(16, 8, 0.01), pt(64, 32, 0.01), True),      # 1
    Case("glass_mirror", "pt", pt(16, 32, 0.01), pt(64, 64, 0.01), True),    # 6
    Case("rough_area", "pt", pt(16, 16, 0.01), pt(64, 32, 0.01), True),      # 1.4
    Case("box_diffuse", "bdpt", pt(12, 2), pt(48, 4, 0.01)),                 # 10
    # 8 spp: at 12 x 2 spp the caustic under the sphere, carried by rare bright paths,
    # was missed by every seed of one set (block (2, 4) 7 % dark at z -9.3 with the small
    # spread of runs that all lack it; 24 seeds gave z -2.0, numpy uniforms z -0.3, and the
    # per-strategy contributions equal the numpy bdpt's for the same uniforms)
    Case("glass_mirror", "bdpt", pt(12, 8), pt(48, 8, 0.01)),                # 5
    Case("rough_area", "bdpt", pt(12, 4), pt(32, 4, 0.01)),                  # 7
    Case("box_diffuse", "pssmlt", mc(8, 8, 512, 20_000),
         mc(12, 16, 512, 100_000, 0.01)),                                    # 42
    Case("glass_mirror", "pssmlt", mc(8, 4, 512, 30_000),
         mc(12, 16, 512, 100_000, 0.01)),                                    # 53
    Case("rough_area", "pssmlt", mc(8, 8, 512, 30_000),
         mc(12, 16, 512, 100_000, 0.01)),                                    # 27
    Case("box_diffuse", "mmlt", mc(12, 16, 1024, 50_000),
         mc(12, 32, 1024, 200_000, 0.01)),                                   # 13
    Case("glass_mirror", "mmlt", mc(16, 8, 1024, 100_000),
         mc(16, 32, 1024, 400_000, 0.01)),                                   # 55
    Case("rough_area", "mmlt", mc(16, 8, 1024, 100_000),
         mc(16, 32, 1024, 400_000, 0.01)),                                   # 29
    Case("box_diffuse", "mlt", mc(12, 16, 512, 50_000),
         mc(12, 32, 512, 200_000, 0.01)),                                    # 39
    Case("glass_mirror", "mlt", mc(16, 8, 512, 100_000),
         mc(16, 32, 512, 400_000, 0.01)),                                    # 81
    Case("rough_area", "mlt", mc(16, 8, 512, 100_000),
         mc(16, 32, 512, 400_000, 0.01)),                                    # 33
]
# fmt: on
SEED0 = {"ci": 5000, "long": 6000}  # the two budgets use disjoint seeds
SCENES = sorted({c.scene for c in TABLE})


def _params(which: str) -> list:
    out = []
    for c in TABLE:
        marks = []
        if which == "ci" and not c.default_suite:
            marks += [pytest.mark.slow, pytest.mark.ci]
        if c.xfail:
            marks.append(pytest.mark.xfail(reason=c.xfail, strict=True, raises=AssertionError))
        out.append(pytest.param(c, id=f"{c.scene}-{c.integrator}", marks=marks))
    return out


def check(case: Case, which: str) -> None:
    b: Budget = getattr(case, which)
    check_against_mitsuba(case.scene, case.integrator, b.spp, b.seeds, SEED0[which],
                          mlt_kw=b.mlt_kw(), alpha=ALPHA, mean_tol=b.mean_tol,
                          chi2_level=CHI2_LEVEL)  # fmt: skip


@pytest.mark.parametrize("case", _params("ci"))
def test_integrator_matches_mitsuba(case: Case) -> None:
    check(case, "ci")


@pytest.mark.slow
@pytest.mark.parametrize("case", _params("long"))
def test_integrator_matches_mitsuba_long(case: Case) -> None:
    check(case, "long")


# -- the references are what Mitsuba renders of the checked-in XML -------------------------
@pytest.fixture
def mi_llvm():  # type: ignore[no-untyped-def]
    """Mitsuba with the references' variant, llvm_ad_rgb (libLLVM); without Mitsuba or
    libLLVM the test skips, except under CI=true, where it fails. The variant is global:
    the previous one is restored (the pointwise tests use scalar_rgb)."""
    ci = os.environ.get("CI") == "true"
    mi = __import__("mitsuba") if ci else pytest.importorskip("mitsuba")
    previous = mi.variant()
    try:
        mi.set_variant("llvm_ad_rgb")
        float(np.array(mi.Float(1.0) + 1.0)[0])  # runs a kernel: libLLVM is there
    except Exception as e:  # noqa: BLE001 - whatever drjit raises without libLLVM
        (pytest.fail if ci else pytest.skip)(f"Mitsuba's llvm_ad_rgb does not run: {e}")
    yield mi
    if previous:
        mi.set_variant(previous)


FRESH_PASSES, FRESH_SPP = 8, 64


@pytest.mark.mitsuba
@pytest.mark.parametrize("name", SCENES)
def test_reference_is_current(mi_llvm, name: str) -> None:  # type: ignore[no-untyped-def]
    """Fresh Mitsuba passes of tests/reference/<name>.xml (seeds beyond the stored
    ones) agree with the stored passes: image mean and blocks at a family-wise 1e-3.
    Catches a scene edited without rerunning scripts/make_references.py, and a Mitsuba
    upgrade that changes the images."""
    mi = mi_llvm
    ref = load_reference(name)
    scene = mi.load_file(str(REFERENCE_DIR / f"{name}.xml"), spp=FRESH_SPP)
    seeds = range(10_000, 10_000 + FRESH_PASSES)
    imgs = np.stack([np.array(mi.render(scene, seed=s, spp=FRESH_SPP), dtype=np.float64)
                     [..., :3] for s in seeds])  # fmt: skip
    assert imgs.shape[1:] == ref.image.shape
    m = compare(MeanSE.of(imgs.mean(axis=(1, 2))), ref.mean, ALPHA)
    blocks = compare(MeanSE.of(block_means(imgs, ref.block)), ref.blocks, ALPHA)
    print(f"\n{name}: {FRESH_PASSES} fresh passes of {FRESH_SPP} spp vs the stored ones: mean "
          f"z {m.z}; blocks {blocks.summary()}")  # fmt: skip
    assert m.min_p > sidak(ALPHA, 3), f"image mean: z = {m.z}"
    assert blocks.min_p > blocks.level, blocks.summary()

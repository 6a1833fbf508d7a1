"""The MLT family through glass against Mitsuba 3 (issue 16).

``glass_mirror`` (tests/reference/README.md): a closed diffuse box lit only by a small
area light, a rotated mirror cube and a smooth-shaded glass sphere; views through the
glass, the lamp's caustic under it, both seen in the mirror. mlt, mmlt and pssmlt run
the whole pipeline (bootstrap, chains, assemble) over independent seeds and are
compared, as check_mlt does, with sigma measured on both sides: the Mitsuba reference's
32 passes, our runs' spread. Every 8x8-pixel block (the reference's) and the image
mean must lie within the t quantile of a 4-sigma normal tail
(mlt_helpers.assert_k_sigma); the long version also asks for the image mean within
1 % of Mitsuba's, which needs runs that resolve 1 %.

The image mean is b's (every mutation splats luminance weight 1), and b is the noisiest
number here: its relative standard error per run is 1.9-2.3 % at 100k bootstrap samples
for mlt and mmlt (shared bootstrap), so a 1 % test needs about 400k samples and 12 runs.
The measure itself is checked path by path in test_mlt_measure.py.
"""

from __future__ import annotations

import mlt_helpers as mh
import numpy as np
import pytest
from reference_tools import REFERENCE_DIR, load_reference

CI = pytest.mark.ci
SCENE = str(REFERENCE_DIR / "glass_mirror.xml")
CHAINS = {"mlt": 512, "mmlt": 1024, "pssmlt": 512}


def check_glass(integrator: str, mpp: int, bootstrap: int, seeds: range,
                mean_tol: float | None) -> mh.Agreement:  # fmt: skip
    ref = load_reference("glass_mirror")
    kw = dict(mpp=mpp, chains=CHAINS[integrator], bootstrap=bootstrap)
    test = mh.runs(SCENE, integrator, seeds, **kw)
    ag = mh.reference_agreement(test, ref)
    r = mh.render(SCENE, integrator, seed=seeds[0], **kw)
    b_rel_se = r.norm.b_se / r.norm.b
    print("\n" + ag.summary(f"{integrator} vs Mitsuba on glass_mirror, {len(seeds)} runs {kw}"))
    print(f"   b={r.norm.b:.6g} (relative standard error {b_rel_se:.2%} per run), "
          f"acceptance={r.counts['accepted'] / r.counts['mutations']:.3f}")  # fmt: skip
    assert np.all(np.isfinite(test))
    if mean_tol is not None:
        # The 1 % criterion only means something if the runs resolve 1 %.
        assert ag.rel_se < mean_tol / 2, f"runs too noisy for a {mean_tol:.0%} test"
        assert abs(ag.rel_mean) < mean_tol, ag.summary(integrator)
    mh.assert_k_sigma(ag.mean)
    mh.assert_k_sigma(ag.blocks)
    return ag


# Bounded: CPU about 60 s (mlt), 40 s (mmlt), 220 s (pssmlt, every strategy per
# mutation). The mean is tested at 4 sigma only: 6 runs of 50k bootstrap samples know
# it to 1.4 % (mlt, mmlt: b's error) and 0.4 % (pssmlt). Measured: mlt +0.15 % blocks
# max|z| 9.5 (df 5, limit ~12: block (1, 2) red, see /work/notes/issue-16.md), mmlt
# +0.15 % max|z| 2.3, pssmlt +0.01 % max|z| 3.9.
@pytest.mark.slow
@CI
@pytest.mark.parametrize("integrator", ["mlt", "mmlt", "pssmlt"])
def test_mlt_family_through_glass(integrator: str) -> None:
    check_glass(integrator, mpp=16, bootstrap=50_000, seeds=range(300, 306), mean_tol=None)


@pytest.mark.slow
@pytest.mark.parametrize("integrator", ["mlt", "mmlt", "pssmlt"])
def test_mlt_family_through_glass_long(integrator: str) -> None:
    check_glass(integrator, mpp=32, bootstrap=400_000, seeds=range(400, 412), mean_tol=0.01)

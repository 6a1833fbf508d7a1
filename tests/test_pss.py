"""Primary sample space (services/render/integrators/pss.py): the Kelemen mutation.

* The small step's |dx| has Kelemen's density: |dx| = s2 exp(-log(s2/s1) v) with v
  uniform, i.e. log|dx| uniform on [log s1, log s2] (pdf 1 / (a log(s2/s1)) on
  [s1, s2]); KS and chi-square tests on the steps ``propose`` actually takes.
* The proposal is symmetric on the torus: the step does not depend on x, its sign is
  fair, and u <-> u + 1/2 (sign flip, same v) maps x -> y to y -> x exactly.
* Large steps happen with probability p_large and draw fresh uniforms.
* States stay in [0, 1) over long runs (1e6 lane-steps here, 1e8 in the stress suite),
  and wrap01 never returns 1.0, even for the inputs where x - floor(x) rounds to 1.

Statistical tests use fixed seeds and an overall 1e-3 level, Sidak-corrected over the
tests of this module.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from mltfarm.services.render.integrators import pss
from scipy import stats

S1, S2 = 1.0 / 1024.0, 1.0 / 64.0
N_STAT_TESTS = 12
LEVEL = 1.0 - (1.0 - 1e-3) ** (1.0 / N_STAT_TESTS)  # Sidak: overall 1e-3
Z_LIMIT = float(stats.norm.isf(LEVEL / 2))  # ~4.0 for binomial z-tests


def kelemen_cdf(a: np.ndarray) -> np.ndarray:
    """P(|dx| <= a) for Kelemen's step: log(a / s1) / log(s2 / s1) on [s1, s2]."""
    return np.clip(np.log(np.asarray(a) / S1) / np.log(S2 / S1), 0.0, 1.0)


def small_steps(n_lanes: int = 4096, D: int = 8, steps: int = 8, seed: int = 7,
                x0: float = 0.5) -> np.ndarray:  # fmt: skip
    """(steps * n_lanes * D,) signed displacements of propose()'s small steps from x0."""
    keys = pss.stream_keys(seed, pss.DOMAIN_CHAIN, np.arange(n_lanes))
    x = np.full((n_lanes, D), x0)
    out = []
    for step in range(steps):
        y, large, _ = pss.propose(x, keys, step, p_large=0.0)
        assert not large.any()
        out.append((y - x).ravel())
    return np.concatenate(out)


def torus_delta(y: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Signed displacement from x to y on the unit circle, in [-1/2, 1/2)."""
    return (y - x + 0.5) % 1.0 - 0.5


# -- the step distribution ------------------------------------------------------------------
def test_kelemen_step_size_ks():
    dx = small_steps()
    a = np.abs(dx)
    assert a.min() >= S1 * (1 - 1e-12) and a.max() <= S2 * (1 + 1e-12)
    res = stats.kstest(a, kelemen_cdf)
    print(f"KS |dx| vs Kelemen cdf: n={a.size} D={res.statistic:.2e} p={res.pvalue:.3f}")
    assert res.pvalue > LEVEL


def test_kelemen_step_size_chi2():
    """Chi-square on 40 bins equally spaced in log|dx| (each has expectation 1/40)."""
    a = np.abs(small_steps(seed=11))
    edges = np.exp(np.linspace(np.log(S1), np.log(S2), 41))
    edges[0], edges[-1] = 0.0, np.inf
    obs, _ = np.histogram(a, edges)
    exp = np.full(40, a.size / 40)
    chi2 = float(((obs - exp) ** 2 / exp).sum())
    p = float(stats.chi2.sf(chi2, 39))
    print(f"chi2 of log|dx| histogram: {chi2:.1f} on 39 dof, p={p:.3f}")
    assert p > LEVEL


def test_kelemen_perturb_maps_v_exactly():
    """kelemen_perturb itself: u < 1/2 steps up by s2 exp(-log(s2/s1) 2u), else down by
    s2 exp(-log(s2/s1) (2u - 1))."""
    u = np.linspace(0.0, 1.0, 1001, endpoint=False)[:, None]
    x = np.full_like(u, 0.5)
    y = pss.kelemen_perturb(x, u, S1, S2)
    v = np.where(u < 0.5, 2 * u, 2 * u - 1)
    expect = 0.5 + np.where(u < 0.5, 1.0, -1.0) * S2 * np.exp(-np.log(S2 / S1) * v)
    np.testing.assert_allclose(y, expect, rtol=0, atol=2e-16)


def test_sign_is_fair_and_sizes_do_not_depend_on_sign():
    dx = small_steps(seed=13)
    up = dx > 0
    n = dx.size
    z = (up.sum() - n / 2) / np.sqrt(n / 4)
    res = stats.ks_2samp(dx[up], -dx[~up])
    print(f"P(up) = {up.mean():.5f} (z={z:+.2f}); KS up vs down sizes p={res.pvalue:.3f}")
    assert abs(z) < Z_LIMIT
    assert res.pvalue > LEVEL


# -- symmetry -----------------------------------------------------------------------------
@pytest.mark.parametrize("x0", [0.0, 1e-300, 1e-4, 0.3, 0.999, float(np.nextafter(1.0, 0.0))])
def test_step_does_not_depend_on_x(x0):
    """With the same random numbers, the displacement on the torus is the same from any
    x (translation invariance, wrapping included), so T(x -> y) = T(0 -> y - x)."""
    ref = small_steps(n_lanes=512, D=4, steps=4, seed=3, x0=0.5)
    keys = pss.stream_keys(3, pss.DOMAIN_CHAIN, np.arange(512))
    x = np.full((512, 4), x0)
    got = []
    for step in range(4):
        y, _, _ = pss.propose(x, keys, step, p_large=0.0)
        assert np.all((y >= 0) & (y < 1))
        got.append(torus_delta(y, x).ravel())
    np.testing.assert_allclose(np.concatenate(got), ref, rtol=0, atol=4e-16)


def test_kelemen_proposal_is_exactly_reversible():
    """u and u + 1/2 (mod 1) pick the same |dx| with opposite signs: this measure-
    preserving pairing maps every step x -> y to a step y -> x, so T is symmetric."""
    rng = np.random.default_rng(5)
    x = rng.random((20000, 6))
    x[:100] = 0.0
    x[100:200] = np.nextafter(1.0, 0.0)
    x[200:300] = 1e-3  # steps down wrap around
    u = rng.random(x.shape)
    y = pss.kelemen_perturb(x, u, S1, S2)
    back = pss.kelemen_perturb(y, (u + 0.5) % 1.0, S1, S2)
    err = np.abs(torus_delta(back, x))
    assert err.max() < 1e-15, err.max()


def test_gaussian_proposal_is_reversible():
    """pbrt's Gaussian small step (``sigma`` option): u and 1 - u give z and -z."""
    rng = np.random.default_rng(6)
    x = rng.random((20000, 4))
    u = rng.random(x.shape) * (1 - 2e-9) + 1e-9
    y = pss.gaussian_perturb(x, u, 0.01)
    back = pss.gaussian_perturb(y, 1.0 - u, 0.01)
    assert np.all((y >= 0) & (y < 1))
    assert np.abs(torus_delta(back, x)).max() < 1e-12


def test_uniform_density_is_stationary():
    """Symmetric kernel on the torus => uniform is invariant: always accept from
    uniform states, and the histogram of every coordinate stays uniform."""
    n, D = 20000, 3
    keys = pss.stream_keys(21, pss.DOMAIN_CHAIN, np.arange(n))
    x = pss.uniforms(pss.stream_keys(21, pss.DOMAIN_BOOTSTRAP, np.arange(n)), 0, D)
    for step in range(50):
        x, _, _ = pss.propose(x, keys, step, p_large=0.0)
    obs, _ = np.histogram(x.ravel(), bins=64, range=(0.0, 1.0))
    exp = x.size / 64
    p = float(stats.chi2.sf(((obs - exp) ** 2 / exp).sum(), 63))
    print(f"uniform after 50 small steps: chi2 p={p:.3f}")
    assert p > LEVEL


# -- large steps --------------------------------------------------------------------------
@pytest.mark.parametrize("p_large", [0.0, 0.05, 0.3, 0.7, 1.0])
def test_large_step_frequency(p_large):
    n, steps, D = 4096, 50, 5
    keys = pss.stream_keys(17, pss.DOMAIN_CHAIN, np.arange(n))
    x = np.full((n, D), 0.25)
    count = 0
    for step in range(steps):
        _, large, _ = pss.propose(x, keys, step, p_large)
        count += int(large.sum())
    total = n * steps
    if p_large in (0.0, 1.0):
        assert count == p_large * total
        return
    z = (count - p_large * total) / np.sqrt(total * p_large * (1 - p_large))
    print(f"p_large={p_large}: observed {count / total:.5f} (z={z:+.2f})")
    assert abs(z) < Z_LIMIT


def test_large_steps_are_fresh_uniform_vectors():
    n, D = 50000, 6
    keys = pss.stream_keys(19, pss.DOMAIN_CHAIN, np.arange(n))
    xa = np.full((n, D), 0.1)
    xb = np.full((n, D), 0.9)
    ya, large, ua = pss.propose(xa, keys, 3, 0.3)
    yb, large_b, ub = pss.propose(xb, keys, 3, 0.3)
    np.testing.assert_array_equal(large, large_b)
    np.testing.assert_array_equal(ua, ub)
    np.testing.assert_array_equal(ya[large], yb[large])  # independent of the current state
    assert np.all(ya[~large] != yb[~large])
    res = stats.kstest(ya[large].ravel(), "uniform")
    print(f"large-step coordinates vs U(0,1): p={res.pvalue:.3f}")
    assert res.pvalue > LEVEL
    # Small steps mutate every coordinate (the whole state is perturbed at once).
    assert np.all(ya[~large] != xa[~large])


def test_acceptance_uniform_is_uniform():
    n = 200000
    keys = pss.stream_keys(23, pss.DOMAIN_CHAIN, np.arange(n))
    _, _, u = pss.propose(np.zeros((n, 2)), keys, 0, 0.3)
    assert np.all((u >= 0) & (u < 1))
    assert stats.kstest(u, "uniform").pvalue > LEVEL


# -- range --------------------------------------------------------------------------------
def test_wrap01_never_returns_one():
    one_minus = np.nextafter(1.0, 0.0)
    tiny = np.array([-1e-17, -1e-300, -5e-324, -0.0, -np.finfo(float).eps / 4])
    x = np.concatenate([
        tiny, tiny - 1.0, tiny + 1.0, tiny - 7.0, tiny + 3.0,
        [1.0, 2.0, -1.0, -3.0, one_minus, 1.0 + np.finfo(float).eps, 0.5, 1e16, -1e16, 3e300],
        np.nextafter(np.arange(-5.0, 6.0), -np.inf),
        np.nextafter(np.arange(-5.0, 6.0), np.inf),
    ])  # fmt: skip
    y = pss.wrap01(x)
    assert np.all(y >= 0.0) and np.all(y < 1.0), x[(y < 0) | (y >= 1)]
    # and it is still x mod 1 (up to the one ulp clamp below 1)
    assert np.all(np.abs(torus_delta(y, x % 1.0)) <= 1.2e-16)
    # the failure it guards against: x - floor(x) really rounds to 1.0 here
    assert -1e-17 - np.floor(-1e-17) == 1.0


def _invert_mix64(y: int) -> int:
    """Inverse of pss.mix64 on one 64-bit integer (xorshifts and odd multipliers)."""
    mask = (1 << 64) - 1

    def unxorshift(x: int, s: int) -> int:
        out = x
        for _ in range(64 // s + 1):
            out = x ^ (out >> s)
        return out & mask

    x = y
    x = unxorshift(x, 31)
    x = (x * pow(int(pss._M2), -1, 1 << 64)) & mask
    x = unxorshift(x, 27)
    x = (x * pow(int(pss._M1), -1, 1 << 64)) & mask
    return unxorshift(x, 30)


def test_uniforms_extremes_stay_in_unit_interval():
    """Keys whose first hash is all ones (or zero) give the largest (smallest) uniform:
    (2^53 - 1) / 2^53 < 1 and 0."""
    mask = (1 << 64) - 1
    for target, expect in ((mask, 1.0 - 2.0**-53), (0, 0.0)):
        pre = _invert_mix64(target)
        assert int(pss.mix64(np.array([pre], dtype=np.uint64))[0]) == target
        key = np.array([(pre - int(pss.GOLDEN)) & mask], dtype=np.uint64)  # counter 0, dim 0
        u = pss.uniforms(key, 0, 1)[0, 0]
        assert u == expect and u < 1.0


def run_long_chain(n_lanes: int, steps: int, D: int, seed: int, sigma=None) -> float:
    """Accept every proposal for ``steps`` steps on (n_lanes, D) states starting at the
    edges of [0, 1); asserts every state of every step is in [0, 1). Returns seconds."""
    t0 = time.perf_counter()
    keys = pss.stream_keys(seed, pss.DOMAIN_CHAIN, np.arange(n_lanes))
    x = np.empty((n_lanes, D))
    x[0::3] = 0.0
    x[1::3] = np.nextafter(1.0, 0.0)
    x[2::3] = 1e-300
    lo, hi = 1.0, 0.0
    for step in range(steps):
        x, _, _ = pss.propose(x, keys, step, p_large=0.1, sigma=sigma)
        lo, hi = min(lo, float(x.min())), max(hi, float(x.max()))
        assert lo >= 0.0 and hi < 1.0, (step, lo, hi)
    return time.perf_counter() - t0


@pytest.mark.parametrize("sigma", [None, 0.01])
def test_states_stay_in_unit_interval_1e6(sigma):
    secs = run_long_chain(n_lanes=1000, steps=1000, D=4, seed=29, sigma=sigma)
    print(f"1e6 lane-steps (x4 dims) in {secs:.2f} s")


@pytest.mark.stress
@pytest.mark.timeout(900)
@pytest.mark.parametrize("sigma", [pytest.param(None, marks=pytest.mark.ci), 0.01])
def test_states_stay_in_unit_interval_1e8(sigma):
    """1e8 proposals: 100 000 lanes x 1000 steps, vectorized across lanes (~20 s CPU)."""
    secs = run_long_chain(n_lanes=100_000, steps=1000, D=4, seed=31, sigma=sigma)
    print(f"1e8 lane-steps (x4 dims) in {secs:.1f} s")
    assert secs < 600

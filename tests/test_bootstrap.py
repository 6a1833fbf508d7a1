"""Bootstrap normalization and chain seeding (services/render/integrators/mlt_common.py).

* b computed whole equals b computed in 7 block-aligned pieces, bitwise (and in any
  order); a misaligned start raises ValueError.
* Chain start states: drawn in proportion to the bootstrap weights, rebuilt from
  (job seed, bootstrap index) alone.
* Chain RNG streams: keys unique over 1e6 chain indices, different for different seeds
  and domains, and never the same stream shifted (the counter-based hash is
  mix64(key + position * GOLDEN), so two streams overlap only if their keys differ by
  a small multiple of GOLDEN); chains that resample the same bootstrap index diverge.
* Chains are reproducible: the same seed gives a bitwise-identical film.
"""

from __future__ import annotations

import dataclasses
import random

import mlt_helpers as mh
import numpy as np
import pytest
from mltfarm.services.render import kernel
from mltfarm.services.render.film import Film
from mltfarm.services.render.integrators import mlt_common, mmlt, pss
from scipy import stats

BLOCK = mlt_common.BOOTSTRAP_BLOCK
SMALL = dict(width=32, height=32, max_depth=4)
N_BOOT = 40_000
# 7 block-aligned pieces of unequal sizes (1, 2, 1, 1, 3, 1 blocks and a partial one).
PIECES = [0, BLOCK, 3 * BLOCK, 4 * BLOCK, 5 * BLOCK, 8 * BLOCK, 9 * BLOCK, N_BOOT]


def boot_settings(integrator: str, seed: int = 1, **kw) -> kernel.RenderSettings:
    base = dict(mpp=4, chains=1024, bootstrap=N_BOOT, seed=seed, **SMALL)
    base.update(kw)
    return kernel.RenderSettings(integrator=integrator, **base)


def bootstrap(cs, s, bounds) -> tuple[list[kernel.BootstrapPart], kernel.Normalization]:
    parts = [
        kernel.run_bootstrap(cs, s, a, b) for a, b in zip(bounds[:-1], bounds[1:], strict=True)
    ]
    shuffled = parts[:]
    random.Random(0).shuffle(shuffled)  # finish_bootstrap must not depend on arrival order
    return parts, kernel.finish_bootstrap(cs, s, shuffled)


# -- b, whole versus in pieces ------------------------------------------------------------
@pytest.mark.parametrize("integrator", ["mmlt", "pssmlt"])
def test_b_whole_equals_b_in_7_pieces_bitwise(integrator):
    cs = mh.scene("cornell")
    s = boot_settings(integrator)
    assert len(PIECES) - 1 == 7 and all(a % BLOCK == 0 for a in PIECES[:-1])
    whole_parts, whole = bootstrap(cs, s, [0, N_BOOT])
    parts, pieces = bootstrap(cs, s, PIECES)
    pl = kernel.plan(cs, s)
    _, planned = bootstrap(cs, s, [a for a, _ in pl.bootstrap_ranges] + [N_BOOT])
    print(f"{integrator}: b whole={whole.b!r} 7 pieces={pieces.b!r} plan={planned.b!r}")
    for other in (pieces, planned):
        assert other.b == whole.b  # bitwise: float equality
        np.testing.assert_array_equal(other.chain_start, whole.chain_start)
        np.testing.assert_array_equal(other.chain_depth, whole.chain_depth)
    w = np.concatenate([p.weights for p in parts])
    e = np.concatenate([p.estimates for p in parts])
    assert w.tobytes() == whole_parts[0].weights.tobytes()
    assert e.tobytes() == whole_parts[0].estimates.tobytes()
    assert sum(p.direct for p in parts) == whole_parts[0].direct
    assert all(p.direct == 0.0 for p in parts[1:])  # the grid estimate lives in part 0
    assert whole.b > 0 and np.isfinite(whole.b)


def test_bootstrap_part_survives_serialization_bitwise():
    cs = mh.scene("cornell")
    s = boot_settings("mmlt")
    part = kernel.run_bootstrap(cs, s, 2 * BLOCK, 3 * BLOCK + 17)
    back = kernel.BootstrapPart.from_bytes(part.to_bytes())
    assert back.start == part.start and back.direct == part.direct
    assert back.weights.tobytes() == part.weights.tobytes()
    s1 = dataclasses.replace(s, bootstrap=BLOCK)  # one part that tiles the whole bootstrap
    norm = kernel.finish_bootstrap(cs, s1, [kernel.run_bootstrap(cs, s1, 0, BLOCK)])
    nb = kernel.Normalization.from_bytes(norm.to_bytes())
    assert nb.b == norm.b and nb.chain_start.tobytes() == norm.chain_start.tobytes()


@pytest.mark.parametrize("start", [1, BLOCK - 1, BLOCK + 1, 5000, 3 * BLOCK // 2])
def test_misaligned_bootstrap_start_raises(start):
    cs = mh.scene("cornell")
    with pytest.raises(ValueError, match=str(BLOCK)):
        kernel.run_bootstrap(cs, boot_settings("mmlt"), start, start + BLOCK)


@pytest.mark.parametrize("n_boot", [1, BLOCK, BLOCK + 1, 100_000, 1_000_003])
def test_plan_bootstrap_ranges_tile_the_bootstrap(n_boot):
    cs = mh.scene("cornell")
    pl = kernel.plan(cs, boot_settings("mmlt", bootstrap=n_boot))
    r = pl.bootstrap_ranges
    assert r[0][0] == 0 and r[-1][1] == n_boot
    assert all(a % BLOCK == 0 and a < b for a, b in r)
    assert all(b == a2 for (_, b), (a2, _) in zip(r[:-1], r[1:], strict=True))


@pytest.mark.parametrize("defect", ["missing", "duplicate", "overlap"])
def test_finish_bootstrap_rejects_parts_that_do_not_tile(defect):
    cs = mh.scene("cornell")
    s = boot_settings("mmlt", bootstrap=4 * BLOCK)
    parts = [kernel.run_bootstrap(cs, s, a, a + BLOCK) for a in range(0, 4 * BLOCK, BLOCK)]
    if defect == "missing":
        bad = parts[:1] + parts[2:]
    elif defect == "duplicate":
        bad = parts + [parts[1]]
    else:
        bad = parts[:2] + [kernel.run_bootstrap(cs, s, BLOCK, 3 * BLOCK)] + parts[2:]
    with pytest.raises(ValueError):
        kernel.finish_bootstrap(cs, s, bad)


# -- b and the chain starts from given weights ----------------------------------------------
def test_b_formula_and_resampling_in_proportion_to_weight():
    """Synthetic parts: b = mean(estimates) + direct (pssmlt), b = sum over depths >= 2
    of the per-depth mean + direct (mmlt); chain starts follow the weights (chi2)."""
    cs = mh.scene("cornell")
    rng = np.random.default_rng(3)
    n = 600
    w = rng.random(n) * (rng.random(n) < 0.5)
    w[:10] = 0.0
    M = SMALL["max_depth"]
    depth = 1 + np.arange(n) % M
    est = rng.random(n) * (depth > 1)  # run_bootstrap leaves one-edge paths to the grid
    parts = [kernel.BootstrapPart(start=0, weights=w[:300], estimates=est[:300], direct=0.25),
             kernel.BootstrapPart(start=300, weights=w[300:], estimates=est[300:])]  # fmt: skip
    s = boot_settings("pssmlt", chains=200_000, bootstrap=n)
    norm = kernel.finish_bootstrap(cs, s, parts[::-1])
    assert norm.b == pytest.approx(est.mean() + 0.25, rel=1e-14)
    counts = np.bincount(norm.chain_start, minlength=n)
    assert counts[w == 0].sum() == 0
    expect = w / w.sum() * s.chains
    live = w > 0
    chi2 = float(((counts[live] - expect[live]) ** 2 / expect[live]).sum())
    p = float(stats.chi2.sf(chi2, live.sum() - 1))
    print(f"chain starts vs weights: chi2={chi2:.1f} on {live.sum() - 1} dof, p={p:.3f}")
    assert p > 1e-3
    sm = boot_settings("mmlt", chains=1000, bootstrap=n)
    nm = kernel.finish_bootstrap(cs, sm, parts)
    expect_b = sum(est[depth == d].mean() for d in range(2, M + 1)) + 0.25
    assert nm.b == pytest.approx(expect_b, rel=1e-14)
    np.testing.assert_array_equal(nm.chain_depth, 1 + nm.chain_start % M)


# -- chain RNG streams ---------------------------------------------------------------------
def weyl_min_gap(keys: np.ndarray) -> int:
    """Smallest |k| with key_i = key_j + k * GOLDEN (mod 2^64) over all pairs i != j:
    stream i at position p equals stream j at position p + k."""
    inv = np.uint64(pow(int(pss.GOLDEN), -1, 1 << 64))
    with np.errstate(over="ignore"):
        w = np.sort(keys * inv)
        wrap = w[0] - w[-1]
    return min(int(np.diff(w).min()), int(wrap))


def test_chain_keys_unique_over_1e6_chains_and_across_seeds():
    idx = np.arange(1_000_000)
    k0 = pss.stream_keys(0, pss.DOMAIN_CHAIN, idx)
    k1 = pss.stream_keys(1, pss.DOMAIN_CHAIN, idx)
    kb = pss.stream_keys(0, pss.DOMAIN_BOOTSTRAP, idx)
    assert np.unique(k0).size == idx.size
    assert np.intersect1d(k0, k1).size == 0  # different seeds: different streams
    assert np.intersect1d(k0, kb).size == 0  # chain and bootstrap streams are apart
    # Big seeds (above 2^63) and negative seeds stay distinct too.
    ks = {int(pss.stream_keys(sd, pss.DOMAIN_CHAIN, np.array([0]))[0])
          for sd in (0, 1, 2, 2**32, 2**63 + 5, 2**64 - 1)}  # fmt: skip
    assert len(ks) == 6
    gaps = [weyl_min_gap(k) for k in (k0, k1, np.concatenate([k0, kb]))]
    print(f"min shift between any two of 1e6 chain streams: {gaps} positions")
    # One mutation consumes 2 + 2 D positions (~170 for max_depth 12): no two of a
    # million chains replay each other's numbers within their first 5000 mutations.
    assert min(gaps) > 1_000_000


def test_chain_keys_come_from_the_chain_index_not_the_bootstrap_index():
    """The proposal numbers of chain c are uniforms(key(seed, CHAIN, c), step, .): two
    chains started from the same bootstrap index get different numbers."""
    k = pss.stream_keys(5, pss.DOMAIN_CHAIN, np.array([0, 1, 2, 3]))
    u = pss.uniforms(k, 0, 16)
    assert np.unique(u, axis=0).shape[0] == 4
    assert not np.any(u[0] == u[1])


# -- run_chains with a recording contribution -----------------------------------------------
class Recorder:
    """Wraps a contribution function and keeps (X, I) of every call."""

    def __init__(self, fn):
        self.fn = fn
        self.calls: list[tuple[np.ndarray, np.ndarray]] = []

    def __call__(self, ctx, X, depth, M):
        out = self.fn(ctx, X, depth, M)
        self.calls.append((X.copy(), np.asarray(out[2]).copy()))
        return out


def chain_run(cs, s, norm, chains, starts=None, n_mut=6):
    """run_chains on the given chain ids (and start indices); returns (film, recorder)."""
    ctx = kernel.context(cs, s)
    contrib, dims = mlt_common._chain(s)
    _, _, M = s.resolved(cs)
    w, h, _ = s.resolved(cs)
    chains = np.asarray(chains, dtype=np.int64)
    start = np.asarray(norm.chain_start)[chains] if starts is None else np.asarray(starts)
    depth = mlt_common._depth_of(s, start, M)
    depth = np.zeros_like(start) if depth is None else depth
    rec = Recorder(contrib)
    film = Film(w, h)
    mlt_common.run_chains(ctx, s, chains, start, depth, n_mut, film, rec, dims(M), M)
    return film.data, rec


@pytest.fixture(scope="module")
def mmlt_job():
    cs = mh.scene("cornell")
    s = boot_settings("mmlt", bootstrap=3 * BLOCK)
    parts = [kernel.run_bootstrap(cs, s, 0, 3 * BLOCK)]
    return cs, s, parts, kernel.finish_bootstrap(cs, s, parts)


def test_chain_start_state_depends_only_on_seed_and_bootstrap_index(mmlt_job):
    cs, s, parts, norm = mmlt_job
    _, dims = mlt_common._chain(s)
    M = SMALL["max_depth"]
    D = dims(M)
    idx = np.array([5, 4096, 77, 5, 12000, 3])
    X = mlt_common.bootstrap_samples(s, idx, D, M)
    full = mlt_common.bootstrap_samples(s, np.arange(3 * BLOCK), D, M)
    assert X.tobytes() == full[idx].tobytes()  # whatever the batch
    other = kernel.RenderSettings(integrator="mmlt", seed=s.seed, chains=7, mpp=99, p_large=0.9,
                                  bootstrap=123, **SMALL)  # fmt: skip
    assert mlt_common.bootstrap_samples(other, idx, D, M).tobytes() == X.tobytes()
    reseeded = kernel.RenderSettings(integrator="mmlt", seed=s.seed + 1, **SMALL)
    assert not np.any(mlt_common.bootstrap_samples(reseeded, idx, D, M) == X)
    # The chains of a unit start exactly there, with the target the bootstrap saw.
    chains = np.arange(0, 64)
    _, rec = chain_run(cs, s, norm, chains, n_mut=0)
    X0, I0 = rec.calls[0]
    start = norm.chain_start[chains]
    depth = 1 + start % M
    ctx = kernel.context(cs, s)
    assert X0.tobytes() == mlt_common.start_samples(ctx, s, start, depth, D, M).tobytes()
    # Only the strategy coordinate differs from the bootstrap sample, and the target
    # is the redrawn strategy's luminance times the number of strategies.
    col = D - 4
    boot = mlt_common.bootstrap_samples(s, start, D, M)
    np.testing.assert_array_equal(np.delete(X0, col, axis=1), np.delete(boot, col, axis=1))
    lum = mmlt.strategy_luminance(ctx, boot, depth, M)
    s_new, _, n_live = mmlt.choose_strategy(depth, X0[:, col], not ctx.lights.has_area)
    np.testing.assert_allclose(I0, lum[np.arange(start.size), s_new] * n_live, rtol=1e-9)
    np.testing.assert_allclose(lum.sum(axis=1), parts[0].weights[start], rtol=1e-9)
    assert np.all(I0 > 0)


def test_chains_resampling_the_same_index_diverge(mmlt_job):
    cs, s, parts, norm = mmlt_job
    M = SMALL["max_depth"]
    w = np.where(1 + np.arange(parts[0].weights.size) % M >= 3, parts[0].weights, 0.0)
    i = int(np.argmax(w))  # a popular start with 2+ bounces
    chains = np.arange(8)
    film, rec = chain_run(cs, s, norm, chains, starts=np.full(8, i), n_mut=4)
    X0 = rec.calls[0][0]
    assert np.all(X0[0] == X0)  # the same start state ...
    for X, _ in rec.calls[1:]:  # ... but every proposal differs from chain to chain
        assert np.unique(X, axis=0).shape[0] == 8
    single = [chain_run(cs, s, norm, [c], starts=[i], n_mut=32)[0] for c in (0, 1)]
    assert not np.array_equal(single[0], single[1])


def test_chain_trajectory_does_not_depend_on_its_batch(mmlt_job):
    """Chain 5's proposals are the same run alone or among 40 others (lockstep lanes
    never mix), so units may group chains any way. (Its target may differ in the last
    bit: the BSDF code takes other paths for batches of one material kind.)"""
    cs, s, _, norm = mmlt_job
    _, alone = chain_run(cs, s, norm, [5], n_mut=8)
    _, batch = chain_run(cs, s, norm, np.arange(40), n_mut=8)
    for (Xa, Ia), (Xb, Ib) in zip(alone.calls, batch.calls, strict=True):
        assert Xa[0].tobytes() == Xb[5].tobytes()
        assert Ia[0] == pytest.approx(Ib[5], rel=1e-12, abs=1e-300)


# -- reproducibility ------------------------------------------------------------------------
@pytest.mark.parametrize("integrator", ["mmlt", "pssmlt"])
def test_same_seed_gives_bitwise_identical_film(integrator):
    cs = mh.scene("cornell")
    s = boot_settings(integrator, bootstrap=2 * BLOCK, chains=600, mpp=2)
    a = mh.run_pipeline(cs, s)
    kernel._CONTEXTS.clear()  # nothing cached in the process may matter
    b = mh.run_pipeline(cs, s)
    assert a.film.tobytes() == b.film.tobytes()
    assert a.img.tobytes() == b.img.tobytes()
    assert a.norm.b == b.norm.b
    c = mh.run_pipeline(
        cs, boot_settings(integrator, seed=2, bootstrap=2 * BLOCK, chains=600, mpp=2)
    )
    assert not np.array_equal(a.film, c.film)
    assert a.counts["mutations"] == c.counts["mutations"]


# -- chain starts: stratified allocation and the strategy redraw ----------------------------
def test_redraw_strategy_follows_strategy_luminance(mmlt_job):
    """P(s) = lum_s / sum(lum) for a fixed path (chi2 over 40,000 redraws)."""
    cs, s, parts, _ = mmlt_job
    M = SMALL["max_depth"]
    D = mmlt.dims(M)
    ctx = kernel.context(cs, s)
    depth_all = 1 + np.arange(parts[0].weights.size) % M
    w = np.where(depth_all == M, parts[0].weights, 0.0)
    i = int(np.argmax(w))  # a bright path of the longest length: M + 1 strategies compete
    n = 40_000
    X = np.repeat(mlt_common.bootstrap_samples(s, np.array([i]), D, M), n, axis=0)
    depth = np.full(n, M)
    u = np.random.default_rng(5).random((n, 2))
    Y = mmlt.redraw_strategy(ctx, X, depth, M, u)
    lum = mmlt.strategy_luminance(ctx, X[:1], depth[:1], M)[0]
    s_new, _, _ = mmlt.choose_strategy(depth, Y[:, D - 4], not ctx.lights.has_area)
    counts = np.bincount(s_new, minlength=M + 1)
    live = lum > 0
    assert counts[~live].sum() == 0 and live.sum() >= 2
    expect = lum[live] / lum.sum() * n
    chi2 = float(((counts[live] - expect) ** 2 / expect).sum())
    p = float(stats.chi2.sf(chi2, live.sum() - 1))
    print(f"strategy redraw: chi2={chi2:.1f} on {live.sum() - 1} dof, p={p:.3f}")
    assert p > 1e-3
    # everything but the strategy coordinate is untouched
    np.testing.assert_array_equal(np.delete(Y, D - 4, axis=1), np.delete(X, D - 4, axis=1))


def test_stratified_chain_starts_per_length_and_gain(mmlt_job):
    """Chains per path length are within one of chains * b_d / b, and the gains
    make each length's chains carry exactly b_d's share."""
    cs, s, parts, _ = mmlt_job
    M = SMALL["max_depth"]
    sm = dataclasses.replace(s, chains=1000)
    norm = kernel.finish_bootstrap(cs, sm, parts)
    b_d = mlt_common.per_length_b(norm.b_sum, norm.b_n, norm.direct)
    W_d = np.bincount(1 + np.arange(parts[0].weights.size) % M, weights=parts[0].weights,
                      minlength=M + 1)  # fmt: skip
    alloc = np.where(W_d > 0, b_d, 0.0)
    n_d = np.bincount(norm.chain_depth, minlength=M + 1)
    expect = sm.chains * alloc / alloc.sum()
    assert np.all(np.abs(n_d - expect) <= 1.0), (n_d, expect)
    for d in np.flatnonzero(n_d):
        g = norm.chain_gain[norm.chain_depth == d]
        assert g.sum() * norm.b / sm.chains == pytest.approx(alloc[d], rel=1e-12)
    # weights of zero are never chosen; the start set is seeded and order-dealt
    assert np.all(parts[0].weights[norm.chain_start] > 0)
    again = kernel.finish_bootstrap(cs, sm, parts)
    assert again.chain_start.tobytes() == norm.chain_start.tobytes()
    pbrt = dataclasses.replace(sm, options={"chain_starts": "pbrt"})
    assert np.all(kernel.finish_bootstrap(cs, pbrt, parts).chain_gain == 1.0)

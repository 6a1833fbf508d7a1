"""What the Metropolis integrators share: bootstrap, chain starts, the chain loop.

* **Bootstrap.** Sample i's primary sample vector comes from its own stream
  (job seed, i); its weight is the luminance of its contribution. b is the mean
  weight (summed over path lengths for mmlt, as in pbrt-v4). Ranges of samples
  are processed in fixed, globally aligned blocks, so any split of the bootstrap
  into block-aligned ranges gives bitwise the same weights, hence the same b.
* **Chain starts** are drawn from an alias table over the weights; a chain's
  start state is rebuilt from (job seed, bootstrap index) alone.
* **Chains** run in lockstep (one lane each); the proposal and the current state
  are both splatted, weighted a / I(y) and (1 - a) / I(x) (expected values).
  The image is sum(films) * b * pixels / mutations.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from ..film import Film, deposit
from ..frame import LUMINANCE
from ..jit import kernel
from ..job import (
    RNG_DIRECT,
    RNG_PROBE,
    BootstrapPart,
    Budget,
    NoLightError,
    Normalization,
    Plan,
    unit_rng,
)
from ..sampling import AliasTable
from ..scene.compiled import LIGHT_POINT, LIGHT_SPOT
from . import mmlt, pssmlt
from .acceptance import acceptance, splat_weights
from .base import traits
from .common import SceneContext
from .layout import CameraDim, one_strategy
from .pss import (
    DOMAIN_BOOTSTRAP,
    DOMAIN_CHAIN,
    S1,
    S2,
    propose_lanes,
    stream_keys,
    uniforms,
    wrap01,
)  # fmt: skip

BOOTSTRAP_BLOCK = 4096
# An open-ended render (RenderSettings.open_slots) plans this many bootstrap samples in
# parts of OPEN_BOOTSTRAP_PART, and the farm drops the parts still queued after
# BOOTSTRAP_SHARE of the time budget: b's error is a floor the chains cannot lower, and
# at 100k samples it was most of mmlt's (glass_mirror 64x48, 30 s: relMSE 0.11, image
# 2.3 % dark; with 1M samples 0.0098, 0.07 % bright)
OPEN_BOOTSTRAP = 1 << 24
OPEN_BOOTSTRAP_PART = 8 * BOOTSTRAP_BLOCK
BOOTSTRAP_SHARE = 0.1
DOMAIN_RESAMPLE = 3
DOMAIN_DIRECT = 4
DOMAIN_STRATEGY = 5
DIRECT_SPP = 16  # Mitsuba 0.6 MLT's directSamples
DIRECT_UNIT_SAMPLES = 1 << 18
Contribution = Callable[..., tuple[np.ndarray, np.ndarray, np.ndarray, int]]


def _chain(s: Any) -> tuple[Contribution, Callable[[int], int]]:
    """The contribution and primary-sample layout of the integrator's bootstrap and PSS
    chains: mlt (path-space MLT) shares mmlt's, one (s, t) sample per path length."""
    if traits(s).multiplexed:
        return mmlt.contribution, mmlt.dims
    return pssmlt.contribution, pssmlt.dims


def _depth_of(s: Any, index: np.ndarray, max_depth: int) -> np.ndarray | None:
    """Multiplexed: bootstrap sample i explores paths of 1 + i % max_depth edges."""
    return 1 + index % max_depth if traits(s).multiplexed else None


def plan(scene: Any, s: Any) -> Plan:
    w, h, _ = s.resolved(scene)
    n_boot = max(int(s.bootstrap), 1)
    per = BOOTSTRAP_BLOCK * max(1, math.ceil(n_boot / BOOTSTRAP_BLOCK / 8))
    window = 0.0
    if s.open_slots:  # parts small enough that the ones running at the cut end soon
        per, window = OPEN_BOOTSTRAP_PART, BOOTSTRAP_SHARE
    ranges = [(a, min(a + per, n_boot)) for a in range(0, n_boot, per)]
    cpu = chains_per_unit(s)
    n_units = math.ceil(s.chains / cpu)
    per_chain = mutations_per_chain(s, w * h)
    per_unit = [min(cpu, s.chains - u * cpu) for u in range(n_units)]
    cost = [float(c * per_chain) for c in per_unit]
    if not separate_direct(s, scene):
        return Plan(ranges, n_units, cost, bootstrap_window=window)
    # direct-lighting units follow the chain units, but are dispatched first: they are
    # short, and a deadline then cuts the chains, never the direct light
    total = direct_spp(s) * w * h
    per = direct_unit_samples(w * h)
    cost += [float(min(per, total - a)) for a in range(0, total, per)]
    order = [*range(n_units, len(cost)), *range(n_units)]
    return Plan(ranges, len(cost), cost, order, bootstrap_window=window)


def separate_direct(s: Any, scene: Any) -> bool:
    """options["separate_direct"] (mmlt, mlt): paths of one and two edges (emitters
    seen directly, direct lighting) come from a path tracer with next-event
    estimation (direct_spp samples per pixel, default 16) instead of the chains,
    which then only carry paths of three or more edges (Veach 11.3.3, Mitsuba's
    separateDirect).

    Unset ("auto"), mlt turns it on when every light is a point or spot light: next-event
    estimation then has no light-sampling noise at all and no emitter can be seen, so
    the path tracer leaves the direct part almost noise-free (egg, 30 s: relMSE 0.0077
    with it, 0.019 without; docs/benchmarks/mlt). With area lights it does not pay:
    pool 0.058 against 0.061 (a wash), and with 16 spp pool 0.113 against 0.079 and door
    0.027 against 0.020 (the lamp reflected in pool's water is a small, bright E S L
    highlight that a path tracer resolves poorly)."""
    t = traits(s)
    if not t.multiplexed:
        return False
    value = (s.options or {}).get("separate_direct", "auto")
    if value == "auto":
        return t.path_space and only_delta_lights(scene)
    return bool(value)


def only_delta_lights(scene: Any) -> bool:
    kind = np.asarray(scene.lights.kind)
    return bool(kind.size) and bool(np.all((kind == LIGHT_POINT) | (kind == LIGHT_SPOT)))


def direct_spp(s: Any) -> int:
    return max(1, int((s.options or {}).get("direct_spp", DIRECT_SPP)))


def min_edges(s: Any, scene: Any) -> int:
    """The shortest path (in edges) the chains carry."""
    return 3 if separate_direct(s, scene) else 1


def chains_per_unit(s: Any) -> int:
    """Chains advanced in lockstep by one render unit. An mlt step traces ~2.4 rays per
    chain, so at 1024 lanes it is numpy's per-call overhead (Embree ~2 % of the time):
    pool, one core, 1024 / 4096 / 8192 lanes ran 27k / 48k / 49k mutations/s.
    options["chains_per_unit"] overrides it (python -m mltfarm.services.bench.width)."""
    return int((s.options or {}).get("chains_per_unit", traits(s).chains_per_unit))


def mutations_per_chain(s: Any, n_pixels: int) -> int:
    return max(1, math.ceil(s.mpp * n_pixels / s.chains))


# Kronecker (R_d) sequence generators: 1/phi_d^k with phi_3 the root of x^4 = x + 1.
_PHI3 = 1.2207440846057596
_R3 = np.array([1 / _PHI3, 1 / _PHI3**2, 1 / _PHI3**3])


def primary_samples(seed: int, index: np.ndarray, D: int, strata: int = 1,
                    stratified: tuple[int, ...] = (0, 1)) -> np.ndarray:  # fmt: skip
    """(n, D) primary sample vectors of bootstrap samples ``index``.

    The columns in ``stratified`` (film position, and mmlt's strategy choice) follow
    a randomly shifted R_3 low-discrepancy sequence over ``index // strata`` (strata
    = the number of path lengths that interleave), the rest are independent
    uniforms. Each value is still a function of (seed, index) alone, and the random
    shift keeps every coordinate uniform, so b stays unbiased; it loses most of its
    variance (directly visible lights cover few pixels).
    """
    X = uniforms(stream_keys(seed, DOMAIN_BOOTSTRAP, index), 0, D)
    shift = uniforms(stream_keys(seed, DOMAIN_RESAMPLE, np.array([1])), 0, 3)[0]
    k = (np.asarray(index) // strata).astype(np.float64)
    for j, col in enumerate(stratified):
        X[:, col] = wrap01(shift[j] + k * _R3[j])
    return X


def _stratified_columns(s: Any, M: int) -> tuple[int, ...]:
    """The film position, and mmlt's strategy coordinate (both layouts start with the
    camera block)."""
    film = (int(CameraDim.FILM_X), int(CameraDim.FILM_Y))
    if traits(s).multiplexed:
        return (*film, one_strategy(M).strategy)
    return film


def bootstrap_samples(s: Any, index: np.ndarray, D: int, M: int) -> np.ndarray:
    strata = M if traits(s).multiplexed else 1
    return primary_samples(s.seed, index, D, strata, _stratified_columns(s, M))


def run_bootstrap(ctx: SceneContext, s: Any, start: int, stop: int) -> Any:
    if start % BOOTSTRAP_BLOCK:
        raise ValueError(f"bootstrap ranges must start at multiples of {BOOTSTRAP_BLOCK}")
    contrib, dims = _chain(s)
    _, _, M = s.resolved(ctx.scene)
    D = dims(M)
    weights = np.zeros(stop - start)
    estimates = np.zeros(stop - start)
    for b0 in range(start, stop, BOOTSTRAP_BLOCK):
        b1 = min(b0 + BOOTSTRAP_BLOCK, stop)
        index = np.arange(b0, b1, dtype=np.int64)
        X = bootstrap_samples(s, index, D, M)
        if traits(s).multiplexed:
            depth = 1 + index % M  # multiplexed: see _depth_of
            I_pick, I_all = mmlt.bootstrap_contribution(ctx, X, depth, M)
            I = I_pick if pbrt_starts(s) else I_all  # see mmlt.redraw_strategy
            I_all = np.where(depth == 1, 0.0, I_all)
        else:
            _, C, I, _ = contrib(ctx, X, None, M)
            direct = C[:, 0] @ LUMINANCE if ctx.lights.has_area else 0.0
            I_all = I - direct  # strategy (0, 2) comes first; b adds it from the grid
        weights[b0 - start : b1 - start] = _finite_positive(I)
        estimates[b0 - start : b1 - start] = _finite_positive(I_all)
    direct, direct_var = direct_emission(ctx, s.seed) if start == 0 else (0.0, 0.0)
    return BootstrapPart(start=start, weights=weights, estimates=estimates, direct=direct,
                         direct_var=direct_var)  # fmt: skip


DIRECT_RAYS = 1 << 20
DIRECT_BATCH = 1 << 18  # camera rays per Embree batch


def direct_emission(ctx: SceneContext, seed: int) -> tuple[float, float]:
    """Mean luminance of emitters seen directly by the camera (paths of one edge), and
    the variance of that mean.

    Estimated with about DIRECT_RAYS stratified, jittered camera rays instead of from
    the bootstrap samples: a light covering a few pixels is hit by very few of
    those, which made b the noisiest number of the whole render. Each (pixel, cell)
    stratum has one ray, so the variance comes from collapsed strata: the squared
    differences between the rays of cells 2m and 2m+1 of the same pixel (an upper
    estimate; with an odd number of cells the last one's share is extrapolated).
    """
    cam = ctx.camera
    if not (ctx.lights.has_area or ctx.lights.env_ids.size):
        return 0.0, 0.0
    total = sq = 0.0
    n_pix = cam.n_pixels
    side = int(np.clip(np.sqrt(DIRECT_RAYS / n_pix), 2, 8))
    n_cells = side * side
    # One Embree batch holds a chunk of pixels times a group of cells, an even number so
    # that the pairs (2m, 2m+1) stay together: at a pilot's 48x30, 64 batches of one
    # cell's 1,440 rays made this 40 % of the whole pilot's time.
    chunk = min(n_pix, DIRECT_BATCH)
    group = min(n_cells, max(2, DIRECT_BATCH // chunk // 2 * 2))
    for p0 in range(0, n_pix, chunk):
        pixel = np.arange(p0, min(p0 + chunk, n_pix))
        keys = stream_keys(seed, DOMAIN_DIRECT, pixel)
        for j0 in range(0, n_cells, group):
            j1 = min(j0 + group, n_cells)
            j = np.arange(j0, j1)
            cell = np.stack([j % side, j // side], axis=1).astype(np.float64)  # (g, 2)
            # cell j's jitter is numbers 2j, 2j + 1 of the pixel's stream
            jitter = uniforms(keys, 0, 2 * n_cells, 2 * j0, 2 * (j1 - j0))
            u = (cell[None, :, :] + jitter.reshape(pixel.size, j1 - j0, 2)) / side
            y = _direct_luminance(ctx, np.repeat(pixel, j1 - j0), u.reshape(-1, 2))
            y = y.reshape(pixel.size, j1 - j0)
            total += float(y.sum())
            pairs = (j1 - j0) // 2 * 2
            sq += float(np.sum((y[:, 0:pairs:2] - y[:, 1:pairs:2]) ** 2))
    n = n_pix * n_cells
    return total / n, sq * (n_cells / (2 * (n_cells // 2))) / (n * n)


def _direct_luminance(ctx: SceneContext, pixel: np.ndarray, u: np.ndarray) -> np.ndarray:
    """(n,) luminance of the emitter (area or environment) that the camera ray through
    ``pixel`` at jitter u (n, 2) sees first; 0 if none."""
    o, d = ctx.camera.generate_rays(pixel, u)
    hit = ctx.accel.intersect(o, d)
    L = np.zeros((pixel.size, 3))
    em = hit.valid & (hit.light >= 0)
    L[em] = ctx.lights.le_area(hit.light[em].astype(np.int64), hit.ng[em], -d[em])
    L[~hit.valid] = ctx.lights.le_env(d[~hit.valid])[0]
    return _finite_positive(L @ LUMINANCE)


def _finite_positive(x: np.ndarray) -> np.ndarray:
    return np.where(np.isfinite(x) & (x > 0), x, 0.0)


def finish_bootstrap(scene: Any, s: Any, parts: list[Any]) -> Any:
    """b and the chain starts from the bootstrap parts, which tile [0, s.bootstrap); in
    an open-ended render, a prefix of them (the farm dropped the rest at the cut)."""
    parts = sorted(parts, key=lambda p: p.start)
    covered = sum(len(p.weights) for p in parts)
    _check_tiling(parts, covered if s.open_slots else int(s.bootstrap))
    w = np.concatenate([np.asarray(p.weights, dtype=np.float64) for p in parts])
    est = np.concatenate([np.asarray(p.estimates, dtype=np.float64) for p in parts])
    _, _, M = s.resolved(scene)
    if min_edges(s, scene) > 1:  # separate_direct: the chains start on long paths only
        w = np.where(_bucket(s, np.arange(w.size), M) < min_edges(s, scene), 0.0, w)
    if not np.any(w > 0):
        if separate_direct(s, scene):
            raise NoLightError(
                f"the bootstrap found no light-carrying path of 3 or more edges in {w.size} "
                "samples, so there is nothing for the chains with separate_direct: render "
                "without it"
            )
        raise NoLightError(
            f"the bootstrap found no light-carrying path in {w.size} samples: the scene "
            "has no light that reaches the camera (check lights, emitter orientation, "
            "max_depth)"
        )
    bucket = _bucket(s, np.arange(w.size), M)
    # Pairwise sums per bucket (np.sum), not bincount's running sum: 1e-16 not 1e-11.
    b_sum = np.array([est[bucket == d].sum() for d in range(M + 1)])
    b_n = np.bincount(bucket, minlength=M + 1).astype(np.float64)
    direct = float(sum(p.direct for p in parts))
    direct_var = float(sum(getattr(p, "direct_var", 0.0) for p in parts))
    b_d = per_length_b(b_sum, b_n, direct)
    b = normalization_b(direct, b_sum, b_n)
    first = 0
    if min_edges(s, scene) > 1:  # b is then the chains' share only
        first = min_edges(s, scene)
        b_d[:first] = 0.0
        b = float(b_d.sum())
    b_se = normalization_se(est, bucket, M, first, direct_var if first <= 1 else 0.0)
    start, gain = chain_starts(s, w, b_d, b, M, scene)
    depth0 = _depth_of(s, start, M)
    chain_depth = depth0 if depth0 is not None else np.zeros(s.chains, np.int64)
    return Normalization(b=b, chain_start=start, chain_depth=chain_depth.astype(np.int64),
                         direct=direct, b_sum=b_sum, b_n=b_n, chain_gain=gain,
                         b_se=b_se)  # fmt: skip


def chain_starts(s: Any, w: np.ndarray, b_d: np.ndarray, b: float, M: int, scene: Any
                 ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """(start, gain): (chains,) int64 bootstrap indices drawn in proportion to the
    weights w (n,), and (chains,) float64 splat gains.

    Default (stratified): chains are dealt to path lengths in proportion to b_d
    (M+1,), the low-variance all-strategy estimate, and within a length by
    systematic resampling over the samples in Morton order of their film position.
    So every length and region gets its expected share of chains to within one,
    where i.i.d. draws (pbrt-v4) scatter them with Poisson noise that slowly mixing
    chains keep for the whole render. An mmlt chain never changes length, so its
    splats get gain b_d n / (b n_d): the chains of length d then sum to exactly
    b_d's share of the image (a length whose bootstrap found no path gets no
    chains). The strata are dealt to chains in a seeded random order, so a unit
    gets no particular region or length.

    options["chain_starts"] = "pbrt" restores pbrt-v4's starts: i.i.d. alias-table
    draws over each sample's own-strategy I, gain 1, no strategy redraw.
    """
    n = s.chains
    u = uniforms(stream_keys(s.seed, DOMAIN_RESAMPLE, np.arange(1)), 0, n + 2)[0]
    ones = np.ones(n)
    if pbrt_starts(s):
        return AliasTable(w).sample(u[:n]).astype(np.int64), ones
    bucket = _bucket(s, np.arange(w.size), M)
    order = _sample_order(s, w.size, M, scene)
    W_d = np.bincount(bucket, weights=w, minlength=M + 1)
    alloc = np.where(W_d > 0, b_d, 0.0) if traits(s).multiplexed else (W_d > 0) * 1.0
    share = b  # an mmlt chain of length d carries b_d of b
    if not alloc.sum() > 0:  # b's estimates missed every length the weights found
        alloc, share = W_d, float(W_d.sum())
    n_d = np.bincount(_systematic(np.cumsum(alloc), n, u[n]), minlength=M + 1)
    strata, gain = [], []
    for d in np.flatnonzero(n_d):
        sel = order[bucket[order] == d]
        strata.append(sel[_systematic(np.cumsum(w[sel]), int(n_d[d]), u[n + 1])])
        gain.append(np.full(n_d[d], alloc[d] * n / (share * n_d[d])))
    deal = np.random.Generator(np.random.Philox(key=int(stream_keys(
        s.seed, DOMAIN_RESAMPLE, np.array([2]))[0]))).permutation(n)  # fmt: skip
    g = np.concatenate(gain)[deal] if traits(s).per_length_b else ones
    return np.concatenate(strata)[deal].astype(np.int64), g


def pbrt_starts(s: Any) -> bool:
    return (s.options or {}).get("chain_starts", "stratified") == "pbrt"


def start_samples(ctx: SceneContext, s: Any, index: np.ndarray, depth: np.ndarray | None,
                  D: int, M: int) -> np.ndarray:  # fmt: skip
    """(n, D) start states of chains that resampled bootstrap samples ``index``: the
    samples' primary sample vectors; for multiplexed chains with the strategy
    redrawn (mmlt.redraw_strategy) from a stream of (seed, bootstrap index), so a
    start is still a function of the job seed and the bootstrap index alone."""
    X = bootstrap_samples(s, index, D, M)
    if not traits(s).multiplexed or pbrt_starts(s) or depth is None:
        return X
    u = uniforms(stream_keys(s.seed, DOMAIN_STRATEGY, index), 0, 2)
    return mmlt.redraw_strategy(ctx, X, depth, M, u)


def _systematic(cdf: np.ndarray, k: int, u: float) -> np.ndarray:
    """k indices into cdf's entries, at the points (j + u) / k of its total."""
    pos = (np.arange(k) + u) * (cdf[-1] / k)
    return np.minimum(np.searchsorted(cdf, pos, side="right"), cdf.size - 1)


def _sample_order(s: Any, n: int, M: int, scene: Any) -> np.ndarray:
    """Bootstrap indices sorted by (path length bucket, Morton code of the pixel)."""
    w, h, _ = s.resolved(scene)
    index = np.arange(n, dtype=np.int64)
    strata = M if traits(s).multiplexed else 1
    X = primary_samples(s.seed, index, 2, strata, (0, 1))
    ix = np.minimum((X[:, 0] * w).astype(np.int64), w - 1)
    iy = np.minimum((X[:, 1] * h).astype(np.int64), h - 1)
    return np.lexsort((_morton(ix, iy), _bucket(s, index, M)))


def _morton(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    code = np.zeros_like(x)
    for bit in range(16):
        code |= ((x >> bit) & 1) << (2 * bit) | ((y >> bit) & 1) << (2 * bit + 1)
    return code


def _check_tiling(parts: list[Any], n: int) -> None:
    """The parts must cover [0, n) exactly once, or b and the chain starts are wrong."""
    at = 0
    for p in parts:
        if p.start != at:
            raise ValueError(f"bootstrap parts do not tile [0, {n}): a part starts at "
                             f"{p.start}, expected {at}")  # fmt: skip
        at += len(p.weights)
    if at != n:
        raise ValueError(f"bootstrap parts cover [0, {at}), expected [0, {n})")


def chain_b(norm: Any, depth: np.ndarray, per_length: bool) -> np.ndarray | float:
    """The b that Kelemen's weights need for each chain: a chain that keeps one path
    length d (``Traits.per_length_b``) has its own b_d (the direct-emission grid's
    share for d = 1)."""
    if not per_length:
        return float(norm.b)
    return per_length_b(norm.b_sum, norm.b_n, norm.direct)[depth]


def per_length_b(b_sum: np.ndarray, b_n: np.ndarray, direct: float) -> np.ndarray:
    """(M+1,) b_d: each path length's share of b (d = 1 from the direct grid)."""
    b_n = np.asarray(b_n, dtype=np.float64)
    b_d = np.asarray(b_sum, dtype=np.float64) / np.where(b_n > 0, b_n, 1.0)
    b_d[1:2] = float(direct)
    return b_d


def _bucket(s: Any, index: np.ndarray, M: int) -> np.ndarray:
    """Which partial sum of b a sample feeds: its path length for mmlt, else 0.
    Bucket 1 (one-edge paths) is the direct-emission grid's, so it stays empty."""
    if not traits(s).multiplexed:
        return np.zeros(index.size, np.int64)
    return 1 + index % M


def normalization_b(direct: float, b_sum: np.ndarray, b_n: np.ndarray) -> float:
    """b = direct emission + sum over buckets of their mean estimate."""
    used = b_n > 0
    return float(direct + np.sum(b_sum[used] / b_n[used]))


def normalization_se(est: np.ndarray, bucket: np.ndarray, M: int, first: int = 0,
                     direct_var: float = 0.0) -> float:  # fmt: skip
    """Standard error of b: sqrt(direct_var + sum over buckets d >= first of
    var(est_d) / n_d), est (n,) float64 per-sample estimates, bucket (n,) their bucket,
    direct_var the variance of the directly-seen-emitter estimate. The film-position
    columns are stratified, so the i.i.d. formula errs on the high side."""
    var = float(direct_var)
    for d in range(first, M + 1):
        e = est[bucket == d]
        if e.size > 1:
            var += float(np.var(e, ddof=1)) / e.size
    return math.sqrt(var)


def run_unit(ctx: SceneContext, s: Any, unit: int, norm: Any, budget: Budget | None = None
             ) -> tuple[np.ndarray, dict[str, float]]:  # fmt: skip
    """Run chains [unit * chains_per_unit(s), ...) for all their mutations, or until
    their share of the budget (:meth:`Budget.for_open_unit`) is over; units past the
    chains' are separate direct-lighting units."""
    n_chain_units = math.ceil(s.chains / chains_per_unit(s))
    if unit >= n_chain_units:
        return _two_part(run_direct_unit(ctx, s, unit - n_chain_units, budget), 1)
    if budget is not None:
        budget = budget.for_open_unit()
    if traits(s).path_space:
        from . import mlt

        part = 0 if separate_direct(s, ctx.scene) else None
        return _two_part(mlt.run_unit(ctx, s, unit, norm, budget), part)
    contrib, dims = _chain(s)
    w, h, M = s.resolved(ctx.scene)
    cpu = chains_per_unit(s)
    chains = np.arange(unit * cpu, min((unit + 1) * cpu, s.chains))
    film = Film(w, h)
    depth = np.asarray(norm.chain_depth)[chains]
    gain = np.asarray(norm.chain_gain, dtype=np.float64)
    stats = run_chains(ctx, s, chains, np.asarray(norm.chain_start)[chains], depth,
                       mutations_per_chain(s, w * h), film, contrib, dims(M), M,
                       b=chain_b(norm, depth, traits(s).per_length_b),
                       gain=gain[chains] if gain.size else 1.0,
                       budget=budget, first=unit == 0)  # fmt: skip
    stats["nonfinite"] += film.nonfinite
    return _two_part((film.data, stats), 0 if separate_direct(s, ctx.scene) else None)


def _two_part(result: tuple[np.ndarray, dict[str, float]], part: int | None
              ) -> tuple[np.ndarray, dict[str, float]]:  # fmt: skip
    """With separate_direct every unit's film is (2, H, W, 3): the chains' splats in
    [0] and the direct-lighting samples in [1], so that the sum over units keeps the
    two apart and kernel.assemble scales each by the work actually done (a time
    budget may drop units of either kind)."""
    film, counts = result
    if part is None:
        return film, counts
    out = np.zeros((2, *film.shape))
    out[part] = film
    return out, counts


def direct_unit_samples(n_pix: int) -> int:
    """Samples per direct-lighting unit: DIRECT_UNIT_SAMPLES, in whole passes over the
    pixels once that holds one (a deadline then cuts no pixel short)."""
    if n_pix > DIRECT_UNIT_SAMPLES:
        return DIRECT_UNIT_SAMPLES
    return n_pix * (DIRECT_UNIT_SAMPLES // n_pix)


def run_direct_unit(ctx: SceneContext, s: Any, k: int, budget: Budget | None = None
                    ) -> tuple[np.ndarray, dict[str, float]]:  # fmt: skip
    """Samples [k * direct_unit_samples, ...) of the direct-lighting path tracer
    (max depth 2: emitters seen directly and direct lighting, with NEE and MIS)."""
    from . import path as pt
    from .sampled import trace_passes

    w, h, _ = s.resolved(ctx.scene)
    total = direct_spp(s) * w * h
    per = direct_unit_samples(w * h)
    span = k * per, min((k + 1) * per, total)
    film = Film(w, h)
    rng = unit_rng(s.seed, RNG_DIRECT, k)
    samples, vertices = trace_passes(pt.render_samples, ctx, film, span, rng, 2, budget,
                                     first=k == 0)  # fmt: skip
    counts = {"direct_samples": float(samples), "vertices": float(vertices),
              "nonfinite": float(film.nonfinite)}  # fmt: skip
    return film.data, counts


DIRECT_SHARE = 0.05  # of a time budget, for the separate direct-lighting units


def fit_direct(ctx: SceneContext, s: Any, seconds: float, workers: int) -> tuple[Any, float]:
    """(settings, wall seconds of the direct-lighting units) for a time budget.

    Without an explicit direct_spp, the direct units get DIRECT_SHARE of the budget (at
    least DIRECT_SPP samples per pixel): a fixed 16 spp made their noise a floor that
    longer budgets could not lower (egg, mlt: relMSE 0.0047 at 60 s, only 0.0026 at
    240 s, where pssmlt went from 0.0155 to 0.0042)."""
    import dataclasses
    import time

    from . import path as pt

    if not separate_direct(s, ctx.scene):
        return s, 0.0
    w, h, _ = s.resolved(ctx.scene)
    n = min(w * h, 1 << 14)
    t0 = time.perf_counter()
    pt.render_samples(ctx, Film(w, h), 0, n, unit_rng(s.seed, RNG_PROBE, 1), 2)
    rate = n / max(time.perf_counter() - t0, 1e-9) * max(workers, 1)  # samples/s, all workers
    opts = dict(s.options or {})
    if "direct_spp" not in opts:
        opts["direct_spp"] = max(DIRECT_SPP, int(DIRECT_SHARE * seconds * rate / (w * h)))
        s = dataclasses.replace(s, options=opts)
    return s, direct_spp(s) * w * h / rate


@kernel
def metropolis_step(I_x, I_y, u_accept, large, kelemen, p_large, b, gain, pix_x, C_x, pix_y,
                    C_y, X, Y, sums, stats, tally):  # fmt: skip
    """One Metropolis step of every chain i: splat the proposal Y[i] (contributions C_y,
    pixels pix_y, target I_y) weighted a / I(y) and the current state (1 - a) / I(x)
    (Kelemen's weights if ``kelemen``), scaled by gain[i]; accept with u_accept[i] < a,
    else keep (restore) the current row. tally (4,) int64 += accepted, large steps,
    large steps accepted, non-finite targets (which are rejected)."""
    for i in range(I_x.shape[0]):
        Ix = I_x[i]
        a, Iy, bad = acceptance(Ix, I_y[i], 1.0, True)  # Kelemen's mutations are symmetric
        finite = not bad
        if bad:
            tally[3] += 1
        if kelemen:
            w_y = (a + large[i]) / (Iy + p_large * b[i])
            w_x = (1.0 - a) / (Ix + p_large * b[i])
        else:
            w_y, w_x = splat_weights(a, Ix, Iy)
        w_y, w_x = w_y * gain[i], w_x * gain[i]
        for j in range(pix_y.shape[1]):
            if finite and pix_y[i, j] >= 0:
                deposit(sums, stats, pix_y[i, j], C_y[i, j, 0] * w_y, C_y[i, j, 1] * w_y,
                        C_y[i, j, 2] * w_y)  # fmt: skip
            if pix_x[i, j] >= 0:
                deposit(sums, stats, pix_x[i, j], C_x[i, j, 0] * w_x, C_x[i, j, 1] * w_x,
                        C_x[i, j, 2] * w_x)  # fmt: skip
        tally[1] += large[i]
        if not (u_accept[i] < a):
            continue
        tally[0] += 1
        tally[2] += large[i]
        I_x[i] = Iy
        for j in range(X.shape[1]):
            X[i, j] = Y[i, j]
        for j in range(pix_y.shape[1]):
            pix_x[i, j] = pix_y[i, j]
            C_x[i, j, 0], C_x[i, j, 1], C_x[i, j, 2] = C_y[i, j, 0], C_y[i, j, 1], C_y[i, j, 2]


def run_chains(ctx: SceneContext, s: Any, chains: np.ndarray, start: np.ndarray,
               depth: np.ndarray, n_mutations: int, film: Film, contrib: Contribution,
               D: int, M: int, b: float | np.ndarray = 1.0, gain: float | np.ndarray = 1.0,
               budget: Budget | None = None, first: bool = True) -> dict[str, float]:  # fmt: skip
    """Advance chains (n,) in lockstep for n_mutations each, or until the budget's
    deadline (after one mutation if ``first``), splatting into film (each chain's
    splats scaled by its gain, see :func:`chain_starts`). A step is the proposals
    (:func:`pss.propose_lanes`), their contributions (the walk and connection kernels)
    and :func:`metropolis_step`; a chain's splats depend only on (job seed, chain index,
    start state).

    options["kelemen_weights"] switches to Kelemen et al.'s large-step weighting:
    splats (a + large) / (I(y) + p_large b) and (1 - a) / (I(x) + p_large b),
    which pulls large-step samples toward plain BDPT weights in dark regions.
    """
    opts = s.options or {}
    kelemen = bool(opts.get("kelemen_weights", False))
    sigma = float(opts.get("sigma") or 0.0)
    depth_arg = depth if traits(s).per_length_b else None
    keys = stream_keys(s.seed, DOMAIN_CHAIN, chains)
    n = chains.size
    c = np.ascontiguousarray
    # ---- chain state (one row per chain) -----------------------------------------
    X = c(start_samples(ctx, s, start, depth_arg, D, M), dtype=np.float64)  # (n, D) current
    pix_x, C_x, I_x, verts = contrib(ctx, X, depth_arg, M)  # its splats and target
    pix_x, C_x = c(pix_x, dtype=np.int64), c(C_x, dtype=np.float64)
    I_x = c(np.where(np.isfinite(I_x), I_x, 0.0))
    Y, large, u_acc = np.empty_like(X), np.empty(n, bool), np.empty(n)  # the proposals
    # -------------------------------------------------------------------------------
    b_n = c(np.broadcast_to(np.asarray(b, dtype=np.float64), (n,)))
    gain_n = c(np.broadcast_to(np.asarray(gain, dtype=np.float64), (n,)))
    tally = np.zeros(4, np.int64)
    counts = {"vertices": float(verts), "zero_start": float(np.sum(I_x <= 0))}
    steps = 0  # lockstep mutations made (fewer than n_mutations if the deadline came)
    for step in range(n_mutations):
        if budget is not None and budget.over() and not (first and step == 0):
            break
        propose_lanes(keys, step, float(s.p_large), S1, S2, sigma, X, Y, large, u_acc)
        pix_y, C_y, I_y, verts = contrib(ctx, Y, depth_arg, M)
        metropolis_step(I_x, c(I_y, dtype=np.float64), u_acc, large, kelemen, float(s.p_large),
                        b_n, gain_n, pix_x, C_x, c(pix_y, dtype=np.int64),
                        c(C_y, dtype=np.float64), X, Y, film.sums, film.stats, tally)  # fmt: skip
        counts["vertices"] += verts
        steps = step + 1
    counts.update(mutations=float(n * steps), accepted=float(tally[0]),
                  large_steps=float(tally[1]), large_accepted=float(tally[2]),
                  nonfinite=float(tally[3]))  # fmt: skip
    return counts


def probe_rates(ctx: SceneContext, s: Any, seconds: float) -> tuple[float, float]:
    """(mutations/s, bootstrap samples/s) on one core, measured for ~seconds."""
    import time

    contrib, dims = _chain(s)
    _, _, M = s.resolved(ctx.scene)
    n = min(chains_per_unit(s), s.chains)
    # The second block when there is one: the first also estimates the directly seen
    # emitters (~1M camera rays, once per job), which made the rate 5x low on pool.
    b0 = BOOTSTRAP_BLOCK if s.bootstrap > BOOTSTRAP_BLOCK else 0
    t0 = time.perf_counter()
    part = run_bootstrap(ctx, s, b0, min(b0 + BOOTSTRAP_BLOCK, s.bootstrap))
    boot_rate = part.weights.size / max(time.perf_counter() - t0, 1e-9)
    w = np.asarray(part.weights)
    if min_edges(s, ctx.scene) > 1:  # as finish_bootstrap: the chains' (longer) paths only
        index = np.arange(b0, b0 + w.size)
        w = np.where(_bucket(s, index, M) < min_edges(s, ctx.scene), 0.0, w)
    if not np.any(w > 0):
        return 1e5, boot_rate  # the real bootstrap will report the missing light
    table = AliasTable(w)
    start = b0 + table.sample(uniforms(stream_keys(s.seed, 98, np.arange(1)), 0, n)[0])
    depth = _depth_of(s, start, M)
    film = Film(*s.resolved(ctx.scene)[:2])
    # Time a few mutations after the (one-off) evaluation of the start states.
    chain_depth = depth if depth is not None else start * 0

    def chains_for(k: int) -> None:
        if traits(s).path_space:
            from . import mlt

            mlt.run_chains(ctx, s, np.arange(n), start, k, film, M)
        else:
            run_chains(ctx, s, np.arange(n), start, chain_depth, k, film, contrib, dims(M), M)

    # An untimed run first: a kernel's first call in a process (loading it from the
    # cache, its first page faults) once made the short run below slower than the long
    # one, and the ~0 difference planned 403M mutations per unit.
    chains_for(2)
    # Two runs of different lengths: their difference cancels the one-off cost of the
    # start states (evaluating them, the strategy redraw), which would bias the rate low.
    t1 = time.perf_counter()
    chains_for(2)
    t_two = time.perf_counter() - t1
    k = int(np.clip(2 + seconds * 0.5 / max(t_two / 2, 1e-9), 4, 60))
    t2 = time.perf_counter()
    chains_for(k)
    t_k = time.perf_counter() - t2
    # A one-off stall in the short run can still leave no difference to measure; the
    # long run's own rate (start-up included, so low) is then the safe bound.
    if t_k - t_two > 0.05 * t_k:
        return (k - 2) * n / (t_k - t_two), boot_rate
    return k * n / max(t_k, 1e-9), boot_rate

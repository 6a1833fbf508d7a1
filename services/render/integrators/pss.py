"""Primary sample space: counter-based random streams and Kelemen mutations.

Every random number of a chain is ``uniform(key, counter, dim)``: a SplitMix64
hash of the chain's 64-bit key and a position, vectorized over chains. A chain's
key is derived from (job seed, chain index), and a bootstrap sample's key from
(job seed, bootstrap index), so streams are independent of how work is split
into tasks, and no two chains share a stream (pbrt-v4 seeds chains from the
bootstrap index, so chains that resample the same index start in lockstep).

The state of n chains is one ``(n, D)`` float64 array; a proposal is a new array
and "restore on rejection" is keeping the old rows (pbrt-v4's MLTSampler backs up
each modified sample instead). Unlike pbrt, all D dimensions are mutated at every
step rather than lazily when next used: the proposal is still symmetric, so the
chain has the same stationary distribution, and the whole state stays vectorized.
"""

from __future__ import annotations

import numpy as np

GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_ONE_MINUS_EPS = np.nextafter(1.0, 0.0)

# Domains keep the key spaces of different kinds of streams apart.
DOMAIN_BOOTSTRAP = 1
DOMAIN_CHAIN = 2
DOMAIN_LENS_STRATA = 6  # mlt: the lens subpath mutation's per-unit image strata


def mix64(x: np.ndarray) -> np.ndarray:
    """SplitMix64's finalizer on uint64 arrays (a bijection with good avalanche)."""
    with np.errstate(over="ignore"):
        x = (x ^ (x >> np.uint64(30))) * _M1
        x = (x ^ (x >> np.uint64(27))) * _M2
        return x ^ (x >> np.uint64(31))


def stream_keys(seed: int, domain: int, index: np.ndarray) -> np.ndarray:
    """(n,) uint64 keys for streams (seed, domain, index)."""
    with np.errstate(over="ignore"):
        base = mix64(np.array([(seed & 0xFFFFFFFFFFFFFFFF)], dtype=np.uint64) + GOLDEN)
        base = mix64(base ^ (np.uint64(domain) * GOLDEN))
        return mix64(base + np.asarray(index, dtype=np.uint64) * _M2)


def uniforms(keys: np.ndarray, counter: int, dims: int, first: int = 0, count: int | None = None
             ) -> np.ndarray:  # fmt: skip
    """(n, count) float64 uniforms in [0, 1): columns [first, first + count) of block
    ``counter`` (``dims`` numbers per block) of each stream."""
    count = dims - first if count is None else count
    with np.errstate(over="ignore"):
        cols = np.arange(first, first + count, dtype=np.uint64)
        pos = np.uint64(counter) * np.uint64(dims) + cols
        x = mix64(keys[:, None] + (pos[None, :] + np.uint64(1)) * GOLDEN)
    return (x >> np.uint64(11)).astype(np.float64) * (1.0 / 9007199254740992.0)


def wrap01(x: np.ndarray) -> np.ndarray:
    """Wrap into [0, 1): x - floor(x) can round up to 1.0 for tiny negative x."""
    y = x - np.floor(x)
    return np.minimum(y, _ONE_MINUS_EPS)


def kelemen_perturb(x: np.ndarray, u: np.ndarray, s1: float, s2: float) -> np.ndarray:
    """Kelemen et al.'s exponential small step: |dx| = s2 exp(-log(s2/s1) v), random sign.

    x, u: (n, D); u supplies both the sign (u < 1/2) and v (remapped to [0,1)).
    """
    up = u < 0.5
    v = np.where(up, 2.0 * u, 2.0 * u - 1.0)
    dv = s2 * np.exp(-np.log(s2 / s1) * v)
    return wrap01(np.where(up, x + dv, x - dv))


def gaussian_perturb(x: np.ndarray, u: np.ndarray, sigma: float) -> np.ndarray:
    """pbrt-v4's small step: x + N(0, sigma^2), wrapped. u: (n, D) uniforms."""
    from scipy.special import ndtri  # inverse normal cdf, vectorized

    z = ndtri(np.clip(u, 1e-300, _ONE_MINUS_EPS))
    return wrap01(x + sigma * z)


def propose(
    x: np.ndarray,
    keys: np.ndarray,
    step: int,
    p_large: float,
    s1: float = 1.0 / 1024.0,
    s2: float = 1.0 / 64.0,
    sigma: float | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Proposals for n chains at mutation ``step``.

    Returns (y (n, D), large (n,) bool, u_accept (n,)). A large step draws a fresh
    uniform vector; a small step perturbs every dimension (Kelemen's kernel, or a
    Gaussian when ``sigma`` is given).
    """
    n, D = x.shape
    block = 2 + 2 * D  # [large?, accept, D fresh values, D perturbation values]
    u = uniforms(keys, step, block, 0, 2)
    large = u[:, 0] < p_large
    y = np.empty_like(x)
    # Only the numbers a lane uses are generated: fresh ones for large steps,
    # perturbations for small ones (their stream positions stay fixed).
    y[large] = uniforms(keys[large], step, block, 2, D)
    small = ~large
    u_small = uniforms(keys[small], step, block, 2 + D, D)
    x_small = x[small]
    y[small] = (gaussian_perturb(x_small, u_small, sigma) if sigma
                else kelemen_perturb(x_small, u_small, s1, s2))  # fmt: skip
    return y, large, u[:, 1]

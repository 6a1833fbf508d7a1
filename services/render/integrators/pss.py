"""Primary sample space: counter-based random streams and Kelemen mutations.

Every random number of a chain is ``uniform(key, counter, dim)``: a SplitMix64
hash of the chain's 64-bit key and a position, vectorized over chains. A chain's
key is derived from (job seed, chain index), and a bootstrap sample's key from
(job seed, bootstrap index), so streams are independent of how work is split
into tasks, and no two chains share a stream (pbrt-v4 seeds chains from the
bootstrap index, so chains that resample the same index start in lockstep).

The state of n chains is one ``(n, D)`` float64 array; a proposal is a second one
(:func:`propose_lanes`, one lane per chain) and "restore on rejection" is keeping the
old row (pbrt-v4's MLTSampler backs up each modified sample instead). Unlike pbrt,
all D dimensions are mutated at every step rather than lazily when next used: the
proposal is still symmetric, so the chain has the same stationary distribution.
"""

from __future__ import annotations

import math

import numpy as np

from ..jit import kernel, lane
from ..streams import uniform

GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_ONE_MINUS_EPS = np.nextafter(1.0, 0.0)
ONE_MINUS_EPS = float(_ONE_MINUS_EPS)
S1, S2 = 1.0 / 1024.0, 1.0 / 64.0  # Kelemen's small-step range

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
    keys = np.ascontiguousarray(keys, dtype=np.uint64).reshape(-1)
    out = np.empty((keys.shape[0], count))
    _uniform_lanes(keys, np.uint64(counter) * np.uint64(dims) + np.uint64(first), out)
    return out


@kernel
def _uniform_lanes(keys, pos0, out):
    """out[i, j] = uniform(keys[i], pos0 + j) (the lanes' own streams.uniform)."""
    for i in range(out.shape[0]):
        for j in range(out.shape[1]):
            out[i, j] = uniform(keys[i], pos0 + np.uint64(j))


def wrap01(x: np.ndarray) -> np.ndarray:
    """Wrap into [0, 1): x - floor(x) can round up to 1.0 for tiny negative x."""
    y = x - np.floor(x)
    return np.minimum(y, _ONE_MINUS_EPS)


@lane
def wrap(x):
    """x wrapped into [0, 1) (x - floor(x) can round up to 1.0 for tiny negative x)."""
    return min(x - math.floor(x), ONE_MINUS_EPS)


@lane
def kelemen_step(x, u, s1, s2):
    """Kelemen et al.'s exponential small step of x: |dx| = s2 exp(-log(s2/s1) v), up
    for u < 1/2 (v = 2u) and down otherwise (v = 2u - 1)."""
    up = u < 0.5
    v = 2.0 * u if up else 2.0 * u - 1.0
    dv = s2 * math.exp(-math.log(s2 / s1) * v)
    return wrap(x + dv if up else x - dv)


# Wichura's AS241 (PPND16): the inverse normal cdf to ~1e-16, in closed form.
_A = (3.387132872796366608, 133.14166789178437745, 1971.5909503065514427,
      13731.693765509461125, 45921.953931549871457, 67265.770927008700853,
      33430.575583588128105, 2509.0809287301226727)  # fmt: skip
_B = (1.0, 42.313330701600911252, 687.1870074920579083, 5394.1960214247511077,
      21213.794301586595867, 39307.89580009271061, 28729.085735721942674,
      5226.495278852545925)  # fmt: skip
_C = (1.42343711074968357734, 4.6303378461565452959, 5.7694972214606914055,
      3.64784832476320460504, 1.27045825245236838258, 0.24178072517745061177,
      0.0227238449892691845833, 7.7454501427834140764e-4)  # fmt: skip
_D = (1.0, 2.05319162663775882187, 1.6763848301838038494, 0.68976733498510000455,
      0.14810397642748007459, 0.0151986665636164571966, 5.475938084995344946e-4,
      1.05075007164441684324e-9)  # fmt: skip
_E = (6.6579046435011037772, 5.4637849111641143699, 1.7848265399172913358,
      0.29656057182850489123, 0.026532189526576123093, 0.0012426609473880784386,
      2.71155556874348757815e-5, 2.01033439929228813265e-7)  # fmt: skip
_F = (1.0, 0.59983220655588793769, 0.13692988092273580531, 0.0148753612908506148525,
      7.868691311456132591e-4, 1.8463183175100546818e-5, 1.4215117583164458887e-7,
      2.04426310338993978564e-15)  # fmt: skip


@lane
def _ratio(c, d, r):
    """(c0 + c1 r + ... + c7 r^7) / (d0 + d1 r + ... + d7 r^7), Horner's rule."""
    num = ((((((c[7] * r + c[6]) * r + c[5]) * r + c[4]) * r + c[3]) * r + c[2]) * r + c[1]) * r
    den = ((((((d[7] * r + d[6]) * r + d[5]) * r + d[4]) * r + d[3]) * r + d[2]) * r + d[1]) * r
    return (num + c[0]) / (den + d[0])


@lane
def ndtri(p):
    """The standard normal quantile of p in (0, 1) (odd about p = 1/2 by construction)."""
    q = p - 0.5
    if abs(q) <= 0.425:
        return q * _ratio(_A, _B, 0.180625 - q * q)
    r = math.sqrt(-math.log(p if q < 0.0 else 1.0 - p))
    z = _ratio(_C, _D, r - 1.6) if r <= 5.0 else _ratio(_E, _F, r - 5.0)
    return -z if q < 0.0 else z


@lane
def gaussian_step(x, u, sigma):
    """pbrt-v4's small step: x + N(0, sigma^2) (z from u), wrapped."""
    return wrap(x + sigma * ndtri(min(max(u, 1e-300), ONE_MINUS_EPS)))


@kernel
def _perturb_lanes(X, U, s1, s2, sigma, Y):
    for i in range(X.shape[0]):
        for j in range(X.shape[1]):
            if sigma > 0.0:
                Y[i, j] = gaussian_step(X[i, j], U[i, j], sigma)
            else:
                Y[i, j] = kelemen_step(X[i, j], U[i, j], s1, s2)


def kelemen_perturb(x: np.ndarray, u: np.ndarray, s1: float, s2: float) -> np.ndarray:
    """:func:`kelemen_step` of every entry of x (n, D) with u (n, D)."""
    y = np.empty(np.shape(x))
    _perturb_lanes(_f64(x), _f64(u), s1, s2, 0.0, y)
    return y


def gaussian_perturb(x: np.ndarray, u: np.ndarray, sigma: float) -> np.ndarray:
    """:func:`gaussian_step` of every entry of x (n, D) with u (n, D)."""
    y = np.empty(np.shape(x))
    _perturb_lanes(_f64(x), _f64(u), S1, S2, float(sigma), y)
    return y


def _f64(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64)


@kernel
def propose_lanes(keys, step, p_large, s1, s2, sigma, X, Y, large, u_accept):
    """Chain i's proposal Y[i] from X[i] at mutation ``step``: block ``step`` of its
    stream is [large?, accept, D fresh values, D perturbation values] and only the
    numbers a lane uses are drawn (their positions stay fixed). sigma > 0: Gaussian
    small steps, else Kelemen's."""
    n, D = X.shape
    block = np.uint64(2 + 2 * D)
    for i in range(n):
        key, base = keys[i], np.uint64(step) * block
        lg = uniform(key, base) < p_large
        large[i], u_accept[i] = lg, uniform(key, base + np.uint64(1))
        for j in range(D):
            if lg:
                Y[i, j] = uniform(key, base + np.uint64(2 + j))
                continue
            u = uniform(key, base + np.uint64(2 + D + j))
            if sigma > 0.0:
                Y[i, j] = gaussian_step(X[i, j], u, sigma)
            else:
                Y[i, j] = kelemen_step(X[i, j], u, s1, s2)


def propose(
    x: np.ndarray,
    keys: np.ndarray,
    step: int,
    p_large: float,
    s1: float = S1,
    s2: float = S2,
    sigma: float | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Proposals for n chains at mutation ``step`` (:func:`propose_lanes`).

    Returns (y (n, D), large (n,) bool, u_accept (n,)). A large step draws a fresh
    uniform vector; a small step perturbs every dimension (Kelemen's kernel, or a
    Gaussian when ``sigma`` is given).
    """
    n = x.shape[0]
    y, large, u = np.empty(np.shape(x)), np.empty(n, bool), np.empty(n)
    propose_lanes(np.ascontiguousarray(keys, dtype=np.uint64), int(step), float(p_large),
                  float(s1), float(s2), float(sigma or 0.0), _f64(x), y, large, u)  # fmt: skip
    return y, large, u

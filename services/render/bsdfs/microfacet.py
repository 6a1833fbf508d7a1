"""Isotropic GGX and Beckmann microfacet distributions for one lane.

Mirrors Mitsuba 3's ``MicrofacetDistribution`` (include/mitsuba/render/microfacet.h)
with ``sample_visible = true``: the normal distribution ``D`` (:func:`ndf`), Smith's
``G1`` (:func:`g1`; the separable ``G = G1(wo) G1(wi)``) and visible-normal sampling
(:func:`sample_visible`, density ``D_wo(m) = G1(wo, m) |wo.m| D(m) / cos(wo)``). Every
function takes the lane's ``dist`` (GGX or BECKMANN; anything else is GGX) and
``alpha`` (clamped to >= 1e-4 like Mitsuba's ``configure()``). Directions are local
shading-frame 3-tuples.

Sampling:

* GGX: Heitz, "Sampling the GGX Distribution of Visible Normals" (JCGT 2018). It
  draws exactly the same distribution as Mitsuba's slope-space routine (Heitz 2017).
* Beckmann: Mitsuba's ``sample_visible_11``: Jakob's numerically inverted CDF of the
  visible slopes ("An Improved Visible Normal Sampling Routine for the Beckmann
  Distribution"), three Newton steps in the erf domain, then stretch/rotate.

Deliberate numeric deviation from Mitsuba: Beckmann ``G1`` uses the exact Smith
``Lambda`` (erf based) instead of Walter's rational fit (< 0.35 % error, G1 := 1 for
a >= 1.6). The visible-normal sampler draws from the *exact* VNDF, so only the exact
``G1`` makes the visible-normal density the true density of :func:`sample_visible`,
which the path weights (f cos / pdf) and BDPT/MLT MIS rely on. The uniform clamp of the
Beckmann sampler is 1e-12 (float64) instead of Mitsuba's float32 1e-6.

The array forms :func:`erf`, :func:`erfc`, :func:`erfinv`, :func:`eval_d` and
:func:`smith_g1` (k lanes at once) are kernels over these lanes, for tests and tools.
"""

from __future__ import annotations

import math

import numpy as np

from ..jit import kernel, lane
from ..scene.compiled import BECKMANN
from ..trig import sincos_2pi
from ..vecmath import cross, dot, normalize, row
from . import special

__all__ = ["ALPHA_MIN", "erf", "erfc", "erfinv", "eval_d", "g1", "ndf", "sample_visible",
           "smith_g1"]  # fmt: skip

ALPHA_MIN = 1e-4
INV_SQRT_PI = 1.0 / math.sqrt(math.pi)
EPS = 2.0**-52  # float64 machine epsilon


@lane
def clamp(x, lo, hi):
    return min(max(x, lo), hi)


@lane
def clamp_alpha(alpha):
    return max(alpha, ALPHA_MIN)


# ---------------------------------------------------------------- distributions
@lane
def ndf(dist, alpha, m):
    """Microfacet normal distribution D(m); 0 for m.z <= 0 (Mitsuba)."""
    a = clamp_alpha(alpha)
    a2 = a * a
    xy2 = m[0] * m[0] + m[1] * m[1]
    z = m[2]
    z2 = z * z
    if dist == BECKMANN:
        d = math.exp(-xy2 / (a2 * z2)) / (math.pi * a2 * z2 * z2)
    else:
        t = xy2 / a2 + z2
        d = 1.0 / (math.pi * a2 * (t * t))
    if math.isfinite(d) and d * z > 1e-20:
        return d
    return 0.0


@lane
def lambda_beckmann(a):
    """Smith Lambda of Beckmann for a = 1 / (alpha tan theta) > 0 (exact)."""
    return 0.5 * (math.exp(-a * a) * INV_SQRT_PI / a - special.erfc(a))


@lane
def g1(dist, alpha, v, m):
    """Smith's G1(v, m) in [0, 1]; 0 if v sees the back of m."""
    a = clamp_alpha(alpha)
    xy_alpha_2 = a * a * (v[0] * v[0] + v[1] * v[1])
    tan_theta_alpha_2 = xy_alpha_2 / (v[2] * v[2])
    if xy_alpha_2 == 0.0:
        g = 1.0
    elif dist == BECKMANN:
        inv_a = math.sqrt(tan_theta_alpha_2)  # 1 / a
        ok = inv_a > 0.0 and inv_a < 1e300  # a = 0 or inf: grazing
        g = 1.0 / (1.0 + lambda_beckmann(1.0 / inv_a)) if ok else 0.0
    else:
        g = 2.0 / (1.0 + math.sqrt(1.0 + tan_theta_alpha_2))
    if dot(v, m) * v[2] <= 0.0 or not math.isfinite(g):
        return 0.0
    return g


# ------------------------------------------------------------------- sampling
@lane
def sample_ggx(a, wo, u0, u1):
    """Heitz 2018 VNDF sampling (isotropic), wo.z > 0 -> a microfacet normal."""
    vh = normalize((a * wo[0], a * wo[1], wo[2]))
    lensq = vh[0] * vh[0] + vh[1] * vh[1]
    if lensq > 0.0:
        inv = 1.0 / math.sqrt(lensq)
        t1v = (-vh[1] * inv, vh[0] * inv, 0.0)
    else:
        t1v = (1.0, 0.0, 0.0)  # any tangent will do at normal incidence
    t2v = cross(vh, t1v)
    r = math.sqrt(u0)
    sin_phi, cos_phi = sincos_2pi(u1)
    t1, t2 = r * cos_phi, r * sin_phi
    s = 0.5 * (1.0 + vh[2])
    t2 = (1.0 - s) * math.sqrt(max(0.0, 1.0 - t1 * t1)) + s * t2
    t3 = math.sqrt(max(0.0, 1.0 - t1 * t1 - t2 * t2))
    nh = (t1 * t1v[0] + t2 * t2v[0] + t3 * vh[0], t1 * t1v[1] + t2 * t2v[1] + t3 * vh[1],
          t1 * t1v[2] + t2 * t2v[2] + t3 * vh[2])  # fmt: skip
    return normalize((a * nh[0], a * nh[1], max(0.0, nh[2])))


@lane
def sample_visible_11_beckmann(cos_theta_i, u0, u1):
    """Mitsuba's Beckmann ``sample_visible_11``: slopes (x, y) for alpha = 1."""
    cos_theta_i = clamp(cos_theta_i, 1e-12, 1.0)
    tan_theta_i = math.sqrt(max(0.0, 1.0 - cos_theta_i * cos_theta_i)) / cos_theta_i
    tan_theta_i = max(tan_theta_i, 1e-12)
    cot_theta_i = 1.0 / tan_theta_i
    maxval = special.erf(cot_theta_i)  # search interval, parameterized in the erf() domain
    u0 = clamp(u0, 1e-12, 1.0 - 1e-12)
    u1 = clamp(u1, 1e-12, 1.0 - 1e-12)
    # initial guess: the analytic solution for theta_i = pi/2
    x = maxval - (maxval + 1.0) * special.erf(math.sqrt(-math.log(u0)))
    # normalization factor of the CDF
    ux = u0 * (1.0 + maxval + INV_SQRT_PI * tan_theta_i * math.exp(-(cot_theta_i * cot_theta_i)))
    for _ in range(3):  # three Newton iterations, as in Mitsuba
        slope = special.erfinv(x)
        value = 1.0 + x + INV_SQRT_PI * tan_theta_i * math.exp(-slope * slope) - ux
        derivative = 1.0 - slope * tan_theta_i
        x = x - value / (derivative if derivative > 1e-300 else 1e-300)
        x = clamp(x, -1.0, maxval)  # float64 guard; never active once converged
    return special.erfinv(x), special.erfinv(2.0 * u1 - 1.0)


@lane
def sample_beckmann(a, wo, u0, u1):
    """Stretch wo to alpha = 1, sample the slopes, rotate and unstretch them."""
    wi_p = normalize((a * wo[0], a * wo[1], wo[2]))
    r2 = wi_p[0] * wi_p[0] + wi_p[1] * wi_p[1]
    if r2 <= 4.0 * EPS:
        cos_phi, sin_phi = 1.0, 0.0
    else:
        inv = 1.0 / math.sqrt(r2)
        cos_phi = clamp(wi_p[0] * inv, -1.0, 1.0)
        sin_phi = clamp(wi_p[1] * inv, -1.0, 1.0)
    slope_x, slope_y = sample_visible_11_beckmann(wi_p[2], u0, u1)
    sx = (cos_phi * slope_x - sin_phi * slope_y) * a
    sy = (sin_phi * slope_x + cos_phi * slope_y) * a
    return normalize((-sx, -sy, 1.0))


@lane
def sample_visible(dist, alpha, wo, u0, u1):
    """A visible microfacet normal for wo (wo.z > 0 required), (u0, u1) in [0, 1)^2.

    Density (solid angle, over m): G1(wo, m) |wo.m| D(m) / cos(wo).
    """
    a = clamp_alpha(alpha)
    if dist == BECKMANN:
        return sample_beckmann(a, wo, u0, u1)
    return sample_ggx(a, wo, u0, u1)


# ------------------------------------------------------------------ array forms
@kernel
def _special_kernel(which, x, out):
    for i in range(x.shape[0]):
        if which == 0:
            out[i] = special.erf(x[i])
        elif which == 1:
            out[i] = special.erfc(x[i])
        else:
            out[i] = special.erfinv(x[i])


def _special(which: int, x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    flat = np.ascontiguousarray(x).reshape(-1)
    out = np.empty_like(flat)
    _special_kernel(which, flat, out)
    return out.reshape(x.shape)


def erf(x: np.ndarray) -> np.ndarray:
    """Error function, elementwise (:func:`.special.erf`)."""
    return _special(0, x)


def erfc(x: np.ndarray) -> np.ndarray:
    """Complementary error function, elementwise (:func:`.special.erfc`)."""
    return _special(1, x)


def erfinv(x: np.ndarray) -> np.ndarray:
    """Inverse error function, elementwise (:func:`.special.erfinv`), always finite."""
    return _special(2, x)


@kernel
def _distribution_kernel(which, dist, alpha, v, m, out):
    for i in range(out.shape[0]):
        if which == 0:
            out[i] = ndf(dist[i], alpha[i], row(m, i))
        else:
            out[i] = g1(dist[i], alpha[i], row(v, i), row(m, i))


def _lanes(which: int, dist, alpha, v, m) -> np.ndarray:
    m = np.ascontiguousarray(m, dtype=np.float64).reshape(-1, 3)
    n = m.shape[0]
    v = m if v is None else np.ascontiguousarray(v, dtype=np.float64).reshape(n, 3)
    dist = np.ascontiguousarray(np.broadcast_to(dist, (n,)), dtype=np.int32)
    alpha = np.ascontiguousarray(np.broadcast_to(alpha, (n,)), dtype=np.float64)
    out = np.empty(n)
    _distribution_kernel(which, dist, alpha, v, m, out)
    return out


def eval_d(dist: np.ndarray, alpha: np.ndarray, m: np.ndarray) -> np.ndarray:
    """D(m) of k lanes: dist (k,) int, alpha (k,), m (k, 3) -> (k,) float64."""
    return _lanes(0, dist, alpha, None, m)


def smith_g1(dist: np.ndarray, alpha: np.ndarray, v: np.ndarray, m: np.ndarray) -> np.ndarray:
    """Smith's G1(v, m) of k lanes -> (k,) float64 in [0, 1]."""
    return _lanes(1, dist, alpha, v, m)

"""Isotropic GGX and Beckmann microfacet distributions, vectorized over lanes.

Mirrors Mitsuba 3's ``MicrofacetDistribution`` (include/mitsuba/render/microfacet.h)
with ``sample_visible = true``: ``D`` (:func:`eval_d`), Smith's ``G1`` and the
separable ``G = G1(wo) G1(wi)``, visible-normal sampling and its pdf. Every function
takes per-lane ``dist`` (GGX or BECKMANN, (k,) int32) and ``alpha`` ((k,) float64,
clamped to >= 1e-4 like Mitsuba's ``configure()``). Directions are in the local
shading frame, (k, 3) float64.

Sampling:

* GGX: Heitz, "Sampling the GGX Distribution of Visible Normals" (JCGT 2018). It
  draws exactly the same distribution as Mitsuba's slope-space routine (Heitz 2017).
* Beckmann: Mitsuba's ``sample_visible_11``: Jakob's numerically inverted CDF of the
  visible slopes ("An Improved Visible Normal Sampling Routine for the Beckmann
  Distribution"), three Newton steps in the erf domain, then stretch/rotate.

Deliberate numeric deviation from Mitsuba: Beckmann ``G1`` uses the exact Smith
``Lambda`` (erf based) instead of Walter's rational fit (< 0.35 % error, G1 := 1 for
a >= 1.6). The visible-normal sampler draws from the *exact* VNDF, so only the exact
``G1`` makes :func:`pdf_visible` the true density of :func:`sample_visible`, which the
path weights (f cos / pdf) and BDPT/MLT MIS rely on. The uniform clamp of the Beckmann
sampler is 1e-12 (float64) instead of Mitsuba's float32 1e-6.

erf/erfc (Cephes ndtr rational fits) and erfinv (Giles 2010, double precision) are
implemented here in numpy so the renderer does not need scipy at run time.
"""

from __future__ import annotations

import numpy as np

from ..scene.compiled import BECKMANN

__all__ = [
    "ALPHA_MIN",
    "erf",
    "erfc",
    "erfinv",
    "eval_d",
    "pdf_visible",
    "sample_visible",
    "smith_g",
    "smith_g1",
]

ALPHA_MIN = 1e-4
INV_SQRT_PI = 1.0 / np.sqrt(np.pi)

# ---------------------------------------------------------------------------- erf
# fmt: off
# Cephes (S. L. Moshier) ndtr.c coefficients, highest degree first.
_ERF_T = (9.60497373987051638749e0, 9.00260197203842689217e1, 2.23200534594684319226e3,
          7.00332514112805075473e3, 5.55923013010394962768e4)
_ERF_U = (1.0, 3.35617141647503099647e1, 5.21357949780152679795e2, 4.59432382970980127987e3,
          2.26290000613890934246e4, 4.92673942608635921086e4)
_ERFC_P = (2.46196981473530512524e-10, 5.64189564831068821977e-1, 7.46321056442269912687e0,
           4.86371970985681366614e1, 1.96520832956077098242e2, 5.26445194995477358631e2,
           9.34528527171957607540e2, 1.02755188689515710272e3, 5.57535335369399327526e2)
_ERFC_Q = (1.0, 1.32281951154744992508e1, 8.67072140885989742329e1, 3.54937778887819891062e2,
           9.75708501743205489753e2, 1.82390916687909736289e3, 2.24633760818710981792e3,
           1.65666309194161350182e3, 5.57535340817727675546e2)
_ERFC_R = (5.64189583547755073984e-1, 1.27536670759978104416e0, 5.01905042251180477414e0,
           6.16021097993053585195e0, 7.40974269950448939160e0, 2.97886665372100240670e0)
_ERFC_S = (1.0, 2.26052863220117276590e0, 9.39603524938001434673e0, 1.20489539808096656605e1,
           1.70814450747565897222e1, 9.60896809063285878198e0, 3.36907645100081516050e0)

# Giles, "Approximating the erfinv function" (GPU Computing Gems, 2010), double version.
_GILES_1 = (-3.6444120640178196996e-21, -1.685059138182016589e-19, 1.2858480715256400167e-18,
            1.115787767802518096e-17, -1.333171662854620906e-16, 2.0972767875968561637e-17,
            6.6376381343583238325e-15, -4.0545662729752068639e-14, -8.1519341976054721522e-14,
            2.6335093153082322977e-12, -1.2975133253453532498e-11, -5.4154120542946279317e-11,
            1.051212273321532285e-09, -4.1126339803469836976e-09, -2.9070369957882005086e-08,
            4.2347877827932403518e-07, -1.3654692000834678645e-06, -1.3882523362786468719e-05,
            0.0001867342080340571352, -0.00074070253416626697512, -0.0060336708714301490533,
            0.24015818242558961693, 1.6536545626831027356)
_GILES_2 = (2.2137376921775787049e-09, 9.0756561938885390979e-08, -2.7517406297064545428e-07,
            1.8239629214389227755e-08, 1.5027403968909827627e-06, -4.013867526981545969e-06,
            2.9234449089955446044e-06, 1.2475304481671778723e-05, -4.7318229009055733981e-05,
            6.8284851459573175448e-05, 2.4031110387097893999e-05, -0.0003550375203628474796,
            0.00095328937973738049703, -0.0016882755560235047313, 0.0024914420961078508066,
            -0.0037512085075692412107, 0.005370914553590063617, 1.0052589676941592334,
            3.0838856104922207635)
_GILES_3 = (-2.7109920616438573243e-11, -2.5556418169965252055e-10, 1.5076572693500548083e-09,
            -3.7894654401267369937e-09, 7.6157012080783393804e-09, -1.4960026627149240478e-08,
            2.9147953450901080826e-08, -6.7711997758452339498e-08, 2.2900482228026654717e-07,
            -9.9298272942317002539e-07, 4.5260625972231537039e-06, -1.9681778105531670567e-05,
            7.5995277030017761139e-05, -0.00021503011930044477347, -0.00013871931833623122026,
            1.0103004648645343977, 4.8499064014085844221)
# fmt: on


def _poly(x: np.ndarray, c: tuple[float, ...]) -> np.ndarray:
    """Horner evaluation, coefficients highest degree first."""
    r = np.full_like(x, c[0])
    for ci in c[1:]:
        r = r * x + ci
    return r


def erfc(x: np.ndarray) -> np.ndarray:
    """Complementary error function, (k,) float64 -> (k,), ~1e-15 relative (Cephes)."""
    x = np.asarray(x, dtype=np.float64)
    ax = np.abs(x)
    out = np.empty_like(x)
    small = ax < 1.0
    xs = x[small]
    z = xs * xs
    out[small] = 1.0 - xs * _poly(z, _ERF_T) / _poly(z, _ERF_U)
    big = ~small
    ab = np.minimum(ax[big], 30.0)  # erfc(30) underflows to 0 anyway
    mid = ab < 8.0
    p = np.where(
        mid, _poly(ab, _ERFC_P) / _poly(ab, _ERFC_Q), _poly(ab, _ERFC_R) / _poly(ab, _ERFC_S)
    )
    y = np.exp(-ab * ab) * p
    out[big] = np.where(x[big] < 0.0, 2.0 - y, y)
    return out


def erf(x: np.ndarray) -> np.ndarray:
    """Error function, (k,) float64 -> (k,) (Cephes)."""
    x = np.asarray(x, dtype=np.float64)
    small = np.abs(x) <= 1.0
    out = np.empty_like(x)
    xs = x[small]
    z = xs * xs
    out[small] = xs * _poly(z, _ERF_T) / _poly(z, _ERF_U)
    xb = x[~small]
    out[~small] = np.copysign(1.0 - erfc(np.abs(xb)), xb)
    return out


def erfinv(x: np.ndarray) -> np.ndarray:
    """Inverse error function on (-1, 1) (Giles 2010, double precision).

    Arguments are clamped to +-(1 - 2^-53), so the result is always finite (|y| < 5.9).
    """
    x = np.clip(np.asarray(x, dtype=np.float64), -1.0 + 2.0**-53, 1.0 - 2.0**-53)
    w = -np.log((1.0 - x) * (1.0 + x))
    p = np.empty_like(x)
    b1 = w < 6.25
    b3 = w >= 16.0
    b2 = ~(b1 | b3)
    p[b1] = _poly(w[b1] - 3.125, _GILES_1)
    p[b2] = _poly(np.sqrt(w[b2]) - 3.25, _GILES_2)
    p[b3] = _poly(np.sqrt(w[b3]) - 5.0, _GILES_3)
    return p * x


# ---------------------------------------------------------------- distributions
def _alpha(alpha: np.ndarray) -> np.ndarray:
    return np.maximum(np.asarray(alpha, dtype=np.float64), ALPHA_MIN)


def eval_d(dist: np.ndarray, alpha: np.ndarray, m: np.ndarray) -> np.ndarray:
    """Microfacet normal distribution D(m), (k,) float64; 0 for m.z <= 0 (Mitsuba)."""
    a = _alpha(alpha)
    a2 = a * a
    x2, y2, z = m[:, 0] ** 2, m[:, 1] ** 2, m[:, 2]
    z2 = z * z
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        beck = np.exp(-(x2 + y2) / (a2 * z2)) / (np.pi * a2 * z2 * z2)
        ggx = 1.0 / (np.pi * a2 * ((x2 + y2) / a2 + z2) ** 2)
        d = np.where(dist == BECKMANN, beck, ggx)
        ok = np.isfinite(d) & (d * z > 1e-20)
    return np.where(ok, d, 0.0)


def _lambda_beckmann(a: np.ndarray) -> np.ndarray:
    """Smith Lambda of Beckmann for a = 1 / (alpha tan theta) > 0 (exact)."""
    return 0.5 * (np.exp(-a * a) * INV_SQRT_PI / a - erfc(a))


def smith_g1(dist: np.ndarray, alpha: np.ndarray, v: np.ndarray, m: np.ndarray) -> np.ndarray:
    """Smith's G1(v, m), (k,) float64 in [0, 1]; 0 if v sees the back of m."""
    a = _alpha(alpha)
    xy_alpha_2 = a * a * (v[:, 0] ** 2 + v[:, 1] ** 2)
    z2 = v[:, 2] ** 2
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        tan_theta_alpha_2 = xy_alpha_2 / z2
        ggx = 2.0 / (1.0 + np.sqrt(1.0 + tan_theta_alpha_2))
        inv_a = np.sqrt(tan_theta_alpha_2)  # 1 / a
    g = ggx
    beck = dist == BECKMANN
    if np.any(beck):
        ia = inv_a[beck]
        ok = (ia > 0.0) & np.isfinite(ia) & (ia < 1e300)
        gb = np.zeros_like(ia)
        gb[ok] = 1.0 / (1.0 + _lambda_beckmann(1.0 / ia[ok]))
        g = g.copy()
        g[beck] = gb
    g = np.where(xy_alpha_2 == 0.0, 1.0, g)
    g = np.where((np.einsum("ki,ki->k", v, m) * v[:, 2] <= 0.0) | ~np.isfinite(g), 0.0, g)
    return g


def smith_g(
    dist: np.ndarray, alpha: np.ndarray, wo: np.ndarray, wi: np.ndarray, m: np.ndarray
) -> np.ndarray:
    """Separable Smith shadowing-masking G1(wo, m) G1(wi, m), (k,) float64."""
    return smith_g1(dist, alpha, wo, m) * smith_g1(dist, alpha, wi, m)


def pdf_visible(dist: np.ndarray, alpha: np.ndarray, wo: np.ndarray, m: np.ndarray) -> np.ndarray:
    """Density of visible normals D_wo(m) = G1(wo, m) |wo.m| D(m) / cos(wo), (k,)."""
    cos_o = wo[:, 2]
    num = eval_d(dist, alpha, m) * smith_g1(dist, alpha, wo, m)
    num = num * np.abs(np.einsum("ki,ki->k", wo, m))
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        r = num / cos_o
    return np.where((cos_o > 0.0) & np.isfinite(r), r, 0.0)


# ------------------------------------------------------------------- sampling
def _normalize(v: np.ndarray) -> np.ndarray:
    n = np.sqrt(np.einsum("ki,ki->k", v, v))
    return v / np.where(n > 0.0, n, 1.0)[:, None]


def _sample_ggx(a: np.ndarray, wo: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Heitz 2018 VNDF sampling (isotropic), wo.z > 0 -> (k, 3) microfacet normals."""
    vh = _normalize(np.column_stack([a * wo[:, 0], a * wo[:, 1], wo[:, 2]]))
    lensq = vh[:, 0] ** 2 + vh[:, 1] ** 2
    has = lensq > 0.0
    inv = 1.0 / np.sqrt(lensq[has])
    t1v = np.zeros_like(vh)
    t1v[:, 0] = 1.0  # any tangent will do at normal incidence
    t1v[has, 0] = -vh[has, 1] * inv
    t1v[has, 1] = vh[has, 0] * inv
    t2v = np.cross(vh, t1v)
    r = np.sqrt(u[:, 0])
    phi = 2.0 * np.pi * u[:, 1]
    t1, t2 = r * np.cos(phi), r * np.sin(phi)
    s = 0.5 * (1.0 + vh[:, 2])
    t2 = (1.0 - s) * np.sqrt(np.maximum(0.0, 1.0 - t1 * t1)) + s * t2
    t3 = np.sqrt(np.maximum(0.0, 1.0 - t1 * t1 - t2 * t2))
    nh = t1[:, None] * t1v + t2[:, None] * t2v + t3[:, None] * vh
    return _normalize(np.column_stack([a * nh[:, 0], a * nh[:, 1], np.maximum(0.0, nh[:, 2])]))


def _sample_visible_11_beckmann(cos_theta_i: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Mitsuba's Beckmann ``sample_visible_11``: (k,) cos, (k, 2) u -> (k, 2) slopes."""
    cos_theta_i = np.clip(cos_theta_i, 1e-12, 1.0)
    tan_theta_i = np.sqrt(np.maximum(0.0, 1.0 - cos_theta_i * cos_theta_i)) / cos_theta_i
    tan_theta_i = np.maximum(tan_theta_i, 1e-12)
    cot_theta_i = 1.0 / tan_theta_i
    maxval = erf(cot_theta_i)  # search interval, parameterized in the erf() domain
    u = np.clip(u, 1e-12, 1.0 - 1e-12)
    # initial guess: the analytic solution for theta_i = pi/2
    x = maxval - (maxval + 1.0) * erf(np.sqrt(-np.log(u[:, 0])))
    # normalization factor of the CDF
    ux = u[:, 0] * (1.0 + maxval + INV_SQRT_PI * tan_theta_i * np.exp(-(cot_theta_i**2)))
    for _ in range(3):  # three Newton iterations, as in Mitsuba
        slope = erfinv(x)
        value = 1.0 + x + INV_SQRT_PI * tan_theta_i * np.exp(-slope * slope) - ux
        derivative = 1.0 - slope * tan_theta_i
        x = x - value / np.where(derivative > 1e-300, derivative, 1e-300)
        x = np.clip(x, -1.0, maxval)  # float64 guard; never active once converged
    return np.column_stack([erfinv(x), erfinv(2.0 * u[:, 1] - 1.0)])


def _sample_beckmann(a: np.ndarray, wo: np.ndarray, u: np.ndarray) -> np.ndarray:
    wi_p = _normalize(np.column_stack([a * wo[:, 0], a * wo[:, 1], wo[:, 2]]))
    r2 = wi_p[:, 0] ** 2 + wi_p[:, 1] ** 2
    deg = r2 <= 4.0 * np.finfo(np.float64).eps
    inv = 1.0 / np.sqrt(np.where(deg, 1.0, r2))
    cos_phi = np.where(deg, 1.0, np.clip(wi_p[:, 0] * inv, -1.0, 1.0))
    sin_phi = np.where(deg, 0.0, np.clip(wi_p[:, 1] * inv, -1.0, 1.0))
    slope = _sample_visible_11_beckmann(wi_p[:, 2], u)
    sx = (cos_phi * slope[:, 0] - sin_phi * slope[:, 1]) * a
    sy = (sin_phi * slope[:, 0] + cos_phi * slope[:, 1]) * a
    return _normalize(np.column_stack([-sx, -sy, np.ones_like(sx)]))


def sample_visible(
    dist: np.ndarray, alpha: np.ndarray, wo: np.ndarray, u: np.ndarray
) -> np.ndarray:
    """Sample a visible microfacet normal for wo (wo.z > 0 required): (k, 3) float64.

    u: (k, 2) in [0, 1). The density is :func:`pdf_visible` (solid angle, over m).
    """
    a = _alpha(alpha)
    m = np.empty_like(wo)
    g = dist != BECKMANN  # GGX (and anything unknown falls back to GGX)
    b = ~g
    if np.any(g):
        m[g] = _sample_ggx(a[g], wo[g], u[g])
    if np.any(b):
        m[b] = _sample_beckmann(a[b], wo[b], u[b])
    return m

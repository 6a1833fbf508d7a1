"""Warps, MIS weights and alias-table lookups for one lane (the scalar forms of
:mod:`~mltfarm.services.render.sampling`, with the same formulas and conventions)."""

from __future__ import annotations

import math

from .jit import lane
from .trig import cos_small, sin_small, sincos_2pi

INV_PI = 1.0 / math.pi
INV_2PI = 0.5 / math.pi
INV_4PI = 0.25 / math.pi
ONE_MINUS_EPS = 1.0 - 2.0**-53


@lane
def disk_concentric(u0, u1):
    """Shirley-Chiu concentric map of [0,1)^2 onto the unit disk: (x, y)."""
    x = 2.0 * u0 - 1.0
    y = 2.0 * u1 - 1.0
    if x == 0.0 and y == 0.0:
        return 0.0, 0.0
    if abs(x) > abs(y):
        phi = (math.pi / 4) * (y / x)
        return x * cos_small(phi), x * sin_small(phi)
    # phi = pi/2 - a: cos phi = sin a, sin phi = cos a, with a in [-pi/4, pi/4]
    a = (math.pi / 4) * (x / y)
    return y * sin_small(a), y * cos_small(a)


@lane
def cosine_hemisphere(u0, u1):
    """A unit vector about +z with pdf cos(theta) / pi."""
    x, y = disk_concentric(u0, u1)
    z = math.sqrt(max(0.0, 1.0 - (x * x + y * y)))
    return (x, y, z)


@lane
def uniform_sphere(u0, u1):
    """A unit vector with pdf 1 / (4 pi)."""
    z = 1.0 - 2.0 * u0
    r = math.sqrt(max(0.0, 1.0 - z * z))
    sin_phi, cos_phi = sincos_2pi(u1)
    return (r * cos_phi, r * sin_phi, z)


@lane
def uniform_cone(u0, u1, cos_max):
    """A unit vector in the cone about +z, pdf 1 / (2 pi (1 - cos_max))."""
    z = 1.0 - u0 * (1.0 - cos_max)
    r = math.sqrt(max(0.0, 1.0 - z * z))
    sin_phi, cos_phi = sincos_2pi(u1)
    return (r * cos_phi, r * sin_phi, z)


@lane
def triangle(u0, u1):
    """Barycentrics (b1, b2) uniform on the triangle (Heitz 2019)."""
    if u0 < u1:
        return u0 / 2, u1 - (u0 / 2)
    return u0 - (u1 / 2), u1 / 2


@lane
def power_heuristic(pdf_a, pdf_b):
    """Veach's power heuristic (beta = 2) weight of strategy a; 0/0 gives 0."""
    a2 = pdf_a * pdf_a
    denom = a2 + pdf_b * pdf_b
    if denom > 0.0:
        return a2 / denom
    return 0.0


@lane
def alias_sample(prob, alias, u):
    """An index drawn from an alias table (``sampling.AliasTable.prob/.alias``) and u's
    unused part remapped to a fresh uniform in [0, 1)."""
    n = prob.shape[0]
    x = u * n
    i = min(int(x), n - 1)
    frac = x - i
    p = prob[i]
    if frac < p:
        u2 = frac / p if p > 0.0 else 0.0
        j = i
    else:
        u2 = (frac - p) / (1.0 - p) if p < 1.0 else 0.0
        j = alias[i]
    if not (u2 >= 0.0):
        u2 = 0.0
    return j, min(u2, ONE_MINUS_EPS)

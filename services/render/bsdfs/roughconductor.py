"""Rough conductor (Mitsuba 3's ``roughconductor`` with ``sample_visible = true``),
one lane.

f(wo, wi) = R F(wo.m) D(m) G1(wo, m) G1(wi, m) / (4 cos_o cos_i), m = normalize(wo + wi),
front side only (cos_o > 0, cos_i > 0). :func:`sample` draws m from the visible normals
of wo and reflects, so pdf = D_wo(m) / (4 |wo.m|) = D(m) G1(wo, m) / (4 cos_o) and the
weight is R F G1(wi, m). The pdf is exact for both argument orders: ``pdf(wi, wo)`` is
the reverse density BDPT needs. F is the complex-IOR Fresnel term, 1 for
``perfect_mirror``. ``refl``/``eta``/``k`` are 3-tuples, ``mirror`` a bool, ``dist``
and ``alpha`` as in :mod:`.microfacet`.
"""

from __future__ import annotations

import math

from ..jit import lane
from ..vecmath import add, dot, normalize
from . import fresnel
from . import microfacet as mf

ZERO3 = (0.0, 0.0, 0.0)


@lane
def finite_or_zero(x):
    return x if math.isfinite(x) else 0.0


@lane
def eval(refl, eta, k, mirror, dist, alpha, wo, wi):
    """f(wo, wi) without the cosine, a 3-tuple (each channel 0 unless finite)."""
    cos_o, cos_i = wo[2], wi[2]
    if not (cos_o > 0.0 and cos_i > 0.0):
        return ZERO3
    m = normalize(add(wo, wi))
    D = mf.ndf(dist, alpha, m)
    G = mf.g1(dist, alpha, wo, m) * mf.g1(dist, alpha, wi, m)
    F = fresnel.conductor_term(dot(wo, m), eta, k, mirror)
    s = D * G / (4.0 * cos_o * cos_i)
    return (finite_or_zero(refl[0] * F[0] * s), finite_or_zero(refl[1] * F[1] * s),
            finite_or_zero(refl[2] * F[2] * s))  # fmt: skip


@lane
def pdf(dist, alpha, wo, wi):
    """Solid-angle density of :func:`sample` for wi given wo."""
    cos_o = wo[2]
    m = normalize(add(wo, wi))
    if not (cos_o > 0.0 and wi[2] > 0.0 and dot(wo, m) > 0.0 and dot(wi, m) > 0.0):
        return 0.0
    p = mf.ndf(dist, alpha, m) * mf.g1(dist, alpha, wo, m) / (4.0 * cos_o)
    return finite_or_zero(p)


@lane
def sample(refl, eta, k, mirror, dist, alpha, wo, u2a, u2b):
    """Visible-normal sampling, (u2a, u2b) in [0, 1)^2.

    Returns (wi, f, pdf, weight, valid).
    """
    cos_o = wo[2]
    if not cos_o > 0.0:
        return ZERO3, ZERO3, 0.0, ZERO3, False
    m = mf.sample_visible(dist, alpha, wo, u2a, u2b)
    dot_om = dot(wo, m)
    c = 2.0 * dot_om
    wi = (c * m[0] - wo[0], c * m[1] - wo[1], c * m[2] - wo[2])
    cos_i = wi[2]
    D = mf.ndf(dist, alpha, m)
    g1_o = mf.g1(dist, alpha, wo, m)
    g1_i = mf.g1(dist, alpha, wi, m)
    Fr = fresnel.conductor_term(dot_om, eta, k, mirror)
    F = (refl[0] * Fr[0], refl[1] * Fr[1], refl[2] * Fr[2])
    p = D * g1_o / (4.0 * cos_o)  # = D_wo(m) / (4 |wo.m|)
    q = p * g1_i / cos_i
    f = (F[0] * q, F[1] * q, F[2] * q)  # = F D G / (4 cos_o cos_i)
    weight = (F[0] * g1_i, F[1] * g1_i, F[2] * g1_i)
    if not (p > 0.0 and cos_i > 0.0 and dot_om > 0.0 and math.isfinite(p)):
        return ZERO3, ZERO3, 0.0, ZERO3, False
    return wi, f, p, weight, True

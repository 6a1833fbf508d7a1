"""Smooth diffuse (Lambertian) reflection, Mitsuba 3's ``diffuse`` plugin, one lane.

f = R / pi on the front side (wo.z > 0 and wi.z > 0), 0 otherwise; :func:`sample`
draws cosine-weighted directions (concentric map, as Mitsuba's
``square_to_cosine_hemisphere``), so the sample weight is exactly R. Directions are in
the local shading frame; two-sidedness is handled by the dispatch (:mod:`.lanes`).
"""

from __future__ import annotations

from ..jit import lane
from ..warp import INV_PI, cosine_hemisphere

ZERO3 = (0.0, 0.0, 0.0)


@lane
def eval(refl, wo, wi):
    """f(wo, wi) without the cosine, a 3-tuple."""
    if wo[2] > 0.0 and wi[2] > 0.0:
        return (refl[0] * INV_PI, refl[1] * INV_PI, refl[2] * INV_PI)
    return ZERO3


@lane
def pdf(wo, wi):
    """Solid-angle density of :func:`sample`: cos(wi) / pi."""
    if wo[2] > 0.0 and wi[2] > 0.0:
        return wi[2] * INV_PI
    return 0.0


@lane
def sample(refl, wo, u2a, u2b):
    """Cosine-hemisphere sampling; returns (wi, f, pdf, weight, valid)."""
    wi = cosine_hemisphere(u2a, u2b)
    p = wi[2] * INV_PI
    if not (wo[2] > 0.0 and p > 0.0):
        return ZERO3, ZERO3, 0.0, ZERO3, False
    return wi, (refl[0] * INV_PI, refl[1] * INV_PI, refl[2] * INV_PI), p, refl, True

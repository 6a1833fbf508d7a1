"""Unpolarized Fresnel reflectance for one lane: conductors (complex IOR) and
dielectrics (Mitsuba 3's ``fresnel_conductor`` and ``fresnel``).

Called as ``fresnel.conductor(...)`` / ``fresnel.dielectric(...)`` from the BSDF lanes;
the array forms that tests use are ``conductor.fresnel_conductor`` and
``dielectric.fresnel``.
"""

from __future__ import annotations

import math

from ..jit import lane


@lane
def clamp01(x):
    return min(max(x, 0.0), 1.0)


@lane
def conductor_1(c, eta, k):
    """One channel of :func:`conductor`; c = cos theta_i already clamped to [0, 1]."""
    c2 = c * c
    s2 = 1.0 - c2
    e2, k2 = eta * eta, k * k
    temp_1 = e2 - k2 - s2
    a_2_pb_2 = math.sqrt(max(temp_1 * temp_1 + 4.0 * k2 * e2, 0.0))
    a = math.sqrt(max(0.5 * (a_2_pb_2 + temp_1), 0.0))
    term_2 = 2.0 * c * a
    term_1 = a_2_pb_2 + c2
    term_3 = a_2_pb_2 * c2 + s2 * s2
    term_4 = term_2 * s2
    r_s = (term_1 - term_2) / (term_1 + term_2)
    r = 0.5 * r_s * (1.0 + (term_3 - term_4) / (term_3 + term_4))  # (r_s + r_p) / 2
    if not math.isfinite(r):
        # 0/0 only for a vanishing IOR at grazing/normal incidence: total reflection
        return 1.0
    return clamp01(r)


@lane
def conductor(cos_theta_i, eta, k):
    """Reflectance of a conductor with IOR eta + i k, per channel (after Moeller,
    "Optics", 1988). cos_theta_i >= 0 (light arrives from outside the conductor);
    eta, k 3-tuples -> a 3-tuple in [0, 1]."""
    c = clamp01(cos_theta_i)
    return (conductor_1(c, eta[0], k[0]), conductor_1(c, eta[1], k[1]),
            conductor_1(c, eta[2], k[2]))  # fmt: skip


@lane
def conductor_term(cos_theta_i, eta, k, mirror):
    """The Fresnel factor of the conductor BSDFs: 1 for a perfect mirror (Mitsuba's
    ``material="none"``), else :func:`conductor`."""
    if mirror:
        return (1.0, 1.0, 1.0)
    return conductor(cos_theta_i, eta, k)


@lane
def dielectric(cos_theta_i, eta):
    """Dielectric reflectance for a signed cos_theta_i (> 0: outside) and relative IOR
    eta = int / ext.

    Returns (F, cos_theta_t, eta_it, eta_ti): F in [0, 1] (1 under total internal
    reflection, 0 when index matched), cos_theta_t the signed cosine of the refracted
    direction (opposite side to cos_theta_i, 0 under TIR), eta_it the relative IOR in
    the direction of travel and eta_ti = 1 / eta_it.
    """
    safe_eta = eta if eta > 0.0 else 1.0
    eta_it = safe_eta if cos_theta_i >= 0.0 else 1.0 / safe_eta
    eta_ti = 1.0 / eta_it
    cos_theta_t_sqr = 1.0 - (1.0 - cos_theta_i * cos_theta_i) * eta_ti * eta_ti
    cos_i = abs(cos_theta_i)
    cos_t = math.sqrt(max(0.0, cos_theta_t_sqr))
    if safe_eta == 1.0:
        r = 0.0
    elif cos_i == 0.0:
        r = 1.0
    else:
        a_s = (cos_i - eta_it * cos_t) / (cos_i + eta_it * cos_t)
        a_p = (cos_t - eta_it * cos_i) / (cos_t + eta_it * cos_i)
        r = 0.5 * (a_s * a_s + a_p * a_p)
        r = clamp01(r) if math.isfinite(r) else 1.0
    cos_theta_t = -math.copysign(cos_t, cos_theta_i) if cos_theta_t_sqr > 0.0 else 0.0
    return r, cos_theta_t, eta_it, eta_ti

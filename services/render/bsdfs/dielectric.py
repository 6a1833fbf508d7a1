"""Smooth dielectric interface (Mitsuba 3's ``dielectric`` plugin): a delta BSDF with
a reflection and a transmission lobe, always two-sided.

``eta = int_ior / ext_ior``; ``wo.z > 0`` means wo is outside (on the normal's side).
The Fresnel reflectance F picks the lobe: reflection with probability F, transmission
with probability 1 - F (total internal reflection gives F = 1). The returned ``pdf`` is
that discrete lobe probability (pbrt-v4 convention), the weight is
``specular_reflectance`` for reflection and ``specular_transmittance * s`` for
transmission, where

* mode 0 (radiance, camera paths): s = eta_ti^2 = 1 / eta_it^2 — radiance is scaled by
  the solid-angle compression across the interface (Mitsuba's TransportMode::Radiance,
  pbrt-v4's ``/= Sqr(etap)``);
* mode 1 (importance, light paths): s = 1 (importance is not scaled).

``eta_it`` is the relative IOR in the direction of travel (eta when wo is outside,
1/eta inside); it is returned as the sample's ``eta`` for transmission.
"""

from __future__ import annotations

import numpy as np


def fresnel(
    cos_theta_i: np.ndarray, eta: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Unpolarized dielectric Fresnel reflectance (Mitsuba's ``fresnel``).

    cos_theta_i (n,) signed (> 0: outside); eta (n,) relative IOR int/ext.
    Returns (F, cos_theta_t, eta_it, eta_ti), each (n,): F in [0, 1] (1 under total
    internal reflection), cos_theta_t the signed cosine of the refracted direction
    (opposite side to cos_theta_i, 0 under TIR), eta_it the relative IOR in the
    direction of travel and eta_ti = 1 / eta_it.
    """
    eta = np.asarray(eta, dtype=np.float64)
    outside = cos_theta_i >= 0.0
    safe_eta = np.where(eta > 0.0, eta, 1.0)
    eta_it = np.where(outside, safe_eta, 1.0 / safe_eta)
    eta_ti = 1.0 / eta_it
    cos_theta_t_sqr = 1.0 - (1.0 - cos_theta_i * cos_theta_i) * eta_ti * eta_ti
    cos_i = np.abs(cos_theta_i)
    cos_t = np.sqrt(np.maximum(0.0, cos_theta_t_sqr))
    index_matched = safe_eta == 1.0
    special = index_matched | (cos_i == 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        a_s = (cos_i - eta_it * cos_t) / (cos_i + eta_it * cos_t)
        a_p = (cos_t - eta_it * cos_i) / (cos_t + eta_it * cos_i)
    r = 0.5 * (a_s * a_s + a_p * a_p)
    r = np.where(special, np.where(index_matched, 0.0, 1.0), r)
    r = np.clip(np.where(np.isfinite(r), r, 1.0), 0.0, 1.0)
    cos_theta_t = -np.copysign(cos_t, cos_theta_i)  # mulsign_neg
    cos_theta_t = np.where(cos_theta_t_sqr > 0.0, cos_theta_t, 0.0)
    return r, cos_theta_t, eta_it, eta_ti


def refract(w: np.ndarray, cos_theta_t: np.ndarray, eta_ti: np.ndarray) -> np.ndarray:
    """Refraction about the local normal (Mitsuba's ``refract``), (n, 3)."""
    return np.column_stack([-eta_ti * w[:, 0], -eta_ti * w[:, 1], cos_theta_t])


def sample(
    refl: np.ndarray,
    trans: np.ndarray,
    eta: np.ndarray,
    wo: np.ndarray,
    u1: np.ndarray,
    mode: np.ndarray,
) -> tuple[np.ndarray, ...]:
    """Sample the reflection (u1 < F) or the transmission lobe.

    refl, trans (n, 3); eta (n,) int/ext IOR; wo (n, 3); u1 (n,) in [0, 1);
    mode (n,) int (0 radiance, 1 importance).
    Returns (wi, f, pdf, weight, valid, transmission, eta_out).
    """
    cos_o = wo[:, 2]
    r_i, cos_theta_t, eta_it, eta_ti = fresnel(cos_o, eta)
    # u1 < F (Mitsuba: <=): identical in distribution, but never picks a lobe of
    # probability 0 (u1 = 0 with F = 0).
    sel_r = u1 < r_i
    p = np.where(sel_r, r_i, 1.0 - r_i)
    wi_r = np.column_stack([-wo[:, 0], -wo[:, 1], wo[:, 2]])
    wi = np.where(sel_r[:, None], wi_r, refract(wo, cos_theta_t, eta_ti))
    scale = np.where(mode == 0, eta_ti * eta_ti, 1.0)
    weight = np.where(sel_r[:, None], refl, trans * scale[:, None])
    cos_i = np.abs(wi[:, 2])
    valid = (cos_o != 0.0) & (p > 0.0) & (cos_i > 0.0)
    weight = np.where(valid[:, None], weight, 0.0)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        f = weight * (p / np.where(valid, cos_i, 1.0))[:, None]
    transmission = valid & ~sel_r
    eta_out = np.where(transmission, eta_it, 1.0)
    return wi, f, np.where(valid, p, 0.0), weight, valid, transmission, eta_out

"""Smooth conductor / perfect mirror (Mitsuba 3's ``conductor`` plugin) and the
unpolarized complex-IOR Fresnel term shared with the rough conductor.

A delta BSDF: ``sample`` returns the mirror direction with lobe probability 1 and
weight ``specular_reflectance * F(cos theta_o)``; F = 1 for ``perfect_mirror``
(Mitsuba's ``material="none"``). Front side only (wo.z > 0); two-sidedness is handled
by the caller.
"""

from __future__ import annotations

import numpy as np


def fresnel_conductor(cos_theta_i: np.ndarray, eta: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Unpolarized Fresnel reflectance of a conductor with IOR eta + i k (per channel).

    cos_theta_i (n,) >= 0 (light arrives from outside the conductor); eta, k (n, 3)
    -> (n, 3) float64 in [0, 1]. Mitsuba's ``fresnel_conductor`` (after Moeller,
    "Optics", 1988).
    """
    c = np.clip(cos_theta_i, 0.0, 1.0)[:, None]
    c2 = c * c
    s2 = 1.0 - c2
    e2, k2 = eta * eta, k * k
    temp_1 = e2 - k2 - s2
    a_2_pb_2 = np.sqrt(np.maximum(temp_1 * temp_1 + 4.0 * k2 * e2, 0.0))
    a = np.sqrt(np.maximum(0.5 * (a_2_pb_2 + temp_1), 0.0))
    term_2 = 2.0 * c * a
    term_1 = a_2_pb_2 + c2
    term_3 = a_2_pb_2 * c2 + s2 * s2
    term_4 = term_2 * s2
    with np.errstate(divide="ignore", invalid="ignore"):
        r_s = (term_1 - term_2) / (term_1 + term_2)
        r = 0.5 * r_s * (1.0 + (term_3 - term_4) / (term_3 + term_4))  # (r_s + r_p) / 2
    # 0/0 only for a vanishing IOR at grazing/normal incidence: total reflection
    r[~np.isfinite(r)] = 1.0
    return np.clip(r, 0.0, 1.0, out=r)


def fresnel_term(
    cos_theta_i: np.ndarray, eta: np.ndarray, k: np.ndarray, mirror: np.ndarray
) -> np.ndarray:
    """(n, 3) Fresnel factor: 1 for perfect mirrors, else :func:`fresnel_conductor`."""
    F = fresnel_conductor(cos_theta_i, eta, k)
    return np.where(mirror[:, None], 1.0, F)


def reflect(w: np.ndarray) -> np.ndarray:
    """Mirror about the local normal z: (x, y, z) -> (-x, -y, z)."""
    return np.column_stack([-w[:, 0], -w[:, 1], w[:, 2]])


def sample(
    refl: np.ndarray, eta: np.ndarray, k: np.ndarray, mirror: np.ndarray, wo: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Specular reflection. refl/eta/k (n, 3), mirror (n,) bool, wo (n, 3).

    Returns (wi, f, pdf, weight, valid): pdf = 1 (discrete lobe probability), weight =
    refl * F, f = weight / cos(wi) (so that f |cos| / pdf = weight).
    """
    cos_o = wo[:, 2]
    valid = cos_o > 0.0
    wi = reflect(wo)
    weight = np.where(valid[:, None], refl * fresnel_term(cos_o, eta, k, mirror), 0.0)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        f = weight / np.where(valid, cos_o, 1.0)[:, None]
    return wi, f, valid.astype(np.float64), weight, valid

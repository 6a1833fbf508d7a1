"""Rough conductor (Mitsuba 3's ``roughconductor`` with ``sample_visible = true``).

f(wo, wi) = R F(wo.m) D(m) G1(wo, m) G1(wi, m) / (4 cos_o cos_i), m = normalize(wo + wi),
front side only (cos_o > 0, cos_i > 0). ``sample`` draws m from the visible normals of
wo and reflects, so pdf = D_wo(m) / (4 |wo.m|) = D(m) G1(wo, m) / (4 cos_o) and the
weight is R F G1(wi, m). The pdf is exact for both argument orders: ``pdf(wi, wo)`` is
the reverse density BDPT needs. F is the complex-IOR Fresnel term, 1 for
``perfect_mirror``.
"""

from __future__ import annotations

import numpy as np

from . import microfacet as mf
from .conductor import fresnel_term


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("ki,ki->k", a, b)


def _half(wo: np.ndarray, wi: np.ndarray) -> np.ndarray:
    h = wo + wi
    n = np.sqrt(_dot(h, h))
    return h / np.where(n > 0.0, n, 1.0)[:, None]


def _value(refl, eta, k, mirror, dist, alpha, wo, wi, m) -> np.ndarray:
    """R F D G / (4 cos_o cos_i) for a given half vector m, (k, 3); no masking."""
    cos_o, cos_i = wo[:, 2], wi[:, 2]
    D = mf.eval_d(dist, alpha, m)
    G = mf.smith_g(dist, alpha, wo, wi, m)
    F = fresnel_term(_dot(wo, m), eta, k, mirror)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        s = D * G / (4.0 * cos_o * cos_i)
    return refl * F * s[:, None]


def eval(refl, eta, k, mirror, dist, alpha, wo, wi) -> np.ndarray:
    """refl/eta/k (n, 3), mirror (n,) bool, dist (n,) int, alpha (n,), wo/wi (n, 3)
    -> f (n, 3) float64 (no cosine)."""
    active = (wo[:, 2] > 0.0) & (wi[:, 2] > 0.0)
    m = _half(wo, wi)
    f = _value(refl, eta, k, mirror, dist, alpha, wo, wi, m)
    ok = active[:, None] & np.isfinite(f)
    return np.where(ok, f, 0.0)


def _pdf_m(dist, alpha, wo, wi, m) -> np.ndarray:
    cos_o = wo[:, 2]
    active = (cos_o > 0.0) & (wi[:, 2] > 0.0) & (_dot(wo, m) > 0.0) & (_dot(wi, m) > 0.0)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        p = mf.eval_d(dist, alpha, m) * mf.smith_g1(dist, alpha, wo, m) / (4.0 * cos_o)
    return np.where(active & np.isfinite(p), p, 0.0)


def pdf(dist, alpha, wo, wi) -> np.ndarray:
    """Solid-angle density of :func:`sample` for wi given wo, (n,) float64."""
    return _pdf_m(dist, alpha, wo, wi, _half(wo, wi))


def sample(refl, eta, k, mirror, dist, alpha, wo, u2) -> tuple[np.ndarray, ...]:
    """Visible-normal sampling. u2 (n, 2) in [0, 1)^2.

    Returns (wi, f, pdf, weight, valid).
    """
    cos_o = wo[:, 2]
    front = cos_o > 0.0
    # Inactive lanes get a harmless direction so the sampler stays finite.
    wo_s = np.where(front[:, None], wo, np.array([0.0, 0.0, 1.0]))
    cos_o = wo_s[:, 2]
    m = mf.sample_visible(dist, alpha, wo_s, u2)
    dot_om = _dot(wo_s, m)
    wi = 2.0 * dot_om[:, None] * m - wo_s
    cos_i = wi[:, 2]
    D = mf.eval_d(dist, alpha, m)
    g1_o = mf.smith_g1(dist, alpha, wo_s, m)
    g1_i = mf.smith_g1(dist, alpha, wi, m)
    F = refl * fresnel_term(dot_om, eta, k, mirror)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        p = D * g1_o / (4.0 * cos_o)  # = D_wo(m) / (4 |wo.m|)
        f = F * (p * g1_i / cos_i)[:, None]  # = F D G / (4 cos_o cos_i)
    weight = F * g1_i[:, None]
    valid = front & (p > 0.0) & (cos_i > 0.0) & (dot_om > 0.0) & np.isfinite(p)
    valid &= np.isfinite(f).all(axis=1) & np.isfinite(weight).all(axis=1)
    z3 = np.zeros_like(wi)
    return (
        np.where(valid[:, None], wi, z3),
        np.where(valid[:, None], f, z3),
        np.where(valid, p, 0.0),
        np.where(valid[:, None], weight, z3),
        valid,
    )

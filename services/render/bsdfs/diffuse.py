"""Smooth diffuse (Lambertian) reflection, Mitsuba 3's ``diffuse`` plugin.

f = R / pi on the front side (wo.z > 0 and wi.z > 0), 0 otherwise; ``sample`` draws
cosine-weighted directions (concentric map, as Mitsuba's
``square_to_cosine_hemisphere``), so the sample weight is exactly R. All arrays are
over k lanes in the local shading frame; two-sidedness is handled by the caller
(:mod:`mltfarm.services.render.bsdfs`).
"""

from __future__ import annotations

import numpy as np

from ..sampling import square_to_cosine_hemisphere

INV_PI = 1.0 / np.pi


def eval(refl: np.ndarray, wo: np.ndarray, wi: np.ndarray) -> np.ndarray:
    """refl (k, 3), wo/wi (k, 3) -> f (k, 3) float64 (no cosine)."""
    active = (wo[:, 2] > 0.0) & (wi[:, 2] > 0.0)
    return np.where(active[:, None], refl * INV_PI, 0.0)


def pdf(wo: np.ndarray, wi: np.ndarray) -> np.ndarray:
    """Solid-angle density of :func:`sample`: cos(wi) / pi, (k,) float64."""
    active = (wo[:, 2] > 0.0) & (wi[:, 2] > 0.0)
    return np.where(active, wi[:, 2] * INV_PI, 0.0)


def sample(
    refl: np.ndarray, wo: np.ndarray, u2: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Cosine-hemisphere sampling: refl (k, 3), wo (k, 3), u2 (k, 2) in [0, 1)^2.

    Returns (wi (k, 3), f (k, 3), pdf (k,), weight (k, 3), valid (k,) bool).
    """
    wi = square_to_cosine_hemisphere(u2)
    p = wi[:, 2] * INV_PI
    valid = (wo[:, 2] > 0.0) & (p > 0.0)
    f = np.where(valid[:, None], refl * INV_PI, 0.0)
    weight = np.where(valid[:, None], refl, 0.0)
    return wi, f, np.where(valid, p, 0.0), weight, valid

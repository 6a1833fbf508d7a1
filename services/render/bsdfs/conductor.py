"""Smooth conductor / perfect mirror (Mitsuba 3's ``conductor`` plugin), one lane.

A delta BSDF: :func:`sample` returns the mirror direction with lobe probability 1 and
weight ``specular_reflectance * F(cos theta_o)``; F = 1 for ``perfect_mirror``
(Mitsuba's ``material="none"``), else the complex-IOR Fresnel term
(:func:`.fresnel.conductor`). Front side only (wo.z > 0); two-sidedness is handled by
the dispatch (:mod:`.lanes`). ``eval`` and ``pdf`` are 0 (a delta), so there are none.

:func:`fresnel_conductor` is the array form of the Fresnel term (for tests and tools).
"""

from __future__ import annotations

import numpy as np

from ..jit import kernel, lane
from . import fresnel

ZERO3 = (0.0, 0.0, 0.0)


@lane
def reflect(w):
    """Mirror about the local normal z: (x, y, z) -> (-x, -y, z)."""
    return (-w[0], -w[1], w[2])


@lane
def sample(refl, eta, k, mirror, wo):
    """Specular reflection; refl/eta/k 3-tuples, mirror bool, wo a local direction.

    Returns (wi, f, pdf, weight, valid): pdf = 1 (the discrete lobe probability),
    weight = refl F, f = weight / cos(wi) (so that f |cos| / pdf = weight).
    """
    cos_o = wo[2]
    if not cos_o > 0.0:
        return ZERO3, ZERO3, 0.0, ZERO3, False
    F = fresnel.conductor_term(cos_o, eta, k, mirror)
    weight = (refl[0] * F[0], refl[1] * F[1], refl[2] * F[2])
    f = (weight[0] / cos_o, weight[1] / cos_o, weight[2] / cos_o)
    return reflect(wo), f, 1.0, weight, True


@kernel
def _fresnel_conductor_kernel(cos_theta_i, eta, k, out):
    for i in range(cos_theta_i.shape[0]):
        r = fresnel.conductor(cos_theta_i[i], (eta[i, 0], eta[i, 1], eta[i, 2]),
                              (k[i, 0], k[i, 1], k[i, 2]))  # fmt: skip
        out[i, 0], out[i, 1], out[i, 2] = r[0], r[1], r[2]


def fresnel_conductor(cos_theta_i: np.ndarray, eta: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Unpolarized Fresnel reflectance of a conductor with IOR eta + i k (per channel).

    cos_theta_i (n,) >= 0 (light arrives from outside the conductor); eta, k (n, 3)
    -> (n, 3) float64 in [0, 1].
    """
    c = np.ascontiguousarray(cos_theta_i, dtype=np.float64).reshape(-1)
    n = c.shape[0]
    eta = np.ascontiguousarray(np.broadcast_to(eta, (n, 3)), dtype=np.float64)
    k = np.ascontiguousarray(np.broadcast_to(k, (n, 3)), dtype=np.float64)
    out = np.empty((n, 3))
    _fresnel_conductor_kernel(c, eta, k, out)
    return out

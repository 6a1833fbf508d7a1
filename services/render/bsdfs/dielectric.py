"""Smooth dielectric interface (Mitsuba 3's ``dielectric`` plugin), one lane: a delta
BSDF with a reflection and a transmission lobe, always two-sided.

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

:func:`fresnel` is the array form of :func:`.fresnel.dielectric` (for tests and tools).
"""

from __future__ import annotations

import numpy as np

from ..jit import kernel, lane
from . import fresnel as fr

ZERO3 = (0.0, 0.0, 0.0)


@lane
def refract(w, cos_theta_t, eta_ti):
    """Refraction about the local normal (Mitsuba's ``refract``)."""
    return (-eta_ti * w[0], -eta_ti * w[1], cos_theta_t)


@lane
def sample(refl, trans, eta, wo, u1, mode):
    """Sample the reflection (u1 < F) or the transmission lobe.

    refl, trans 3-tuples; eta the int/ext IOR; u1 in [0, 1); mode 0 radiance, 1
    importance. Returns (wi, f, pdf, weight, valid, transmission, eta_out).
    """
    cos_o = wo[2]
    r_i, cos_theta_t, eta_it, eta_ti = fr.dielectric(cos_o, eta)
    # u1 < F (Mitsuba: <=): identical in distribution, but never picks a lobe of
    # probability 0 (u1 = 0 with F = 0).
    sel_r = u1 < r_i
    if sel_r:
        p = r_i
        wi = (-wo[0], -wo[1], wo[2])
        weight = refl
    else:
        p = 1.0 - r_i
        wi = refract(wo, cos_theta_t, eta_ti)
        s = eta_ti * eta_ti if mode == 0 else 1.0
        weight = (trans[0] * s, trans[1] * s, trans[2] * s)
    cos_i = abs(wi[2])
    if not (cos_o != 0.0 and p > 0.0 and cos_i > 0.0):
        return wi, ZERO3, 0.0, ZERO3, False, False, 1.0
    q = p / cos_i
    f = (weight[0] * q, weight[1] * q, weight[2] * q)
    if sel_r:
        return wi, f, p, weight, True, False, 1.0
    return wi, f, p, weight, True, True, eta_it


@kernel
def _fresnel_kernel(cos_theta_i, eta, r, cos_t, eta_it, eta_ti):
    for i in range(cos_theta_i.shape[0]):
        r[i], cos_t[i], eta_it[i], eta_ti[i] = fr.dielectric(cos_theta_i[i], eta[i])


def fresnel(
    cos_theta_i: np.ndarray, eta: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Unpolarized dielectric Fresnel reflectance (Mitsuba's ``fresnel``).

    cos_theta_i (n,) signed (> 0: outside); eta (n,) relative IOR int/ext.
    Returns (F, cos_theta_t, eta_it, eta_ti), each (n,): see :func:`.fresnel.dielectric`.
    """
    c = np.ascontiguousarray(cos_theta_i, dtype=np.float64).reshape(-1)
    n = c.shape[0]
    eta = np.ascontiguousarray(np.broadcast_to(eta, (n,)), dtype=np.float64)
    out = tuple(np.empty(n) for _ in range(4))
    _fresnel_kernel(c, eta, *out)
    return out  # type: ignore[return-value]

"""The BSDF entry points for one lane, dispatched on the lane's material kind.

Kernels (``bsdfs.eval``/``pdf``/``sample`` here, and the integrators' own) call these
with ``mat`` = :attr:`MaterialTable.kernel_data` (a :class:`MaterialArrays`), the lane's
material id ``m`` and local shading-frame directions (3-tuples, z = shading normal).
The semantics are those of the package docstring (:mod:`mltfarm.services.render.bsdfs`),
one lane at a time:

* :func:`bsdf_eval` (r, g, b) — f without the cosine, 0 for delta materials;
* :func:`bsdf_pdf` — solid-angle density of :func:`bsdf_sample`, 0 for delta;
  swapping wo and wi gives the reverse density;
* :func:`bsdf_sample` — (wi, f, pdf, weight, delta, transmission, eta, valid);
* :func:`bsdf_is_delta`.

Sidedness: a ``twosided`` non-dielectric lane with wo.z < 0 is mirrored to the front
(z of wo and wi negated, and of the sampled wi back) like Mitsuba's ``twosided``
adapter. Nothing non-finite leaves these functions: a non-finite value is 0, a sample
with any non-finite part is invalid (all zeros, eta 1), and so is everything computed
from a non-finite input (a direction component or a random number: an upstream bug must
not turn into a plausible, valid sample, e.g. a diffuse wo = (nan, 0, 0.5)).
"""

from __future__ import annotations

import math

from ..jit import lane, scene_lane
from ..scene.compiled import CONDUCTOR, DIELECTRIC, DIFFUSE, ROUGHCONDUCTOR
from ..vecmath import is_finite3, row
from . import conductor, dielectric, diffuse, roughconductor

ZERO3 = (0.0, 0.0, 0.0)


@lane
def flip_z(v):
    return (v[0], v[1], -v[2])


@scene_lane
def mirrored(mat, m, wo):
    """The lane is mirrored to the front side (see the module docstring)."""
    return mat.twosided[m] and mat.kind[m] != DIELECTRIC and wo[2] < 0.0


@scene_lane
def bsdf_is_delta(mat, m):
    """The material's BSDF is a Dirac delta (smooth conductor or dielectric)."""
    kind = mat.kind[m]
    return kind in (CONDUCTOR, DIELECTRIC)


@scene_lane
def bsdf_eval(mat, m, wo, wi):
    """f(wo, wi) without the cosine, (r, g, b); 0 for delta materials."""
    if not (is_finite3(wo) and is_finite3(wi)):
        return ZERO3
    if mirrored(mat, m, wo):
        wo, wi = flip_z(wo), flip_z(wi)
    kind = mat.kind[m]
    if kind == DIFFUSE:
        f = diffuse.eval(row(mat.reflectance, m), wo, wi)
    elif kind == ROUGHCONDUCTOR:
        f = roughconductor.eval(
            row(mat.reflectance, m), row(mat.eta, m), row(mat.k, m), mat.perfect_mirror[m],
            mat.distribution[m], mat.alpha[m], wo, wi,
        )  # fmt: skip
    else:
        f = ZERO3
    return f if is_finite3(f) else ZERO3


@scene_lane
def bsdf_pdf(mat, m, wo, wi):
    """Solid-angle pdf of :func:`bsdf_sample` choosing wi given wo; 0 for delta
    materials. ``bsdf_pdf(mat, m, wi, wo)`` is the reverse pdf."""
    if not (is_finite3(wo) and is_finite3(wi)):
        return 0.0
    if mirrored(mat, m, wo):
        wo, wi = flip_z(wo), flip_z(wi)
    kind = mat.kind[m]
    if kind == DIFFUSE:
        p = diffuse.pdf(wo, wi)
    elif kind == ROUGHCONDUCTOR:
        p = roughconductor.pdf(mat.distribution[m], mat.alpha[m], wo, wi)
    else:
        p = 0.0
    return p if p > 0.0 and math.isfinite(p) else 0.0


@scene_lane
def bsdf_sample(mat, m, wo, u1, u2a, u2b, mode):
    """Sample wi given wo: u1 in [0, 1) picks a lobe (dielectric), (u2a, u2b) in
    [0, 1)^2 a direction (diffuse, roughconductor); mode 0 radiance, 1 importance.

    Returns (wi, f, pdf, weight, delta, transmission, eta, valid) with weight =
    f |cos wi| / pdf; for delta lobes pdf is the discrete lobe probability; ``delta``
    is :func:`bsdf_is_delta` (also for invalid samples); invalid samples have wi = f =
    weight = 0, pdf = 0, transmission False and eta 1.
    """
    delta = bsdf_is_delta(mat, m)
    if not (is_finite3(wo) and is_finite3((u1, u2a, u2b))):
        return ZERO3, ZERO3, 0.0, ZERO3, delta, False, 1.0, False
    flip = mirrored(mat, m, wo)
    if flip:
        wo = flip_z(wo)
    kind = mat.kind[m]
    transmission = False
    eta = 1.0
    if kind == DIFFUSE:
        wi, f, p, weight, valid = diffuse.sample(row(mat.reflectance, m), wo, u2a, u2b)
    elif kind == ROUGHCONDUCTOR:
        wi, f, p, weight, valid = roughconductor.sample(
            row(mat.reflectance, m), row(mat.eta, m), row(mat.k, m), mat.perfect_mirror[m],
            mat.distribution[m], mat.alpha[m], wo, u2a, u2b,
        )  # fmt: skip
    elif kind == CONDUCTOR:
        wi, f, p, weight, valid = conductor.sample(
            row(mat.reflectance, m), row(mat.eta, m), row(mat.k, m), mat.perfect_mirror[m], wo
        )
    elif kind == DIELECTRIC:
        wi, f, p, weight, valid, transmission, eta = dielectric.sample(
            row(mat.reflectance, m), row(mat.transmittance, m), mat.eta[m, 0], wo, u1, mode
        )
    else:
        wi, f, p, weight, valid = ZERO3, ZERO3, 0.0, ZERO3, False
    ok = valid and p > 0.0 and math.isfinite(p)
    ok = ok and is_finite3(wi) and is_finite3(f) and is_finite3(weight)
    if not ok:
        return ZERO3, ZERO3, 0.0, ZERO3, delta, False, 1.0, False
    if flip:
        wi = flip_z(wi)
    return wi, f, p, weight, delta, transmission, eta if transmission else 1.0, True

"""Vectorized BSDFs with Mitsuba 3 semantics, dispatched per lane by material kind.

All directions are unit (n, 3) float64 vectors in the local shading frame (z = shading
normal; see :mod:`mltfarm.services.render.frame`). ``wo`` points toward the camera /
previous vertex, ``wi`` toward the light / next vertex. ``mid`` (n,) int material ids
index the :class:`~mltfarm.services.render.scene.compiled.MaterialTable` ``mt``.

* :func:`eval` — f(wo, wi) **without** the cosine, (n, 3); 0 for delta materials.
* :func:`pdf` — solid-angle density of :func:`sample` for wi given wo, (n,); 0 for delta
  materials. Swapping the arguments, ``pdf(mt, mid, wi, wo)``, gives the *reverse* density
  (of sampling wo from wi) that BDPT MIS needs; it is exact for both orders.
* :func:`sample` — a :class:`BSDFSample`; ``weight = f |cos wi| / pdf``. For delta lobes
  ``pdf`` is the discrete lobe-selection probability (pbrt-v4 convention) and ``f`` is
  chosen so that the same identity holds.
* :func:`is_delta` — (n,) bool.

``mode`` is 0 for radiance (camera paths) and 1 for importance (light paths); an int or
an (n,) array. It only changes dielectric transmission: in radiance mode the weight is
scaled by 1 / eta_it^2 (Mitsuba's TransportMode, pbrt-v4's 1 / etap^2); in importance
mode it is not. All other BSDFs here are symmetric, so ``eval`` ignores ``mode``.

Sidedness (Mitsuba): diffuse, conductor and roughconductor are one-sided — black from
behind (wo.z <= 0 or wi.z <= 0: f = 0, pdf = 0, sample invalid). With ``mt.twosided``
a lane with wo.z < 0 is mirrored to the front (z of wo and wi negated), like Mitsuba's
``twosided`` adapter; wo.z == 0 is always black. The dielectric is inherently two-sided.

Invalid samples have ``valid = False`` and wi = f = weight = 0, pdf = 0. No function
returns NaN or Inf for finite inputs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..scene.compiled import CONDUCTOR, DIELECTRIC, DIFFUSE, ROUGHCONDUCTOR, MaterialTable
from . import conductor, dielectric, diffuse, roughconductor

__all__ = ["BSDFSample", "eval", "is_delta", "pdf", "sample", "RADIANCE", "IMPORTANCE"]

RADIANCE = 0
IMPORTANCE = 1


@dataclass
class BSDFSample:
    """Result of :func:`sample` over n lanes."""

    wi: np.ndarray  # (n, 3) float64 sampled direction (local frame), 0 if invalid
    f: np.ndarray  # (n, 3) float64 BSDF value (no cosine); delta: weight * pdf / |cos wi|
    pdf: np.ndarray  # (n,) float64 solid-angle pdf; delta: discrete lobe probability
    weight: np.ndarray  # (n, 3) float64 f |cos wi| / pdf, 0 if invalid
    delta: np.ndarray  # (n,) bool: the sampled lobe is a Dirac delta
    transmission: np.ndarray  # (n,) bool: wi is on the other side of the surface
    eta: np.ndarray  # (n,) float64 relative IOR crossed (eta_it), 1 unless transmission
    valid: np.ndarray  # (n,) bool


def is_delta(mt: MaterialTable, mid: np.ndarray) -> np.ndarray:
    """(n,) bool: the material of each lane is a delta BSDF (smooth conductor/dielectric)."""
    return mt.is_delta[np.asarray(mid)]


def _prepare(mt: MaterialTable, mid, wo) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    mid = np.asarray(mid, dtype=np.int64)
    wo = np.asarray(wo, dtype=np.float64)
    kind = mt.kind[mid]
    flip = mt.twosided[mid] & (kind != DIELECTRIC) & (wo[:, 2] < 0.0)
    return mid, kind, flip


def _flip_z(v: np.ndarray, flip: np.ndarray) -> np.ndarray:
    if not flip.any():
        return np.asarray(v, dtype=np.float64)
    v = np.array(v, dtype=np.float64, copy=True)
    v[flip, 2] = -v[flip, 2]
    return v


def _lanes(kind: np.ndarray, code: int) -> slice | np.ndarray:
    """The lanes of one material kind: a full slice when every lane has it (the
    common case of a scene or batch with one kind), so no gather/scatter is paid."""
    hit = kind == code
    if hit.all():
        return slice(None)
    return np.flatnonzero(hit)


def _any(idx: slice | np.ndarray) -> bool:
    return isinstance(idx, slice) or idx.size > 0


def _finite_rows(a: np.ndarray) -> np.ndarray:
    return np.isfinite(a).all(axis=1) if a.ndim == 2 else np.isfinite(a)


def eval(mt: MaterialTable, mid, wo, wi, mode=RADIANCE) -> np.ndarray:
    """BSDF value f(wo, wi) without the cosine: (n, 3) float64; 0 for delta materials."""
    del mode  # every non-delta BSDF here is symmetric
    mid, kind, flip = _prepare(mt, mid, wo)
    wo, wi = _flip_z(wo, flip), _flip_z(wi, flip)
    f = np.zeros((mid.shape[0], 3))
    with np.errstate(all="ignore"):
        idx = _lanes(kind, DIFFUSE)
        if _any(idx):
            f[idx] = diffuse.eval(mt.reflectance[mid[idx]], wo[idx], wi[idx])
        idx = _lanes(kind, ROUGHCONDUCTOR)
        if _any(idx):
            m = mid[idx]
            f[idx] = roughconductor.eval(
                mt.reflectance[m], mt.eta[m], mt.k[m], mt.perfect_mirror[m],
                mt.distribution[m], mt.alpha[m], wo[idx], wi[idx],
            )  # fmt: skip
    return np.where(_finite_rows(f)[:, None], f, 0.0)


def pdf(mt: MaterialTable, mid, wo, wi) -> np.ndarray:
    """Solid-angle pdf of :func:`sample` choosing wi given wo, (n,) float64.

    0 for delta materials. ``pdf(mt, mid, wi, wo)`` is the reverse pdf.
    """
    mid, kind, flip = _prepare(mt, mid, wo)
    wo, wi = _flip_z(wo, flip), _flip_z(wi, flip)
    p = np.zeros(mid.shape[0])
    with np.errstate(all="ignore"):
        idx = _lanes(kind, DIFFUSE)
        if _any(idx):
            p[idx] = diffuse.pdf(wo[idx], wi[idx])
        idx = _lanes(kind, ROUGHCONDUCTOR)
        if _any(idx):
            m = mid[idx]
            p[idx] = roughconductor.pdf(mt.distribution[m], mt.alpha[m], wo[idx], wi[idx])
    return np.where(np.isfinite(p) & (p > 0.0), p, 0.0)


def sample(mt: MaterialTable, mid, wo, u1, u2, mode=RADIANCE) -> BSDFSample:
    """Sample wi for each lane.

    mid (n,) int; wo (n, 3); u1 (n,) in [0, 1) (lobe selection: dielectric);
    u2 (n, 2) in [0, 1)^2 (direction: diffuse, roughconductor); mode 0/1 or (n,).
    """
    mid, kind, flip = _prepare(mt, mid, wo)
    n = mid.shape[0]
    wo = _flip_z(wo, flip)
    u1 = np.asarray(u1, dtype=np.float64).reshape(n)
    u2 = np.asarray(u2, dtype=np.float64).reshape(n, 2)
    mode = np.broadcast_to(np.asarray(mode), (n,))
    wi = np.zeros((n, 3))
    f = np.zeros((n, 3))
    weight = np.zeros((n, 3))
    p = np.zeros(n)
    valid = np.zeros(n, bool)
    transmission = np.zeros(n, bool)
    eta = np.ones(n)
    with np.errstate(all="ignore"):
        idx = _lanes(kind, DIFFUSE)
        if _any(idx):
            r = diffuse.sample(mt.reflectance[mid[idx]], wo[idx], u2[idx])
            wi[idx], f[idx], p[idx], weight[idx], valid[idx] = r
        idx = _lanes(kind, ROUGHCONDUCTOR)
        if _any(idx):
            m = mid[idx]
            r = roughconductor.sample(
                mt.reflectance[m], mt.eta[m], mt.k[m], mt.perfect_mirror[m],
                mt.distribution[m], mt.alpha[m], wo[idx], u2[idx],
            )  # fmt: skip
            wi[idx], f[idx], p[idx], weight[idx], valid[idx] = r
        idx = _lanes(kind, CONDUCTOR)
        if _any(idx):
            m = mid[idx]
            r = conductor.sample(
                mt.reflectance[m], mt.eta[m], mt.k[m], mt.perfect_mirror[m], wo[idx]
            )
            wi[idx], f[idx], p[idx], weight[idx], valid[idx] = r
        idx = _lanes(kind, DIELECTRIC)
        if _any(idx):
            m = mid[idx]
            r = dielectric.sample(
                mt.reflectance[m], mt.transmittance[m], mt.eta[m, 0], wo[idx], u1[idx],
                mode[idx],
            )  # fmt: skip
            wi[idx], f[idx], p[idx], weight[idx], valid[idx], transmission[idx], eta[idx] = r
    valid &= _finite_rows(wi) & _finite_rows(f) & _finite_rows(weight) & np.isfinite(p)
    valid &= p > 0.0
    v3 = valid[:, None]
    wi = np.where(v3, _flip_z(wi, flip), 0.0)
    return BSDFSample(
        wi=wi,
        f=np.where(v3, f, 0.0),
        pdf=np.where(valid, p, 0.0),
        weight=np.where(v3, weight, 0.0),
        delta=mt.is_delta[mid],
        transmission=transmission & valid,
        eta=np.where(valid & transmission, eta, 1.0),
        valid=valid,
    )

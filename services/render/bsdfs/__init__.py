"""BSDFs with Mitsuba 3 semantics: numba lanes dispatched per lane by material kind,
and their array forms.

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
returns NaN or Inf, whatever the inputs: a non-finite direction or random number gives
0 / an invalid sample.

Each array function is one ``@kernel`` loop over the lanes of
:mod:`.lanes` (``bsdf_eval``, ``bsdf_pdf``, ``bsdf_sample``, ``bsdf_is_delta``), which
kernels elsewhere call directly with ``mt.kernel_data``; both give the same bits.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..jit import kernel
from ..scene.compiled import MaterialTable
from ..vecmath import row
from .lanes import bsdf_eval, bsdf_is_delta, bsdf_pdf, bsdf_sample

__all__ = [
    "BSDFSample", "eval", "is_delta", "pdf", "sample", "RADIANCE", "IMPORTANCE",
    "bsdf_eval", "bsdf_is_delta", "bsdf_pdf", "bsdf_sample",
]  # fmt: skip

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


# Inputs are converted to one dtype and layout each, so every call runs the same
# compiled specialization (material ids int64, modes int64, C-contiguous float64).
def _ids(mid) -> np.ndarray:
    return np.ascontiguousarray(mid, dtype=np.int64).reshape(-1)


def _dirs(v, n: int) -> np.ndarray:
    return np.ascontiguousarray(v, dtype=np.float64).reshape(n, 3)


@kernel
def _is_delta_kernel(mat, mid, out):
    for i in range(mid.shape[0]):
        out[i] = bsdf_is_delta(mat, mid[i])


@kernel
def _eval_kernel(mat, mid, wo, wi, out):
    for i in range(mid.shape[0]):
        out[i, 0], out[i, 1], out[i, 2] = bsdf_eval(mat, mid[i], row(wo, i), row(wi, i))


@kernel
def _pdf_kernel(mat, mid, wo, wi, out):
    for i in range(mid.shape[0]):
        out[i] = bsdf_pdf(mat, mid[i], row(wo, i), row(wi, i))


@kernel
def _sample_kernel(mat, mid, wo, u1, u2, mode, wi, f, p, weight, delta, transmission, eta,
                   valid):  # fmt: skip
    for i in range(mid.shape[0]):
        r = bsdf_sample(mat, mid[i], row(wo, i), u1[i], u2[i, 0], u2[i, 1], mode[i])
        wi[i, 0], wi[i, 1], wi[i, 2] = r[0]
        f[i, 0], f[i, 1], f[i, 2] = r[1]
        p[i] = r[2]
        weight[i, 0], weight[i, 1], weight[i, 2] = r[3]
        delta[i], transmission[i], eta[i], valid[i] = r[4], r[5], r[6], r[7]


def is_delta(mt: MaterialTable, mid: np.ndarray) -> np.ndarray:
    """(n,) bool: the material of each lane is a delta BSDF (smooth conductor/dielectric)."""
    shape = np.shape(mid)
    ids = _ids(mid)
    out = np.empty(ids.shape[0], dtype=np.bool_)
    _is_delta_kernel(mt.kernel_data, ids, out)
    return out.reshape(shape)


def eval(mt: MaterialTable, mid, wo, wi, mode=RADIANCE) -> np.ndarray:
    """BSDF value f(wo, wi) without the cosine: (n, 3) float64; 0 for delta materials."""
    del mode  # every non-delta BSDF here is symmetric
    ids = _ids(mid)
    n = ids.shape[0]
    out = np.empty((n, 3))
    _eval_kernel(mt.kernel_data, ids, _dirs(wo, n), _dirs(wi, n), out)
    return out


def pdf(mt: MaterialTable, mid, wo, wi) -> np.ndarray:
    """Solid-angle pdf of :func:`sample` choosing wi given wo, (n,) float64.

    0 for delta materials. ``pdf(mt, mid, wi, wo)`` is the reverse pdf.
    """
    ids = _ids(mid)
    n = ids.shape[0]
    out = np.empty(n)
    _pdf_kernel(mt.kernel_data, ids, _dirs(wo, n), _dirs(wi, n), out)
    return out


def sample(mt: MaterialTable, mid, wo, u1, u2, mode=RADIANCE) -> BSDFSample:
    """Sample wi for each lane.

    mid (n,) int; wo (n, 3); u1 (n,) in [0, 1) (lobe selection: dielectric);
    u2 (n, 2) in [0, 1)^2 (direction: diffuse, roughconductor); mode 0/1 or (n,).
    """
    ids = _ids(mid)
    n = ids.shape[0]
    u1 = np.ascontiguousarray(u1, dtype=np.float64).reshape(n)
    u2 = np.ascontiguousarray(u2, dtype=np.float64).reshape(n, 2)
    modes = np.ascontiguousarray(np.broadcast_to(np.asarray(mode, dtype=np.int64), (n,)))
    s = BSDFSample(
        wi=np.empty((n, 3)), f=np.empty((n, 3)), pdf=np.empty(n), weight=np.empty((n, 3)),
        delta=np.empty(n, np.bool_), transmission=np.empty(n, np.bool_), eta=np.empty(n),
        valid=np.empty(n, np.bool_),
    )  # fmt: skip
    _sample_kernel(mt.kernel_data, ids, _dirs(wo, n), u1, u2, modes, s.wi, s.f, s.pdf,
                   s.weight, s.delta, s.transmission, s.eta, s.valid)  # fmt: skip
    return s

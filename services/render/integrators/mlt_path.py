"""Path-space state for Veach's MLT: one full path per chain, as padded vertex arrays.

A path of ``L`` vertices is stored in *light order*: vertex 0 is on a light, vertex
``L - 1`` is the (pinhole) camera, ``L - 1`` edges in all. Arrays are (n, K, ...) with
K = max_depth + 1; entries at index >= L are padding.

**Measure and the reduced contribution f~.** The measurement contribution f(x) is
taken w.r.t. the product of area measures of the vertices (the camera is a fixed
point; a point/spot light position is a counting measure). Specular (delta)
vertices carry Dirac deltas in f and in every sampling density. We split a path
into *segments* between consecutive non-specular vertices (the light and camera
vertices count as non-specular ends). For a segment with at least one specular
vertex, f contains the delta-chain factor prod(c_i) * J(b->a), where b is the eye
end, a the light end, c_i the radiance-mode delta coefficients (Fresnel weights
including the 1/eta^2 radiance scaling) and J(b->a) = d omega_b / dA_a the Jacobian
of the specular chain (a generalized geometry term). We never compute J: all code
works with f~ = f / prod J over specular segments, and densities of traced specular
segments divided by the same J:

* traced from the eye end b:   p_omega(b) * prod(lobe probabilities);
* traced from the light end a: p_omega(a) * prod(lobe probabilities) * E cos_b / cos_a,
  with cos the geometric cosines of the segment's end edges and E = prod(e_i) the
  product of the vertices' etendue factors (J(a->b) = E cos_b / cos_a J(b->a)).

**Etendue factors.** n^2 cos_g dA d omega (geometric cosine) is what a specular
vertex conserves in physical optics, which gives e_i = (n_eye / n_light)^2 = 1/eta^2,
the radiance scaling. Our specular vertices refract and reflect about the
interpolated *shading* normal ns, and then the directional Jacobian at the vertex is
n^2 cos_s d omega (shading cosines) while the beam's cross-section still goes by ng:
e_i = (1/eta^2) / R_i with R_i = |wo.ng| |wi.ns| / (|wo.ns| |wi.ng|) (wo toward the
eye, wi toward the light): Veach's adjoint BSDF correction for shading normals
(thesis 5.3), the factor BDPT's light subpaths carry in importance mode
(subpath.shading_correction). Without R a chain through a smooth-shaded sphere was
weighted by the wrong density whenever it was traced from the light (issue 16:
mlt's caustics 28-43 % dark).

If a is a delta light the segment is divided by J(a->b) instead (it can only be
traced from a): importance-mode coefficients c_i / e_i (Fresnel times R_i: the flux a
beam keeps), no density factor, and instead of the cosine at b the ratio of its
shading to geometric cosine (J(a->b) = d omega_a / dA_b holds cos_g).
Ratios f(y) T(y->x) / (f(x) T(x->y)) are unchanged as long as every new specular
segment is traced, never connected, which all mutations here guarantee.

``measure`` returns f~ (n, 3), the raster pixel, and for every vertex its area
density when sampled from its light-side neighbour (``p_light``) and from its eye-side
neighbour (``p_eye``), in the same reduced units (1 at specular vertices; a segment's
density sits on its far end).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from .. import bsdfs
from ..bsdfs import RADIANCE
from ..frame import LUMINANCE, Frame, dot, to_local
from ..scene.compiled import LIGHT_AREA, LIGHT_POINT, LIGHT_SPOT
from .common import SceneContext
from .connect import _emission_pdf_dir

_EPS_T = 1.0 - 1e-12  # u1 that forces the transmission lobe of a dielectric


@dataclass
class Paths:
    """n full paths of up to K vertices, in light order (vertex 0 on a light)."""

    L: np.ndarray  # (n,) int64 vertex count (0: no path)
    p: np.ndarray  # (n, K, 3) positions (vertex L-1: the camera)
    ng: np.ndarray  # (n, K, 3) geometric normals (zero for point/spot lights, camera)
    ns: np.ndarray  # (n, K, 3) shading normals
    mid: np.ndarray  # (n, K) int32 material ids (surface vertices)
    light: np.ndarray  # (n, K) int32 light id at vertex 0, area light id of surfaces or -1

    @staticmethod
    def empty(n: int, K: int) -> Paths:
        z = np.zeros((n, K, 3))
        return Paths(np.zeros(n, np.int64), z, z.copy(), z.copy(), np.zeros((n, K), np.int32),
                     np.full((n, K), -1, np.int32))  # fmt: skip

    @property
    def K(self) -> int:
        return int(self.p.shape[1])

    def rows(self, idx: np.ndarray) -> Paths:
        return Paths(**{f.name: getattr(self, f.name)[idx] for f in fields(self)})

    def copy(self) -> Paths:
        return Paths(**{f.name: getattr(self, f.name).copy() for f in fields(self)})

    def assign(self, idx: np.ndarray, other: Paths) -> None:
        """self[idx] = other (row-wise)."""
        for f in fields(self):
            getattr(self, f.name)[idx] = getattr(other, f.name)

    def set_vertex(self, rows: np.ndarray, i: np.ndarray | int, src: Paths, srows, j) -> None:
        """Vertex i of self[rows] = vertex j of src[srows] (per-lane i and j allowed)."""
        for f in ("p", "ng", "ns", "mid", "light"):
            getattr(self, f)[rows, i] = getattr(src, f)[srows, j]


def specular(ctx: SceneContext, P: Paths) -> np.ndarray:
    """(n, K) bool: interior vertices with a delta BSDF."""
    n, K = P.mid.shape
    idx = np.arange(K)[None, :]
    interior = (idx >= 1) & (idx < P.L[:, None] - 1)
    return interior & ctx.scene.materials.is_delta[P.mid]


def is_delta_light(ctx: SceneContext, light: np.ndarray) -> np.ndarray:
    kind = ctx.scene.lights.kind[np.maximum(light, 0)]
    return (kind == LIGHT_POINT) | (kind == LIGHT_SPOT)


def light_origin_pdf(ctx: SceneContext, light: np.ndarray) -> np.ndarray:
    """Density of LightSampler.sample_le picking the light point (area or counting)."""
    Lt = ctx.scene.lights
    li = np.maximum(light, 0)
    area = Lt.kind[li] == LIGHT_AREA
    pmf = ctx.lights.pmf[li]
    return np.where(light < 0, 0.0, np.where(area, pmf / np.where(area, Lt.area[li], 1.0), pmf))


def emitted(ctx: SceneContext, light: np.ndarray, n_l: np.ndarray, w: np.ndarray) -> np.ndarray:
    """(n, 3) Le (area) or intensity (point/spot) leaving light vertex toward unit w."""
    li = np.maximum(light, 0).astype(np.int64)
    area = ctx.scene.lights.kind[li] == LIGHT_AREA
    Le = np.where(area[:, None], ctx.lights.le_area(li, n_l, w), 0.0)
    dl = is_delta_light(ctx, li)
    if np.any(dl):
        Le[dl] = ctx.lights.emitted_intensity(li[dl], w[dl])
    return np.where((light >= 0)[:, None], Le, 0.0)


@dataclass
class Measure:
    F: np.ndarray  # (n, 3) reduced contribution f~ (0 where invalid)
    pixel: np.ndarray  # (n,) int64 raster pixel (-1: outside / invalid)
    raster: np.ndarray  # (n, 2) continuous raster position of the camera edge
    p_light: np.ndarray  # (n, K) reduced area density from the light-side neighbour
    p_eye: np.ndarray  # (n, K) reduced area density from the eye-side neighbour
    spec: np.ndarray  # (n, K) bool specular interior vertices
    refl: np.ndarray  # (n, K) bool: specular vertex reflects (else transmits)
    lobe: np.ndarray  # (n, K) lobe probability at specular vertices (1 elsewhere)
    scale: np.ndarray  # (n, K) etendue factor e_i = (1/eta_it^2) / R_i at specular vertices

    @property
    def lum(self) -> np.ndarray:
        return self.F @ LUMINANCE


def _shading_factor(ns, ng, wo, wi) -> np.ndarray:
    """R = |wo.ng| |wi.ns| / (|wo.ns| |wi.ng|) (wo toward the eye, wi toward the
    light; 0 where a direction lies in the surface): BDPT's importance-mode shading
    correction at this vertex, the same expression as subpath.shading_correction."""
    num = np.abs(dot(wo, ng)) * np.abs(dot(wi, ns))
    den = np.abs(dot(wo, ns)) * np.abs(dot(wi, ng))
    return np.where(den > 0, num / np.where(den > 0, den, 1.0), 0.0)


def _bsdf_pdf(ctx, mid, ns, wo, wi) -> np.ndarray:
    frame = Frame(ns)
    return bsdfs.pdf(ctx.scene.materials, mid, frame.to_local(wo), frame.to_local(wi))


def measure(ctx: SceneContext, P: Paths, densities: bool = True) -> Measure:
    """f~, pixel and the per-vertex densities of paths P (see the module docstring)."""
    mt = ctx.scene.materials
    cam = ctx.camera
    n, K = P.mid.shape
    rows = np.arange(n)
    L = P.L
    ok = L >= 2
    Kl = int(np.clip(L.max() if n else 2, 2, K))  # loops stop at the longest path
    spec = specular(ctx, P)
    # Edges i -> i+1 (toward the eye): direction, squared length.
    e = P.p[:, 1:] - P.p[:, :-1]  # (n, K-1, 3)
    d2 = np.maximum(dot(e, e), 1e-300)
    w = e / np.sqrt(d2)[..., None]  # unit, from i to i+1
    # Specular vertices: forced-lobe samples give lobe probability, coefficient, scaling.
    lobe = np.ones((n, K))
    coef = np.ones((n, K, 3))
    scale = np.ones((n, K))
    refl = np.zeros((n, K), bool)
    for i in range(1, Kl - 1):
        m = spec[:, i]
        if not np.any(m):
            continue
        idx = rows[m]
        wo, wi = w[idx, i], -w[idx, i - 1]  # toward the eye side, toward the light side
        ns = P.ns[idx, i]
        same = dot(wo, ns) * dot(wi, ns) > 0
        u1 = np.where(same, 0.0, _EPS_T)
        bs = bsdfs.sample(mt, P.mid[idx, i], to_local(ns, wo), u1, np.zeros((idx.size, 2)),
                          RADIANCE)  # fmt: skip
        good = bs.valid & (bs.transmission != same)
        R = _shading_factor(ns, P.ng[idx, i], wo, wi)
        good &= R > 0  # a direction in the surface: a null set, f = 0 there
        lobe[idx, i] = np.where(good, bs.pdf, 0.0)
        coef[idx, i] = np.where(good[:, None], bs.weight * bs.pdf[:, None], 0.0)
        e = 1.0 / (np.maximum(bs.eta, 1e-300) ** 2 * np.where(R > 0, R, 1.0))
        scale[idx, i] = np.where(good, e, 1.0)
        refl[idx, i] = same
    # ---- f~ -------------------------------------------------------------------------
    F = np.ones((n, 3))
    lid0 = P.light[:, 0]
    dl0 = is_delta_light(ctx, lid0) & (lid0 >= 0)
    F *= emitted(ctx, lid0, P.ng[:, 0], w[:, 0])
    in_dl_chain = dl0.copy()
    for i in range(1, Kl):
        live = i < L - 1  # interior vertex
        is_cam = i == L - 1
        # edge (i-1, i): Jacobian of vertex i-1 seen from i, if i is a segment end
        end = is_cam | (live & ~spec[:, i])
        cos = np.abs(dot(P.ng[:, i - 1], w[:, i - 1]))
        cos = np.where(dot(P.ng[:, i - 1], P.ng[:, i - 1]) > 0, cos, 1.0)
        J = cos / d2[:, i - 1]
        F *= np.where(((i < L) & end & ~spec[:, i - 1])[:, None], J[:, None], 1.0)
        if i < K - 1:
            sp = live & spec[:, i]
            F *= np.where(sp[:, None], coef[:, i], 1.0)
            # the far end of a delta light's specular chain: f / J(a->b) has no cos
            # there (J(a->b) = d omega_a / dA_b holds it), unlike f / J(b->a)
            dl_end = in_dl_chain & live & ~spec[:, i] & (i >= 2)
            in_dl_chain &= sp | ~live
            F /= np.where(sp & in_dl_chain, scale[:, i], 1.0)[:, None]
            ds = live & ~spec[:, i]
            if np.any(ds):
                idx = rows[ds]
                wo, wi = w[idx, i], -w[idx, i - 1]
                ns = P.ns[idx, i]
                frame = Frame(ns)
                f = bsdfs.eval(mt, P.mid[idx, i], frame.to_local(wo), frame.to_local(wi), RADIANCE)
                cos_s = np.abs(dot(ns, wi))
                cos_g = np.abs(dot(P.ng[idx, i], wi))
                cos_in = np.where(dl_end[idx], cos_s / np.where(cos_g > 0, cos_g, np.inf), cos_s)
                F[idx] *= f * cos_in[:, None]
        if np.any(is_cam):
            idx = rows[is_cam]
            F[idx] *= cam.pdf_direction(-w[idx, i - 1])[:, None]  # We cos = 1 / (A cos^3)
    # raster position of the camera edge
    last = np.clip(L - 2, 0, K - 2)
    d_cam = -w[rows, last]
    px, py, inside = cam.raster_of_direction(d_cam)
    ok &= inside
    # A delta light joined to the pinhole by nothing but specular vertices (L = 2, or
    # L S* E) is a point-to-point path: it carries a Dirac in the image, which no
    # renderer (nor our BDPT) counts. Its f~ would be finite but w.r.t. a counting
    # measure, an atom the chains would pile onto (box_diffuse: the point light's
    # image block z = +236 before this).
    ok &= ~(dl0 & (spec.sum(axis=1) == np.maximum(L - 2, 0)))  # every interior specular
    F = np.where((ok & np.isfinite(F).all(axis=1) & (F.min(axis=1) >= 0))[:, None], F, 0.0)
    pixel = np.where(ok & (F.max(axis=1) > 0), cam.pixel_index(px, py), -1)
    raster = np.column_stack([px, py])
    if not densities:
        return Measure(F, pixel, raster, np.zeros((n, K)), np.zeros((n, K)), spec, refl, lobe,
                       scale)  # fmt: skip
    # ---- p_light: densities sampled from the light side ------------------------------------
    p_light = np.zeros((n, K))
    p_light[:, 0] = light_origin_pdf(ctx, lid0)
    acc, E, cos_a, nsp = np.zeros(n), np.ones(n), np.ones(n), np.zeros(n, np.int64)
    src_dl = dl0
    for i in range(1, Kl):
        prev_end = (i - 1 == 0) | ~spec[:, i - 1]
        # direction pdf at i-1 toward i
        if i - 1 == 0:
            pdf = _emission_pdf_dir(ctx, np.maximum(lid0, 0).astype(np.int64), P.ng[:, 0], w[:, 0])
        else:
            pdf = _bsdf_pdf(ctx, P.mid[:, i - 1], P.ns[:, i - 1], -w[:, i - 2], w[:, i - 1])
        cos_prev = np.abs(dot(P.ng[:, i - 1], w[:, i - 1]))
        acc = np.where(prev_end, pdf, acc * lobe[:, i - 1])
        E = np.where(prev_end, 1.0, E * scale[:, i - 1])
        cos_a = np.where(prev_end, cos_prev, cos_a)
        nsp = np.where(prev_end, 0, nsp + 1)
        src_dl = dl0 if i == 1 else np.where(prev_end, False, src_dl)
        cos_b = np.abs(dot(P.ng[:, i], w[:, i - 1]))
        direct = acc * cos_b / d2[:, i - 1]
        chain = acc * np.where(src_dl, 1.0, E * cos_b / np.maximum(cos_a, 1e-300))
        val = np.where(nsp == 0, direct, chain)
        val = np.where(spec[:, i], 1.0, val)
        p_light[:, i] = np.where((i < L - 1), val, 0.0)
    # ---- p_eye: densities sampled from the eye side --------------------------------------
    p_eye = np.zeros((n, K))
    p_eye[rows, np.clip(L - 1, 0, K - 1)] = 1.0
    acc, nsp = np.zeros(n), np.zeros(n, np.int64)
    for i in range(Kl - 2, -1, -1):
        live = i <= L - 2
        nxt_cam = i + 1 == L - 1
        nxt_end = nxt_cam | ~spec[:, i + 1]
        pdf_cam = cam.pdf_direction(-w[:, i])
        if i + 2 <= K - 1:
            pdf_s = _bsdf_pdf(ctx, P.mid[:, i + 1], P.ns[:, i + 1], w[:, i + 1], -w[:, i])
        else:
            pdf_s = np.zeros(n)
        pdf = np.where(nxt_cam, pdf_cam, pdf_s)
        acc = np.where(nxt_end, pdf, acc * lobe[:, i + 1])
        nsp = np.where(nxt_end, 0, nsp + 1)
        cos_i = np.abs(dot(P.ng[:, i], w[:, i]))
        direct = acc * cos_i / d2[:, i]
        val = np.where(nsp == 0, direct, acc)
        val = np.where(spec[:, i], 1.0, val)
        if i == 0:
            val = np.where(dl0, 0.0, val)
        p_eye[:, i] = np.where(live, val, p_eye[:, i])
    p_light = np.where(np.isfinite(p_light), p_light, 0.0)
    p_eye = np.where(np.isfinite(p_eye), p_eye, 0.0)
    return Measure(F, pixel, raster, p_light, p_eye, spec, refl, lobe, scale)

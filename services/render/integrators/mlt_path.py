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

``measure`` (one kernel, :func:`measure_paths`, a lane per path) returns f~ (n, 3), the
raster pixel, and for every vertex its area density when sampled from its light-side
neighbour (``p_light``) and from its eye-side neighbour (``p_eye``), in the same
reduced units (1 at specular vertices; a segment's density sits on its far end).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from .. import vecmath as vm
from ..bsdfs import RADIANCE, bsdf_eval, bsdf_is_delta, bsdf_pdf, bsdf_sample
from ..frame import LUMINANCE, dot, unit
from ..jit import kernel, lane, scene_lane
from ..light_lanes import emitted, pdf_emit_dir, pdf_emit_pos
from ..scene.compiled import LIGHT_POINT, LIGHT_SPOT
from .common import SceneContext

__all__ = ["LUMINANCE", "Measure", "Paths", "dot", "measure", "unit"]

_EPS_T = 1.0 - 1e-12  # u1 that forces the transmission lobe of a dielectric


class Paths(NamedTuple):
    """n full paths of up to K vertices, in light order (vertex 0 on a light).

    A NamedTuple of contiguous arrays, so kernels take it whole (dtypes fixed)."""

    L: np.ndarray  # (n,) int64 vertex count (0: no path)
    p: np.ndarray  # (n, K, 3) float64 positions (vertex L-1: the camera)
    ng: np.ndarray  # (n, K, 3) float64 geometric normals (zero: point/spot light, camera)
    ns: np.ndarray  # (n, K, 3) float64 shading normals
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
        return Paths(*(a[idx] for a in self))

    def copy(self) -> Paths:
        return Paths(*(a.copy() for a in self))

    def assign(self, idx: np.ndarray, other: Paths) -> None:
        """self[idx] = other (row-wise)."""
        for a, b in zip(self, other, strict=True):
            a[idx] = b


class Measure(NamedTuple):
    F: np.ndarray  # (n, 3) reduced contribution f~ (0 where invalid)
    pixel: np.ndarray  # (n,) int64 raster pixel (-1: outside / invalid)
    raster: np.ndarray  # (n, 2) continuous raster position of the camera edge
    p_light: np.ndarray  # (n, K) reduced area density from the light-side neighbour
    p_eye: np.ndarray  # (n, K) reduced area density from the eye-side neighbour
    spec: np.ndarray  # (n, K) bool specular interior vertices
    refl: np.ndarray  # (n, K) bool: specular vertex reflects (else transmits)
    lobe: np.ndarray  # (n, K) lobe probability at specular vertices (1 elsewhere)
    scale: np.ndarray  # (n, K) etendue factor e_i = (1/eta_it^2) / R_i at specular vertices

    @staticmethod
    def empty(n: int, K: int) -> Measure:
        return Measure(np.zeros((n, 3)), np.full(n, -1, np.int64), np.zeros((n, 2)),
                       np.zeros((n, K)), np.zeros((n, K)), np.zeros((n, K), bool),
                       np.zeros((n, K), bool), np.ones((n, K)), np.ones((n, K)))  # fmt: skip

    @property
    def lum(self) -> np.ndarray:
        return self.F @ LUMINANCE

    def rows(self, idx: np.ndarray) -> Measure:
        return Measure(*(a[idx] for a in self))

    def assign(self, idx: np.ndarray, other: Measure) -> None:
        for a, b in zip(self, other, strict=True):
            a[idx] = b


# ---- lanes: one path vertex / edge --------------------------------------------------------
# The camera seen as a path's last vertex. camera.py gains the same lanes (raster_of,
# camera_pdf_dir) on the bdpt13 branch; these go when both are merged.
@scene_lane
def cam_raster(cam, d):
    """(px, py, inside, cos) of unit world direction d from the pinhole (as
    Camera.raster_of_direction; px, py are computed with z := 1 behind the camera)."""
    R = cam.R
    x = d[0] * R[0, 0] + d[1] * R[1, 0] + d[2] * R[2, 0]
    y = d[0] * R[0, 1] + d[1] * R[1, 1] + d[2] * R[2, 1]
    z = d[0] * R[0, 2] + d[1] * R[1, 2] + d[2] * R[2, 2]
    safe = z if z > 0.0 else 1.0
    px = (1.0 - x / safe / cam.tan_x) * 0.5 * cam.width
    py = (1.0 - y / safe / cam.tan_y) * 0.5 * cam.height
    inside = z > 0.0 and px >= 0.0 and px < cam.width and py >= 0.0 and py < cam.height
    return px, py, inside, z


@scene_lane
def cam_pdf(cam, d):
    """Solid-angle pdf of camera direction d by uniform raster sampling, 1 / (A cos^3)."""
    _, _, inside, c = cam_raster(cam, d)
    if not inside:
        return 0.0
    return 1.0 / ((2.0 * cam.tan_x) * (2.0 * cam.tan_y) * (c * c * c))


@lane
def vtx(a, i, j):
    """Vertex j of path i of an (n, K, 3) array, as a tuple."""
    return (a[i, j, 0], a[i, j, 1], a[i, j, 2])


@lane
def put_vtx(a, i, j, v):
    a[i, j, 0], a[i, j, 1], a[i, j, 2] = v[0], v[1], v[2]


@scene_lane
def edge(P, i, j):
    """(w, d2): unit direction from vertex j to j + 1 of path i and the squared length."""
    e = vm.sub(vtx(P.p, i, j + 1), vtx(P.p, i, j))
    d2 = max(vm.dot(e, e), 1e-300)
    r = math.sqrt(d2)
    return (e[0] / r, e[1] / r, e[2] / r), d2


@lane
def abs_cos(n, w):
    return abs(vm.dot(n, w))


@lane
def shading_factor(ns, ng, wo, wi):
    """R = |wo.ng| |wi.ns| / (|wo.ns| |wi.ng|) (wo toward the eye, wi toward the light;
    0 where a direction lies in the surface): BDPT's importance-mode shading correction
    at this vertex, the same expression as subpath.shading_correction."""
    num = abs(vm.dot(wo, ng)) * abs(vm.dot(wi, ns))
    den = abs(vm.dot(wo, ns)) * abs(vm.dot(wi, ng))
    return num / den if den > 0.0 else 0.0


@scene_lane
def local_pdf(mat, m, ns, wo, wi):
    """bsdf_pdf of world directions in the shading frame of ns."""
    s, t = vm.coordinate_system(ns)
    return bsdf_pdf(mat, m, vm.to_local(s, t, ns, wo), vm.to_local(s, t, ns, wi))


@scene_lane
def delta_light(ld, light):
    if light < 0:
        return False
    k = ld.kind[light]
    return k in (LIGHT_POINT, LIGHT_SPOT)


@scene_lane
def is_spec(mat, P, i, j):
    """Vertex j of path i is an interior vertex with a delta BSDF."""
    return j >= 1 and j < P.L[i] - 1 and bsdf_is_delta(mat, P.mid[i, j])


@scene_lane
def specular_vertex(mat, P, i, j):
    """The forced-lobe sample at specular vertex j: (lobe, coef, scale, refl, good)."""
    wo, _ = edge(P, i, j)
    w_in, _ = edge(P, i, j - 1)
    wi = vm.neg(w_in)
    ns, ng = vtx(P.ns, i, j), vtx(P.ng, i, j)
    same = vm.dot(wo, ns) * vm.dot(wi, ns) > 0.0
    s, t = vm.coordinate_system(ns)
    u1 = 0.0 if same else _EPS_T
    _, _, pdf, weight, _, transmission, eta, valid = bsdf_sample(
        mat, P.mid[i, j], vm.to_local(s, t, ns, wo), u1, 0.0, 0.0, RADIANCE
    )
    R = shading_factor(ns, ng, wo, wi)
    good = valid and transmission != same and R > 0.0
    if not good:
        return 0.0, (0.0, 0.0, 0.0), 1.0, same
    e = 1.0 / (max(eta, 1e-300) ** 2 * R)
    return pdf, vm.scale(weight, pdf), e, same


# ---- the measure kernel -----------------------------------------------------------------
@scene_lane
def contribution(cam, mat, ld, P, i, m):
    """f~ of path i (writes the specular vertices' lobe, scale, refl into m) and its
    raster point: (F, px, py, inside). F is not yet checked for validity."""
    L = P.L[i]
    light0 = P.light[i, 0]
    dl0 = delta_light(ld, light0)
    w0, _ = edge(P, i, 0)
    F = emitted(ld, light0, vtx(P.ng, i, 0), w0)
    in_dl_chain = dl0
    for v in range(1, L):
        live = v < L - 1
        w_prev, d2_prev = edge(P, i, v - 1)
        sp = live and m.spec[i, v]
        # edge (v-1, v): the Jacobian of vertex v-1 seen from v, if v ends a segment
        if not sp and not m.spec[i, v - 1]:
            ng = vtx(P.ng, i, v - 1)
            c = abs_cos(ng, w_prev) if vm.dot(ng, ng) > 0.0 else 1.0
            F = vm.scale(F, c / d2_prev)
        if not live:
            F = vm.scale(F, cam_pdf(cam, vm.neg(w_prev)))  # We cos = 1 / (A cos^3)
            continue
        if sp:
            lobe, coef, e, same = specular_vertex(mat, P, i, v)
            m.lobe[i, v], m.scale[i, v], m.refl[i, v] = lobe, e, same
            F = vm.mul(F, coef)
            if in_dl_chain:
                F = vm.scale(F, 1.0 / e)
            continue
        # the far end of a delta light's specular chain: f / J(a->b) has no cos
        # there (J(a->b) = d omega_a / dA_b holds it), unlike f / J(b->a)
        dl_end = in_dl_chain and v >= 2
        in_dl_chain = False
        wo, _ = edge(P, i, v)
        wi = vm.neg(w_prev)
        ns, ng = vtx(P.ns, i, v), vtx(P.ng, i, v)
        s, t = vm.coordinate_system(ns)
        f = bsdf_eval(mat, P.mid[i, v], vm.to_local(s, t, ns, wo), vm.to_local(s, t, ns, wi))
        cos_s, cos_g = abs_cos(ns, wi), abs_cos(ng, wi)
        cos_in = cos_s / (cos_g if cos_g > 0.0 else math.inf) if dl_end else cos_s
        F = vm.mul(F, vm.scale(f, cos_in))
    w_cam, _ = edge(P, i, L - 2)
    px, py, inside, _ = cam_raster(cam, vm.neg(w_cam))
    return F, px, py, inside


@scene_lane
def light_densities(mat, ld, P, i, m):
    """p_light: each vertex's reduced area density when sampled from its light side."""
    L = P.L[i]
    light0 = P.light[i, 0]
    dl0 = delta_light(ld, light0)
    m.p_light[i, 0] = pdf_emit_pos(ld, light0)
    acc, E, cos_a, nsp, src_dl = 0.0, 1.0, 1.0, 0, dl0
    for v in range(1, L - 1):
        w_prev, d2_prev = edge(P, i, v - 1)
        if v == 1:  # the direction pdf at the segment's light end
            pdf = pdf_emit_dir(ld, max(light0, 0), vtx(P.ng, i, 0), w_prev)
            acc, E, cos_a, nsp = pdf, 1.0, abs_cos(vtx(P.ng, i, 0), w_prev), 0
        elif not m.spec[i, v - 1]:
            w_pp, _ = edge(P, i, v - 2)
            pdf = local_pdf(mat, P.mid[i, v - 1], vtx(P.ns, i, v - 1), vm.neg(w_pp), w_prev)
            acc, E, cos_a, nsp = pdf, 1.0, abs_cos(vtx(P.ng, i, v - 1), w_prev), 0
            src_dl = False
        else:
            acc, E, nsp = acc * m.lobe[i, v - 1], E * m.scale[i, v - 1], nsp + 1
        cos_b = abs_cos(vtx(P.ng, i, v), w_prev)
        if m.spec[i, v]:
            val = 1.0
        elif nsp == 0:
            val = acc * cos_b / d2_prev
        else:
            val = acc * (1.0 if src_dl else E * cos_b / max(cos_a, 1e-300))
        m.p_light[i, v] = val if math.isfinite(val) else 0.0


@scene_lane
def eye_densities(cam, mat, ld, P, i, m):
    """p_eye: each vertex's reduced area density when sampled from its eye side."""
    L = P.L[i]
    m.p_eye[i, L - 1] = 1.0
    acc, nsp = 0.0, 0
    for v in range(L - 2, -1, -1):
        w, d2 = edge(P, i, v)
        nxt_cam = v + 1 == L - 1
        if nxt_cam:
            acc, nsp = cam_pdf(cam, vm.neg(w)), 0
        elif not m.spec[i, v + 1]:
            w_n, _ = edge(P, i, v + 1)
            acc, nsp = local_pdf(mat, P.mid[i, v + 1], vtx(P.ns, i, v + 1), w_n, vm.neg(w)), 0
        else:
            acc, nsp = acc * m.lobe[i, v + 1], nsp + 1
        if m.spec[i, v]:
            val = 1.0
        elif nsp == 0:
            val = acc * abs_cos(vtx(P.ng, i, v), w) / d2
        else:
            val = acc
        if v == 0 and delta_light(ld, P.light[i, 0]):
            val = 0.0
        m.p_eye[i, v] = val if math.isfinite(val) else 0.0


@kernel
def measure_paths(cam, mat, ld, P, densities, m):
    """Fill Measure m for every path of P (see the module docstring)."""
    K = P.p.shape[1]
    for i in range(P.L.shape[0]):
        L = P.L[i]
        n_spec = 0
        for j in range(K):
            sp = is_spec(mat, P, i, j)
            if sp:
                n_spec += 1
            m.spec[i, j], m.refl[i, j] = sp, False
            m.lobe[i, j], m.scale[i, j], m.p_light[i, j], m.p_eye[i, j] = 1.0, 1.0, 0.0, 0.0
        m.pixel[i] = -1
        m.F[i, 0], m.F[i, 1], m.F[i, 2], m.raster[i, 0], m.raster[i, 1] = 0.0, 0.0, 0.0, 0.0, 0.0
        if L < 2:
            continue
        F, px, py, ok = contribution(cam, mat, ld, P, i, m)
        m.raster[i, 0], m.raster[i, 1] = px, py
        # A delta light joined to the pinhole by nothing but specular vertices (L = 2,
        # or L S* E) is a point-to-point path: it carries a Dirac in the image, which
        # no renderer (nor our BDPT) counts. Its f~ would be finite but w.r.t. a
        # counting measure, an atom the chains would pile onto (box_diffuse: the point
        # light's image block z = +236 before this).
        ok = ok and not (delta_light(ld, P.light[i, 0]) and n_spec == L - 2)
        ok = ok and vm.is_finite3(F) and min(F[0], min(F[1], F[2])) >= 0.0
        if ok:
            m.F[i, 0], m.F[i, 1], m.F[i, 2] = F
            if vm.max3(F) > 0.0:
                x = min(max(int(px), 0), cam.width - 1)
                y = min(max(int(py), 0), cam.height - 1)
                m.pixel[i] = y * cam.width + x
        if densities:
            light_densities(mat, ld, P, i, m)
            eye_densities(cam, mat, ld, P, i, m)


def measure(ctx: SceneContext, P: Paths, densities: bool = True) -> Measure:
    """f~, pixel and the per-vertex densities of paths P (see the module docstring)."""
    n, K = P.mid.shape
    m = Measure.empty(n, K)
    measure_paths(ctx.camera.data, ctx.scene.materials.kernel_data, ctx.lights.kernel_data,
                  P, densities, m)  # fmt: skip
    return m

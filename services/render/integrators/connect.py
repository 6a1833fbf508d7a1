"""Connection strategies (s, t) of bidirectional path tracing with MIS weights, per lane.

:func:`connect` evaluates, for every lane i and slot j, strategy (S[i, j], T[i, j]):
bdpt and pssmlt give every lane all strategies, mmlt one per chain (or all of one
path length for its bootstrap). It follows pbrt-v4's ``ConnectBDPT`` and
``MISWeight`` (the balance heuristic, as in pbrt): the reverse densities of the up to
four vertices around the connection are recomputed as overrides, then the ratios
r_i are accumulated along both subpaths. One kernel evaluates every strategy and
writes the shadow rays of those that need one; a single Embree ``occluded`` call
tests them all, and a second kernel drops the blocked ones.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import NamedTuple

import numpy as np

from .. import vecmath as vm
from ..accel import segment
from ..bsdfs import IMPORTANCE, RADIANCE, bsdf_eval, bsdf_is_delta, bsdf_pdf
from ..camera import camera_pdf_dir, pixel_of, raster_of
from ..jit import kernel, lane, scene_lane
from ..light_lanes import le_area, pdf_emit_dir, pdf_emit_pos, sample_li
from .common import SceneContext
from .layout import ConnectDim, Layout
from .subpath import CAMERA, LIGHT, SURFACE, Subpaths, convert_density, row2, shading_correction

ZERO = (0.0, 0.0, 0.0)


class Connections(NamedTuple):
    pixel: np.ndarray  # (n, m) int64 splat pixel of each strategy (-1: nothing to add)
    L: np.ndarray  # (n, m, 3) float64 MIS-weighted contributions (0 where invalid)
    rays: int  # shadow rays traced


class Shadows(NamedTuple):
    """Shadow rays of a batch of connections."""

    slot: np.ndarray  # (r,) int64 flat index i * m + j of the connection
    o32: np.ndarray  # (r, 3) float32
    d32: np.ndarray  # (r, 3) float32
    tmax: np.ndarray  # (r,) float32


@scene_lane
def _f(mat, m, ns, ng, wo, wi, mode):
    """BSDF value at a surface vertex for world directions wo, wi (with the adjoint
    shading-normal correction in importance mode)."""
    s, t = vm.coordinate_system(ns)
    f = bsdf_eval(mat, m, vm.to_local(s, t, ns, wo), vm.to_local(s, t, ns, wi))
    if mode == IMPORTANCE:
        f = vm.scale(f, shading_correction(ns, ng, wo, wi))
    return f


@scene_lane
def _pdf(mat, m, ns, wo, wi):
    """Solid-angle BSDF pdf at a surface vertex for world directions."""
    s, t = vm.coordinate_system(ns)
    return bsdf_pdf(mat, m, vm.to_local(s, t, ns, wo), vm.to_local(s, t, ns, wi))


@lane
def _remap0(x):
    return x if x != 0.0 else 1.0


@scene_lane
def _connectable(mat, V, i, j):
    return V.kind[i, j] == SURFACE and not bsdf_is_delta(mat, V.mid[i, j])


@scene_lane
def mis_weight(mat, ld, cam, C, Lp, i, s, t, pt_p, pt_ng, pt_ns, pt_wo, pt_mid, pt_light,
               qs_p, qs_ng, qs_ns, qs_wo, qs_mid, qs_light, qs_kind, qs_fwd0, dl):  # fmt: skip
    """pbrt-v4's MISWeight of strategy (s, t) of lane i, whose connection vertices are
    pt (camera side; the camera itself when t == 1) and qs (light side; the resampled
    light point when s == 1)."""
    if s + t == 2:  # one edge: (0, 2) is the only strategy, (1, 1) is unused
        return 1.0
    w_qs = vm.normalize(vm.sub(qs_p, pt_p))
    if s == 0:  # pt emits: its reverse density is that of a light origin
        pt_rev = pdf_emit_pos(ld, pt_light)
    elif qs_kind == LIGHT:
        pt_rev = convert_density(pdf_emit_dir(ld, qs_light, qs_ng, vm.neg(w_qs)), qs_p, pt_p,
                                 pt_ng)  # fmt: skip
    else:
        pt_rev = convert_density(_pdf(mat, qs_mid, qs_ns, qs_wo, vm.neg(w_qs)), qs_p, pt_p, pt_ng)
    ptm_rev = 0.0
    if t >= 2:
        ptm_p, ptm_ng = row2(C.p, i, t - 2), row2(C.ng, i, t - 2)
        w_ptm = vm.normalize(vm.sub(ptm_p, pt_p))
        if s >= 1:
            pdf = _pdf(mat, pt_mid, pt_ns, w_qs, w_ptm)
        else:  # emitted from pt: its cosine density
            pdf = max(vm.dot(pt_ng, w_ptm), 0.0) / math.pi
        ptm_rev = convert_density(pdf, pt_p, ptm_p, ptm_ng)
    qs_rev = 0.0
    if s >= 1:
        pdf = camera_pdf_dir(cam, w_qs) if t == 1 else _pdf(mat, pt_mid, pt_ns, pt_wo, w_qs)
        qs_rev = convert_density(pdf, pt_p, qs_p, qs_ng)
    qsm_rev = 0.0
    if s >= 2:
        qsm_p, qsm_ng = row2(Lp.p, i, s - 2), row2(Lp.ng, i, s - 2)
        pdf = _pdf(mat, qs_mid, qs_ns, vm.neg(w_qs), vm.normalize(vm.sub(qsm_p, qs_p)))
        qsm_rev = convert_density(pdf, qs_p, qsm_p, qsm_ng)
    total = 0.0
    ri = 1.0
    for j in range(t - 1, 0, -1):  # camera side: vertices t-1 .. 1 (pt is not delta here)
        rev = pt_rev if j == t - 1 else (ptm_rev if j == t - 2 else C.pdf_rev[i, j])
        ri *= _remap0(rev) / _remap0(C.pdf_fwd[i, j])
        if (j == t - 1 or not C.delta[i, j]) and not C.delta[i, j - 1]:
            total += ri
    ri = 1.0
    for j in range(s - 1, -1, -1):  # light side: s-1 .. 0, vertex 0 unless a delta light
        rev = qs_rev if j == s - 1 else (qsm_rev if j == s - 2 else Lp.pdf_rev[i, j])
        ri *= _remap0(rev) / _remap0(qs_fwd0 if j == 0 else Lp.pdf_fwd[i, j])
        prev_delta = dl if j == 0 else Lp.delta[i, j - 1]
        if (j == s - 1 or not Lp.delta[i, j]) and not prev_delta:
            total += ri
    return 1.0 / (1.0 + total)


@scene_lane
def strategy(mat, ld, cam, C, Lp, i, s, t, u_sel, u0, u1, mis):
    """Strategy (s, t) of lane i: (L, pixel, shadow, a, na, b, nb). L is the
    MIS-weighted contribution (0 where the strategy cannot contribute), pixel the
    splat pixel of light tracing (t == 1; -1 otherwise), shadow whether the segment
    a -> b (geometric normals na, nb; zero nb: not on a surface) must be unblocked.
    mis False: the unweighted contribution f / p (for tests of the measure)."""
    none = (ZERO, -1, False, ZERO, ZERO, ZERO, ZERO)
    if t < 1 or t > C.count[i] or s > Lp.count[i] or (s == 1 and t == 1):
        return none
    jt, js = t - 1, max(s - 1, 0)
    pt_p, pt_ng, pt_ns, pt_wo = (
        row2(C.p, i, jt),
        row2(C.ng, i, jt),
        row2(C.ns, i, jt),
        row2(C.wo, i, jt),
    )
    pt_mid, pt_light = C.mid[i, jt], C.light[i, jt]
    qs_p, qs_ng, qs_ns, qs_wo = (
        row2(Lp.p, i, js),
        row2(Lp.ng, i, js),
        row2(Lp.ns, i, js),
        row2(Lp.wo, i, js),
    )
    qs_mid, qs_light, qs_kind = Lp.mid[i, js], Lp.light[i, js], Lp.kind[i, js]
    qs_fwd0, dl = Lp.pdf_fwd[i, 0], Lp.delta_light[i]
    pixel, shadow = -1, True
    a, na, b, nb = pt_p, pt_ng, qs_p, qs_ng
    if s == 0:  # the camera subpath itself ends on an emitter
        if t < 2 or C.kind[i, jt] != SURFACE or pt_light < 0:
            return none
        L = vm.mul(row2(C.beta, i, jt), le_area(ld, pt_light, pt_ng, pt_wo))
        shadow = False
    elif s == 1:  # next-event estimation: a resampled light vertex
        if t < 2 or not _connectable(mat, C, i, jt):
            return none
        wi, _, Li, pdf, p_l, n_l, delta, light = sample_li(ld, pt_p, u_sel, u0, u1)
        if not (pdf > 0.0):
            return none
        f = _f(mat, pt_mid, pt_ns, pt_ng, pt_wo, wi, RADIANCE)
        L = vm.scale(vm.mul(vm.mul(row2(C.beta, i, jt), f), Li), abs(vm.dot(pt_ns, wi)) / pdf)
        qs_p, qs_ng, qs_ns, qs_light, qs_kind = p_l, n_l, n_l, light, LIGHT
        qs_fwd0, dl = pdf_emit_pos(ld, light), delta
        b, nb = p_l, n_l
    elif t == 1:  # light tracing: splat where the light vertex projects
        if not _connectable(mat, Lp, i, js):
            return none
        o = (cam.o[0], cam.o[1], cam.o[2])
        w = vm.sub(o, qs_p)
        dist = vm.length(w)
        wi = vm.scale(w, 1.0 / max(dist, 1e-300))
        px, py, inside, _ = raster_of(cam, vm.neg(wi))
        if not inside:
            return none
        f = _f(mat, qs_mid, qs_ns, qs_ng, qs_wo, wi, IMPORTANCE)
        g = camera_pdf_dir(cam, vm.neg(wi)) * abs(vm.dot(qs_ns, wi)) / max(dist * dist, 1e-300)
        L = vm.scale(vm.mul(row2(Lp.beta, i, js), f), g)  # beta f We cos / pdf
        pixel = pixel_of(cam, px, py)
        pt_p, pt_ng = o, ZERO
        a, na, b, nb = qs_p, qs_ng, o, ZERO
    else:  # join two surface vertices
        if not (_connectable(mat, C, i, jt) and _connectable(mat, Lp, i, js)):
            return none
        d = vm.sub(qs_p, pt_p)
        d2 = max(vm.dot(d, d), 1e-300)
        dn = vm.scale(d, 1.0 / math.sqrt(d2))
        f_pt = _f(mat, pt_mid, pt_ns, pt_ng, pt_wo, dn, RADIANCE)
        f_qs = _f(mat, qs_mid, qs_ns, qs_ng, qs_wo, vm.neg(dn), IMPORTANCE)
        G = abs(vm.dot(pt_ns, dn)) * abs(vm.dot(qs_ns, dn)) / d2
        L = vm.scale(
            vm.mul(vm.mul(row2(C.beta, i, jt), f_pt), vm.mul(f_qs, row2(Lp.beta, i, js))), G
        )
    if not (vm.max3(L) > 0.0):
        return none
    if not mis:
        return L, pixel, shadow, a, na, b, nb
    w = mis_weight(mat, ld, cam, C, Lp, i, s, t, pt_p, pt_ng, pt_ns, pt_wo, pt_mid, pt_light,
                   qs_p, qs_ng, qs_ns, qs_wo, qs_mid, qs_light, qs_kind, qs_fwd0, dl)  # fmt: skip
    return vm.scale(L, w), pixel, shadow, a, na, b, nb


@kernel
def connect_lanes(mat, ld, cam, C, Lp, S, T, X, lay, own, mis, pixel, L, R, counts):
    """Strategy (S[i, j], T[i, j]) (T 0: none) of every lane i and slot j into pixel
    and L (n, m); the shadow rays into R. counts[0] out: rays in R."""
    n, m = S.shape
    nr = 0
    for i in range(n):
        for j in range(m):
            s, t = S[i, j], T[i, j]
            c = lay.connect + lay.connect_stride * max(t - 1, 0)
            Lc, px, shadow, a, na, b, nb = strategy(
                mat, ld, cam, C, Lp, i, s, t, X[i, c + ConnectDim.SELECT],
                X[i, c + ConnectDim.U0], X[i, c + ConnectDim.U1], mis,
            )  # fmt: skip
            live = vm.max3(Lc) > 0.0
            L[i, j, 0], L[i, j, 1], L[i, j, 2] = Lc[0], Lc[1], Lc[2]
            pixel[i, j] = -1 if not live else (px if t == 1 else own[i])
            if live and shadow:
                o, d, tmax = segment(a, na, b, nb, True)
                R.slot[nr], R.tmax[nr] = i * m + j, tmax
                R.o32[nr, 0], R.o32[nr, 1], R.o32[nr, 2] = o[0], o[1], o[2]
                R.d32[nr, 0], R.d32[nr, 1], R.d32[nr, 2] = d[0], d[1], d[2]
                nr += 1
    counts[0] = nr


@kernel
def drop_blocked(R, n, visible, pixel, L):
    """Zero the connections whose shadow ray Embree found blocked (visible False)."""
    m = pixel.shape[1]
    for r in range(n):
        if not visible[r]:
            i, j = R.slot[r] // m, R.slot[r] % m
            pixel[i, j] = -1
            L[i, j, 0], L[i, j, 1], L[i, j, 2] = 0.0, 0.0, 0.0


@lru_cache(maxsize=4)
def _shadows(r: int) -> Shadows:
    """Shadow ray buffers reused from call to call (fresh ones cost page faults;
    connect_lanes writes a ray before drop_blocked reads it)."""
    e = np.empty
    return Shadows(e(r, np.int64), e((r, 3), np.float32), e((r, 3), np.float32),
                   e(r, np.float32))  # fmt: skip


def connect(ctx: SceneContext, cam: Subpaths, lp: Subpaths, S: np.ndarray, T: np.ndarray,
            X: np.ndarray, lay: Layout, own: np.ndarray, mis: bool = True
            ) -> Connections:  # fmt: skip
    """Strategies (S, T) (n, m) int64 of the subpaths cam and lp (n lanes) with the
    light samples of X (n, lay.dims); own (n,) int64 is each lane's pixel; mis False
    leaves out the MIS weights."""
    n, m = S.shape
    pixel, L = np.empty((n, m), np.int64), np.empty((n, m, 3))
    R = _shadows(n * m)
    counts = np.zeros(1, np.int64)
    c = np.ascontiguousarray
    connect_lanes(ctx.scene.materials.kernel_data, ctx.lights.kernel_data, ctx.camera.data,
                  cam, lp, c(S, dtype=np.int64), c(T, dtype=np.int64), X, lay,
                  c(own, dtype=np.int64), bool(mis), pixel, L, R, counts)  # fmt: skip
    r = int(counts[0])
    if r:
        drop_blocked(R, r, ctx.accel.unblocked(R.o32[:r], R.d32[:r], R.tmax[:r]), pixel, L)
    return Connections(pixel, L, r)


@kernel
def _emission_pdf_lanes(ld, light, n_l, w, out):
    for i in range(light.shape[0]):
        out[i] = pdf_emit_dir(ld, light[i], vm.row(n_l, i), vm.row(w, i))


def _emission_pdf_dir(ctx: SceneContext, light: np.ndarray, n_l: np.ndarray, w: np.ndarray
                      ) -> np.ndarray:  # fmt: skip
    """pdf_dir (k,) of emitting unit directions w (k, 3) from light vertices with normals
    n_l (k, 3) (mlt's measure uses it)."""
    out = np.empty(light.shape[0])
    c = np.ascontiguousarray
    _emission_pdf_lanes(ctx.lights.kernel_data, c(light, dtype=np.int64),
                        c(n_l, dtype=np.float64), c(w, dtype=np.float64), out)  # fmt: skip
    return out


__all__ = ["CAMERA", "Connections", "connect"]

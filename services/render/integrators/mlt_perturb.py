"""Veach's perturbations (11.4.2-11.4.3): lens, caustic and multi-chain, as kernels
over chains around one retrace walk (:mod:`mlt_walk`, mode RETRACE) per chain.

Both are symmetric moves that keep the path's length and its specular signature:
the modes (reflection / transmission) of the perturbed specular chain are kept,
and a move that lands a specular vertex on a non-specular surface (or the reverse),
misses the scene, leaves the image, or hits total internal reflection where the
old path refracted fails and is rejected.

Because the perturbation density is symmetric (the same image-plane distance, or
the same angle, both ways), T(y->x) / T(x->y) is the ratio of the Jacobians that
map the perturbed quantity to the area measure of the moved non-specular vertex z,
in the reduced units of :mod:`mlt_path`:

* lens (image point -> z): pdf_dir(w_cam) (the raster -> solid angle factor), times
  J(cam -> z) = |cos_z| / d^2 when z is seen directly, 1 through a specular chain
  (z may be the emitter itself: E S* L on an area light, which has no x_{m-1} to join);
* caustic (direction at x_c -> z): J(c -> z) when direct, else E cos_z / cos_c
  (1 when x_c is a point/spot light), E the product of the chain's etendue factors
  (Measure.scale: 1/eta^2 over the shading-normal factor R, see mlt_path).
"""

from __future__ import annotations

import math

import numpy as np

from .. import vecmath as vm
from ..accel import offset_origin
from ..camera import raster_ray
from ..jit import kernel, lane, scene_lane
from ..trig import sincos_2pi
from .common import SceneContext
from .mlt_layout import Perturb
from .mlt_mutations import Draft, copy_row, lens_perturbable, lens_vertex, set_walk
from .mlt_path import Measure, Paths, cam_pdf, delta_light, vtx
from .mlt_walk import RETRACE, Walks, visible, walk, walks

_RADIUS, _ANGLE, _CHAINS = int(Perturb.RADIUS), int(Perturb.ANGLE), int(Perturb.CHAINS)


def lens_radii(ctx: SceneContext, r1: float | None, r2: float | None) -> tuple[float, float]:
    """Mitsuba 0.6's defaults: a minimum jump of 0.1 pixel, 5% of the image covered."""
    w, h = ctx.camera.width, ctx.camera.height
    r2 = r2 if r2 else float(np.sqrt(0.05 * w * h / np.pi))
    r1 = r1 if r1 else 0.1
    return r1, max(r2, r1 * 1.000001)


@lane
def retrace_walk(W, i, o, d, first, last, ok):
    """Walk i retraces vertices first .. last of path i (first specular, ..., last
    non-specular; first > last walks eyeward -> lightward) with the same modes."""
    step = -1 if first >= last else 1
    set_walk(W, i, i, o, d, abs(first - last) + 1 if ok else 0, first, step, 0, RETRACE, ok)


@lane
def perturbed(w, th, u_ph):
    """The unit direction at angle th from unit w, azimuth 2 pi u_ph."""
    s, t = vm.coordinate_system(w)
    sin_ph, cos_ph = sincos_2pi(u_ph)
    a, b, c = math.sin(th) * cos_ph, math.sin(th) * sin_ph, math.cos(th)
    return vm.add(vm.add(vm.scale(s, a), vm.scale(t, b)), vm.scale(w, c))


@lane
def exp_size(r1, r2, u):
    """r2 exp(-ln(r2 / r1) u): Veach's perturbation sizes, between r1 and r2."""
    return r2 * math.exp(-math.log(r2 / r1) * u)


@scene_lane
def image_move(cam, mx, U, i, r1, r2, ok):
    """The camera ray through the image point moved by exp_size(r1, r2, u0) in direction
    2 pi u1: (direction, ok: the point stays on the image)."""
    R = exp_size(r1, r2, U[i, _RADIUS])
    sin_th, cos_th = sincos_2pi(U[i, _ANGLE])
    px, py = mx.raster[i, 0] + R * cos_th, mx.raster[i, 1] + R * sin_th
    ok = ok and px >= 0.0 and px < cam.width and py >= 0.0 and py < cam.height
    return raster_ray(cam, px, py), ok


@kernel
def lens_start(cam, mat, ld, X, mx, lum, U, r1, r2, multichain, sel, Y, W, mv):
    """Move the image point and retrace the lens subpath E S* x_mv with the same modes
    (multichain: only paths with a vertex x_{mv-1} to go on from)."""
    for i in range(X.L.shape[0]):
        if not sel[i]:
            W.ok[i] = False
            continue
        copy_row(Y, X, i)
        m_ = lens_vertex(X, mx.spec, i)
        mv[i] = m_
        if multichain:
            ok = X.L[i] >= 3 and m_ >= 1 and lum[i] > 0.0
        else:
            ok = lens_perturbable(mat, ld, X, i, m_) and lum[i] > 0.0
        d, ok = image_move(cam, mx, U, i, r1, r2, ok)
        retrace_walk(W, i, (cam.o[0], cam.o[1], cam.o[2]), d, X.L[i] - 2, m_, ok)


@scene_lane
def lens_jacobian(cam, P, i, L, mv):
    """pdf_dir(w_cam) (raster -> solid angle) times J(cam -> z) = |cos_z| / d^2 when z
    is seen directly, 1 through a specular chain."""
    e = vm.sub(vtx(P.p, i, L - 2), vtx(P.p, i, L - 1))
    d2 = max(vm.dot(e, e), 1e-300)
    r = math.sqrt(d2)
    w = (e[0] / r, e[1] / r, e[2] / r)
    pdf = cam_pdf(cam, w)
    return pdf * (abs(vm.dot(vtx(P.ng, i, L - 2), w)) / d2 if mv == L - 2 else 1.0)


@kernel
def join_start(X, sel, Y, cur, ok, join):
    """After the retrace: paths that end on the light (cur = 0) must hit an emitter;
    the others join x_cur to x_{cur-1}."""
    for i in range(X.L.shape[0]):
        if not sel[i]:
            ok[i], join[i] = False, False
            continue
        on_light = cur[i] == 0
        g = ok[i] and (not on_light or Y.light[i, 0] >= 0)
        Y.L[i] = X.L[i] if g else 0
        ok[i], join[i] = g, g and not on_light


@kernel
def join_finish(cam, X, sel, Y, mv, join, vis, ok, ratio):
    """The T ratio is the lens edge's Jacobian (the later chains' cancel)."""
    for i in range(X.L.shape[0]):
        if not sel[i]:
            continue
        g = ok[i] and (not join[i] or vis[i])
        ratio[i] = 0.0
        if g:
            L = X.L[i]
            jx, jy = lens_jacobian(cam, X, i, L, mv[i]), lens_jacobian(cam, Y, i, L, mv[i])
            g = jy > 0.0 and math.isfinite(jx) and math.isfinite(jy)
            if g:
                ratio[i] = jx / jy
        ok[i] = g
        Y.L[i] = X.L[i] if g else 0


def _join(ctx: SceneContext, X: Paths, sel: np.ndarray, Y: Paths, mv: np.ndarray,
          cur: np.ndarray, ok: np.ndarray) -> Draft:  # fmt: skip
    """Finish a lens-side perturbation (ok: (n,) bool, updated): join x_cur to x_{cur-1}
    or land on an emitter; the T ratio is the lens edge's Jacobian."""
    n = X.L.shape[0]
    join, ratio = np.zeros(n, bool), np.zeros(n)
    join_start(X, sel, Y, cur, ok, join)
    vis = visible(ctx, Y, cur - 1, cur, join)
    join_finish(ctx.camera.data, X, sel, Y, mv, join, vis, ok, ratio)
    return Draft(Y, ok, lambda my: (np.where(my.lum > 0, ratio, 0.0), ok & (my.lum > 0)))


def _lens_part(ctx: SceneContext, X: Paths, mx: Measure, U: np.ndarray, sel: np.ndarray,
               Y: Paths, r1: float, r2: float, multichain: bool
               ) -> tuple[Walks, np.ndarray]:  # fmt: skip
    n = X.L.shape[0]
    W, mv = walks(n), np.zeros(n, np.int64)
    lens_start(ctx.camera.data, ctx.scene.materials.kernel_data, ctx.lights.kernel_data, X, mx,
               np.ascontiguousarray(mx.lum), U, r1, r2, multichain, sel, Y, W, mv)  # fmt: skip
    walk(ctx, W, Y, U, mx.refl)
    return W, mv


def lens(ctx: SceneContext, X: Paths, mx: Measure, U: np.ndarray, sel: np.ndarray, Y: Paths,
         r1: float, r2: float) -> Draft:  # fmt: skip
    """Perturb the image point by R = r2 exp(-ln(r2/r1) u) in a uniform direction and
    retrace the lens subpath E S* D with the same modes; z joins x_{m-1}."""
    W, mv = _lens_part(ctx, X, mx, U, sel, Y, r1, r2, False)
    return _join(ctx, X, sel, Y, mv, mv, W.ok.copy())


@kernel
def caustic_start(ld, X, mx, lum, U, th1, th2, sel, Y, W, c_out, z_out):
    """Perturb the direction leaving x_c and retrace the specular chain to z."""
    K = X.p.shape[1]
    for i in range(X.L.shape[0]):
        if not sel[i]:
            W.ok[i] = False
            continue
        copy_row(Y, X, i)
        L = X.L[i]
        z = min(max(L - 2, 0), K - 1)
        ok = L >= 3 and lum[i] > 0.0 and not mx.spec[i, z]
        c = -1  # the last non-specular vertex before z (lightward)
        for v in range(min(max(L - 2, 0), K)):
            if not mx.spec[i, v]:
                c = v
        ok = ok and c >= 0
        ci = max(c, 0)
        pc, ngc = vtx(X.p, i, ci), vtx(X.ng, i, ci)
        w = vm.normalize(vm.sub(vtx(X.p, i, min(ci + 1, K - 1)), pc))
        th = exp_size(th1, th2, U[i, _RADIUS])
        d = perturbed(w, th, U[i, _ANGLE])
        o = offset_origin(pc, ngc, d) if vm.dot(ngc, ngc) > 0.0 else pc
        retrace_walk(W, i, o, d, c + 1, z, ok)
        c_out[i], z_out[i] = c, z


@scene_lane
def caustic_jacobian(ld, P, scale, i, c, z):
    """J(c -> z) when z is seen directly from x_c, else E cos_z / cos_c (1 when x_c
    is a point/spot light), E the chain's etendue factors."""
    K = P.p.shape[1]
    ci = max(c, 0)
    wa = vm.normalize(vm.sub(vtx(P.p, i, min(c + 1, K - 1)), vtx(P.p, i, ci)))
    wb = vm.sub(vtx(P.p, i, z), vtx(P.p, i, max(z - 1, 0)))
    d2 = max(vm.dot(wb, wb), 1e-300)
    cos_b = abs(vm.dot(vtx(P.ng, i, z), vm.normalize(wb)))
    if z == c + 1:
        return cos_b / d2
    if c == 0 and delta_light(ld, P.light[i, 0]):
        return 1.0
    E = 1.0
    for v in range(c + 1, z):
        E *= scale[i, v]
    cos_a = abs(vm.dot(vtx(P.ng, i, ci), wa))
    return E * cos_b / max(cos_a, 1e-300)


@kernel
def caustic_ratio(ld, X, x_scale, Y, y_scale, c, z, ok, lum, ratio, good):
    for i in range(X.L.shape[0]):
        ratio[i], good[i] = 0.0, False
        if not (ok[i] and lum[i] > 0.0):
            continue
        gx = caustic_jacobian(ld, X, x_scale, i, c[i], z[i])
        gy = caustic_jacobian(ld, Y, y_scale, i, c[i], z[i])
        if gy > 0.0 and math.isfinite(gx) and math.isfinite(gy):
            ratio[i], good[i] = gx / gy, True


def caustic(ctx: SceneContext, X: Paths, mx: Measure, U: np.ndarray, sel: np.ndarray, Y: Paths,
            th1: float, th2: float) -> Draft:  # fmt: skip
    """Perturb the direction leaving x_c (the light-side end of the caustic chain
    (D|L) S* D E) by an angle th2 exp(-ln(th2/th1) u), retrace the same specular
    sequence to the vertex z seen by the camera, and join z to the camera."""
    n = X.L.shape[0]
    ld = ctx.lights.kernel_data
    W = walks(n)
    c, z = np.zeros(n, np.int64), np.zeros(n, np.int64)
    caustic_start(ld, X, mx, np.ascontiguousarray(mx.lum), U, th1, th2, sel, Y, W, c, z)
    walk(ctx, W, Y, U, mx.refl)
    ok = W.ok.copy()
    Y.L[sel] = np.where(ok, X.L, 0)[sel]
    ok &= visible(ctx, Y, z, X.L - 1, ok)
    Y.L[sel] = np.where(ok, X.L, 0)[sel]

    def ratio_of(my: Measure) -> tuple[np.ndarray, np.ndarray]:
        ratio, good = np.zeros(n), np.zeros(n, bool)
        caustic_ratio(ld, X, mx.scale, Y, my.scale, c, z, ok, np.ascontiguousarray(my.lum),
                      ratio, good)  # fmt: skip
        return ratio, good

    return Draft(Y, ok, ratio_of)


@kernel
def chain_start(X, spec, Y, U, it, th1, th2, cur, ok, W, nxt, active):
    """Iteration it of the multi-chain perturbation: where the vertex lightward of x_cur
    is specular, perturb the old direction toward it and retrace that chain to the next
    non-specular vertex nxt."""
    K = X.p.shape[1]
    for i in range(X.L.shape[0]):
        c = cur[i]
        a = ok[i] and c >= 1 and spec[i, max(c - 1, 0)]
        active[i] = a
        W.ok[i], W.steps[i] = False, 0
        if not a:
            continue
        k = 0  # the next non-specular vertex lightward of cur
        for v in range(min(c, K)):
            if not spec[i, v]:
                k = v
        nxt[i] = k
        w = vm.normalize(vm.sub(vtx(X.p, i, c - 1), vtx(X.p, i, c)))
        col = _CHAINS + 2 * it
        u0, u1 = (U[i, col], U[i, col + 1]) if U.shape[1] >= col + 2 else (0.0, 0.0)
        d = perturbed(w, exp_size(th1, th2, u0), u1)
        o = offset_origin(vtx(Y.p, i, c), vtx(Y.ng, i, c), d)
        retrace_walk(W, i, o, d, c - 1, k, True)


def multichain(ctx: SceneContext, X: Paths, mx: Measure, U: np.ndarray, sel: np.ndarray,
               Y: Paths, r1: float, r2: float, th1: float, th2: float) -> Draft:  # fmt: skip
    """Veach's multi-chain perturbation (Figure 11.6, the pool): perturb the lens edge
    and retrace E S* to the first non-specular vertex z_1; then, while the next
    vertex lightward is specular, perturb the old direction toward it by an angle
    th2 exp(-ln(th2/th1) u), cast a ray and retrace that chain with the same modes
    to the next non-specular vertex z_k (possibly the light itself); finally join z_k
    to the kept vertex before it. With x_{m-1} non-specular it is a lens perturbation.

    The angle perturbations are symmetric and every later chain is specular, so its
    Jacobian is 1 in reduced units: the T ratio is the lens part's alone.
    """
    n, K = X.mid.shape
    W, mv = _lens_part(ctx, X, mx, U, sel, Y, r1, r2, True)
    ok = W.ok.copy()
    cur = np.maximum(mv, 0)
    nxt, active = np.zeros(n, np.int64), np.zeros(n, bool)
    rows = np.arange(n)
    for it in range(K):
        chain_start(X, mx.spec, Y, U, it, th1, th2, cur, ok, W, nxt, active)
        if not active.any():
            break
        walk(ctx, W, Y, U, mx.refl)
        ok = np.where(active, W.ok, ok)
        cur = np.where(active, nxt, cur)
    ok &= ~(mx.spec[rows, np.maximum(cur - 1, 0)] & (cur >= 1))  # ran out of iterations
    return _join(ctx, X, sel, Y, mv, cur, ok)

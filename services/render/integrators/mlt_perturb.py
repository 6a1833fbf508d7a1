"""Veach's perturbations (11.4.2-11.4.3): lens and caustic, vectorized over chains.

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

import numpy as np

from ..accel import offset_ray_origin
from ..frame import coordinate_system, dot, unit
from .common import SceneContext
from .mlt_mutations import Draft, camera_ray, lens_perturbable, lens_vertex, visible, walk
from .mlt_path import Measure, Paths, is_delta_light


def lens_radii(ctx: SceneContext, r1: float | None, r2: float | None) -> tuple[float, float]:
    """Mitsuba 0.6's defaults: a minimum jump of 0.1 pixel, 5% of the image covered."""
    w, h = ctx.camera.width, ctx.camera.height
    r2 = r2 if r2 else float(np.sqrt(0.05 * w * h / np.pi))
    r1 = r1 if r1 else 0.1
    return r1, max(r2, r1 * 1.000001)


def _retrace(ctx: SceneContext, X: Paths, mx: Measure, rows: np.ndarray, o: np.ndarray,
             d: np.ndarray, first: np.ndarray, last: np.ndarray, ok: np.ndarray
             ) -> tuple[Paths, np.ndarray]:  # fmt: skip
    """Trace (o, d) through vertices ``first`` .. ``last`` of X (first specular, ...,
    last non-specular; first > last walks eyeward->lightward), keeping every mode
    (the modes come from ``mx``, the measure of the original path).
    Returns Y (X with those vertices replaced) and ok."""
    n, K = X.mid.shape
    step = np.where(first >= last, -1, 1)
    steps = np.where(ok, np.abs(first - last) + 1, 0)
    force = np.full((n, K), -1, np.int8)
    for j in range(K):
        src = first + step * j
        m = ok & (j < steps - 1)
        si = np.clip(src, 0, K - 1)
        force[:, j] = np.where(m, np.where(mx.refl[rows, si], 0, 1), -1)
    V, g = walk(ctx, o, d, steps, np.zeros((n, 3 * K)), force)
    ok = ok & g
    Y = X.copy()
    mt = ctx.scene.materials
    for j in range(K):
        m = ok & (j < steps)
        if not np.any(m):
            continue
        r = rows[m]
        dst = (first + step * j)[m]
        want_spec = j < steps[m] - 1
        bad = mt.is_delta[V.mid[r, j]] != want_spec
        ok[r[bad]] = False
        Y.set_vertex(r, dst, V, r, j)
    return Y, ok


def lens(ctx: SceneContext, X: Paths, mx: Measure, U: np.ndarray, r1: float, r2: float
         ) -> Draft:  # fmt: skip
    """Perturb the image point by R = r2 exp(-ln(r2/r1) u) in a uniform direction and
    retrace the lens subpath E S* D with the same modes; z joins x_{m-1}."""
    m_ = lens_vertex(mx, X)
    ok = lens_perturbable(ctx, X, m_) & (mx.lum > 0)
    Y, ok = _move_image_point(ctx, X, mx, m_, U[:, :2], r1, r2, ok)
    on_light = m_ == 0  # E S* L: the retraced ray must hit an emitter
    ok &= ~on_light | (Y.light[:, 0] >= 0)
    return _join(ctx, X, Y, mx, m_, ok, ok & ~on_light, m_ - 1, m_)


def _move_image_point(ctx: SceneContext, X: Paths, mx: Measure, m_: np.ndarray,
                      u: np.ndarray, r1: float, r2: float, ok: np.ndarray
                      ) -> tuple[Paths, np.ndarray]:  # fmt: skip
    """Move the image point by R = r2 exp(-ln(r2/r1) u0) in direction 2 pi u1 and
    retrace the lens subpath E S* x_m with the same modes (u: (n, 2))."""
    cam = ctx.camera
    R = r2 * np.exp(-np.log(r2 / r1) * u[:, 0])
    th = 2.0 * np.pi * u[:, 1]
    raster = mx.raster + R[:, None] * np.column_stack([np.cos(th), np.sin(th)])
    ok = ok & (raster[:, 0] >= 0) & (raster[:, 0] < cam.width)
    ok &= (raster[:, 1] >= 0) & (raster[:, 1] < cam.height)
    o, d = camera_ray(ctx, raster)
    return _retrace(ctx, X, mx, np.arange(X.L.size), o, d, X.L - 2, m_, ok)


def _join(ctx: SceneContext, X: Paths, Y: Paths, mx: Measure, m_: np.ndarray, ok: np.ndarray,
          join: np.ndarray, a: np.ndarray, b: np.ndarray) -> Draft:  # fmt: skip
    """Finish a lens-side perturbation: lanes in ``join`` need vertex a visible from
    b; the T ratio is the lens edge's Jacobian (the later chains' cancel)."""
    rows = np.arange(X.L.size)
    Y.L[:] = np.where(ok, X.L, 0)
    if np.any(join):
        r = rows[join]
        ok[r] = visible(ctx, Y, r, a[r], b[r])
    Y.L[:] = np.where(ok, X.L, 0)
    jx = _lens_jacobian(ctx, X, m_)
    jy = _lens_jacobian(ctx, Y, m_)
    ok &= (jy > 0) & np.isfinite(jx) & np.isfinite(jy)
    Y.L[:] = np.where(ok, X.L, 0)
    ratio = np.where(ok, jx / np.where(ok, jy, 1.0), 0.0)
    return Draft(Y, ok, lambda my: (np.where(my.lum > 0, ratio, 0.0), ok & (my.lum > 0)))


def _lens_jacobian(ctx: SceneContext, P: Paths, m_: np.ndarray) -> np.ndarray:
    n, K = P.mid.shape
    rows = np.arange(n)
    c = np.clip(P.L - 1, 0, K - 1)
    e = np.clip(P.L - 2, 0, K - 1)
    w = P.p[rows, e] - P.p[rows, c]
    d2 = np.maximum(dot(w, w), 1e-300)
    w = w / np.sqrt(d2)[:, None]
    pdf = ctx.camera.pdf_direction(w)
    J = np.abs(dot(P.ng[rows, e], w)) / d2
    return pdf * np.where(m_ == P.L - 2, J, 1.0)


def caustic(ctx: SceneContext, X: Paths, mx: Measure, U: np.ndarray, th1: float, th2: float
            ) -> Draft:  # fmt: skip
    """Perturb the direction leaving x_c (the light-side end of the caustic chain
    (D|L) S* D E) by an angle th2 exp(-ln(th2/th1) u), retrace the same specular
    sequence to the vertex z seen by the camera, and join z to the camera."""
    n, K = X.mid.shape
    rows = np.arange(n)
    L = X.L
    z = np.clip(L - 2, 0, K - 1)
    ok = (L >= 3) & (mx.lum > 0) & ~mx.spec[rows, z]
    c = np.full(n, -1, np.int64)  # the last non-specular vertex before z (lightward)
    for i in range(K):
        cand = (i < L - 2) & ~mx.spec[:, i]
        c = np.where(cand, i, c)
    ok &= c >= 0
    ci = np.clip(c, 0, K - 1)
    c1 = np.clip(c + 1, 0, K - 1)
    w = unit(X.p[rows, c1] - X.p[rows, ci])
    th = th2 * np.exp(-np.log(th2 / th1) * U[:, 0])
    ph = 2.0 * np.pi * U[:, 1]
    s, t = coordinate_system(w)
    d = (s * (np.sin(th) * np.cos(ph))[:, None] + t * (np.sin(th) * np.sin(ph))[:, None]
         + w * np.cos(th)[:, None])  # fmt: skip
    pc, ngc = X.p[rows, ci], X.ng[rows, ci]
    on = dot(ngc, ngc) > 0
    o = np.where(on[:, None], offset_ray_origin(pc, np.where(on[:, None], ngc, 1.0), d), pc)
    Y, ok = _retrace(ctx, X, mx, rows, o, d, c + 1, z, ok)
    Y.L[:] = np.where(ok, L, 0)
    if np.any(ok):
        r = rows[ok]
        ok[r] = visible(ctx, Y, r, z[r], L[r] - 1)
    Y.L[:] = np.where(ok, L, 0)
    gx = _caustic_jacobian(ctx, X, mx, c, z)

    def ratio_of(my: Measure) -> tuple[np.ndarray, np.ndarray]:
        gy = _caustic_jacobian(ctx, Y, my, c, z)
        good = ok & (my.lum > 0) & (gy > 0) & np.isfinite(gx) & np.isfinite(gy)
        return np.where(good, gx / np.where(good, gy, 1.0), 0.0), good

    return Draft(Y, ok, ratio_of)


def _caustic_jacobian(ctx: SceneContext, P: Paths, m: Measure, c: np.ndarray, z: np.ndarray
                      ) -> np.ndarray:  # fmt: skip
    n, K = P.mid.shape
    rows = np.arange(n)
    ci = np.clip(c, 0, K - 1)
    direct = z == c + 1
    wa = P.p[rows, np.clip(c + 1, 0, K - 1)] - P.p[rows, ci]
    wb = P.p[rows, z] - P.p[rows, np.clip(z - 1, 0, K - 1)]
    d2 = np.maximum(dot(wb, wb), 1e-300)
    cos_b = np.abs(dot(P.ng[rows, z], unit(wb)))
    cos_a = np.abs(dot(P.ng[rows, ci], unit(wa)))
    E = np.ones(n)
    for i in range(K):
        E *= np.where((i > c) & (i < z), m.scale[:, i], 1.0)
    dl = (c == 0) & is_delta_light(ctx, P.light[:, 0])
    chain = np.where(dl, 1.0, E * cos_b / np.maximum(cos_a, 1e-300))
    return np.where(direct, cos_b / d2, chain)


def multichain(ctx: SceneContext, X: Paths, mx: Measure, U: np.ndarray, r1: float, r2: float,
               th1: float, th2: float) -> Draft:  # fmt: skip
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
    rows = np.arange(n)
    m_ = lens_vertex(mx, X)
    ok = (X.L >= 3) & (m_ >= 1) & (mx.lum > 0)
    Y, ok = _move_image_point(ctx, X, mx, m_, U[:, :2], r1, r2, ok)
    cur = np.maximum(m_, 0)
    for it in range(K):
        prev_spec = mx.spec[rows, np.maximum(cur - 1, 0)] & (cur >= 1)
        active = ok & prev_spec
        if not np.any(active):
            break
        nxt = np.zeros(n, np.int64)  # next non-specular vertex lightward of cur
        for i in range(K):
            nxt = np.where((i < cur) & ~mx.spec[:, i], i, nxt)
        w = unit(X.p[rows, np.maximum(cur - 1, 0)] - X.p[rows, cur])
        u = U[:, 2 + 2 * it : 4 + 2 * it] if U.shape[1] >= 4 + 2 * it else np.zeros((n, 2))
        ang = th2 * np.exp(-np.log(th2 / th1) * u[:, 0])
        ph = 2.0 * np.pi * u[:, 1]
        s_, t_ = coordinate_system(w)
        dn = (s_ * (np.sin(ang) * np.cos(ph))[:, None] + t_ * (np.sin(ang) * np.sin(ph))[:, None]
              + w * np.cos(ang)[:, None])  # fmt: skip
        pc, ngc = Y.p[rows, cur], Y.ng[rows, cur]
        oc = offset_ray_origin(pc, ngc, dn)
        Y2, ok2 = _retrace(ctx, Y, mx, rows, oc, dn, cur - 1, nxt, active)
        Y.assign(rows[active], Y2.rows(rows[active]))
        ok = np.where(active, ok2, ok)
        cur = np.where(active, nxt, cur)
    ok &= ~(mx.spec[rows, np.maximum(cur - 1, 0)] & (cur >= 1))  # ran out of iterations
    ends_on_light = cur == 0
    ok &= ~ends_on_light | (Y.light[:, 0] >= 0)
    return _join(ctx, X, Y, mx, m_, ok, ok & ~ends_on_light, cur - 1, cur)


def multichain_dims(M: int) -> int:
    return 2 + 2 * (M + 1)

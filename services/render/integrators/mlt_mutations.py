"""Veach's bidirectional mutation and lens subpath mutation, vectorized over chains.

Every mutation takes the current paths X (n lanes), their :class:`Measure` and a
block of uniforms U (n, dims) and returns a :class:`Draft`: the proposed paths Y
(L = 0 where the proposal failed), ``ok``, and ``ratio_of(my)``, which gives
T(y->x) / T(x->y) (in the reduced units of :mod:`mlt_path`) and the final ok from
Y's measure. The chain loop measures the drafts of every mutation of a step in one
call (measure is most of a step's cost, and it is per-call overhead at a few hundred
lanes).

**Bidirectional mutation** (Veach 11.3). Keep a light prefix of A vertices and an
eye suffix of B >= 1 vertices (the camera is always kept), deleting D = L - A - B
vertices, then insert N new ones: s traced from the light side (from the kept end,
or a fresh light sample when A = 0), t = N - s from the eye side, and one
deterministic connecting edge (none when A = 0 and s = 0: the eye walk hits a light).

* D: P(k_d = D + 1) proportional to Veach's p_d (1/4, 1/2, 2^-k), over feasible D;
  the position A is uniform. A light vertex on a point/spot light is never deleted
  (it could otherwise be regenerated identically, a second way to make y).
* N: P(N) proportional to q(|N - D|) (1/2, 0.15, 0.1, then 0.2 2^-k), over
  feasible N (L' <= max_depth + 1, a light vertex when A = 0).
* s: uniform on 0..N.

T(x->y) = P(D, A | x) P(N | D, A, B) sum_s' P(s') p_{s'}(new vertices of y), where
the sum runs over every split s' whose connecting edge joins two non-specular
vertices (Veach's "all ways the path could be generated"). Kept ends must be
non-specular (else the proposal fails, identically in both directions).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .. import bsdfs
from ..accel import offset_ray_origin
from ..bsdfs import RADIANCE
from ..frame import coordinate_system, dot, to_local, to_world, unit
from ..sampling import square_to_cosine_hemisphere, square_to_uniform_cone, square_to_uniform_sphere
from ..scene.compiled import LIGHT_AREA, LIGHT_POINT, LIGHT_SPOT
from .common import SceneContext
from .mlt_path import _EPS_T, Measure, Paths, is_delta_light
from .pss import uniforms

RatioOf = Callable[[Measure], tuple[np.ndarray, np.ndarray]]


@dataclass
class Draft:
    """A proposal before Y is measured: Y (n lanes, L = 0 where it failed), ok (n,)
    and ``ratio_of(my) -> (ratio, ok)`` from Y's measure ``my`` (n lanes)."""

    Y: Paths
    ok: np.ndarray
    ratio_of: RatioOf


def bidir_dims(M: int) -> int:
    return 4 + 5 + 3 * (M + 1) + 2 + 3 * (M + 1)


# ---- tracing ----------------------------------------------------------------------------
def walk(ctx: SceneContext, o: np.ndarray, d: np.ndarray, steps: np.ndarray, U: np.ndarray,
         force: np.ndarray | None = None, stop_diffuse: bool = False
         ) -> tuple[Paths, np.ndarray]:  # fmt: skip
    """Trace rays (o, d) for up to ``steps`` (n,) hits, sampling BSDFs in between.

    U: (n, 3 * S) uniforms; force: (n, S) int8 lobe of hit j (0 reflect, 1 transmit,
    -1 sample). stop_diffuse ends a lane at its first non-specular hit. Returns the
    hits as Paths (index j = hit j, L = hits made) and ok (n,): every requested hit
    was made (or, with stop_diffuse, a non-specular one was reached).
    """
    mt = ctx.scene.materials
    n = o.shape[0]
    S = max(int(steps.max()) if n else 0, 1)
    V = Paths.empty(n, S)
    ok = np.ones(n, bool)
    reached = np.zeros(n, bool)
    lane = np.nonzero(steps > 0)[0]
    reached[steps <= 0] = True
    o, d = o[lane], d[lane]
    for j in range(S):
        if lane.size == 0:
            break
        hit = ctx.accel.intersect(o, d)
        ok[lane[~hit.valid]] = False
        k = hit.valid
        lane, d = lane[k], d[k]
        p, ng, ns, mid = hit.p[k], hit.ng[k], hit.ns[k], hit.material[k]
        V.p[lane, j], V.ng[lane, j], V.ns[lane, j] = p, ng, ns
        V.mid[lane, j], V.light[lane, j] = mid, hit.light[k]
        V.L[lane] = j + 1
        done = V.L[lane] >= steps[lane]
        if stop_diffuse:
            diffuse = ~mt.is_delta[mid]
            reached[lane[diffuse]] = True
            done |= diffuse
        else:
            reached[lane[done]] = True
        go = ~done
        lane, d, p, ng, ns, mid = lane[go], d[go], p[go], ng[go], ns[go], mid[go]
        if lane.size == 0:
            break
        u = U[lane, 3 * j : 3 * j + 3]
        u1 = u[:, 0]
        forced = np.zeros(lane.size, bool)
        want_t = np.zeros(lane.size, bool)
        if force is not None:
            fj = force[lane, j] if j < force.shape[1] else np.full(lane.size, -1)
            forced = fj >= 0
            want_t = fj == 1
            u1 = np.where(forced, np.where(want_t, _EPS_T, 0.0), u1)
        bs = bsdfs.sample(mt, mid, to_local(ns, -d), u1, u[:, 1:3], RADIANCE)
        good = bs.valid & (~forced | (bs.delta & (bs.transmission == want_t)))
        ok[lane[~good]] = False
        wi = to_world(ns, bs.wi)
        lane, p, ng, wi = lane[good], p[good], ng[good], wi[good]
        o, d = offset_ray_origin(p, ng, wi), wi
    return V, ok & reached


def sample_surface_dir(ctx: SceneContext, P: Paths, rows: np.ndarray, i: np.ndarray,
                       toward: np.ndarray, u: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """Sample a direction at vertex i of P[rows] given the neighbour index ``toward``
    (the wo side). Returns (o, d, ok)."""
    p, ng, ns = P.p[rows, i], P.ng[rows, i], P.ns[rows, i]
    wo = unit(P.p[rows, toward] - p)
    bs = bsdfs.sample(ctx.scene.materials, P.mid[rows, i], to_local(ns, wo), u[:, 0], u[:, 1:3],
                      RADIANCE)  # fmt: skip
    d = to_world(ns, bs.wi)
    ok = bs.valid & ~bs.delta
    return offset_ray_origin(p, ng, d), d, ok


def sample_emit_dir(ctx: SceneContext, light: np.ndarray, p: np.ndarray, n_l: np.ndarray,
                    u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """An emission direction from a given light point (as LightSampler.sample_le)."""
    Lt = ctx.scene.lights
    li = np.maximum(light, 0)
    kind = Lt.kind[li]
    d = np.zeros_like(p)
    area = kind == LIGHT_AREA
    if np.any(area):
        s, t = coordinate_system(n_l[area])
        loc = square_to_cosine_hemisphere(u[area])
        d[area] = s * loc[:, 0:1] + t * loc[:, 1:2] + n_l[area] * loc[:, 2:3]
    pt = kind == LIGHT_POINT
    if np.any(pt):
        d[pt] = square_to_uniform_sphere(u[pt])
    sp = kind == LIGHT_SPOT
    if np.any(sp):
        loc = square_to_uniform_cone(u[sp], Lt.cos_cutoff[li[sp]])
        d[sp] = np.einsum("nij,nj->ni", Lt.to_world[li[sp]], loc)
    nn = np.where((dot(n_l, n_l) > 0)[:, None], n_l, np.array([0.0, 0.0, 1.0]))
    o = np.where(area[:, None], offset_ray_origin(p, nn, d), p)
    return o, d


def camera_ray(ctx: SceneContext, raster: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return ctx.camera.rays_from_raster(raster[:, 0], raster[:, 1])


def nonspec(ctx: SceneContext, P: Paths, rows: np.ndarray, i: np.ndarray) -> np.ndarray:
    """Vertex i of P[rows] is a segment end: the light, the camera, or non-delta."""
    end = (i == 0) | (i == P.L[rows] - 1)
    return end | ~ctx.scene.materials.is_delta[P.mid[rows, np.clip(i, 0, P.K - 1)]]


def visible(ctx: SceneContext, P: Paths, rows: np.ndarray, i: np.ndarray, j: np.ndarray
            ) -> np.ndarray:  # fmt: skip
    """Edge (i, j) of P[rows] is unoccluded (point lights / camera: no end offset)."""
    a, b = P.p[rows, i], P.p[rows, j]
    na, nb = P.ng[rows, i], P.ng[rows, j]
    on_a = dot(na, na) > 0
    on_b = dot(nb, nb) > 0
    w = b - a
    oa = np.where(on_a[:, None], offset_ray_origin(a, np.where(on_a[:, None], na, 1.0), w), a)
    ob = np.where(on_b[:, None], offset_ray_origin(b, np.where(on_b[:, None], nb, 1.0), -w), b)
    dd = ob - oa
    dist = np.linalg.norm(dd, axis=1)
    out = np.zeros(rows.size, bool)
    good = dist > 0
    if np.any(good):
        dn = dd[good] / dist[good, None]
        out[good] = ~ctx.accel.occluded(oa[good], dn, dist[good] * (1.0 - 1e-6))
    return out


# ---- the bidirectional mutation -----------------------------------------------------------
_PD = np.array([0.0, 0.25, 0.5] + [2.0**-k for k in range(3, 40)])  # by k_d = D + 1


def _q(k: np.ndarray) -> np.ndarray:
    k = np.abs(k)
    return np.select([k == 0, k == 1, k == 2], [0.5, 0.15, 0.1], 0.2 * 2.0 ** -k.astype(float))


def p_delete(L: np.ndarray, D: np.ndarray, amin: np.ndarray) -> np.ndarray:
    """P(D, A | L) for one position A (positions uniform)."""
    Dmax = L - 1 - amin
    Z = np.zeros(L.shape)
    for dd in range(int(L.max()) if L.size else 0):
        Z += np.where(dd <= Dmax, _PD[dd + 1], 0.0)
    ok = (D >= 0) & (Dmax >= D)
    return np.where(ok, _PD[np.clip(D + 1, 0, _PD.size - 1)] / np.maximum(Z, 1e-300)
                    / np.maximum(L - D - amin, 1), 0.0)  # fmt: skip


def _n_range(A: np.ndarray, B: np.ndarray, M: int) -> tuple[np.ndarray, np.ndarray]:
    return np.where(A == 0, 1, 0), M + 1 - A - B


def p_add(N: np.ndarray, D: np.ndarray, A: np.ndarray, B: np.ndarray, M: int) -> np.ndarray:
    lo, hi = _n_range(A, B, M)
    Z = np.zeros(N.shape)
    for k in range(M + 2):
        Z += np.where((k >= lo) & (k <= hi), _q(k - D), 0.0)
    ok = (lo <= N) & (hi >= N)
    return np.where(ok, _q(N - D) / np.maximum(Z, 1e-300), 0.0)


def strategy_sum(ctx: SceneContext, P: Paths, m: Measure, A: np.ndarray, C: np.ndarray
                 ) -> np.ndarray:  # fmt: skip
    """sum over s' of P(s') p_s'(vertices A..A+C-1 of P): Veach's generation density of
    the inserted vertices, over all splits s' in 0..C (uniform) that are possible."""
    n, K = P.mid.shape
    rows = np.arange(n)
    total = np.zeros(n)
    end = np.zeros((n, K), bool)
    Kl = int(np.clip(P.L.max() if n else 1, 1, K))
    for i in range(Kl):
        end[:, i] = nonspec(ctx, P, rows, np.full(n, i))
    for sp in range(Kl + 1):
        live = sp <= C
        if not np.any(live):
            break
        prod = np.ones(n)
        for i in range(Kl):
            in_l = (i >= A) & (i < A + sp)
            in_e = (i >= A + sp) & (i < A + C)
            prod *= np.where(in_l, m.p_light[:, i], np.where(in_e, m.p_eye[:, i], 1.0))
        a_idx, b_idx = A + sp - 1, A + sp
        conn_ok = (a_idx < 0) | (end[rows, np.clip(a_idx, 0, K - 1)]
                                 & end[rows, np.clip(b_idx, 0, K - 1)])  # fmt: skip
        total += np.where(live & conn_ok, prod, 0.0)
    return total / np.maximum(C + 1, 1)


def bidirectional(ctx: SceneContext, X: Paths, mx: Measure, U: np.ndarray, M: int) -> Draft:
    n, K = X.mid.shape
    rows = np.arange(n)
    L = X.L
    amin = np.where(is_delta_light(ctx, X.light[:, 0]), 1, 0)
    # -- choose D, A, N, s ---------------------------------------------------------------
    Dmax = L - 1 - amin
    cdf = np.zeros((n, K + 1))
    for dd in range(K):
        cdf[:, dd + 1] = cdf[:, dd] + np.where(dd <= Dmax, _PD[dd + 1], 0.0)
    u = U[:, 0] * cdf[:, -1]
    D = np.clip((cdf[:, 1:] <= u[:, None]).sum(axis=1), 0, np.maximum(Dmax, 0))
    npos = np.maximum(L - D - amin, 1)
    A = amin + np.minimum((U[:, 1] * npos).astype(np.int64), npos - 1)
    B = L - A - D
    lo, hi = _n_range(A, B, M)
    cdf = np.zeros((n, M + 3))
    for k in range(M + 2):
        cdf[:, k + 1] = cdf[:, k] + np.where((k >= lo) & (k <= hi), _q(k - D), 0.0)
    u = U[:, 2] * cdf[:, -1]
    N = np.clip((cdf[:, 1:] <= u[:, None]).sum(axis=1), lo, np.maximum(hi, lo))
    s = np.minimum((U[:, 3] * (N + 1)).astype(np.int64), N)
    t = N - s
    Lp = A + N + B
    ok = (L >= 2) & (hi >= lo) & (Lp <= M + 1) & (Lp >= 2)
    # kept ends must be segment ends (non-specular)
    ok &= (A == 0) | nonspec(ctx, X, rows, A - 1)
    ok &= nonspec(ctx, X, rows, L - B)
    # -- build Y ------------------------------------------------------------------------
    Y = Paths.empty(n, K)
    Y.L[:] = np.where(ok, Lp, 0)
    for i in range(K):  # kept prefix and suffix
        pre = i < A
        if np.any(pre):
            Y.set_vertex(rows[pre], i, X, rows[pre], i)
        j = i - N + D  # source index in X of suffix vertex i of Y
        suf = (i >= A + N) & (i < Lp) & (j >= 0) & (j < K)
        if np.any(suf):
            Y.set_vertex(rows[suf], i, X, rows[suf], j[suf])
    o1 = 9 + 3 * (M + 1)
    # light side: a fresh light vertex (A == 0) or a direction from x_{A-1}
    Ul = U[:, 4:9]
    fresh = ok & (A == 0) & (s >= 1)
    o = np.zeros((n, 3))
    d = np.zeros((n, 3))
    lsteps = np.where(fresh, s - 1, np.where(ok & (A >= 1), s, 0))
    if np.any(fresh) and not ctx.lights.empty:
        r = rows[fresh]
        es = ctx.lights.sample_le(Ul[r, 0], Ul[r, 1:3], Ul[r, 3:5])
        Y.p[r, 0], Y.ng[r, 0], Y.ns[r, 0], Y.light[r, 0] = es.p, es.n, es.n, es.light
        good = (es.pdf_pos > 0) & (es.pdf_dir > 0)
        ok[r[~good]] = False
        nn = np.where((dot(es.n, es.n) > 0)[:, None], es.n, np.array([0.0, 0.0, 1.0]))
        o[r] = np.where(es.delta_pos[:, None], es.p, offset_ray_origin(es.p, nn, es.d))
        d[r] = es.d
    from_light = ok & (A == 1) & (s >= 1)
    if np.any(from_light):
        r = rows[from_light]
        o[r], d[r] = sample_emit_dir(ctx, X.light[r, 0], X.p[r, 0], X.ng[r, 0], Ul[r, 1:3])
    from_surf = ok & (A >= 2) & (s >= 1)
    if np.any(from_surf):
        r = rows[from_surf]
        o[r], d[r], g = sample_surface_dir(ctx, X, r, A[r] - 1, A[r] - 2, Ul[r, 0:3])
        ok[r[~g]] = False
    lsteps = np.where(ok, lsteps, 0)
    if np.any(lsteps > 0):
        V, g = walk(ctx, o, d, lsteps, U[:, 9:o1])
        ok &= g | (lsteps == 0)
        first = np.where(A == 0, 1, A)
        for j in range(V.K):
            m = ok & (j < lsteps)
            if np.any(m):
                Y.set_vertex(rows[m], first[m] + j, V, rows[m], j)
    # eye side: from the camera (B == 1) or from x_{L-B}
    Ue = U[:, o1:]
    o = np.zeros((n, 3))
    d = np.zeros((n, 3))
    cam_src = ok & (B == 1) & (t >= 1)
    if np.any(cam_src):
        r = rows[cam_src]
        raster = np.column_stack([Ue[r, 0] * ctx.camera.width, Ue[r, 1] * ctx.camera.height])
        o[r], d[r] = camera_ray(ctx, raster)
    surf_src = ok & (B >= 2) & (t >= 1)
    if np.any(surf_src):
        r = rows[surf_src]
        o[r], d[r], g = sample_surface_dir(ctx, X, r, L[r] - B[r], L[r] - B[r] + 1,
                                           Ue[r, 0:3])  # fmt: skip
        ok[r[~g]] = False
    esteps = np.where(ok, t, 0)
    if np.any(esteps > 0):
        V, g = walk(ctx, o, d, esteps, Ue[:, 3:])
        ok &= g | (esteps == 0)
        for j in range(V.K):
            m = ok & (j < esteps)
            if np.any(m):
                Y.set_vertex(rows[m], A[m] + N[m] - 1 - j, V, rows[m], j)
    # the connecting edge
    Y.L[:] = np.where(ok, Lp, 0)
    conn = ok & ~((A == 0) & (s == 0))
    if np.any(conn):
        r = rows[conn]
        a_i, b_i = A[r] + s[r] - 1, A[r] + s[r]
        g = nonspec(ctx, Y, r, a_i) & nonspec(ctx, Y, r, b_i)
        g[g] = visible(ctx, Y, r[g], a_i[g], b_i[g])
        ok[r[~g]] = False
    ok &= ~((A == 0) & (s == 0)) | (Y.light[:, 0] >= 0)
    # -- transition densities -------------------------------------------------------------
    amin_y = np.where(is_delta_light(ctx, Y.light[:, 0]), 1, 0)
    # A fresh light vertex on a point/spot light could never be deleted again, so
    # the reverse move does not exist (T(y->x) = 0): without this, chains drained
    # from area lights into delta lights (box_diffuse: blue +11 %, red -3 %).
    ok &= A - amin_y >= 0
    Y.L[:] = np.where(ok, Lp, 0)
    rev = p_delete(Lp, N, amin_y) * p_add(D, N, A, B, M) * strategy_sum(ctx, X, mx, A, D)
    p_fwd = p_delete(L, D, amin) * p_add(N, D, A, B, M)

    def ratio_of(my: Measure) -> tuple[np.ndarray, np.ndarray]:
        fwd = p_fwd * strategy_sum(ctx, Y, my, A, N)
        good = ok & (my.lum > 0) & (fwd > 0) & np.isfinite(fwd) & np.isfinite(rev)
        return np.where(good, rev / np.where(good, fwd, 1.0), 0.0), good

    return Draft(Y, ok, ratio_of)


# ---- the lens subpath mutation ----------------------------------------------------------
def lens_vertex(m: Measure, P: Paths) -> np.ndarray:
    """(n,) index of the first non-specular vertex seen from the eye (the lens
    subpath's end), -1 if none before vertex 0 ... i.e. the largest i < L-1 that
    is not specular (vertex 0 counts as non-specular)."""
    n, K = P.mid.shape
    out = np.full(n, -1, np.int64)
    for i in range(K):
        cand = (i < P.L - 1) & ~m.spec[:, i]
        out = np.where(cand, i, out)
    return out


def stratified_raster(key: np.ndarray, step: int, jitter: np.ndarray, width: int, height: int
                      ) -> np.ndarray:  # fmt: skip
    """(n, 2) unit-square image points for n chains at one step, stratified *across*
    the chains: a grid of G >= n cells, cell perm[c] for chain c (perm a fresh uniform
    permutation per step from the 1-element stream ``key``), jittered by the chain's
    own uniforms ``jitter`` (n, 2).

    Each chain's point is uniform over the image and independent from step to step
    (its cell is uniform on the G cells, its jitter uniform in the cell), so every
    chain alone is the unstratified mutation exactly (same T, no bias); only the
    n chains' points at one step are spread over the image, Veach 11.4.4's aim.
    """
    n = jitter.shape[0]
    gx = max(1, int(round(np.sqrt(n * width / max(height, 1)))))
    gy = -(-n // gx)
    perm = np.argsort(uniforms(key, step, gx * gy)[0], kind="stable")[:n]
    cx, cy = perm % gx, perm // gx
    return np.column_stack([(cx + jitter[:, 0]) / gx, (cy + jitter[:, 1]) / gy])


def lens_applicable(ctx: SceneContext, P: Paths, m_: np.ndarray) -> np.ndarray:
    """(n,) the lens subpath x_m .. x_{L-1} (m_ from :func:`lens_vertex`) can be
    replaced: the path has a diffuse vertex to move and x_{m-1} to join it to
    (the lens perturbation's and the lens subpath mutation's precondition)."""
    rows = np.arange(P.L.size)
    return (P.L >= 3) & (m_ >= 1) & nonspec(ctx, P, rows, np.maximum(m_ - 1, 0))


def lens_perturbable(ctx: SceneContext, P: Paths, m_: np.ndarray) -> np.ndarray:
    """(n,) the lens perturbation applies: the lens subpath joins x_{m-1}
    (:func:`lens_applicable`), or it *is* the whole path, E S* L on an area light
    (m = 0: an emitter seen directly or through specular surfaces). The perturbed
    ray must then land on an emitter again. Without this a chain on such a path
    (pool: the lamp reflected in the water) could only leave it by a bidirectional
    mutation, which rarely succeeds there, and it put its whole run into one pixel
    (pool 128x80: pixels of 60 where the reference has 1.5)."""
    own = (P.L >= 2) & (m_ == 0) & (P.light[:, 0] >= 0) & ~is_delta_light(ctx, P.light[:, 0])
    return lens_applicable(ctx, P, m_) | own


def lens_subpath_dims(M: int) -> int:
    return 2 + 3 * (M + 1)


def lens_subpath(ctx: SceneContext, X: Paths, mx: Measure, U: np.ndarray, M: int) -> Draft:
    """Regenerate the lens subpath E S* D: a fresh image point (U[:, 0:2], uniform on
    the unit square), traced through specular bounces to the first non-specular
    vertex z, joined to x_{m-1}."""
    n, K = X.mid.shape
    rows = np.arange(n)
    m_ = lens_vertex(mx, X)  # the lens subpath is x_m .. x_{L-1}
    ok = lens_applicable(ctx, X, m_)
    raster = np.column_stack([U[:, 0] * ctx.camera.width, U[:, 1] * ctx.camera.height])
    o, d = camera_ray(ctx, raster)
    limit = np.where(ok, M - m_, 0)  # new path: m kept + walk + camera <= M + 1
    ok &= limit >= 1
    limit = np.where(ok, limit, 0)
    V, g = walk(ctx, o, d, limit, U[:, 2:], stop_diffuse=True)
    ok &= g & (V.L >= 1)
    Lp = m_ + V.L + 1
    Y = Paths.empty(n, K)
    for i in range(K):
        pre = ok & (i < m_)
        if np.any(pre):
            Y.set_vertex(rows[pre], i, X, rows[pre], i)
    for j in range(V.K):
        sel = ok & (j < V.L)
        if np.any(sel):
            Y.set_vertex(rows[sel], Lp[sel] - 2 - j, V, rows[sel], j)
    last = ok
    if np.any(last):
        r = rows[last]
        Y.p[r, Lp[r] - 1] = ctx.camera.o
        Y.ng[r, Lp[r] - 1] = 0.0
    Y.L[:] = np.where(ok, Lp, 0)
    if np.any(ok):
        r = rows[ok]
        ok[r] = visible(ctx, Y, r, m_[r] - 1, m_[r])
    Y.L[:] = np.where(ok, Lp, 0)
    mi = np.clip(m_, 0, K - 1)
    rev = mx.p_eye[rows, mi]

    def ratio_of(my: Measure) -> tuple[np.ndarray, np.ndarray]:
        fwd = my.p_eye[rows, mi]
        good = ok & (my.lum > 0) & (fwd > 0) & np.isfinite(fwd) & np.isfinite(rev)
        return np.where(good, rev / np.where(good, fwd, 1.0), 0.0), good

    return Draft(Y, ok, ratio_of)

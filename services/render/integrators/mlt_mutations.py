"""Veach's bidirectional mutation and lens subpath mutation, as kernels over chains.

Every mutation takes the current paths X (n lanes), their :class:`Measure` and a
block of uniforms U (n, dims) and returns a :class:`Draft`: the proposed paths Y
(L = 0 where the proposal failed), ``ok``, and ``ratio_of(my)``, which gives
T(y->x) / T(x->y) (in the reduced units of :mod:`mlt_path`) and the final ok from
Y's measure. The chain loop measures the drafts of every mutation of a step in one
call. Each mutation is a few kernels (a lane per chain: choose, build Y, start the
walks; join; the densities) around :func:`mlt_walk.walk` and :func:`mlt_walk.visible`,
one Embree call per bounce over all of its chains. The numbers each lane reads are
named in :mod:`mlt_layout`.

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

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .. import vecmath as vm
from ..accel import offset_origin
from ..bsdfs import RADIANCE, bsdf_is_delta, bsdf_sample
from ..camera import raster_ray
from ..jit import kernel, lane, scene_lane
from ..light_lanes import sample_emit_dir, sample_le
from ..scene.compiled import LIGHT_AREA
from .common import SceneContext
from .mlt_layout import Bidir, LensSubpath, bidir_eye, bidir_eye_walk, step_uniforms
from .mlt_path import Measure, Paths, delta_light, put_vtx, vtx
from .mlt_walk import SAMPLE, TO_DIFFUSE, visible, walk, walks

RatioOf = Callable[[Measure], tuple[np.ndarray, np.ndarray]]
# the layout's offsets as plain ints: numba folds them into the kernels
_DELETE, _POSITION, _ADD, _SPLIT = (
    int(Bidir.DELETE),
    int(Bidir.POSITION),
    int(Bidir.ADD),
    int(Bidir.SPLIT),
)
_LIGHT, _LIGHT_WALK = int(Bidir.LIGHT), int(Bidir.LIGHT_WALK)
_RASTER_X, _RASTER_Y, _SUB_WALK = (int(LensSubpath.RASTER_X), int(LensSubpath.RASTER_Y),
                                   int(LensSubpath.WALK))  # fmt: skip


@dataclass
class Draft:
    """A proposal before Y is measured: Y (n lanes, L = 0 where it failed), ok (n,)
    and ``ratio_of(my) -> (ratio, ok)`` from Y's measure ``my`` (n lanes)."""

    Y: Paths
    ok: np.ndarray
    ratio_of: RatioOf


# ---- lanes shared by the mutations --------------------------------------------------------
@scene_lane
def nonspec(mat, P, i, j):
    """Vertex j of path i is a segment end: the light, the camera, or non-delta."""
    if j == 0 or j == P.L[i] - 1:
        return True
    return not bsdf_is_delta(mat, P.mid[i, min(max(j, 0), P.mid.shape[1] - 1)])


@lane
def lens_vertex(P, spec, i):
    """The first non-specular vertex seen from the eye (the lens subpath's end): the
    largest j < L - 1 that is not specular (vertex 0 counts as non-specular), or -1."""
    out = -1
    for j in range(min(P.L[i] - 1, spec.shape[1])):
        if not spec[i, j]:
            out = j
    return out


@scene_lane
def lens_applicable(mat, P, i, mv):
    """The lens subpath x_mv .. x_{L-1} can be replaced: the path has a diffuse vertex to
    move and x_{mv-1} to join it to (the lens perturbation's and the lens subpath
    mutation's precondition)."""
    return P.L[i] >= 3 and mv >= 1 and nonspec(mat, P, i, max(mv - 1, 0))


@scene_lane
def lens_perturbable(mat, ld, P, i, mv):
    """The lens perturbation applies: the lens subpath joins x_{mv-1}, or it *is* the
    whole path, E S* L on an area light (mv = 0: an emitter seen directly or through
    specular surfaces), and the perturbed ray must land on an emitter again. Without
    this a chain on such a path (pool: the lamp reflected in the water) could only
    leave it by a bidirectional mutation, which rarely succeeds there, and it put its
    whole run into one pixel (pool 128x80: pixels of 60 where the reference has 1.5)."""
    l0 = P.light[i, 0]
    own = P.L[i] >= 2 and mv == 0 and l0 >= 0 and not delta_light(ld, l0)
    return lens_applicable(mat, P, i, mv) or own


@lane
def copy_vtx(Y, i, v, X, j):
    """Vertex v of Y's path i = vertex j of X's path i."""
    for c in range(3):
        Y.p[i, v, c], Y.ng[i, v, c], Y.ns[i, v, c] = X.p[i, j, c], X.ng[i, j, c], X.ns[i, j, c]
    Y.mid[i, v], Y.light[i, v] = X.mid[i, j], X.light[i, j]


@lane
def copy_row(Y, X, i):
    """Path i of Y = path i of X."""
    Y.L[i] = X.L[i]
    for v in range(X.p.shape[1]):
        copy_vtx(Y, i, v, X, v)


@lane
def set_walk(W, w, row, o, d, steps, dst, step, uoff, mode, ok):
    W.row[w], W.steps[w], W.dst[w], W.step[w], W.uoff[w], W.mode[w] = (
        row,
        steps,
        dst,
        step,
        uoff,
        mode,
    )
    W.ok[w] = ok
    for c in range(3):
        W.o[w, c], W.d[w, c] = o[c], d[c]


@scene_lane
def surface_dir(mat, P, i, v, toward, u0, u1, u2):
    """A non-delta BSDF direction at vertex v of path i, wo toward vertex ``toward``:
    (offset origin, direction, ok)."""
    p, ng, ns = vtx(P.p, i, v), vtx(P.ng, i, v), vtx(P.ns, i, v)
    wo = vm.normalize(vm.sub(vtx(P.p, i, toward), p))
    s, t = vm.coordinate_system(ns)
    wi, _, _, _, delta, _, _, valid = bsdf_sample(mat, P.mid[i, v], vm.to_local(s, t, ns, wo),
                                                  u0, u1, u2, RADIANCE)  # fmt: skip
    d = vm.to_world(s, t, ns, wi)
    return offset_origin(p, ng, d), d, valid and not delta


# ---- the bidirectional mutation: proposal densities ----------------------------------------
@lane
def p_d(k):
    """Veach's p_d by k_d = D + 1 (1/4, 1/2, then 2^-k)."""
    if k <= 0:
        return 0.0
    if k == 1:
        return 0.25
    if k == 2:
        return 0.5
    return 2.0**-k


@lane
def q_add(k):
    k = abs(k)
    if k == 0:
        return 0.5
    if k == 1:
        return 0.15
    if k == 2:
        return 0.1
    return 0.2 * 2.0**-k


@lane
def p_delete(L, D, amin):
    """P(D, A | L) for one position A (positions uniform)."""
    Dmax = L - 1 - amin
    Z = 0.0
    for dd in range(max(Dmax + 1, 0)):
        Z += p_d(dd + 1)
    if not 0 <= D <= Dmax:
        return 0.0
    return p_d(D + 1) / max(Z, 1e-300) / max(L - D - amin, 1)


@lane
def p_add(N, D, A, B, M):
    lo, hi = (1 if A == 0 else 0), M + 1 - A - B
    Z = 0.0
    for k in range(M + 2):
        if lo <= k <= hi:
            Z += q_add(k - D)
    if not lo <= N <= hi:
        return 0.0
    return q_add(N - D) / max(Z, 1e-300)


@scene_lane
def strategy_sum(mat, P, p_light, p_eye, i, A, C):
    """sum over s' of P(s') p_s'(vertices A..A+C-1 of path i): Veach's generation
    density of the inserted vertices, over all splits s' in 0..C (uniform) whose
    connecting edge joins two non-specular vertices."""
    total = 0.0
    for sp in range(C + 1):
        prod = 1.0
        for v in range(A, A + C):
            prod *= p_light[i, v] if v < A + sp else p_eye[i, v]
        a = A + sp - 1
        if a < 0 or (nonspec(mat, P, i, a) and nonspec(mat, P, i, a + 1)):
            total += prod
    return total / max(C + 1, 1)


class BidirState(NamedTuple):
    """Per chain: the move chosen, and the densities of making it."""

    A: np.ndarray  # (n,) int64 kept light prefix
    D: np.ndarray  # (n,) int64 deleted vertices
    N: np.ndarray  # (n,) int64 inserted vertices
    s: np.ndarray  # (n,) int64 of them from the light side
    ok: np.ndarray  # (n,) bool
    a: np.ndarray  # (n,) int64 the connecting edge (a, a + 1)
    need: np.ndarray  # (n,) bool the connecting edge must be checked
    rev: np.ndarray  # (n,) float64 T(y -> x)
    p_fwd: np.ndarray  # (n,) float64 P(D, A | x) P(N | ...): T(x -> y) but the strategy sum

    @staticmethod
    def empty(n: int) -> BidirState:
        z, f = np.zeros(n, np.int64), np.zeros(n)
        return BidirState(z, z.copy(), z.copy(), z.copy(), np.zeros(n, bool), z.copy(),
                          np.zeros(n, bool), f, f.copy())  # fmt: skip


@lane
def choose_delete(U, i, L, amin, K):
    """D from p_d over the feasible D (numbers as numpy's cumsum would add them)."""
    Dmax = L - 1 - amin
    total = 0.0
    for dd in range(K):
        if dd <= Dmax:
            total += p_d(dd + 1)
    u = U[i, _DELETE] * total
    c, D = 0.0, 0
    for dd in range(K):
        if dd <= Dmax:
            c += p_d(dd + 1)
        if c <= u:
            D += 1
    return min(max(D, 0), max(Dmax, 0))


@lane
def choose_add(U, i, D, lo, hi, M):
    total = 0.0
    for k in range(M + 2):
        if lo <= k <= hi:
            total += q_add(k - D)
    u = U[i, _ADD] * total
    c, N = 0.0, 0
    for k in range(M + 2):
        if lo <= k <= hi:
            c += q_add(k - D)
        if c <= u:
            N += 1
    return min(max(N, lo), max(hi, lo))


@kernel
def bidir_propose(cam, mat, ld, M, eye, eye_walk, X, U, sel, Y, W, st):
    """Choose the move, copy the kept vertices into Y and start the light walk (walk i)
    and the eye walk (walk n + i) of every chain i in sel (eye, eye_walk: the eye
    side's columns of U, mlt_layout.bidir_eye and bidir_eye_walk)."""
    n, K = X.L.shape[0], X.p.shape[1]
    for i in range(n):
        if not sel[i]:
            W.ok[i], W.ok[n + i], st.ok[i] = False, False, False
            continue
        L = X.L[i]
        l0 = X.light[i, 0]
        amin = 1 if delta_light(ld, l0) else 0
        D = choose_delete(U, i, L, amin, K)
        npos = max(L - D - amin, 1)
        A = amin + min(int(U[i, _POSITION] * npos), npos - 1)
        B = L - A - D
        lo, hi = (1 if A == 0 else 0), M + 1 - A - B
        N = choose_add(U, i, D, lo, hi, M)
        s = min(int(U[i, _SPLIT] * (N + 1)), N)
        t = N - s
        Lp = A + N + B
        ok = L >= 2 and hi >= lo and Lp <= M + 1 and Lp >= 2
        # kept ends must be segment ends (non-specular)
        ok = ok and (A == 0 or nonspec(mat, X, i, A - 1)) and nonspec(mat, X, i, L - B)
        st.A[i], st.D[i], st.N[i], st.s[i] = A, D, N, s
        zero = (0.0, 0.0, 0.0)
        o, d, o_e, d_e, lsteps = zero, zero, zero, zero, 0
        if ok:
            for v in range(A):
                copy_vtx(Y, i, v, X, v)
            for v in range(A + N, Lp):
                copy_vtx(Y, i, v, X, v - N + D)
        if ok and s >= 1:  # light side: a fresh light vertex or a direction from x_{A-1}
            b = _LIGHT
            if A == 0:
                lsteps = s - 1
                p, nl, d, _, pdf_pos, pdf_dir, delta_pos, light = sample_le(
                    ld, U[i, b], U[i, b + 1], U[i, b + 2], U[i, b + 3], U[i, b + 4]
                )
                put_vtx(Y.p, i, 0, p)
                put_vtx(Y.ng, i, 0, nl)
                put_vtx(Y.ns, i, 0, nl)
                Y.mid[i, 0], Y.light[i, 0] = 0, light
                ok = pdf_pos > 0.0 and pdf_dir > 0.0
                nn = nl if vm.dot(nl, nl) > 0.0 else (0.0, 0.0, 1.0)
                o = p if delta_pos else offset_origin(p, nn, d)
            elif A == 1:
                lsteps = s
                p0, n0 = vtx(X.p, i, 0), vtx(X.ng, i, 0)
                d, _ = sample_emit_dir(ld, max(l0, 0), n0, U[i, b + 1], U[i, b + 2])
                nn = n0 if vm.dot(n0, n0) > 0.0 else (0.0, 0.0, 1.0)
                o = offset_origin(p0, nn, d) if ld.kind[max(l0, 0)] == LIGHT_AREA else p0
            else:
                lsteps = s
                o, d, ok = surface_dir(mat, X, i, A - 1, A - 2, U[i, b], U[i, b + 1],
                                       U[i, b + 2])  # fmt: skip
        if ok and t >= 1:  # eye side: from the camera or from x_{L-B}
            if B == 1:
                o_e = (cam.o[0], cam.o[1], cam.o[2])
                d_e = raster_ray(cam, U[i, eye] * cam.width, U[i, eye + 1] * cam.height)
            else:
                o_e, d_e, ok = surface_dir(mat, X, i, L - B, L - B + 1, U[i, eye],
                                           U[i, eye + 1], U[i, eye + 2])  # fmt: skip
        set_walk(W, i, i, o, d, lsteps, 1 if A == 0 else A, 1, _LIGHT_WALK, SAMPLE, ok)
        set_walk(W, n + i, i, o_e, d_e, t, A + N - 1, -1, eye_walk, SAMPLE, ok)
        st.ok[i] = ok
        Y.L[i] = 0


@kernel
def bidir_connect(mat, X, sel, Y, W, st):
    """After the walks: the connecting edge (a, a + 1), which must join two non-specular
    vertices (none when the eye walk reached a light: A = 0, s = 0)."""
    n = Y.L.shape[0]
    for i in range(n):
        if not sel[i]:
            continue
        A, D, N, s = st.A[i], st.D[i], st.N[i], st.s[i]
        ok = st.ok[i] and W.ok[i] and W.ok[n + i]
        Y.L[i] = A + N + (X.L[i] - A - D) if ok else 0
        need = ok and not (A == 0 and s == 0)
        a = A + s - 1
        if need and not (nonspec(mat, Y, i, a) and nonspec(mat, Y, i, a + 1)):
            ok, need = False, False
        st.ok[i], st.need[i], st.a[i] = ok, need, a


@kernel
def bidir_finish(mat, ld, M, X, mx, sel, Y, vis, st):
    """The connecting edge's visibility, the delta-light rules and T(y -> x)."""
    for i in range(X.L.shape[0]):
        if not sel[i]:
            continue
        A, D, N, s = st.A[i], st.D[i], st.N[i], st.s[i]
        L = X.L[i]
        B = L - A - D
        Lp = A + N + B
        ok = st.ok[i] and (not st.need[i] or vis[i])
        if A == 0 and s == 0 and Y.light[i, 0] < 0:
            ok = False  # the eye walk must end on an emitter
        amin_y = 1 if delta_light(ld, Y.light[i, 0]) else 0
        # A fresh light vertex on a point/spot light could never be deleted again, so
        # the reverse move does not exist (T(y->x) = 0): without this, chains drained
        # from area lights into delta lights (box_diffuse: blue +11 %, red -3 %).
        ok = ok and A - amin_y >= 0
        Y.L[i] = Lp if ok else 0
        st.ok[i] = ok
        st.rev[i], st.p_fwd[i] = 0.0, 0.0
        if ok:
            amin = 1 if delta_light(ld, X.light[i, 0]) else 0
            st.rev[i] = (p_delete(Lp, N, amin_y) * p_add(D, N, A, B, M)
                         * strategy_sum(mat, X, mx.p_light, mx.p_eye, i, A, D))  # fmt: skip
            st.p_fwd[i] = p_delete(L, D, amin) * p_add(N, D, A, B, M)


@kernel
def bidir_ratio(mat, Y, p_light, p_eye, lum, st, ratio, good):
    """T(y->x) / T(x->y) from Y's measure."""
    for i in range(Y.L.shape[0]):
        ratio[i], good[i] = 0.0, False
        if not (st.ok[i] and lum[i] > 0.0):
            continue
        fwd = st.p_fwd[i] * strategy_sum(mat, Y, p_light, p_eye, i, st.A[i], st.N[i])
        rev = st.rev[i]
        if fwd > 0.0 and math.isfinite(fwd) and math.isfinite(rev):
            ratio[i], good[i] = rev / fwd, True


def bidirectional(ctx: SceneContext, X: Paths, mx: Measure, U: np.ndarray, sel: np.ndarray,
                  Y: Paths, M: int) -> Draft:  # fmt: skip
    """Propose y for the chains in sel (n,) bool, into their rows of Y (see the module
    docstring for the mutation and :class:`Draft` for the result)."""
    n = X.L.shape[0]
    mat, ld = ctx.scene.materials.kernel_data, ctx.lights.kernel_data
    W, st = walks(2 * n), BidirState.empty(n)
    bidir_propose(ctx.camera.data, mat, ld, M, bidir_eye(M), bidir_eye_walk(M), X, U, sel, Y,
                  W, st)  # fmt: skip
    walk(ctx, W, Y, U, mx.refl)
    bidir_connect(mat, X, sel, Y, W, st)
    vis = visible(ctx, Y, st.a, st.a + 1, st.need)
    bidir_finish(mat, ld, M, X, mx, sel, Y, vis, st)

    def ratio_of(my: Measure) -> tuple[np.ndarray, np.ndarray]:
        ratio, good = np.zeros(n), np.zeros(n, bool)
        bidir_ratio(mat, Y, my.p_light, my.p_eye, np.ascontiguousarray(my.lum), st, ratio,
                    good)  # fmt: skip
        return ratio, good

    return Draft(Y, st.ok, ratio_of)


# ---- the lens subpath mutation ----------------------------------------------------------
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
    u = np.zeros((1, gx * gy))
    step_uniforms(key, step, gx * gy, np.zeros((1, 0)), u)
    perm = np.argsort(u[0], kind="stable")[:n]
    cx, cy = perm % gx, perm // gx
    return np.column_stack([(cx + jitter[:, 0]) / gx, (cy + jitter[:, 1]) / gy])


@kernel
def lens_subpath_start(cam, mat, M, X, spec, U, sel, Y, W, mv):
    """Keep x_0 .. x_{mv-1} and start a camera ray through a fresh image point, to be
    walked through specular bounces to the first non-specular vertex (written from
    vertex mv on, eye first; :func:`lens_subpath_join` turns it around)."""
    for i in range(X.L.shape[0]):
        if not sel[i]:
            W.ok[i] = False
            continue
        m_ = lens_vertex(X, spec, i)
        mv[i] = m_
        ok = lens_applicable(mat, X, i, m_)
        limit = M - m_ if ok else 0  # new path: m kept + walk + camera <= M + 1
        ok = ok and limit >= 1
        if ok:
            for v in range(m_):
                copy_vtx(Y, i, v, X, v)
        o = (cam.o[0], cam.o[1], cam.o[2])
        d = raster_ray(cam, U[i, _RASTER_X] * cam.width, U[i, _RASTER_Y] * cam.height)
        set_walk(W, i, i, o, d, limit if ok else 0, max(m_, 0), 1, _SUB_WALK, TO_DIFFUSE, ok)
        Y.L[i] = 0


@kernel
def lens_subpath_join(cam, Y, W, mv, ok):
    """Put the walked vertices in light order and the camera after them."""
    for i in range(Y.L.shape[0]):
        made = W.made[i]
        ok[i] = W.ok[i] and made >= 1
        if not ok[i]:
            continue
        m_ = mv[i]
        for j in range(made // 2):
            a, b = m_ + j, m_ + made - 1 - j
            for c in range(3):
                Y.p[i, a, c], Y.p[i, b, c] = Y.p[i, b, c], Y.p[i, a, c]
                Y.ng[i, a, c], Y.ng[i, b, c] = Y.ng[i, b, c], Y.ng[i, a, c]
                Y.ns[i, a, c], Y.ns[i, b, c] = Y.ns[i, b, c], Y.ns[i, a, c]
            Y.mid[i, a], Y.mid[i, b] = Y.mid[i, b], Y.mid[i, a]
            Y.light[i, a], Y.light[i, b] = Y.light[i, b], Y.light[i, a]
        Lp = m_ + made + 1
        put_vtx(Y.p, i, Lp - 1, (cam.o[0], cam.o[1], cam.o[2]))
        put_vtx(Y.ng, i, Lp - 1, (0.0, 0.0, 0.0))
        put_vtx(Y.ns, i, Lp - 1, (0.0, 0.0, 0.0))
        Y.mid[i, Lp - 1], Y.light[i, Lp - 1] = 0, -1
        Y.L[i] = Lp


def lens_subpath(ctx: SceneContext, X: Paths, mx: Measure, U: np.ndarray, sel: np.ndarray,
                 Y: Paths, M: int) -> Draft:  # fmt: skip
    """Regenerate the lens subpath E S* D of the chains in sel: a fresh image point
    (U[:, 0:2], uniform on the unit square), traced through specular bounces to the
    first non-specular vertex z, joined to x_{m-1}."""
    n, K = X.mid.shape
    cam, mat = ctx.camera.data, ctx.scene.materials.kernel_data
    W = walks(n)
    mv, ok = np.zeros(n, np.int64), np.zeros(n, bool)
    lens_subpath_start(cam, mat, M, X, mx.spec, U, sel, Y, W, mv)
    walk(ctx, W, Y, U, mx.refl)
    lens_subpath_join(cam, Y, W, mv, ok)
    ok &= visible(ctx, Y, mv - 1, mv, ok)
    Y.L[sel & ~ok] = 0
    rows = np.arange(n)
    mi = np.clip(mv, 0, K - 1)
    rev = mx.p_eye[rows, mi]

    def ratio_of(my: Measure) -> tuple[np.ndarray, np.ndarray]:
        fwd = my.p_eye[rows, mi]
        good = ok & (my.lum > 0) & (fwd > 0) & np.isfinite(fwd) & np.isfinite(rev)
        return np.where(good, rev / np.where(good, fwd, 1.0), 0.0), good

    return Draft(Y, ok, ratio_of)

"""Tracing for Veach's mutations: walks written straight into proposed paths, and
visibility of path edges. One Embree call per bounce over every walk of a mutation,
the rest in kernels (:func:`walk_hits`, :func:`edge_rays`).

A walk w starts at ray (o, d) and writes its hit j into vertex ``dst + step * j`` of
row ``row`` of the proposed paths Y, for up to ``steps`` hits. Its mode says what
happens between hits:

* ``SAMPLE``: sample the BSDF with the uniforms ``U[row, uoff + 3 j :]`` (the
  bidirectional mutation's light and eye walks);
* ``RETRACE``: keep the mode (reflect / transmit) of the specular vertex being
  replaced (``refl[row, dst + step * j]``, from the old path's measure); every hit but
  the last must be specular, the last must not (the perturbations);
* ``TO_DIFFUSE``: sample, and stop at the first non-specular hit, which must come
  within ``steps`` hits (the lens subpath mutation).

``ok[w]`` is an input (False: nothing to trace) and the result: every hit made, every
rule kept. ``made[w]`` counts the hits written.
"""

from __future__ import annotations

from functools import lru_cache
from typing import NamedTuple

import numpy as np

from .. import vecmath as vm
from ..accel import offset_origin, surface
from ..bsdfs import RADIANCE, bsdf_is_delta, bsdf_sample
from ..jit import kernel, lane
from .common import SceneContext
from .mlt_path import _EPS_T, Paths, put_vtx, vtx

SAMPLE, RETRACE, TO_DIFFUSE = 0, 1, 2


class Walks(NamedTuple):
    """m walks into the rows of a Paths Y."""

    row: np.ndarray  # (m,) int64 the row of Y, U and refl
    o: np.ndarray  # (m, 3) float64 start origin (offset already)
    d: np.ndarray  # (m, 3) float64 unit start direction
    steps: np.ndarray  # (m,) int64 hits to make (at most, for TO_DIFFUSE)
    dst: np.ndarray  # (m,) int64 vertex of Y that hit 0 fills
    step: np.ndarray  # (m,) int64 +1 / -1: hit j fills dst + step * j
    uoff: np.ndarray  # (m,) int64 column of U of hit 0's numbers
    mode: np.ndarray  # (m,) int64 SAMPLE / RETRACE / TO_DIFFUSE
    made: np.ndarray  # (m,) int64 out: hits written
    ok: np.ndarray  # (m,) bool in: trace it; out: it succeeded

    @staticmethod
    def empty(m: int) -> Walks:
        z = np.zeros(m, np.int64)
        return Walks(np.arange(m, dtype=np.int64), np.zeros((m, 3)), np.zeros((m, 3)), z,
                     z.copy(), np.ones(m, np.int64), z.copy(), z.copy(), z.copy(),
                     np.zeros(m, bool))  # fmt: skip


class Rays(NamedTuple):
    """The rays of the live walks, one row each (compacted after every hit)."""

    walk: np.ndarray  # (k,) int64 index into Walks
    o32: np.ndarray  # (k, 3) float32 offset origin, for Embree
    d32: np.ndarray  # (k, 3) float32 direction, for Embree
    d: np.ndarray  # (k, 3) float64 direction


@lru_cache(maxsize=4)
def _rays(k: int, which: int) -> Rays:
    """Ray buffers, reused from walk to walk (every row is written before it is read)."""
    f = np.float32
    return Rays(np.zeros(k, np.int64), np.zeros((k, 3), f), np.zeros((k, 3), f), np.zeros((k, 3)))


@lru_cache(maxsize=2)
def walks(m: int) -> Walks:
    """A Walks buffer for m walks, shared by the mutations of a step, which run one
    after the other and each set every walk's ok (and the rest where ok) before
    tracing. One render at a time per process, as the executors run them."""
    return Walks.empty(m)


@lane
def put_ray(R, r, w, o, d):
    R.walk[r] = w
    for c in range(3):
        R.o32[r, c], R.d32[r, c], R.d[r, c] = o[c], d[c], d[c]


@kernel
def walk_start(W, R, count):
    """The first ray of every walk with something to trace."""
    k = 0
    for w in range(W.row.shape[0]):
        W.made[w] = 0
        if W.ok[w] and W.steps[w] > 0:
            put_ray(R, k, w, vm.row(W.o, w), vm.row(W.d, w))
            k += 1
    count[0] = k


@kernel
def walk_hits(geo, mat, prim, hu, hv, k, j, W, R, Q, Y, U, refl, count):
    """Hit j of the k rays in R (Embree's prim, hu, hv): write the vertices into Y, and
    the next rays into Q."""
    nq = 0
    for r in range(k):
        w = R.walk[r]
        t = prim[r]
        if t < 0 or geo.degenerate[t]:
            W.ok[w] = False
            continue
        p, ng, ns = surface(geo, t, float(hu[r]), float(hv[r]))
        mid = geo.material[t]
        row, v = W.row[w], W.dst[w] + W.step[w] * j
        put_vtx(Y.p, row, v, p)
        put_vtx(Y.ng, row, v, ng)
        put_vtx(Y.ns, row, v, ns)
        Y.mid[row, v], Y.light[row, v] = mid, geo.light[t]
        W.made[w] = j + 1
        mode = W.mode[w]
        delta = bsdf_is_delta(mat, mid)
        last = j + 1 >= W.steps[w]
        if mode == TO_DIFFUSE and not delta:
            continue  # reached
        if last:
            if (mode == TO_DIFFUSE) or (mode == RETRACE and delta):
                W.ok[w] = False
            continue
        d = vm.row(R.d, r)
        s, tt = vm.coordinate_system(ns)
        wo = vm.to_local(s, tt, ns, vm.neg(d))
        want_t = False
        if mode == RETRACE:
            want_t = not refl[row, v]
            u1, u2, u3 = (_EPS_T if want_t else 0.0), 0.0, 0.0
        else:
            c = W.uoff[w] + 3 * j
            u1, u2, u3 = U[row, c], U[row, c + 1], U[row, c + 2]
        wi, _, _, _, is_d, transmission, _, valid = bsdf_sample(mat, mid, wo, u1, u2, u3,
                                                                RADIANCE)  # fmt: skip
        if mode == RETRACE:
            valid = valid and is_d and transmission == want_t
        if not valid:
            W.ok[w] = False
            continue
        wi_w = vm.to_world(s, tt, ns, wi)
        put_ray(Q, nq, w, offset_origin(p, ng, wi_w), wi_w)
        nq += 1
    count[0] = nq


def walk(ctx: SceneContext, W: Walks, Y: Paths, U: np.ndarray, refl: np.ndarray) -> None:
    """Trace the walks W into Y (U: (n, *) the mutation's uniforms, refl: (n, K) bool the
    old paths' specular modes; rows as W.row)."""
    accel = ctx.accel
    mat, geo = ctx.scene.materials.kernel_data, accel.geo
    m = W.row.shape[0]
    R, Q = _rays(m, 0), _rays(m, 1)
    count = np.zeros(1, np.int64)
    walk_start(W, R, count)
    k, j = int(count[0]), 0
    while k:
        prim, hu, hv = accel.hits(R.o32[:k], R.d32[:k])
        walk_hits(geo, mat, prim, hu, hv, k, j, W, R, Q, Y, U, refl, count)
        k, j = int(count[0]), j + 1
        R, Q = Q, R


# ---- visibility -----------------------------------------------------------------------
@kernel
def edge_rays(P, a, b, active, idx, o32, d32, tmax, count):
    """The shadow ray of edge (a, b) of every active path of P: both ends offset along
    their geometric normals, unless a normal is zero (a point light, the camera)."""
    k = 0
    for i in range(P.L.shape[0]):
        if not active[i]:
            continue
        pa, pb = vtx(P.p, i, a[i]), vtx(P.p, i, b[i])
        na, nb = vtx(P.ng, i, a[i]), vtx(P.ng, i, b[i])
        w = vm.sub(pb, pa)
        oa = offset_origin(pa, na, w) if vm.dot(na, na) > 0.0 else pa
        ob = offset_origin(pb, nb, vm.neg(w)) if vm.dot(nb, nb) > 0.0 else pb
        dd = vm.sub(ob, oa)
        dist = vm.length(dd)
        if not (dist > 0.0):
            continue
        idx[k] = i
        for c in range(3):
            o32[k, c], d32[k, c] = oa[c], dd[c] / dist
        tmax[k] = dist * (1.0 - 1e-6)
        k += 1
    count[0] = k


def visible(ctx: SceneContext, P: Paths, a: np.ndarray, b: np.ndarray, active: np.ndarray
            ) -> np.ndarray:  # fmt: skip
    """(n,) bool: edge (a, b) (per-path vertex indices) of the active paths is unblocked."""
    n = P.L.shape[0]
    idx, tmax = np.zeros(n, np.int64), np.zeros(n)
    o32, d32 = np.zeros((n, 3), np.float32), np.zeros((n, 3), np.float32)
    count = np.zeros(1, np.int64)
    edge_rays(P, a, b, active, idx, o32, d32, tmax, count)
    out = np.zeros(n, bool)
    k = int(count[0])
    if k:
        out[idx[:k]] = ctx.accel.unblocked(o32[:k], d32[:k], tmax[:k])
    return out

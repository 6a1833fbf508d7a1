"""A wavefront unidirectional path tracer with next-event estimation and MIS.

Per bounce: one Embree ``intersect`` for all live paths, one :func:`shade` kernel
(emission, next-event estimation, BSDF sampling, Russian roulette) that writes the
surviving paths compacted and the shadow rays, one Embree ``occluded``, and one
:func:`add_visible` kernel. Semantics follow Mitsuba 3's ``path`` integrator:
``max_depth`` counts edges, emitters are hit with MIS against light sampling,
Russian roulette starts at depth 5.

Every random number is ``uniform(key, sample * DIMS + dim)`` with the dimension
layout :class:`Dim` / :class:`Bounce`, so a sample's path depends only on the unit's
key and the sample's index, not on the batch it is traced in.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum
from functools import lru_cache
from typing import NamedTuple

import numpy as np

from .. import vecmath as vm
from ..accel import Accel, offset_origin, segment, surface
from ..bsdfs import RADIANCE, bsdf_eval, bsdf_is_delta, bsdf_pdf, bsdf_sample
from ..camera import Camera, raster_ray
from ..film import Film
from ..jit import kernel, lane, scene_lane
from ..light_lanes import le_area, le_env, pdf_li, sample_li
from ..lights import LightSampler
from ..scene.compiled import CompiledScene
from ..streams import uniform
from ..warp import power_heuristic
from .common import SceneContext

RR_DEPTH = 5
BATCH = 1 << 17


class Dim(IntEnum):
    """A sample's dimensions: the pixel jitter, then one :class:`Bounce` block per bounce."""

    PIXEL_X = 0
    PIXEL_Y = 1
    BOUNCES = 2


class Bounce(IntEnum):
    """The dimensions of one bounce's block."""

    LIGHT_SELECT = 0
    LIGHT_U0 = 1
    LIGHT_U1 = 2
    BSDF_LOBE = 3
    BSDF_U0 = 4
    BSDF_U1 = 5
    ROULETTE = 6
    COUNT = 7


def sample_dims(max_depth: int) -> int:
    return int(Dim.BOUNCES) + int(Bounce.COUNT) * max_depth


class Paths(NamedTuple):
    """The loop state, one row per live path (compacted after every bounce)."""

    slot: np.ndarray  # (k,) int64 row of the batch's L that this path adds to
    sample: np.ndarray  # (k,) int64 global sample index (the stream position)
    d: np.ndarray  # (k, 3) float64 unit direction of the ray to trace
    o32: np.ndarray  # (k, 3) float32 the ray's offset origin, for Embree
    d32: np.ndarray  # (k, 3) float32 d, for Embree
    beta: np.ndarray  # (k, 3) float64 path throughput
    prev_pdf: np.ndarray  # (k,) float64 solid-angle pdf of the BSDF sample that made d
    prev_delta: np.ndarray  # (k,) bool that sample was specular (or d is a camera ray)
    prev_p: np.ndarray  # (k, 3) float64 the vertex the ray leaves (light-pdf MIS)


class Shadows(NamedTuple):
    """Next-event shadow rays of one bounce and what each adds if unblocked."""

    slot: np.ndarray  # (k,) int64
    o32: np.ndarray  # (k, 3) float32
    d32: np.ndarray  # (k, 3) float32
    tmax: np.ndarray  # (k,) float32
    L: np.ndarray  # (k, 3) float64 the unoccluded contribution beta f cos Li w / pdf


class Hits(NamedTuple):
    """What Embree writes: the closest hits of the paths' rays, the shadow rays' fate."""

    prim: np.ndarray  # (k,) int32 triangle id, -1 on a miss
    u: np.ndarray  # (k,) float32 Embree barycentrics
    v: np.ndarray  # (k,) float32
    visible: np.ndarray  # (k,) bool the shadow ray is unblocked


def _paths(n: int) -> Paths:
    z3 = np.zeros((n, 3))
    return Paths(np.zeros(n, np.int64), np.zeros(n, np.int64), z3, np.zeros((n, 3), np.float32),
                 np.zeros((n, 3), np.float32), z3.copy(), np.zeros(n), np.zeros(n, bool),
                 z3.copy())  # fmt: skip


def _shadows(n: int) -> Shadows:
    f3 = np.float32
    return Shadows(np.zeros(n, np.int64), np.zeros((n, 3), f3), np.zeros((n, 3), f3),
                   np.zeros(n, f3), np.zeros((n, 3)))  # fmt: skip


@lru_cache(maxsize=2)
def _buffers(n: int) -> tuple[Paths, Paths, Shadows, Hits]:
    """The loop state's buffers for batches of n paths, reused from batch to batch instead
    of allocated and page-faulted again (every kernel writes a row before it reads it, so
    nothing leaks from one batch into the next). One render at a time per process, as
    the executors run them."""
    hits = Hits(np.zeros(n, np.int32), np.zeros(n, np.float32), np.zeros(n, np.float32),
                np.zeros(n, bool))  # fmt: skip
    return _paths(n), _paths(n), _shadows(n), hits


@lane
def _put(a, i, v):
    a[i, 0], a[i, 1], a[i, 2] = v[0], v[1], v[2]


@kernel
def camera_rays(cam, key, dims, s0, n_pix, P):
    """Start one path per sample s0 + i, i < P.slot.shape[0], at its pixel
    (s0 + i) % n_pix, n_pix = cam.width * cam.height (row-major)."""
    x, y = (s0 % n_pix) % cam.width, (s0 % n_pix) // cam.width
    for i in range(P.slot.shape[0]):
        s = s0 + i
        base = np.uint64(s) * np.uint64(dims)
        px = x + uniform(key, base + np.uint64(Dim.PIXEL_X))
        py = y + uniform(key, base + np.uint64(Dim.PIXEL_Y))
        # The next sample's pixel, stepped rather than divided out of s (three 64-bit
        # integer divisions per lane).
        x += 1
        if x == cam.width:
            x, y = 0, y + 1
            if y == cam.height:
                y = 0
        d = raster_ray(cam, px, py)
        P.slot[i], P.sample[i] = i, s
        _put(P.d, i, d)
        _put(P.o32, i, (cam.o[0], cam.o[1], cam.o[2]))
        _put(P.d32, i, d)
        _put(P.beta, i, (1.0, 1.0, 1.0))
        P.prev_pdf[i], P.prev_delta[i] = 1.0, True
        _put(P.prev_p, i, (cam.o[0], cam.o[1], cam.o[2]))


@scene_lane
def _emitted(ld, has_env, geo, prim, d, p, ng, prev_pdf, prev_delta, prev_p):
    """Light reaching the path's previous vertex along d: the environment on a miss, an
    area emitter on a hit, MIS-weighted against having sampled it by NEE."""
    if prim < 0:
        if not has_env:
            return (0.0, 0.0, 0.0)
        Le, pdf_env = le_env(ld, d)
        w = 1.0 if prev_delta else power_heuristic(prev_pdf, pdf_env)
        return vm.scale(Le, w)
    li = geo.light[prim]
    if li < 0:
        return (0.0, 0.0, 0.0)
    Le = le_area(ld, li, ng, vm.neg(d))
    w = 1.0 if prev_delta else power_heuristic(prev_pdf, pdf_li(ld, li, prev_p, p, ng))
    return vm.scale(Le, w)


@scene_lane
def _next_event(ld, mat, m, p, ng, s, t, ns, wo, beta, u_sel, u0, u1):
    """NEE toward one sampled light point: the contribution if unblocked and the shadow
    ray (origin, direction, tmax); a zero contribution means no ray."""
    wi_w, dist, Li, pdf, p_l, n_l, delta, _ = sample_li(ld, p, u_sel, u0, u1)
    zero = (0.0, 0.0, 0.0)
    if not (pdf > 0.0) or vm.max3(Li) <= 0.0:
        return zero, zero, zero, 0.0
    wi = vm.to_local(s, t, ns, wi_w)
    if wi[2] == 0.0:
        return zero, zero, zero, 0.0
    f = bsdf_eval(mat, m, wo, wi)
    if vm.max3(f) <= 0.0:
        return zero, zero, zero, 0.0
    w = 1.0 if delta else power_heuristic(pdf, bsdf_pdf(mat, m, wo, wi))
    c = vm.scale(vm.mul(vm.mul(beta, f), Li), abs(wi[2]) * w / pdf)
    on_surface = not delta and dist != np.inf
    o, d, tmax = segment(p, ng, p_l, n_l, on_surface)
    return c, o, d, tmax


@kernel
def shade(geo, mat, ld, has_env, has_lights, key, dims, depth, max_depth,
          prim, hu, hv, P, Q, S, L, counts):  # fmt: skip
    """One bounce of every path in P (Embree's hits in prim, hu, hv): adds emission to
    L, writes the surviving paths to Q (compacted) and the shadow rays to S.
    counts: (3,) int64 out: paths in Q, rays in S, surfaces hit."""
    nq = ns_ = hits = 0
    for i in range(prim.shape[0]):
        k = prim[i]
        if k >= 0 and geo.degenerate[k]:
            k = -1
        slot, d, beta = P.slot[i], vm.row(P.d, i), vm.row(P.beta, i)
        p, ng, n_s = (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
        if k >= 0:
            hits += 1
            p, ng, n_s = surface(geo, k, float(hu[i]), float(hv[i]))
        Le = _emitted(ld, has_env, geo, k, d, p, ng, P.prev_pdf[i], P.prev_delta[i],
                      vm.row(P.prev_p, i))  # fmt: skip
        for c in range(3):
            L[slot, c] += beta[c] * Le[c]
        if k < 0 or depth + 1 >= max_depth:
            continue
        base = np.uint64(P.sample[i]) * np.uint64(dims) + np.uint64(
            Dim.BOUNCES + Bounce.COUNT * depth
        )
        m = geo.material[k]
        s, t = vm.coordinate_system(n_s)
        wo = vm.to_local(s, t, n_s, vm.neg(d))
        if has_lights and not bsdf_is_delta(mat, m):
            u_sel = uniform(key, base + np.uint64(Bounce.LIGHT_SELECT))
            u0 = uniform(key, base + np.uint64(Bounce.LIGHT_U0))
            u1 = uniform(key, base + np.uint64(Bounce.LIGHT_U1))
            c3, o, dl, tmax = _next_event(ld, mat, m, p, ng, s, t, n_s, wo, beta, u_sel, u0, u1)
            if vm.max3(c3) > 0.0:
                S.slot[ns_], S.tmax[ns_] = slot, tmax
                _put(S.o32, ns_, o)
                _put(S.d32, ns_, dl)
                _put(S.L, ns_, c3)
                ns_ += 1
        u_lobe = uniform(key, base + np.uint64(Bounce.BSDF_LOBE))
        u0 = uniform(key, base + np.uint64(Bounce.BSDF_U0))
        u1 = uniform(key, base + np.uint64(Bounce.BSDF_U1))
        wi, _, pdf, weight, delta, _, _, valid = bsdf_sample(mat, m, wo, u_lobe, u0, u1, RADIANCE)
        beta = vm.mul(beta, weight)
        if not valid or not (vm.max3(beta) > 0.0):
            continue
        if depth + 1 >= RR_DEPTH:
            q = min(vm.max3(beta), 0.95)
            if uniform(key, base + np.uint64(Bounce.ROULETTE)) >= q:
                continue
            beta = vm.scale(beta, 1.0 / q)
        wi_w = vm.to_world(s, t, n_s, wi)
        Q.slot[nq], Q.sample[nq] = slot, P.sample[i]
        _put(Q.d, nq, wi_w)
        _put(Q.o32, nq, offset_origin(p, ng, wi_w))
        _put(Q.d32, nq, wi_w)
        _put(Q.beta, nq, beta)
        Q.prev_pdf[nq], Q.prev_delta[nq] = pdf, delta
        _put(Q.prev_p, nq, p)
        nq += 1
    counts[0], counts[1], counts[2] = nq, ns_, hits


@kernel
def add_visible(S, n, visible, L):
    """Add each shadow ray's contribution where Embree found it unblocked."""
    for i in range(n):
        if visible[i]:
            slot = S.slot[i]
            for c in range(3):
                L[slot, c] += S.L[i, c]


def trace_paths(ctx: SceneContext, s0: int, n: int, key: np.uint64, max_depth: int
                ) -> tuple[np.ndarray, int]:  # fmt: skip
    """Radiance estimates of samples s0 .. s0 + n: L (n, 3) float64 (may hold non-finite
    values, which the film rejects and counts) and the number of surfaces hit."""
    accel, lights = ctx.accel, ctx.lights
    dims = sample_dims(max_depth)
    L = np.zeros((n, 3))
    P, Q, S, H = _buffers(n)
    counts = np.zeros(3, np.int64)
    camera_rays(ctx.camera.data, key, dims, s0, ctx.camera.n_pixels, P)
    k, vertices = n, 0
    mat, ld, geo = ctx.scene.materials.kernel_data, lights.kernel_data, accel.geo
    has_env, has_lights = bool(lights.env_ids.size), not lights.empty
    for depth in range(max_depth):
        prim, hu, hv = H.prim[:k], H.u[:k], H.v[:k]
        accel.intersect_rays(P.o32[:k], P.d32[:k], None, prim, hu, hv)
        shade(geo, mat, ld, has_env, has_lights, key, dims, depth, max_depth,
              prim, hu, hv, P, Q, S, L, counts)  # fmt: skip
        k, m, hits = (int(c) for c in counts)
        vertices += hits
        if m:
            accel.occluded_rays(S.o32[:m], S.d32[:m], S.tmax[:m], H.visible[:m])
            add_visible(S, m, H.visible, L)
        if k == 0:
            break
        P, Q = Q, P
    return L, vertices


@dataclass
class PathStats:
    samples: int = 0
    vertices: int = 0


def render_samples(
    ctx: SceneContext,
    film: Film,
    sample_begin: int,
    sample_end: int,
    rng: np.random.Generator,
    max_depth: int,
    batch: int = BATCH,
) -> PathStats:
    """Trace samples [begin, end) of the (spp x pixels) index space into film. The
    unit's stream key is the first draw of ``rng``."""
    stats = PathStats()
    key = np.uint64(rng.integers(0, 2**63 - 1, dtype=np.int64))
    n_pix = ctx.camera.n_pixels
    for b0 in range(sample_begin, sample_end, batch):
        n = min(batch, sample_end - b0)
        L, nv = trace_paths(ctx, b0, n, key, max_depth)
        film.add(np.arange(b0, b0 + n, dtype=np.int64) % n_pix, L)
        stats.samples += n
        stats.vertices += nv
    return stats


def make_context(scene: CompiledScene, accel: Accel, width: int, height: int) -> SceneContext:
    camera = Camera(scene, width, height)
    lights = LightSampler(scene, accel.tri_area, accel.tri_ng)
    return SceneContext(scene, accel, camera, lights)

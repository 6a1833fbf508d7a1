"""Camera and light subpaths for the bidirectional estimators, as lane kernels.

Vertices follow pbrt-v4's BDPT ``Vertex``: each stores its throughput ``beta``,
the forward and reverse sampling densities in *area* measure (``pdf_fwd``,
``pdf_rev``), whether it scatters through a delta lobe, and where it is. The n
subpaths of a batch are one :class:`Subpaths` record of flat (n, K, ...) arrays;
``count`` (n,) says how many vertices of each lane are real (only those are
written: a kernel reads vertex j < count only).

A walk is wavefront: one Embree ``intersect`` per bounce from Python over the live
lanes of both kinds (camera and light subpaths walk together, :func:`trace`), and one
:func:`walk_step` kernel that records the hits and samples the BSDFs.
Random numbers are read from rows of a sample matrix at the columns of
:mod:`.layout`, so the same kernels serve BDPT with independent samples and the
Metropolis samplers with mutated ones.
"""

from __future__ import annotations

from functools import lru_cache
from typing import NamedTuple

import numpy as np

from .. import vecmath as vm
from ..accel import offset_origin, surface
from ..bsdfs import IMPORTANCE, RADIANCE, bsdf_pdf, bsdf_sample
from ..camera import camera_pdf_dir, raster_ray
from ..jit import kernel, lane
from ..light_lanes import sample_le
from .common import SceneContext
from .layout import BounceDim, CameraDim, Layout, LightDim, camera_dims, light_dims

__all__ = ["CAMERA", "LIGHT", "SURFACE", "Subpaths", "camera_dims", "camera_subpaths",
           "light_dims", "light_subpaths", "trace", "trace_both", "trace_camera",
           "trace_light"]  # fmt: skip

CAMERA = 0
LIGHT = 1
SURFACE = 2


class Subpaths(NamedTuple):
    """Flat vertex records of n subpaths of up to K vertices."""

    kind: np.ndarray  # (n, K) int8: CAMERA, LIGHT or SURFACE
    p: np.ndarray  # (n, K, 3) float64 position
    ng: np.ndarray  # (n, K, 3) float64 geometric normal (zero: not on a surface)
    ns: np.ndarray  # (n, K, 3) float64 shading normal
    wo: np.ndarray  # (n, K, 3) float64 unit direction toward the previous vertex
    beta: np.ndarray  # (n, K, 3) float64 throughput up to and including this vertex
    pdf_fwd: np.ndarray  # (n, K) float64 area density of sampling it from its predecessor
    pdf_rev: np.ndarray  # (n, K) float64 area density of sampling it from its successor
    delta: np.ndarray  # (n, K) bool: scatters through a delta lobe
    mid: np.ndarray  # (n, K) int32 material id (surface vertices)
    light: np.ndarray  # (n, K) int32 area light id of the surface, or light id (LIGHT)
    # (n,) int64 number of valid vertices (shadows tuple.count, as the old dataclass's did)
    count: np.ndarray  # type: ignore[assignment]
    delta_light: np.ndarray  # (n,) bool: vertex 0 is a point or spot light (light paths)


def _subpaths(n: int, K: int) -> Subpaths:
    e = np.empty
    return Subpaths(e((n, K), np.int8), e((n, K, 3)), e((n, K, 3)), e((n, K, 3)),
                    e((n, K, 3)), e((n, K, 3)), e((n, K)), e((n, K)), e((n, K), bool),
                    e((n, K), np.int32), e((n, K), np.int32), np.zeros(n, np.int64),
                    np.zeros(n, bool))  # fmt: skip


class Rays(NamedTuple):
    """The walk's loop state: one row per live lane (compacted after every bounce)."""

    lane: np.ndarray  # (k,) int64 subpath the ray extends
    o32: np.ndarray  # (k, 3) float32 offset origin, for Embree
    d32: np.ndarray  # (k, 3) float32 direction, for Embree
    d: np.ndarray  # (k, 3) float64 unit direction
    beta: np.ndarray  # (k, 3) float64 throughput of the vertex the ray will hit
    pdf: np.ndarray  # (k,) float64 solid-angle pdf of d (0: delta)


def _rays(n: int) -> Rays:
    e = np.empty
    return Rays(e(n, np.int64), e((n, 3), np.float32), e((n, 3), np.float32), e((n, 3)),
                e((n, 3)), e(n))  # fmt: skip


@lru_cache(maxsize=4)
def _scratch(n: int, K: int) -> tuple[Subpaths, Rays, Rays]:
    """Vertex and ray buffers reused from batch to batch (as path.py's): fresh ones cost
    more in page faults than the walks that fill them (door bootstrap: start_camera
    spent 2.6 us a lane touching new pages). Every kernel writes a vertex before it
    reads it; one render at a time per process, as the executors run them."""
    return _subpaths(n, K), _rays(n), _rays(n)


@lane
def _put(a, i, v):
    a[i, 0], a[i, 1], a[i, 2] = v[0], v[1], v[2]


@lane
def _put2(a, i, j, v):
    a[i, j, 0], a[i, j, 1], a[i, j, 2] = v[0], v[1], v[2]


@lane
def row2(a, i, j):
    """Vertex j of lane i of an (n, K, 3) array as a tuple."""
    return (a[i, j, 0], a[i, j, 1], a[i, j, 2])


@lane
def convert_density(pdf, p_from, p_to, ng_to):
    """Solid-angle pdf at p_from -> area density at p_to (the cosine only on surfaces,
    i.e. where ng_to is not zero)."""
    w = vm.sub(p_to, p_from)
    inv_d2 = 1.0 / max(vm.dot(w, w), 1e-300)
    if vm.dot(ng_to, ng_to) > 0.0:
        pdf *= abs(vm.dot(ng_to, w)) * np.sqrt(inv_d2)
    return pdf * inv_d2


@lane
def shading_correction(ns, ng, wo, wi):
    """pbrt-v3's adjoint correction for shading normals in importance transport."""
    den = abs(vm.dot(wo, ng)) * abs(vm.dot(wi, ns))
    if not (den > 0.0):
        return 0.0
    return abs(vm.dot(wo, ns)) * abs(vm.dot(wi, ng)) / den


@lane
def _vertex(V, i, j, kind, p, ng, ns, wo, beta, pdf_fwd, mid, light):
    V.kind[i, j], V.pdf_fwd[i, j], V.pdf_rev[i, j], V.delta[i, j] = kind, pdf_fwd, 0.0, False
    V.mid[i, j], V.light[i, j] = mid, light
    _put2(V.p, i, j, p)
    _put2(V.ng, i, j, ng)
    _put2(V.ns, i, j, ns)
    _put2(V.wo, i, j, wo)
    _put2(V.beta, i, j, beta)


@lane
def _ray(R, k, lane_, o, d, beta, pdf):
    R.lane[k], R.pdf[k] = lane_, pdf
    _put(R.o32, k, o)
    _put(R.d32, k, d)
    _put(R.d, k, d)
    _put(R.beta, k, beta)


@kernel
def start_camera(cam, forward, raster, limit, V, R, counts):
    """Vertex 0 (the pinhole) of camera subpaths i < raster.shape[0] (rows i of V), and
    the primary rays of the lanes whose limit allows a second vertex, appended to R at
    counts[0] (updated)."""
    zero, one = (0.0, 0.0, 0.0), (1.0, 1.0, 1.0)
    o = (cam.o[0], cam.o[1], cam.o[2])
    k = counts[0]
    for i in range(raster.shape[0]):
        _vertex(V, i, 0, CAMERA, o, zero, forward, zero, one, 0.0, 0, -1)
        V.count[i], V.delta_light[i] = 1, False
        if limit[i] < 2:
            continue
        d = raster_ray(cam, raster[i, 0], raster[i, 1])
        _ray(R, k, i, o, d, one, camera_pdf_dir(cam, d))
        k += 1
    counts[0] = k


@kernel
def start_light(ld, X, lay, limit, row0, V, R, counts):
    """Vertex 0 (a point on a light, sample_le) of light subpath i (row row0 + i of V)
    for every row i of X with limit[row0 + i] > 0, and its emitted ray where a second
    vertex is allowed, appended to R at counts[0] (updated)."""
    c = lay.light
    k = counts[0]
    for i in range(X.shape[0]):
        r = row0 + i
        V.count[r], V.delta_light[r] = 0, False
        if limit[r] < 1 or ld.alias_prob.shape[0] == 0:
            continue
        p, n_l, d, Le, pdf_pos, pdf_dir, delta_pos, light = sample_le(
            ld, X[i, c + LightDim.SELECT], X[i, c + LightDim.POS_U0],
            X[i, c + LightDim.POS_U1], X[i, c + LightDim.DIR_U0], X[i, c + LightDim.DIR_U1],
        )  # fmt: skip
        _vertex(V, r, 0, LIGHT, p, n_l, n_l, (0.0, 0.0, 0.0), Le, pdf_pos, 0, light)
        V.delta_light[r] = delta_pos
        if not (pdf_pos > 0.0 and pdf_dir > 0.0 and vm.max3(Le) > 0.0):
            continue
        V.count[r] = 1
        if limit[r] < 2:
            continue
        cos = 1.0 if delta_pos else abs(vm.dot(n_l, d))
        beta = vm.scale(Le, cos / (pdf_pos * pdf_dir))
        n_safe = n_l if vm.dot(n_l, n_l) > 0.0 else (0.0, 0.0, 1.0)
        o = p if delta_pos else offset_origin(p, n_safe, d)
        _ray(R, k, r, o, d, beta, pdf_dir)
        k += 1
    counts[0] = k


@kernel
def walk_step(geo, mat, X, n_cam, col_cam, col_light, limit, prim, hu, hv, P, Q, V, counts):
    """Record Embree's hits (prim, hu, hv) of the rays P as new vertices of V, and
    sample the next direction of every lane that may grow, into Q (compacted). Rows
    r < n_cam of V are camera subpaths (radiance, X row r, bounces from column
    col_cam), the others light subpaths (importance, X row r - n_cam, col_light).
    counts[0] out: rays in Q."""
    nq = 0
    for j in range(prim.shape[0]):
        k = prim[j]
        if k < 0 or geo.degenerate[k]:
            continue
        i = P.lane[j]
        v = V.count[i]
        d, beta = vm.row(P.d, j), vm.row(P.beta, j)
        p, ng, ns = surface(geo, k, float(hu[j]), float(hv[j]))
        p_prev = row2(V.p, i, v - 1)
        m = geo.material[k]
        pdf_fwd = convert_density(P.pdf[j], p_prev, p, ng)
        _vertex(V, i, v, SURFACE, p, ng, ns, vm.neg(d), beta, pdf_fwd, m, geo.light[k])
        V.count[i] = v + 1
        if v + 1 >= limit[i]:
            continue
        camera = i < n_cam
        x = i if camera else i - n_cam
        b = (col_cam if camera else col_light) + BounceDim.COUNT * (v - 1)
        s, t = vm.coordinate_system(ns)
        wo = vm.to_local(s, t, ns, vm.neg(d))
        wi, _, pdf, weight, delta, _, _, valid = bsdf_sample(
            mat, m, wo, X[x, b], X[x, b + 1], X[x, b + 2], RADIANCE if camera else IMPORTANCE
        )
        wi_w = vm.to_world(s, t, ns, wi)
        if not camera:
            weight = vm.scale(weight, shading_correction(ns, ng, vm.neg(d), wi_w))
        V.delta[i, v] = delta
        pdf_rev = 0.0 if delta else bsdf_pdf(mat, m, wi, wo)
        V.pdf_rev[i, v - 1] = convert_density(pdf_rev, p, p_prev, row2(V.ng, i, v - 1))
        if not (valid and vm.max3(weight) > 0.0):
            continue
        _ray(Q, nq, i, offset_origin(p, ng, wi_w), wi_w, vm.mul(beta, weight),
             0.0 if delta else pdf)  # fmt: skip
        nq += 1
    counts[0] = nq


def trace(ctx: SceneContext, raster: np.ndarray | None, X: np.ndarray, lay: Layout,
          limit_cam: np.ndarray | None, limit_light: np.ndarray | None, scratch: bool = False
          ) -> tuple[Subpaths | None, Subpaths | None]:  # fmt: skip
    """Camera subpaths through raster (n, 2) float64 of up to limit_cam (n,) int64
    vertices (the camera included) and light subpaths of up to limit_light (n,)
    vertices (the light included), for the samples X (n, lay.dims) float64; either
    kind may be None (not traced). Both walk together: one Embree call per bounce.
    scratch: the records live in reused buffers, valid until the next scratch trace."""
    n = X.shape[0]
    nc = 0 if limit_cam is None else n
    nl = 0 if limit_light is None else n
    parts = [a for a in (limit_cam, limit_light) if a is not None]
    limit = np.ascontiguousarray(np.concatenate(parts), dtype=np.int64)
    K = max(int(limit.max()) if limit.size else 1, 1)
    V, P, Q = (
        _scratch(nc + nl, K) if scratch else (_subpaths(nc + nl, K), *_scratch(nc + nl, 1)[1:])
    )
    counts = np.zeros(1, np.int64)
    if nc:
        start_camera(ctx.camera.data, _forward(ctx), raster, limit, V, P, counts)
    if nl:
        start_light(ctx.lights.kernel_data, X, lay, limit, nc, V, P, counts)
    accel = ctx.accel
    mat, geo = ctx.scene.materials.kernel_data, accel.geo
    col_cam, col_light = lay.camera + CameraDim.BOUNCES, lay.light + LightDim.BOUNCES
    k = int(counts[0])
    while k:
        prim, hu, hv = accel.hits(P.o32[:k], P.d32[:k])
        walk_step(geo, mat, X, nc, col_cam, col_light, limit, prim, hu, hv, P, Q, V,
                  counts)  # fmt: skip
        k = int(counts[0])
        P, Q = Q, P
    cam = Subpaths._make(a[:nc] for a in V) if nc else None
    light = Subpaths._make(a[nc:] for a in V) if nl else None
    return cam, light


def trace_both(ctx: SceneContext, raster: np.ndarray, X: np.ndarray, lay: Layout,
               limit_cam: np.ndarray, limit_light: np.ndarray
               ) -> tuple[Subpaths, Subpaths]:  # fmt: skip
    """:func:`trace` of both kinds (limits: (n,) int64) into the scratch buffers (valid
    until the next call: the integrators consume them at once)."""
    cam, light = trace(ctx, raster, X, lay, limit_cam, limit_light, scratch=True)
    assert cam is not None and light is not None
    return cam, light


def trace_camera(ctx: SceneContext, raster: np.ndarray, X: np.ndarray, lay: Layout,
                 limit: np.ndarray) -> Subpaths:  # fmt: skip
    """Camera subpaths of up to ``limit`` (n,) int64 vertices (the camera included)
    through raster (n, 2) float64 film points; X: (n, lay.dims) samples."""
    cam, _ = trace(ctx, raster, X, lay, limit, None)
    assert cam is not None
    return cam


def trace_light(ctx: SceneContext, X: np.ndarray, lay: Layout, limit: np.ndarray) -> Subpaths:
    """Light subpaths of up to ``limit`` (n,) int64 vertices (the light included);
    X: (n, lay.dims) samples."""
    _, light = trace(ctx, None, X, lay, None, limit)
    assert light is not None
    return light


def _forward(ctx: SceneContext) -> tuple[float, float, float]:
    f = ctx.camera.forward
    return (float(f[0]), float(f[1]), float(f[2]))


def _limits(limit: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(limit, dtype=np.int64)


def camera_subpaths(ctx: SceneContext, raster: np.ndarray, U: np.ndarray, limit: np.ndarray
                    ) -> Subpaths:  # fmt: skip
    """Camera subpaths with up to ``limit`` (n,) vertices (the camera included).

    raster: (n, 2) continuous film positions in pixels; U: (n, camera_dims) uniforms
    (the camera block of :mod:`.layout`; the bounces use U[:, 2:])."""
    U = np.ascontiguousarray(U, dtype=np.float64)
    lay = Layout(0, 0, 0, 0, -1, U.shape[1])
    raster = np.ascontiguousarray(raster, dtype=np.float64)
    return trace_camera(ctx, raster, U, lay, _limits(limit))


def light_subpaths(ctx: SceneContext, U: np.ndarray, limit: np.ndarray) -> Subpaths:
    """Light subpaths with up to ``limit`` (n,) vertices (the light vertex included);
    U: (n, light_dims) uniforms (the light block of :mod:`.layout`)."""
    U = np.ascontiguousarray(U, dtype=np.float64)
    return trace_light(ctx, U, Layout(0, 0, 0, 0, -1, U.shape[1]), _limits(limit))

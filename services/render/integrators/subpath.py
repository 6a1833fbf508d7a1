"""Camera and light subpaths for bidirectional estimators, vectorized over lanes.

Vertices follow pbrt-v4's BDPT ``Vertex``: each stores its throughput ``beta``,
the forward and reverse sampling densities in *area* measure (``pdf_fwd``,
``pdf_rev``), whether it scatters through a delta lobe, and where it is. All
subpaths of a batch share padded arrays of shape (n, K, ...); ``count`` (n,) says
how many entries of each lane are real.

Random numbers come in as whole arrays (the camera and light streams of the
primary sample space), so that the same code serves BDPT with independent
samples and the Metropolis samplers with mutated ones:

* camera stream ``(n, 2 + 3 * max_depth)``: film position, then 3 per bounce;
* light stream ``(n, 5 + 3 * max_depth)``: light choice, position (2),
  direction (2), then 3 per bounce.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import bsdfs
from ..accel import offset_ray_origin
from ..bsdfs import IMPORTANCE, RADIANCE
from ..frame import Frame, dot
from .common import SceneContext

CAMERA = 0
LIGHT = 1
SURFACE = 2


def camera_dims(max_depth: int) -> int:
    return 2 + 3 * max_depth


def light_dims(max_depth: int) -> int:
    return 5 + 3 * max_depth


@dataclass
class Subpaths:
    """Padded vertex arrays for n subpaths of up to K vertices."""

    kind: np.ndarray  # (n, K) int8: CAMERA, LIGHT or SURFACE
    p: np.ndarray  # (n, K, 3) position
    ng: np.ndarray  # (n, K, 3) geometric normal (zero: not on a surface)
    ns: np.ndarray  # (n, K, 3) shading normal
    wo: np.ndarray  # (n, K, 3) unit direction toward the previous vertex
    beta: np.ndarray  # (n, K, 3) throughput up to and including this vertex
    pdf_fwd: np.ndarray  # (n, K) area density of sampling this vertex from its predecessor
    pdf_rev: np.ndarray  # (n, K) area density of sampling it from its successor
    delta: np.ndarray  # (n, K) bool: scatters through a delta lobe
    mid: np.ndarray  # (n, K) int32 material id (surface vertices)
    light: np.ndarray  # (n, K) int32 area light id of the surface, or light id (LIGHT)
    count: np.ndarray  # (n,) int64 number of valid vertices
    delta_light: np.ndarray  # (n,) bool: vertex 0 is a point or spot light (light paths)

    @staticmethod
    def empty(n: int, K: int) -> Subpaths:
        z3 = np.zeros((n, K, 3))
        return Subpaths(
            kind=np.full((n, K), SURFACE, np.int8), p=z3.copy(), ng=z3.copy(), ns=z3.copy(),
            wo=z3.copy(), beta=z3.copy(), pdf_fwd=np.zeros((n, K)), pdf_rev=np.zeros((n, K)),
            delta=np.zeros((n, K), bool), mid=np.zeros((n, K), np.int32),
            light=np.full((n, K), -1, np.int32), count=np.zeros(n, np.int64),
            delta_light=np.zeros(n, bool),
        )  # fmt: skip


def convert_density(pdf: np.ndarray, p_from: np.ndarray, p_to: np.ndarray, ng_to: np.ndarray):
    """Solid-angle pdf at p_from -> area density at p_to (cosine only on surfaces)."""
    w = p_to - p_from
    d2 = dot(w, w)
    inv_d2 = 1.0 / np.maximum(d2, 1e-300)
    cos = np.abs(dot(ng_to, w)) * np.sqrt(inv_d2)
    on_surface = dot(ng_to, ng_to) > 0
    return pdf * np.where(on_surface, cos, 1.0) * inv_d2


def shading_correction(ns, ng, wo, wi) -> np.ndarray:
    """pbrt-v3's adjoint correction for shading normals in importance transport."""
    num = np.abs(dot(wo, ns)) * np.abs(dot(wi, ng))
    den = np.abs(dot(wo, ng)) * np.abs(dot(wi, ns))
    return np.where(den > 0, num / np.where(den > 0, den, 1.0), 0.0)


def random_walk(ctx: SceneContext, path: Subpaths, o, d, beta, pdf_dir, start: int,
                limit: np.ndarray, U: np.ndarray, mode: int) -> None:  # fmt: skip
    """Extend ``path`` from vertex ``start - 1`` along rays (o, d) until each lane
    has ``limit`` vertices or its walk ends. U: (n, 3 * bounces) uniforms."""
    mt = ctx.scene.materials
    # ---- loop state (rows = live lanes) ------------------------------------------
    lane = np.nonzero(path.count < limit)[0]  # (k,) live lanes
    o, d, beta, pdf_fwd = o[lane], d[lane], beta[lane], pdf_dir[lane]
    # -------------------------------------------------------------------------------
    for b in range(path.p.shape[1] - start):
        if lane.size == 0:
            break
        v = start + b
        hit = ctx.accel.intersect(o, d)
        ok = hit.valid
        lane, d, beta, pdf_fwd = lane[ok], d[ok], beta[ok], pdf_fwd[ok]
        prev_p = path.p[:, v - 1][lane]
        p, ng, ns = hit.p[ok], hit.ng[ok], hit.ns[ok]
        path.kind[:, v][lane] = SURFACE
        path.p[:, v][lane], path.ng[:, v][lane], path.ns[:, v][lane] = p, ng, ns
        path.wo[:, v][lane] = -d
        path.beta[:, v][lane] = beta
        path.mid[:, v][lane] = mid = hit.material[ok]
        path.light[:, v][lane] = hit.light[ok]
        path.pdf_fwd[:, v][lane] = convert_density(pdf_fwd, prev_p, p, ng)
        path.count[lane] = v + 1
        go = path.count[lane] < limit[lane]
        lane, d, beta, p, ng, ns, mid = lane[go], d[go], beta[go], p[go], ng[go], ns[go], mid[go]
        if lane.size == 0:
            break
        frame = Frame(ns)
        wo_l = frame.to_local(-d)
        u = U[lane, 3 * b : 3 * b + 3]
        bs = bsdfs.sample(mt, mid, wo_l, u[:, 0], u[:, 1:3], mode)
        wi = frame.to_world(bs.wi)
        pdf_rev = np.where(bs.delta, 0.0, bsdfs.pdf(mt, mid, bs.wi, wo_l))
        weight = bs.weight
        if mode == IMPORTANCE:
            weight = weight * shading_correction(ns, ng, -d, wi)[:, None]
        path.delta[:, v][lane] = bs.delta
        path.pdf_rev[:, v - 1][lane] = convert_density(pdf_rev, p, path.p[:, v - 1][lane],
                                                    path.ng[:, v - 1][lane])  # fmt: skip
        alive = bs.valid & (weight.max(axis=1) > 0)
        beta = beta * weight
        pdf_fwd = np.where(bs.delta, 0.0, bs.pdf)
        sel = alive
        lane, beta, pdf_fwd, wi = lane[sel], beta[sel], pdf_fwd[sel], wi[sel]
        o, d = offset_ray_origin(p[sel], ng[sel], wi), wi


def camera_subpaths(ctx: SceneContext, raster: np.ndarray, U: np.ndarray, limit: np.ndarray
                    ) -> Subpaths:  # fmt: skip
    """Camera subpaths with up to ``limit`` (n,) vertices (the camera included).

    raster: (n, 2) continuous film positions in pixels; U: (n, camera_dims) uniforms
    whose first two columns made ``raster`` (the bounces use U[:, 2:]).
    """
    n = raster.shape[0]
    K = int(limit.max()) if n else 1
    path = Subpaths.empty(n, K)
    cam = ctx.camera
    o, d = cam.rays_from_raster(raster[:, 0], raster[:, 1])
    path.kind[:, 0] = CAMERA
    path.p[:, 0] = o
    path.ns[:, 0] = cam.forward
    path.beta[:, 0] = 1.0
    path.count[:] = 1
    pdf_dir = cam.pdf_direction(d)
    random_walk(ctx, path, o, d, np.ones((n, 3)), pdf_dir, 1, limit, U[:, 2:], RADIANCE)
    return path


def light_subpaths(ctx: SceneContext, U: np.ndarray, limit: np.ndarray) -> Subpaths:
    """Light subpaths with up to ``limit`` (n,) vertices (the light vertex included)."""
    n = U.shape[0]
    K = max(int(limit.max()) if n else 1, 1)
    path = Subpaths.empty(n, K)
    if ctx.lights.empty:  # no emitter: every light subpath is empty
        return path
    active = limit > 0
    es = ctx.lights.sample_le(U[:, 0], U[:, 1:3], U[:, 3:5])
    path.kind[:, 0] = LIGHT
    path.p[:, 0], path.ng[:, 0], path.ns[:, 0] = es.p, es.n, es.n
    path.light[:, 0] = es.light
    path.beta[:, 0] = es.Le
    path.pdf_fwd[:, 0] = es.pdf_pos
    path.delta_light[:] = es.delta_pos
    ok = active & (es.pdf_pos > 0) & (es.pdf_dir > 0) & (es.Le.max(axis=1) > 0)
    path.count[ok] = 1
    cos = np.where(es.delta_pos, 1.0, np.abs(dot(es.n, es.d)))
    denom = np.where(ok, es.pdf_pos * es.pdf_dir, 1.0)
    beta = es.Le * (cos / denom)[:, None]
    o = np.where(es.delta_pos[:, None], es.p, offset_ray_origin(es.p, _safe_n(es.n), es.d))
    lim = np.where(ok, limit, 0)
    random_walk(ctx, path, o, es.d, beta, es.pdf_dir, 1, lim, U[:, 5:], IMPORTANCE)
    return path


def _safe_n(n: np.ndarray) -> np.ndarray:
    """Normals for offsetting; point lights have none (any unit vector will do)."""
    zero = dot(n, n) == 0
    return np.where(zero[:, None], np.array([0.0, 0.0, 1.0]), n)

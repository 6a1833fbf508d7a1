"""A wavefront unidirectional path tracer with next-event estimation and MIS.

One batched Embree call per bounce for all lanes (plus one for shadow rays);
lanes that terminate are compacted away so every numpy operation runs on live
lanes only. Semantics follow Mitsuba 3's ``path`` integrator: ``max_depth``
counts edges, emitters are hit with MIS against light sampling, Russian roulette
starts at depth 5.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import bsdfs
from ..accel import Accel, offset_ray_origin
from ..camera import Camera
from ..film import Film
from ..lights import LightSampler
from ..sampling import power_heuristic
from ..scene.compiled import CompiledScene
from .common import RADIANCE, Frame, SceneContext

RR_DEPTH = 5


@dataclass
class PathStats:
    samples: int = 0
    vertices: int = 0


def trace_paths(
    ctx: SceneContext, pixel: np.ndarray, rng: np.random.Generator, max_depth: int
) -> tuple[np.ndarray, int]:
    """Radiance estimates for one camera sample per lane.

    pixel: (n,) int64 pixel indices. Returns L (n, 3) float64 (may contain
    non-finite values, which the film rejects) and the number of path vertices.
    """
    accel, lights, mt = ctx.accel, ctx.lights, ctx.scene.materials
    n = pixel.shape[0]
    o, d = ctx.camera.generate_rays(pixel, rng.random((n, 2)))

    # ---- loop state (one row per live lane) -------------------------------------------
    lane = np.arange(n)  # (k,) index of each live lane into the output
    L = np.zeros((n, 3))  # (n, 3) accumulated radiance, indexed by lane id
    beta = np.ones((n, 3))  # (k, 3) path throughput
    prev_pdf = np.ones(n)  # (k,) solid-angle pdf of the BSDF sample that made d
    prev_delta = np.ones(n, bool)  # (k,) that sample was specular (or it is the camera ray)
    prev_p = o.copy()  # (k, 3) origin of the current ray (for light-pdf MIS)
    vertices = 0
    # ---------------------------------------------------------------------------------

    for depth in range(max_depth):
        hit = accel.intersect(o, d)
        vertices += int(np.count_nonzero(hit.valid))

        # Escaped rays pick up the environment, weighted against light sampling.
        miss = ~hit.valid
        if np.any(miss) and lights.env_ids.size:
            Le, pdf_env = lights.le_env(d[miss])
            w = np.where(prev_delta[miss], 1.0, power_heuristic(prev_pdf[miss], pdf_env))
            L[lane[miss]] += beta[miss] * Le * w[:, None]

        # Emitters hit by the ray.
        emit = hit.valid & (hit.light >= 0)
        if np.any(emit):
            li = hit.light[emit].astype(np.int64)
            Le = lights.le_area(li, hit.ng[emit], -d[emit])
            pdf_l = lights.pdf_li(li, prev_p[emit], hit.p[emit], hit.ng[emit])
            w = np.where(prev_delta[emit], 1.0, power_heuristic(prev_pdf[emit], pdf_l))
            L[lane[emit]] += beta[emit] * Le * w[:, None]

        if depth + 1 >= max_depth:
            break
        keep = hit.valid
        lane, beta, d = lane[keep], beta[keep], d[keep]
        p, ng, ns, mid = hit.p[keep], hit.ng[keep], hit.ns[keep], hit.material[keep]
        k = lane.shape[0]
        if k == 0:
            break
        u = rng.random((k, 6))
        frame = Frame(ns)
        wo = frame.to_local(-d)
        delta = mt.is_delta[mid]

        # Next-event estimation toward a light (skipped for delta BSDFs).
        nee = ~delta
        if not lights.empty and np.any(nee):
            L_nee = _next_event(ctx, p[nee], ng[nee], frame, nee, wo[nee], mid[nee], u[nee, :3])
            L[lane[nee]] += beta[nee] * L_nee

        # BSDF sampling for the next bounce.
        bs = bsdfs.sample(mt, mid, wo, u[:, 3], u[:, 4:6], RADIANCE)
        beta = beta * bs.weight
        wi = frame.to_world(bs.wi)
        alive = bs.valid & (beta.max(axis=1) > 0)
        if depth + 1 >= RR_DEPTH:
            q = np.minimum(beta.max(axis=1), 0.95)
            survive = rng.random(k) < q
            beta = beta / np.where(survive, q, 1.0)[:, None]
            alive &= survive
        lane, beta, wi = lane[alive], beta[alive], wi[alive]
        p, ng = p[alive], ng[alive]
        prev_pdf, prev_delta, prev_p = bs.pdf[alive], bs.delta[alive], p
        o, d = offset_ray_origin(p, ng, wi), wi
        if lane.shape[0] == 0:
            break
    return L, vertices


def _next_event(
    ctx: SceneContext,
    p: np.ndarray,
    ng: np.ndarray,
    frame: Frame,
    sel: np.ndarray,
    wo: np.ndarray,
    mid: np.ndarray,
    u: np.ndarray,
) -> np.ndarray:
    """Light-sampled direct radiance with MIS; (k, 3). u: (k, 3) uniforms.

    ``frame`` holds the shading frames of all lanes; ``sel`` picks this call's lanes.
    """
    mt = ctx.scene.materials
    ls = ctx.lights.sample_li(p, u[:, 0], u[:, 1:3])
    axes = (frame.s, frame.t, frame.n)
    wi = np.column_stack([np.einsum("ij,ij->i", ls.wi, f[sel]) for f in axes])
    f = bsdfs.eval(mt, mid, wo, wi, RADIANCE)
    ok = (ls.pdf > 0) & (f.max(axis=1) > 0) & (ls.Li.max(axis=1) > 0) & (wi[:, 2] != 0)
    out = np.zeros_like(p)
    if not np.any(ok):
        return out
    q_ng = np.where((ls.delta | (ls.dist == np.inf))[:, None], 0.0, ls.n)
    vis = np.zeros(p.shape[0], bool)
    vis[ok] = ctx.accel.visible(p[ok], ng[ok], ls.p[ok], q_ng[ok])
    ok &= vis
    pdf_bsdf = bsdfs.pdf(mt, mid, wo, wi)
    w = np.where(ls.delta, 1.0, power_heuristic(ls.pdf, pdf_bsdf))
    safe_pdf = np.where(ok, ls.pdf, 1.0)
    val = f * np.abs(wi[:, 2:3]) * ls.Li * (w / safe_pdf)[:, None]
    out[ok] = val[ok]
    return out


def render_samples(
    ctx: SceneContext,
    film: Film,
    sample_begin: int,
    sample_end: int,
    rng: np.random.Generator,
    max_depth: int,
    batch: int = 1 << 17,
) -> PathStats:
    """Trace samples [begin, end) of the (spp x pixels) index space into film."""
    stats = PathStats()
    n_pix = ctx.camera.n_pixels
    for b0 in range(sample_begin, sample_end, batch):
        b1 = min(b0 + batch, sample_end)
        pixel = np.arange(b0, b1, dtype=np.int64) % n_pix
        L, nv = trace_paths(ctx, pixel, rng, max_depth)
        film.add(pixel, L)
        stats.samples += b1 - b0
        stats.vertices += nv
    return stats


def make_context(scene: CompiledScene, accel: Accel, width: int, height: int) -> SceneContext:
    camera = Camera(scene, width, height)
    lights = LightSampler(scene, accel.tri_area, accel.tri_ng)
    return SceneContext(scene, accel, camera, lights)

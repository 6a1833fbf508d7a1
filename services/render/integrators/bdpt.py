"""Wavefront bidirectional path tracing: every (s, t) strategy, combined with MIS.

All lanes build their camera and light subpaths together (one Embree call per
bounce for each), then each strategy (s, t) with s + t - 1 <= max_depth edges is
evaluated for all lanes at once by :func:`connect.connect`. Strategies that can
never contribute in the scene are not evaluated (see :func:`dead_strategies`).
"""

from __future__ import annotations

import numpy as np

from ..film import Film
from .common import SceneContext
from .connect import connect
from .path import PathStats
from .subpath import camera_dims, camera_subpaths, light_dims, light_subpaths


def strategies(max_depth: int) -> list[tuple[int, int]]:
    """All (s, t) with 1 <= t, s + t - 1 <= max_depth edges, except (1, 1), ordered by
    path length then s, so (0, 2), the directly visible emitters, comes first."""
    return [(s, n - s) for n in range(2, max_depth + 2) for s in range(0, n)
            if (s, n - s) != (1, 1)]  # fmt: skip


def skip_report(ctx: SceneContext) -> list[str]:
    """What the bidirectional integrators never evaluate in this scene, and why."""
    report = [f"{k}: {v}" for k, v in dead_strategies(ctx).items()]
    report.append("t=0: the pinhole camera cannot be hit by a ray")
    mt = ctx.scene.materials
    if bool(np.any(mt.is_delta)):
        report.append("connections at mirror/glass vertices: a delta BSDF cannot be connected to")
    if ctx.lights.has_delta:
        report.append("s=0 at point/spot lights: a delta light cannot be hit")
    return report


def dead_strategies(ctx: SceneContext) -> dict[str, str]:
    """Strategy families that cannot contribute in this scene, and why."""
    dead: dict[str, str] = {}
    if not ctx.lights.has_area:
        dead["s=0"] = "no light can be hit by a ray (only point/spot lights)"
    if ctx.lights.empty:
        dead["s>=1"] = "the scene has no lights"
    return dead


def contributions(ctx: SceneContext, raster: np.ndarray, U_cam: np.ndarray,
                  U_light: np.ndarray, U_conn: np.ndarray, max_depth: int
                  ) -> tuple[np.ndarray, np.ndarray, int]:  # fmt: skip
    """All strategies of one BDPT sample per lane.

    raster: (n, 2) film positions. Returns pixel (n, m) int64 (-1: no splat),
    C (n, m, 3) MIS-weighted contributions for the m live strategies, and the
    number of subpath vertices.
    """
    n = raster.shape[0]
    cam = camera_subpaths(ctx, raster, U_cam, np.full(n, max_depth + 1))
    lp = light_subpaths(ctx, U_light, np.full(n, max_depth))
    own_pixel = ctx.camera.pixel_index(raster[:, 0], raster[:, 1])
    dead = dead_strategies(ctx)
    pixels, values = [], []
    for s, t in strategies(max_depth):
        if (s == 0 and "s=0" in dead) or (s >= 1 and "s>=1" in dead):
            continue
        if not np.any((cam.count >= t) & (lp.count >= s)):
            # Keep the strategy's slot so that every call returns the same m.
            pixels.append(np.full(n, -1, np.int64))
            values.append(np.zeros((n, 3)))
            continue
        c = connect(ctx, cam, lp, np.full(n, s), np.full(n, t), U_conn[:, 3 * (t - 1) : 3 * t])
        pixels.append(c.pixel if t == 1 else np.where(c.L.max(axis=1) > 0, own_pixel, -1))
        values.append(c.L)
    if not pixels:
        return np.full((n, 1), -1, np.int64), np.zeros((n, 1, 3)), int(cam.count.sum())
    verts = int(cam.count.sum() + lp.count.sum())
    return np.stack(pixels, axis=1), np.stack(values, axis=1), verts


def splat(film: Film, pixel: np.ndarray, C: np.ndarray, scale: np.ndarray | None = None) -> None:
    """Add (n, m) splats to the film, optionally scaled per lane by scale (n,)."""
    if scale is not None:
        C = C * scale[:, None, None]
    live = pixel >= 0
    film.add(pixel[live], C[live])


def render_samples(ctx: SceneContext, film: Film, sample_begin: int, sample_end: int,
                   rng: np.random.Generator, max_depth: int, batch: int = 1 << 15
                   ) -> PathStats:  # fmt: skip
    stats = PathStats()
    n_pix = ctx.camera.n_pixels
    for b0 in range(sample_begin, sample_end, batch):
        b1 = min(b0 + batch, sample_end)
        n = b1 - b0
        pixel = np.arange(b0, b1, dtype=np.int64) % n_pix
        U_cam = rng.random((n, camera_dims(max_depth)))
        U_light = rng.random((n, light_dims(max_depth)))
        U_conn = rng.random((n, 3 * (max_depth + 1)))
        w = ctx.camera.width
        raster = np.column_stack([pixel % w + U_cam[:, 0], pixel // w + U_cam[:, 1]])
        pix, C, nv = contributions(ctx, raster, U_cam, U_light, U_conn, max_depth)
        splat(film, pix, C)
        stats.vertices += nv
        stats.samples += n
    return stats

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
    """All (s, t) with 1 <= t, s + t - 1 <= max_depth edges, except (1, 1)."""
    return [(s, t) for t in range(1, max_depth + 2) for s in range(0, max_depth + 2 - t)
            if t >= 2 or s >= 2]  # fmt: skip


def dead_strategies(ctx: SceneContext) -> dict[str, str]:
    """Strategy families that cannot contribute in this scene, and why."""
    dead: dict[str, str] = {}
    if not ctx.lights.has_area:
        dead["s=0"] = "no light can be hit by a ray (only point/spot lights)"
    if ctx.lights.empty:
        dead["s>=1"] = "the scene has no lights"
    return dead


def evaluate(ctx: SceneContext, pixel: np.ndarray, U_cam: np.ndarray, U_light: np.ndarray,
             U_conn: np.ndarray, max_depth: int, film: Film) -> int:  # fmt: skip
    """Splat all strategies of one BDPT sample per lane into film; returns vertices."""
    n = pixel.shape[0]
    cam = camera_subpaths(ctx, pixel, U_cam, np.full(n, max_depth + 1))
    lp = light_subpaths(ctx, U_light, np.full(n, max_depth))
    dead = dead_strategies(ctx)
    for s, t in strategies(max_depth):
        if (s == 0 and "s=0" in dead) or (s >= 1 and "s>=1" in dead):
            continue
        m = (cam.count >= t) & (lp.count >= s)
        if not np.any(m):
            continue
        sv = np.full(n, s)
        tv = np.full(n, t)
        c = connect(ctx, cam, lp, sv, tv, U_conn[:, 3 * (t - 1) : 3 * t])
        if t == 1:
            hit = c.pixel >= 0
            film.add(c.pixel[hit], c.L[hit])
        else:
            film.add(pixel, c.L)
    return int(cam.count.sum() + lp.count.sum())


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
        stats.vertices += evaluate(ctx, pixel, U_cam, U_light, U_conn, max_depth, film)
        stats.samples += n
    return stats

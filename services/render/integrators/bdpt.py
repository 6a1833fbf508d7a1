"""Wavefront bidirectional path tracing: every (s, t) strategy, combined with MIS.

All lanes build their camera and light subpaths together (one Embree call per
bounce for each, :mod:`.subpath`), then every strategy (s, t) with s + t - 1 <=
max_depth edges of every lane is evaluated by one :func:`connect.connect` (one
Embree ``occluded`` call for all their shadow rays). Strategies that can never
contribute in the scene are not evaluated (see :func:`dead_strategies`), and the
render metadata say so (:func:`skip_report`).
"""

from __future__ import annotations

import numpy as np

from ..film import Film, deposit
from ..jit import kernel
from ..streams import uniform
from .common import SceneContext
from .connect import connect
from .layout import CameraDim, Layout, all_strategies
from .path import PathStats
from .subpath import trace_both

BATCH = 4096  # lanes per batch: the vertex and connection records take ~10 KB a lane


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


def strategy_table(ctx: SceneContext, max_depth: int) -> tuple[np.ndarray, np.ndarray]:
    """(s, t) (m,) int64 of the strategies evaluated in this scene (see
    :func:`dead_strategies`, which says why the others are not)."""
    dead = dead_strategies(ctx)
    st = [(s, t) for s, t in strategies(max_depth)
          if not ((s == 0 and "s=0" in dead) or (s >= 1 and "s>=1" in dead))]  # fmt: skip
    if not st:
        return np.zeros(1, np.int64), np.zeros(1, np.int64)  # one empty slot (t = 0)
    a = np.array(st, dtype=np.int64)
    return a[:, 0].copy(), a[:, 1].copy()


def contributions(ctx: SceneContext, raster: np.ndarray, X: np.ndarray, lay: Layout,
                  max_depth: int) -> tuple[np.ndarray, np.ndarray, int]:  # fmt: skip
    """All strategies of one BDPT sample per lane.

    raster: (n, 2) film positions; X: (n, lay.dims) samples (:func:`.layout.all_strategies`).
    Returns pixel (n, m) int64 (-1: no splat), C (n, m, 3) MIS-weighted contributions for
    the m strategies of :func:`strategy_table` and the number of subpath vertices.
    """
    n = raster.shape[0]
    raster = np.ascontiguousarray(raster, dtype=np.float64)
    X = np.ascontiguousarray(X, dtype=np.float64)
    cam, lp = trace_both(ctx, raster, X, lay, np.full(n, max_depth + 1, np.int64),
                         np.full(n, max_depth, np.int64))  # fmt: skip
    own = ctx.camera.pixel_index(raster[:, 0], raster[:, 1])
    s, t = strategy_table(ctx, max_depth)
    S = np.ascontiguousarray(np.broadcast_to(s, (n, s.size)))
    T = np.ascontiguousarray(np.broadcast_to(t, (n, t.size)))
    c = connect(ctx, cam, lp, S, T, X, lay, own)
    return c.pixel, c.L, int(cam.count.sum() + lp.count.sum())


@kernel
def _splat(sums, stats, pixel, C):
    """Deposit C[i, j] at pixel[i, j] for every pixel[i, j] >= 0 (lane order)."""
    for i in range(pixel.shape[0]):
        for j in range(pixel.shape[1]):
            if pixel[i, j] >= 0:
                deposit(sums, stats, pixel[i, j], C[i, j, 0], C[i, j, 1], C[i, j, 2])


def splat(film: Film, pixel: np.ndarray, C: np.ndarray) -> None:
    """Add the (n, m) splats pixel (int64, -1: none), C (n, m, 3) to the film."""
    if pixel.size and pixel.max() >= film.sums.shape[0]:
        raise IndexError("splat outside the film")
    c = np.ascontiguousarray
    _splat(film.sums, film.stats, c(pixel, dtype=np.int64), c(C, dtype=np.float64))


@kernel
def _samples(key, s0, X):
    """Row i of X: the uniforms of sample s0 + i, uniform(key, sample * D + column)."""
    n, D = X.shape
    for i in range(n):
        base = np.uint64(s0 + i) * np.uint64(D)
        for j in range(D):
            X[i, j] = uniform(key, base + np.uint64(j))


def render_samples(ctx: SceneContext, film: Film, sample_begin: int, sample_end: int,
                   rng: np.random.Generator, max_depth: int, batch: int = BATCH
                   ) -> PathStats:  # fmt: skip
    """Samples [begin, end) of the (spp x pixels) index space into film; sample i's
    numbers depend only on the unit's stream key (the first draw of rng) and i."""
    stats = PathStats()
    key = np.uint64(rng.integers(0, 2**63 - 1, dtype=np.int64))
    lay = all_strategies(max_depth)
    cam, n_pix = ctx.camera, ctx.camera.n_pixels
    for b0 in range(sample_begin, sample_end, batch):
        n = min(batch, sample_end - b0)
        X = np.empty((n, lay.dims))
        _samples(key, b0, X)
        pixel = np.arange(b0, b0 + n, dtype=np.int64) % n_pix
        fx, fy = lay.camera + CameraDim.FILM_X, lay.camera + CameraDim.FILM_Y
        raster = np.column_stack([pixel % cam.width + X[:, fx], pixel // cam.width + X[:, fy]])
        pix, C, nv = contributions(ctx, raster, X, lay, max_depth)
        splat(film, pix, C)
        stats.vertices += nv
        stats.samples += n
    return stats

"""Multiplexed MLT (Hachisuka et al. 2014; pbrt-v4's MLTIntegrator).

Each chain keeps a path length (in edges) and, per mutation, picks one (s, t)
strategy from its connection stream; the MIS-weighted contribution is scaled by
the number of strategies it could have picked. Strategies that can never
contribute in the scene (s = 0 without a hittable light) are left out of the
choice, which keeps the estimator unbiased because their MIS terms vanish.
"""

from __future__ import annotations

import numpy as np

from ..frame import LUMINANCE
from .common import SceneContext
from .connect import connect
from .subpath import camera_dims, camera_subpaths, light_dims, light_subpaths


def dims(max_depth: int) -> int:
    return camera_dims(max_depth) + light_dims(max_depth) + 4


def choose_strategy(depth: np.ndarray, u: np.ndarray, s0_dead: bool
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """(s, t, n_strategies) for paths of ``depth`` edges; depth 1 has only (0, 2)."""
    n_all = np.where(depth == 1, 1, depth + 1)
    first = 1 if s0_dead else 0
    n_live = n_all - first
    s = first + np.minimum((u * np.maximum(n_live, 1)).astype(np.int64), np.maximum(n_live - 1, 0))
    s = np.where(depth == 1, 0, s)
    return s, depth + 1 - s, n_live


def contribution(ctx: SceneContext, X: np.ndarray, depth: np.ndarray, max_depth: int
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:  # fmt: skip
    """Contributions of primary samples X (n, dims) for chains of path length depth (n,).

    Returns pixel (n, 1), C (n, 1, 3), I (n,) (luminance of C) and vertices traced.
    """
    Dc, Dl = camera_dims(max_depth), light_dims(max_depth)
    Uc, Ul, Un = X[:, :Dc], X[:, Dc : Dc + Dl], X[:, Dc + Dl :]
    s, t, n_live = choose_strategy(depth, Un[:, 0], not ctx.lights.has_area)
    cam_ = ctx.camera
    raster = np.column_stack([Uc[:, 0] * cam_.width, Uc[:, 1] * cam_.height])
    cam = camera_subpaths(ctx, raster, Uc, t)
    lp = light_subpaths(ctx, Ul, s)
    c = connect(ctx, cam, lp, s, t, Un[:, 1:4])
    C = c.L * np.where(n_live > 0, n_live, 0)[:, None]
    own = cam_.pixel_index(raster[:, 0], raster[:, 1])
    pixel = np.where(t == 1, c.pixel, own)
    I = C @ LUMINANCE
    pixel = np.where(I > 0, pixel, -1)
    return pixel[:, None], C[:, None, :], I, int(cam.count.sum() + lp.count.sum())


def strategy_luminance(ctx: SceneContext, X: np.ndarray, depth: np.ndarray, max_depth: int
                       ) -> np.ndarray:  # fmt: skip
    """(n, max_depth + 1) luminance of each strategy s of a path of ``depth`` edges
    built from X's subpaths (MIS-weighted, not scaled by the number of strategies);
    0 where s is not one of that length's strategies."""
    Dc, Dl = camera_dims(max_depth), light_dims(max_depth)
    Uc, Ul, Un = X[:, :Dc], X[:, Dc : Dc + Dl], X[:, Dc + Dl :]
    s0_dead = not ctx.lights.has_area
    cam_ = ctx.camera
    raster = np.column_stack([Uc[:, 0] * cam_.width, Uc[:, 1] * cam_.height])
    cam = camera_subpaths(ctx, raster, Uc, depth + 1)
    lp = light_subpaths(ctx, Ul, depth)
    lum = np.zeros((X.shape[0], max_depth + 1))
    for s in range(1 if s0_dead else 0, max_depth + 1):
        t = depth + 1 - s
        m = (t >= 1) & ~((s == 1) & (t == 1)) & ((depth > 1) | (s == 0))
        if not np.any(m):
            continue
        c = connect(ctx, cam, lp, np.full(X.shape[0], s), np.where(m, t, 0), Un[:, 1:4])
        lum[:, s] = np.where(m, c.L @ LUMINANCE, 0.0)
    return lum


def bootstrap_contribution(ctx: SceneContext, X: np.ndarray, depth: np.ndarray, max_depth: int
                           ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """(I_chosen, I_all) for bootstrap samples: the chain target of the strategy that
    X picks, and the luminance of all strategies of that path length combined with
    MIS (a BDPT estimate from the same subpaths, with far less variance, for b)."""
    lum = strategy_luminance(ctx, X, depth, max_depth)
    Un0 = X[:, camera_dims(max_depth) + light_dims(max_depth)]
    s_pick, _, n_live = choose_strategy(depth, Un0, not ctx.lights.has_area)
    return lum[np.arange(X.shape[0]), s_pick] * n_live, lum.sum(axis=1)


def redraw_strategy(ctx: SceneContext, X: np.ndarray, depth: np.ndarray, max_depth: int,
                    u: np.ndarray) -> np.ndarray:  # fmt: skip
    """X (n, D) with its strategy coordinate redrawn, strategy s with probability
    lum_s / sum(lum) (u: (n, 2) uniforms).

    Resampling bootstrap subpaths by sum(lum) (I_all) and then s this way gives
    (X, s) the chain's target density, like resampling by the chosen strategy's
    I, but from weights with a much lighter tail (door: effective sample size
    455 instead of 137 of 65,536), so far fewer chains share one start.
    """
    lum = strategy_luminance(ctx, X, depth, max_depth)
    total = lum.sum(axis=1)
    s = np.minimum((np.cumsum(lum, axis=1) <= (u[:, :1] * total[:, None])).sum(axis=1),
                   max_depth)  # fmt: skip
    col = camera_dims(max_depth) + light_dims(max_depth)
    first = 1 if not ctx.lights.has_area else 0
    _, _, n_live = choose_strategy(depth, X[:, col], first == 1)
    k = (s - first).astype(np.float64)
    v = (k + u[:, 1]) / np.maximum(n_live, 1)
    v = np.where(np.floor(v * np.maximum(n_live, 1)) == k, v, (k + 0.5) / np.maximum(n_live, 1))
    out = X.copy()
    out[:, col] = np.where((depth > 1) & (total > 0), v, X[:, col])
    return out

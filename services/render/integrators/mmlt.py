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
from .layout import CameraDim, Layout, one_strategy
from .subpath import Subpaths, trace_both


def dims(max_depth: int) -> int:
    return one_strategy(max_depth).dims


def _subpaths(ctx: SceneContext, X: np.ndarray, lay: Layout, t: np.ndarray, s: np.ndarray
              ) -> tuple[np.ndarray, Subpaths, Subpaths]:  # fmt: skip
    """(raster (n, 2), camera subpaths of t (n,) vertices, light subpaths of s)."""
    film = ctx.camera
    X = np.ascontiguousarray(X, dtype=np.float64)
    raster = np.column_stack([X[:, lay.camera + CameraDim.FILM_X] * film.width,
                              X[:, lay.camera + CameraDim.FILM_Y] * film.height])  # fmt: skip
    c = np.ascontiguousarray
    cam, lp = trace_both(ctx, raster, X, lay, c(t, dtype=np.int64), c(s, dtype=np.int64))
    return raster, cam, lp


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
    lay = one_strategy(max_depth)
    X = np.ascontiguousarray(X, dtype=np.float64)
    s, t, n_live = choose_strategy(depth, X[:, lay.strategy], not ctx.lights.has_area)
    raster, cam, lp = _subpaths(ctx, X, lay, t, s)
    own = ctx.camera.pixel_index(raster[:, 0], raster[:, 1])
    c = connect(ctx, cam, lp, s[:, None], t[:, None], X, lay, own)
    C = c.L[:, 0] * np.where(n_live > 0, n_live, 0)[:, None]
    I = C @ LUMINANCE
    pixel = np.where(I > 0, c.pixel[:, 0], -1)
    return pixel[:, None], C[:, None, :], I, int(cam.count.sum() + lp.count.sum())


def strategy_luminance(ctx: SceneContext, X: np.ndarray, depth: np.ndarray, max_depth: int
                       ) -> np.ndarray:  # fmt: skip
    """(n, max_depth + 1) luminance of each strategy s of a path of ``depth`` edges
    built from X's subpaths (MIS-weighted, not scaled by the number of strategies);
    0 where s is not one of that length's strategies."""
    lay = one_strategy(max_depth)
    X = np.ascontiguousarray(X, dtype=np.float64)
    depth = np.asarray(depth, dtype=np.int64)
    raster, cam, lp = _subpaths(ctx, X, lay, depth + 1, depth)
    s = np.arange(max_depth + 1, dtype=np.int64)[None, :]
    t = depth[:, None] + 1 - s
    live = (t >= 1) & ~((s == 1) & (t == 1)) & ((depth[:, None] > 1) | (s == 0))
    if not ctx.lights.has_area:  # s = 0 cannot contribute: never evaluated
        live[:, 0] = False
    S = np.ascontiguousarray(np.broadcast_to(s, t.shape))
    own = ctx.camera.pixel_index(raster[:, 0], raster[:, 1])
    c = connect(ctx, cam, lp, S, np.where(live, t, 0), X, lay, own)
    return np.where(live, c.L @ LUMINANCE, 0.0)


def bootstrap_contribution(ctx: SceneContext, X: np.ndarray, depth: np.ndarray, max_depth: int
                           ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """(I_chosen, I_all) for bootstrap samples: the chain target of the strategy that
    X picks, and the luminance of all strategies of that path length combined with
    MIS (a BDPT estimate from the same subpaths, with far less variance, for b)."""
    lum = strategy_luminance(ctx, X, depth, max_depth)
    Un0 = X[:, one_strategy(max_depth).strategy]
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
    col = one_strategy(max_depth).strategy
    first = 1 if not ctx.lights.has_area else 0
    _, _, n_live = choose_strategy(depth, X[:, col], first == 1)
    k = (s - first).astype(np.float64)
    v = (k + u[:, 1]) / np.maximum(n_live, 1)
    v = np.where(np.floor(v * np.maximum(n_live, 1)) == k, v, (k + 0.5) / np.maximum(n_live, 1))
    out = X.copy()
    out[:, col] = np.where((depth > 1) & (total > 0), v, X[:, col])
    return out

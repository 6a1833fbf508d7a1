"""Multiplexed MLT (Hachisuka et al. 2014; pbrt-v4's MLTIntegrator).

Each chain keeps a path length (in edges) and, per mutation, picks one (s, t)
strategy from its connection stream; the MIS-weighted contribution is scaled by
the number of strategies it could have picked. Strategies that can never
contribute in the scene (s = 0 without a hittable light) are left out of the
choice, which keeps the estimator unbiased because their MIS terms vanish.
"""

from __future__ import annotations

import numpy as np

from .common import SceneContext
from .connect import connect
from .subpath import camera_dims, camera_subpaths, light_dims, light_subpaths

LUMINANCE = np.array([0.2126, 0.7152, 0.0722])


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


def bootstrap_contribution(ctx: SceneContext, X: np.ndarray, depth: np.ndarray, max_depth: int
                           ) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """(I_chosen, I_all) for bootstrap samples: the chain target of the strategy that
    X picks, and the luminance of all strategies of that path length combined with
    MIS (a BDPT estimate from the same subpaths, with far less variance, for b)."""
    Dc, Dl = camera_dims(max_depth), light_dims(max_depth)
    Uc, Ul, Un = X[:, :Dc], X[:, Dc : Dc + Dl], X[:, Dc + Dl :]
    s0_dead = not ctx.lights.has_area
    s_pick, _, n_live = choose_strategy(depth, Un[:, 0], s0_dead)
    cam_ = ctx.camera
    raster = np.column_stack([Uc[:, 0] * cam_.width, Uc[:, 1] * cam_.height])
    cam = camera_subpaths(ctx, raster, Uc, depth + 1)
    lp = light_subpaths(ctx, Ul, depth)
    I_all = np.zeros(X.shape[0])
    I_pick = np.zeros(X.shape[0])
    for s in range(1 if s0_dead else 0, max_depth + 1):
        t = depth + 1 - s
        m = (t >= 1) & ~((s == 1) & (t == 1)) & ((depth > 1) | (s == 0))
        if not np.any(m):
            continue
        c = connect(ctx, cam, lp, np.full(X.shape[0], s), np.where(m, t, 0), Un[:, 1:4])
        lum = np.where(m, c.L @ LUMINANCE, 0.0)
        I_all += lum
        I_pick = np.where(s_pick == s, lum * n_live, I_pick)
    return I_pick, I_all

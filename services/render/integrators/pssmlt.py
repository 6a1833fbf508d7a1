"""Kelemen et al. 2002: primary-sample-space MLT over bidirectional path tracing.

A state is one primary sample vector for a whole BDPT sample; its contribution is
every (s, t) strategy, combined with MIS, and the scalar target is the luminance
of their sum (including light-tracing splats that land on other pixels).
"""

from __future__ import annotations

import numpy as np

from ..frame import LUMINANCE
from .bdpt import contributions
from .common import SceneContext
from .subpath import camera_dims, light_dims


def dims(max_depth: int) -> int:
    return camera_dims(max_depth) + light_dims(max_depth) + 3 * (max_depth + 1)


def contribution(ctx: SceneContext, X: np.ndarray, depth: np.ndarray | None, max_depth: int
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:  # fmt: skip
    """pixel (n, m), C (n, m, 3), I (n,) and vertices for primary samples X (n, dims)."""
    Dc, Dl = camera_dims(max_depth), light_dims(max_depth)
    Uc, Ul, Un = X[:, :Dc], X[:, Dc : Dc + Dl], X[:, Dc + Dl :]
    cam = ctx.camera
    raster = np.column_stack([Uc[:, 0] * cam.width, Uc[:, 1] * cam.height])
    pixel, C, verts = contributions(ctx, raster, Uc, Ul, Un, max_depth)
    I = (C @ LUMINANCE).sum(axis=1)
    return pixel, C, I, verts

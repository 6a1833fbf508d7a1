"""Kelemen et al. 2002: primary-sample-space MLT over bidirectional path tracing.

A state is one primary sample vector for a whole BDPT sample (the layout
:func:`.layout.all_strategies`); its contribution is every (s, t) strategy, combined
with MIS, and the scalar target is the luminance of their sum (including
light-tracing splats that land on other pixels).
"""

from __future__ import annotations

import numpy as np

from ..frame import LUMINANCE
from .bdpt import contributions
from .common import SceneContext
from .layout import CameraDim, all_strategies


def dims(max_depth: int) -> int:
    return all_strategies(max_depth).dims


def contribution(ctx: SceneContext, X: np.ndarray, depth: np.ndarray | None, max_depth: int
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:  # fmt: skip
    """pixel (n, m), C (n, m, 3), I (n,) and vertices for primary samples X (n, dims)."""
    lay = all_strategies(max_depth)
    cam = ctx.camera
    raster = np.column_stack([X[:, lay.camera + CameraDim.FILM_X] * cam.width,
                              X[:, lay.camera + CameraDim.FILM_Y] * cam.height])  # fmt: skip
    pixel, C, verts = contributions(ctx, raster, X, lay, max_depth)
    I = (C @ LUMINANCE).sum(axis=1)
    return pixel, C, I, verts

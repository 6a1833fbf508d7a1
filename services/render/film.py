"""A float64 RGB film with a one-pixel box filter and non-finite rejection."""

from __future__ import annotations

import math

import numpy as np

from .jit import kernel, lane

# Film.stats slots
SPLATS = 0
NONFINITE = 1


@lane
def deposit(sums, stats, pixel, r, g, b):
    """Add one splat to ``sums`` ((H*W, 3) float64) unless a component is NaN or Inf,
    which is counted in ``stats[NONFINITE]`` and dropped whole."""
    if not (math.isfinite(r) and math.isfinite(g) and math.isfinite(b)):
        stats[NONFINITE] += 1
        return
    sums[pixel, 0] += r
    sums[pixel, 1] += g
    sums[pixel, 2] += b
    stats[SPLATS] += 1


@kernel
def _add(sums, stats, pixel, value, active):
    for i in range(pixel.shape[0]):
        if active[i]:
            deposit(sums, stats, pixel[i], value[i, 0], value[i, 1], value[i, 2])


class Film:
    """Accumulates weighted RGB splats into ``(height, width, 3)`` float64 sums.

    Any splat with a NaN or Inf component is rejected whole and counted in
    :attr:`nonfinite`; nothing non-finite ever reaches the sums. Splats are added in
    the order given, so a film is a pure function of its splat sequence.
    Kernels write into :attr:`sums` and :attr:`stats` directly through :func:`deposit`.
    """

    def __init__(self, width: int, height: int) -> None:
        self.width = width
        self.height = height
        self.sums = np.zeros((width * height, 3), dtype=np.float64)
        self.stats = np.zeros(2, dtype=np.int64)

    @property
    def nonfinite(self) -> int:
        return int(self.stats[NONFINITE])

    @property
    def splats(self) -> int:
        return int(self.stats[SPLATS])

    def add(self, pixel: np.ndarray, value: np.ndarray, active: np.ndarray | None = None) -> None:
        """pixel: (n,) int64 linear index; value: (n, 3) float64; active: (n,) bool."""
        pixel = np.ascontiguousarray(pixel, dtype=np.int64)
        n = pixel.shape[0]
        if n and (pixel.min() < 0 or pixel.max() >= self.sums.shape[0]):
            raise IndexError(f"pixel index outside the {self.width}x{self.height} film")
        value = np.ascontiguousarray(value, dtype=np.float64).reshape(n, 3)
        act = np.ones(n, bool) if active is None else np.ascontiguousarray(active, dtype=bool)
        _add(self.sums, self.stats, pixel, value, act)

    @property
    def data(self) -> np.ndarray:
        """(height, width, 3) float64 sums."""
        return self.sums.reshape(self.height, self.width, 3).copy()

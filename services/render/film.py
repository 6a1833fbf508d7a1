"""A float64 RGB film with a one-pixel box filter and non-finite rejection."""

from __future__ import annotations

import numpy as np


class Film:
    """Accumulates weighted RGB splats into ``(height, width, 3)`` float64 sums.

    Any splat with a NaN or Inf component is rejected whole and counted in
    :attr:`nonfinite`; nothing non-finite ever reaches :attr:`data`.
    """

    def __init__(self, width: int, height: int) -> None:
        self.width = width
        self.height = height
        self._sum = np.zeros((3, width * height), dtype=np.float64)
        self.nonfinite = 0
        self.splats = 0

    def add(self, pixel: np.ndarray, value: np.ndarray, active: np.ndarray | None = None) -> None:
        """pixel: (n,) int64 linear index; value: (n, 3) float64; active: (n,) bool."""
        ok = np.isfinite(value).all(axis=1)
        if active is not None:
            self.nonfinite += int(np.count_nonzero(active & ~ok))
            ok &= active
        else:
            self.nonfinite += int(np.count_nonzero(~ok))
        if not np.any(ok):
            return
        pix = pixel[ok]
        val = value[ok]
        self.splats += int(pix.shape[0])
        n = self.width * self.height
        for c in range(3):
            self._sum[c] += np.bincount(pix, weights=val[:, c], minlength=n)

    @property
    def data(self) -> np.ndarray:
        """(height, width, 3) float64 sums."""
        return self._sum.T.reshape(self.height, self.width, 3).copy()

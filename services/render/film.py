"""A float64 RGB film with a one-pixel box filter and non-finite rejection."""

from __future__ import annotations

import numpy as np

FLUSH_SPLATS = 1 << 20


class Film:
    """Accumulates weighted RGB splats into ``(height, width, 3)`` float64 sums.

    Any splat with a NaN or Inf component is rejected whole and counted in
    :attr:`nonfinite`; nothing non-finite ever reaches the sums. Splats are
    buffered and binned in batches of about FLUSH_SPLATS, because a bincount
    costs time proportional to the film size however few splats it gets (the
    flush points depend only on the splat sequence, so results stay reproducible).
    """

    def __init__(self, width: int, height: int) -> None:
        self.width = width
        self.height = height
        self._sum = np.zeros((3, width * height), dtype=np.float64)
        self._pending: list[tuple[np.ndarray, np.ndarray]] = []
        self._pending_count = 0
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
        self._pending.append((pixel[ok], value[ok]))
        self._pending_count += int(np.count_nonzero(ok))
        if self._pending_count >= FLUSH_SPLATS:
            self.flush()

    def flush(self) -> None:
        if not self._pending:
            return
        pix = np.concatenate([p for p, _ in self._pending])
        val = np.concatenate([v for _, v in self._pending])
        self._pending.clear()
        self._pending_count = 0
        self.splats += int(pix.shape[0])
        n = self.width * self.height
        for c in range(3):
            self._sum[c] += np.bincount(pix, weights=val[:, c], minlength=n)

    @property
    def data(self) -> np.ndarray:
        """(height, width, 3) float64 sums."""
        self.flush()
        return self._sum.T.reshape(self.height, self.width, 3).copy()

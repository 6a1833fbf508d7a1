"""Counter-based random streams for one lane: ``uniform(key, pos)`` is SplitMix64's
finalizer of ``key + (pos + 1) * GOLDEN``, the same numbers as
:func:`~mltfarm.services.render.integrators.pss.uniforms` gives for column ``pos``.

A sample's numbers depend only on its stream key and its position, never on which
batch, task or worker draws them: that is what keeps renders bitwise equal however a
job is split.
"""

from __future__ import annotations

import numpy as np

from .jit import lane

GOLDEN = np.uint64(0x9E3779B97F4A7C15)
M1 = np.uint64(0xBF58476D1CE4E5B9)
M2 = np.uint64(0x94D049BB133111EB)
S30, S27, S31, S11 = np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(11)
ONE = np.uint64(1)
INV_2_53 = 1.0 / 9007199254740992.0


@lane
def mix64(x):
    """SplitMix64's finalizer on one uint64 (all operands stay uint64: numba would
    promote a mixed int64/uint64 expression to float64)."""
    x = (x ^ (x >> S30)) * M1
    x = (x ^ (x >> S27)) * M2
    return x ^ (x >> S31)


@lane
def uniform(key, pos):
    """A float64 uniform in [0, 1) at position ``pos`` (uint64) of stream ``key``."""
    x = mix64(key + (pos + ONE) * GOLDEN)
    return float(x >> S11) * INV_2_53

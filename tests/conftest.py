"""Session-wide test setup."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session", autouse=True)
def render_kernels_ready():
    """Compile (cold cache) or load the render kernels once, before the first test.

    Tests start farms whose worker processes load the kernels from the shared cache
    before they claim work; without this, whichever test came first would also time
    numba's compiler (40-90 s of CPU on 2 cores) against its own deadlines.
    """
    from mltfarm.services.render import kernel

    print(f"\n{kernel.warm_up().describe()}")

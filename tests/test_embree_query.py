"""Embree's packet queries (embree_query) give embreex's one-ray answers, bit for bit.

The renderer traces with rtcIntersectK/rtcOccludedK from a kernel; embreex's scene.run
(rtcIntersect1 per ray) is the reference. Rays start inside and outside the scenes, in
all directions, with counts that leave a partial last packet.
"""

from __future__ import annotations

import numpy as np
import pytest
from mltfarm.services.render import kernel
from mltfarm.services.render.accel import Accel


def _rays(scene, n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    lo, hi = scene.vertices.min(axis=0), scene.vertices.max(axis=0)
    span = hi - lo
    o = lo - 0.2 * span + rng.random((n, 3)) * 1.4 * span
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    tmax = rng.random(n) * 2.0 * float(np.linalg.norm(span))
    return o.astype(np.float32), d.astype(np.float32), tmax.astype(np.float32)


@pytest.fixture(scope="module", params=["cornell", "door"])
def accel(request: pytest.FixtureRequest) -> Accel:
    return Accel(kernel.load_job_scene(request.param))


@pytest.mark.parametrize("n", [0, 1, 17, 4099])
def test_packets_equal_embreex(accel: Accel, n: int) -> None:
    assert accel._packets is not None, "no packet queries: the renderer fell back to embreex"
    o, d, tmax = _rays(accel.scene, n, seed=n)
    prim, u, v = np.empty(n, np.int32), np.empty(n, np.float32), np.empty(n, np.float32)
    accel.intersect_rays(o, d, None, prim, u, v)
    visible = np.empty(n, bool)
    accel.occluded_rays(o, d, tmax, visible)
    if n == 0:
        return
    ref = accel._embree.run(o, d, output=True)
    np.testing.assert_array_equal(prim, ref["primID"])
    hit = prim >= 0
    assert n < 1000 or hit.mean() > 0.3  # the rays do reach the geometry
    np.testing.assert_array_equal(u[hit], ref["u"][hit])
    np.testing.assert_array_equal(v[hit], ref["v"][hit])
    occ = np.asarray(accel._embree.run(o, d, dists=tmax.copy(), query="OCCLUDED"))
    np.testing.assert_array_equal(visible, occ != 0)
    assert n < 1000 or 0.0 < visible.mean() < 1.0


def test_intersect_tmax_and_fallback(accel: Accel) -> None:
    """A tmax cuts hits off as embreex's dists do, and the embreex fallback (no proven
    handle) answers the same as the packets."""
    n = 1000
    o, d, tmax = _rays(accel.scene, n, seed=5)
    out = []
    packets = accel._packets
    try:
        for p in (packets, None):
            accel._packets = p
            prim, u, v = np.empty(n, np.int32), np.empty(n, np.float32), np.empty(n, np.float32)
            accel.intersect_rays(o, d, tmax, prim, u, v)
            out.append(prim)
    finally:
        accel._packets = packets
    ref = accel._embree.run(o, d, dists=tmax.copy(), output=True)
    np.testing.assert_array_equal(out[0], ref["primID"])
    np.testing.assert_array_equal(out[1], ref["primID"])
    full = accel._embree.run(o, d, output=True)["primID"]
    assert ((out[0] < 0) & (full >= 0)).any()  # some hits lie beyond tmax

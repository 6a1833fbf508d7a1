"""Bitwise determinism of renders across unit orders and processes (issue 2).

A farm runs a job's units on many workers in any order and merges the unit films in
canonical unit order. The image must not depend on that: the same scene and seed give
bitwise-identical float32 images whether the units ran in order, shuffled, or in two
fresh processes (``spawn``: nothing shared with this one, not even caches).
"""

from __future__ import annotations

import multiprocessing as mp
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import pytest
from reference_tools import n_units, render, render_bytes_job

SCENE = "cornell"
W = H = 32
CASES = {"pt": (64, None), "bdpt": (32, 3)}  # (spp, max_depth): 4 and 2 units of 16384


def bits(img: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(img, dtype=np.float32).view(np.uint32)


@pytest.mark.parametrize("integrator", list(CASES))
def test_unit_order_does_not_change_the_image(integrator):
    from mltfarm.services.render import kernel

    spp, depth = CASES[integrator]
    scene = kernel.load_job_scene(SCENE)
    n = n_units(scene, integrator, spp, W, H)
    assert n >= 2, "the test needs several units"
    kw = dict(width=W, height=H, max_depth=depth)
    ref = render(scene, integrator, spp, 7, **kw)
    assert ref.dtype == np.float32 and np.isfinite(ref).all() and ref.max() > 0
    order = [int(u) for u in np.random.default_rng(0).permutation(n)]
    if order == sorted(order):
        order = order[::-1]
    np.testing.assert_array_equal(bits(render(scene, integrator, spp, 7, order=order, **kw)),
                                  bits(ref))  # fmt: skip
    if integrator == "pt":  # the seed matters (the test would be vacuous otherwise)
        assert not np.array_equal(bits(render(scene, integrator, spp, 8, **kw)), bits(ref))


def test_separate_processes_give_identical_bits():
    from mltfarm.services.render import kernel

    scene = kernel.load_job_scene(SCENE)
    ctx = mp.get_context("spawn")
    # two single-worker pools: two fresh processes; the second runs units in reverse
    pools = [ProcessPoolExecutor(max_workers=1, mp_context=ctx) for _ in range(2)]
    try:
        futures = {}
        for integrator, (spp, depth) in CASES.items():
            n = n_units(scene, integrator, spp, W, H)
            for k, pool in enumerate(pools):
                order = list(range(n))[:: (1, -1)[k]]
                job = (SCENE, integrator, spp, 7, W, H, depth, order)
                futures[integrator, k] = pool.submit(render_bytes_job, job)
        for integrator, (spp, depth) in CASES.items():
            local = bits(render(scene, integrator, spp, 7, width=W, height=H, max_depth=depth))
            for k in range(2):
                img = np.frombuffer(futures[integrator, k].result(), np.uint32).reshape(H, W, 3)
                np.testing.assert_array_equal(img, local, err_msg=f"{integrator} process {k}")
    finally:
        for pool in pools:
            pool.shutdown()

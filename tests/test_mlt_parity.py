"""Veach's mlt gets what pssmlt and mmlt have had (issue 17, item 5): injected NaN/Inf
proposals are rejected, counted and kept off the film (tests/test_numerics.py for the
others), and a job run as units in any order and on two worker processes gives a
bitwise identical image (tests/test_mlt.py for the others).

mlt's state is a path, not a point of primary sample space, so the seam is the path
measurement: ``mlt.measure`` (f~, pixel, densities of a batch of paths) is wrapped, and
from its second call of a run on (the first measures the start paths) a fixed eighth of
the proposals that measured a positive contribution get a non-finite f~ channel.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp

import mlt_helpers as mh
import numpy as np
import pytest
from mltfarm.services.render import integrators, kernel
from mltfarm.services.render.integrators import mlt

TINY = dict(width=16, height=16, max_depth=3)


class MeasureInjector:
    def __init__(self, fn, kind: str):
        self.fn, self.kind = fn, kind
        self.calls = self.injected = 0

    def __call__(self, ctx, P, *a, **kw):
        m = self.fn(ctx, P, *a, **kw)
        self.calls += 1
        if self.calls == 1:  # the start paths
            return m
        rows = np.arange(m.F.shape[0])
        hit = (m.lum > 0) & ((rows + self.calls) % 8 == 0)
        if self.kind == "zero":
            m.F[hit] = 0.0
        else:
            bad = {"nan": np.nan, "inf": np.inf}
            mixed = np.where(rows % 2 == 0, np.nan, np.inf)
            val = mixed if self.kind == "mixed" else np.full(rows.size, bad[self.kind])
            m.F[hit, 0] = val[hit]
        self.injected += int(np.count_nonzero(hit))
        return m


def run_injected(monkeypatch, kind: str):
    cs = mh.scene("cornell")
    s = kernel.RenderSettings(integrator="mlt", mpp=8, chains=512, bootstrap=8192, seed=3, **TINY)
    pl = kernel.plan(cs, s)
    assert pl.n_units == 1
    norm = kernel.finish_bootstrap(cs, s, [kernel.run_bootstrap(cs, s, a, b)
                                           for a, b in pl.bootstrap_ranges])  # fmt: skip
    clean = kernel.run_unit(cs, s, 0, norm)
    with monkeypatch.context() as m:
        inj = MeasureInjector(mlt.measure, kind)
        m.setattr(mlt, "measure", inj)
        res = kernel.run_unit(cs, s, 0, norm)
    img, meta = kernel.assemble(cs, s, res, norm, 1)
    return res, img, meta, inj, clean


# Found by this test: mlt's ratio_of requires my.lum > 0, and NaN > 0 is False, so a NaN
# proposal was filed as a failed mutation and never counted in "nonfinite"; run_chains
# now counts non-finite measures before ratio_of can hide them.
@pytest.mark.parametrize("kind", ["inf", "nan", "mixed"])
def test_mlt_injected_nonfinite_proposals_are_counted_and_rejected(monkeypatch, kind):
    res, img, meta, inj, clean = run_injected(monkeypatch, kind)
    c = res.counts
    print(f"\nmlt/{kind}: injected {inj.injected}, counted {c['nonfinite']:.0f}, "
          f"of {c['mutations']:.0f} mutations; accepted {c['accepted']:.0f} "
          f"(clean {clean.counts['accepted']:.0f})")  # fmt: skip
    assert inj.injected > 0.03 * c["mutations"]
    # the film and image stay finite whatever was injected, and it was rejected
    assert np.all(np.isfinite(res.film)) and np.all(np.isfinite(img)) and img.max() > 0
    assert c["accepted"] < clean.counts["accepted"]
    # every injected proposal is counted exactly once (a proposal whose mutation failed
    # for another reason is never measured as positive, so it is not among them)
    assert c["nonfinite"] == inj.injected, (c["nonfinite"], inj.injected)
    assert meta["nonfinite_rejected"] == inj.injected


def test_mlt_zero_contribution_proposals_are_rejected_cleanly(monkeypatch):
    res, img, meta, inj, clean = run_injected(monkeypatch, "zero")
    c = res.counts
    assert inj.injected > 0.03 * c["mutations"]
    assert c["nonfinite"] == 0 and meta["nonfinite_rejected"] == 0
    assert np.all(np.isfinite(res.film)) and np.all(np.isfinite(img))
    assert c["accepted"] <= clean.counts["accepted"] - inj.injected // 2


# -- determinism across processes and unit orders ------------------------------------------
def test_mlt_units_in_any_order_and_in_two_processes_give_a_bitwise_identical_image():
    """mlt with separate_direct on cornell: chain units and direct (path tracer) units,
    bootstrap in parts, run in a shuffled order in this process and on two spawned
    worker processes as bytes: film, image and metadata bitwise equal."""
    cs = mh.scene("cornell")
    chains = 3 * integrators.get("mlt").traits.chains_per_unit + 100
    s = kernel.RenderSettings(integrator="mlt", chains=chains, width=32, height=32, max_depth=4,
                              mpp=6, bootstrap=2 * 4096 + 100, seed=7,
                              options={"separate_direct": True, "direct_spp": 2})  # fmt: skip
    pl = kernel.plan(cs, s)
    assert pl.n_units >= 5 and len(pl.bootstrap_ranges) >= 3
    canonical = mh.run_pipeline(cs, s)
    assert canonical.counts["direct_samples"] > 0 and canonical.counts["mutations"] > 0
    order = [2, 0, *range(3, pl.n_units), 1]
    by_unit = {u: kernel.run_unit(cs, s, u, canonical.norm) for u in order}
    shuffled = kernel.merge_films([by_unit[u] for u in range(pl.n_units)])
    assert shuffled.film.tobytes() == canonical.film.tobytes()
    with cf.ProcessPoolExecutor(max_workers=2, mp_context=mp.get_context("spawn")) as pool:
        norm, tot, img, meta = mh.farm_render(pool, "cornell", s, pl)
    assert norm.b == canonical.norm.b
    assert norm.chain_start.tobytes() == canonical.norm.chain_start.tobytes()
    assert tot.film.tobytes() == canonical.film.tobytes()
    assert img.tobytes() == canonical.img.tobytes() and meta == canonical.meta
    print(f"\nmlt image mean {canonical.img.mean():.6g}: bitwise equal across orders/processes")

"""Time budgets (issue 13, item 5): a unit stops at its job's deadline and reports the
work it did, which is what the image is normalized by.

* pt/bdpt units stop between whole passes over the pixels, so a cut unit is exactly a
  render with fewer samples per pixel (bitwise, for the first pass);
* chains stop between lockstep mutations, so a cut unit is exactly its chains run for
  fewer mutations (bitwise);
* a unit other than the first that starts after the deadline does nothing; the first
  always does one pass or mutation, so a job always has an image;
* ``for_time_budget`` plans more work than fits, so the deadline ends the render;
* separate direct-lighting units are dispatched before the chains;
* a chain unit takes its fair share of the time left (one round of the farm's running
  units), so a farm with fewer slots than chain units still runs every chain.

No test here measures wall time (the benchmark ``python -m mltfarm.bench_farm budget``
does); the budgets are either over already or far away.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest
from mltfarm.services.render import kernel
from mltfarm.services.render.job import Budget

OVER = Budget(start=0.0, deadline=1.0)  # ended in 1970
FAR = Budget(start=0.0, deadline=time.time() + 10 * 86400.0)


def _settings(integrator: str, **kw) -> kernel.RenderSettings:
    base = {"width": 24, "height": 16, "seed": 3, "time_budget": 30.0}
    return kernel.RenderSettings(integrator=integrator, **(base | kw))


def _open(scene, integrator: str) -> kernel.RenderSettings:
    """Open-ended chain settings whose bootstrap the farm cut at its first range."""
    s = kernel.for_time_budget(scene, _settings(integrator))
    return dataclasses.replace(s, bootstrap=8192)


def _norm(scene, s):
    pl = kernel.plan(scene, s)
    parts = [kernel.run_bootstrap(scene, s, a, b) for a, b in pl.bootstrap_ranges]
    return kernel.finish_bootstrap(scene, s, parts)


@pytest.mark.parametrize("integrator", ["pt", "bdpt"])
def test_a_cut_sampled_unit_is_a_render_with_fewer_passes(integrator):
    scene = kernel.load_job_scene("cornell")
    s = kernel.for_time_budget(scene, _settings(integrator))
    n_pix = 24 * 16
    assert s.spp * n_pix > 100 * kernel.plan(scene, s).n_units  # far more than fits
    cut = kernel.run_unit(scene, s, 0, None, OVER)
    assert cut.counts["samples"] == n_pix  # unit 0: its first pass, whole, and no more
    # the same as a 1-spp render: the same stream, one sample per pixel
    one = kernel.run_unit(scene, dataclasses.replace(s, spp=1, time_budget=None), 0, None)
    assert one.counts["samples"] == n_pix
    np.testing.assert_array_equal(cut.film, one.film)
    late = kernel.run_unit(scene, s, 1, None, OVER)
    assert late.counts["samples"] == 0 and not late.film.any()


def test_a_sampled_unit_with_time_left_does_whole_passes():
    scene = kernel.load_job_scene("cornell")
    s = dataclasses.replace(_settings("pt"), spp=3)  # units of whole passes: 3 in one unit
    assert kernel.plan(scene, s).n_units == 1
    r = kernel.run_unit(scene, s, 0, None, FAR)
    assert r.counts["samples"] == 3 * 24 * 16
    ref = kernel.run_unit(scene, dataclasses.replace(s, time_budget=None), 0, None)
    img, meta = kernel.assemble(scene, s, r, None, 1)
    ref_img, _ = kernel.assemble(scene, s, ref, None, 1)
    # pass by pass is another order of the same kind of samples: same mean, within noise
    se = ref_img.std() / np.sqrt(ref_img.size)
    assert abs(img.mean() - ref_img.mean()) < 6 * se + 1e-12
    assert meta["samples"] == 3 * 24 * 16


@pytest.mark.parametrize("integrator", ["pssmlt", "mmlt", "mlt"])
def test_a_cut_chain_unit_is_its_chains_for_fewer_mutations(integrator):
    scene = kernel.load_job_scene("cornell")
    s = _open(scene, integrator)
    norm = _norm(scene, s)
    cut = kernel.run_unit(scene, s, 0, norm, OVER)
    chains = min(s.n_chains, kernel.integrators.traits(s).chains_per_unit)
    assert cut.counts["mutations"] == chains  # one lockstep mutation per chain
    # the same chains run for exactly one mutation each, without a budget
    one = dataclasses.replace(s, mpp=s.n_chains / (24 * 16), time_budget=None)
    ref = kernel.run_unit(scene, one, 0, norm)
    assert ref.counts["mutations"] == chains
    np.testing.assert_array_equal(cut.film, ref.film)
    late = kernel.run_unit(scene, s, 1, norm, OVER)
    assert late.counts["mutations"] == 0 and not np.asarray(late.film).any()
    img, meta = kernel.assemble(scene, s, kernel.merge_films([cut, late]), norm, 2)
    assert np.isfinite(img).all() and img.mean() > 0 and meta["mutations"] == chains


def test_open_ended_chains_are_one_unit_per_slot_and_fill_a_large_farm():
    scene = kernel.load_job_scene("cornell")
    for name in ("pssmlt", "mmlt", "mlt"):
        base = _settings(name)
        small = kernel.for_time_budget(scene, base, slots=2)
        assert small.n_chains == base.n_chains, name  # the default chains: 2 units
        assert kernel.plan(scene, small).n_units == 2, name
        large = kernel.for_time_budget(scene, base, slots=48)
        assert kernel.plan(scene, large).n_units == 48, name
        for s in (small, large):
            assert s.open_slots in (2, 48)
            assert np.ceil(s.mpp * 24 * 16 / s.n_chains) > 1e4, name  # mutations per chain
    # without a farm (mltfarm bench's auto, which fits the chosen settings to its time
    # by a probe) the bootstrap stays as given: nothing would cut it
    probe = kernel.integrators.get("mmlt").for_time_budget(scene, _settings("mmlt"))
    assert probe.bootstrap == _settings("mmlt").bootstrap
    assert kernel.plan(scene, probe).bootstrap_window == 0.0
    # pt's open plan does not depend on the farm's size
    pt = kernel.for_time_budget(scene, _settings("pt"), slots=48)
    assert (
        kernel.plan(scene, pt).n_units
        == kernel.plan(scene, kernel.for_time_budget(scene, _settings("pt"), slots=1)).n_units
    )


def test_a_benchs_kernel_overrides_reach_the_plan():
    """``bench_farm budget --set``: a setting users may not give (the chain width) goes
    into the kernel settings before the open plan is made, and the plan follows it."""
    from mltfarm.services.jobs import RenderParams
    from mltfarm.services.settings import FarmSettings

    from mltfarm.local import prepare

    p = RenderParams(integrator="mmlt", time_budget=30.0, width=24, height=16, seed=1)
    _, plain, plain_plan = prepare(kernel, "cornell", p, FarmSettings(), workers=2)
    _, wide, wide_plan = prepare(kernel, "cornell", p, FarmSettings(), workers=2,
                                 overrides={"options": {"chains_per_unit": 4096}})  # fmt: skip
    assert wide.options["chains_per_unit"] == 4096 and "chains_per_unit" not in plain.options
    cpu = kernel.integrators.get("mmlt").traits.chains_per_unit
    assert (plain.n_chains, wide.n_chains) == (2 * cpu, 2 * 4096)  # one unit per slot
    assert plain_plan.n_units == wide_plan.n_units == 2


def test_an_open_unit_takes_one_round_of_the_time_left():
    b = Budget(start=0.0, deadline=100.0, slot_share=2 / 32)
    assert b.for_open_unit(now=36.0) == Budget(0.0, 36.0 + 64.0 / 16)  # its share, taken
    assert b.for_open_unit(now=120.0).deadline == 100.0  # past the deadline: none left
    assert Budget(0.0, 100.0).for_open_unit(now=36.0).deadline == 100.0  # nothing waits
    assert Budget(0.0, 100.0, 7.0).for_open_unit(now=36.0).deadline == 100.0


@pytest.mark.parametrize("integrator", ["pssmlt", "mlt"])
def test_a_chain_unit_stops_at_its_share_not_at_the_jobs_deadline(integrator):
    scene = kernel.load_job_scene("cornell")
    s = _open(scene, integrator)
    norm = _norm(scene, s)
    none_left = dataclasses.replace(FAR, slot_share=0.0)  # the deadline is days away
    first = kernel.run_unit(scene, s, 0, norm, none_left)
    chains = min(s.n_chains, kernel.integrators.traits(s).chains_per_unit)
    assert first.counts["mutations"] == chains  # unit 0 still makes its first mutation
    late = kernel.run_unit(scene, s, 1, norm, none_left)
    assert late.counts["mutations"] == 0


def test_an_open_bootstrap_is_normalized_from_the_prefix_the_farm_reached():
    scene = kernel.load_job_scene("cornell")
    s = kernel.for_time_budget(scene, _settings("mmlt"), slots=2)
    pl = kernel.plan(scene, s)
    assert s.bootstrap >= 1 << 24 and pl.bootstrap_window == 0.1
    (a0, b0), (a1, b1), (a2, b2) = pl.bootstrap_ranges[:3]
    parts = [kernel.run_bootstrap(scene, s, a, b) for a, b in ((a0, b0), (a1, b1))]
    norm = kernel.finish_bootstrap(scene, s, parts)
    # the same as a fixed render with that many bootstrap samples: a sample is a
    # function of its index, however the ranges were cut
    fixed = dataclasses.replace(s, open_slots=0, time_budget=None, bootstrap=b1)
    ref = _norm(scene, fixed)
    assert norm.b == ref.b and norm.b_n.sum() == b1
    np.testing.assert_array_equal(norm.chain_start, ref.chain_start)
    np.testing.assert_array_equal(norm.chain_gain, ref.chain_gain)
    gap = [parts[0], kernel.run_bootstrap(scene, s, a2, b2)]
    with pytest.raises(ValueError, match="do not tile"):
        kernel.finish_bootstrap(scene, s, gap)
    with pytest.raises(ValueError, match="expected"):  # a fixed bootstrap needs every part
        kernel.finish_bootstrap(scene, dataclasses.replace(s, open_slots=0), parts)


def test_direct_light_units_are_dispatched_before_the_chains():
    scene = kernel.load_job_scene("door")  # a small lamp: separate direct lighting is on
    s = _settings("mmlt", options={"separate_direct": True, "direct_spp": 2000})
    pl = kernel.plan(scene, s)
    n_chain = int(np.ceil(s.n_chains / kernel.integrators.traits(s).chains_per_unit))
    assert pl.order is not None and sorted(pl.order) == list(range(pl.n_units))
    assert pl.order[: pl.n_units - n_chain] == list(range(n_chain, pl.n_units))
    # and each direct unit is whole passes over the pixels (a cut leaves no pixel short)
    for cost in pl.unit_cost[n_chain:-1]:
        assert cost % (24 * 16) == 0


def test_the_farm_enqueues_units_in_the_plans_order():
    from mltfarm.services.jobs import JobState, RenderParams, make_job
    from mltfarm.services.queue.memory import MemoryBackend
    from mltfarm.services.scheduler import Scheduler
    from mltfarm.services.settings import FarmSettings

    scene = kernel.load_job_scene("cornell")
    s = _settings("pt", time_budget=None)
    pl = kernel.Plan([], 4, [1.0] * 4, order=[2, 0, 3, 1])
    job, rec = make_job(scene, s, pl, RenderParams(), 5, "cornell")
    b = MemoryBackend()
    b.create_job(job, rec)
    Scheduler(b, FarmSettings()).tick()
    assert b.get_job(job.id).state == JobState.RENDERING
    got = [b.claim("w", f"w/{i}", True).tid for i in range(4)]
    assert got == ["u2", "u0", "u3", "u1"]


def test_a_stalled_probe_run_never_plans_hours_of_mutations(monkeypatch):
    """The MLT probe times chains for 2 and k mutations and takes the difference. A stall
    in the short run (once: a kernel's first load) left ~0 to divide by, and a unit got
    403M mutations at 16x16. A scripted clock replays that stall exactly."""
    from mltfarm.services.render.integrators import mlt_common

    scene = kernel.load_job_scene("cornell")
    s = _settings("mmlt", bootstrap=2048, chains=64)
    ctx = kernel.context(scene, s)
    clock = [0.0]
    runs: list[int] = []
    real = mlt_common.run_chains

    def scripted(ctx, s, chains, start, depth, k, *rest):
        real(ctx, s, chains, start, depth, k, *rest)
        runs.append(k)
        # 1 s per mutation, and the timed 2-mutation run stalls for almost the long one
        clock[0] += k + (40.0 if len(runs) == 2 else 0.0)

    monkeypatch.setattr(mlt_common, "run_chains", scripted)
    monkeypatch.setattr(time, "perf_counter", lambda: clock[0])
    rate, _ = mlt_common.probe_rates(ctx, s, seconds=10.0)
    assert runs[:2] == [2, 2] and len(runs) == 3  # a warm-up, then the two timed runs
    n = min(mlt_common.chains_per_unit(s), s.chains)
    # 1 mutation per second per chain is the truth; the stalled difference said 100x that
    assert n / 2 <= rate <= n * 1.01, (rate, runs)

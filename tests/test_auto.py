"""``--integrator auto`` (issue 18): the pilot's choice is a pure function of the job, it
prunes what the scene cannot use, and on scenes built so that one candidate is clearly
best, it picks that one."""

from __future__ import annotations

import dataclasses
import json
import math
import random

import numpy as np
import pytest
from mltfarm.services.jobs import RenderParams
from mltfarm.services.render import analysis, imageio, kernel, pilot
from mltfarm.services.render.integrators import mlt_common
from mltfarm.services.render.scene.compile import compile_scene
from mltfarm.services.render.scene.model import SceneDescription

from mltfarm.local import render_local, summary_line

ci = pytest.mark.ci

# A diffuse floor lit by a diffuse emitter that fills the half of the sky behind the
# camera: one bounce, a large light, nothing for light paths or chains to find.
BIGSKY = {
    "name": "bigsky", "film": {"width": 64, "height": 48}, "max_depth": 6,
    "materials": {"white": {"type": "diffuse"}},
    "shapes": [
        {"type": "rectangle", "material": "white",
         "to_world": [[4, 0, 0, 0], [0, 4, 0, 0], [0, 0, -1, 3], [0, 0, 0, 1]]},
        {"type": "rectangle", "material": "white", "emission": [1, 1, 1],
         "to_world": [[10, 0, 0, 0], [0, 10, 0, 0], [0, 0, 1, -0.5], [0, 0, 0, 1]]},
    ],
}  # fmt: skip


def _scene(name: str):
    if name == "bigsky":
        return compile_scene(SceneDescription.model_validate(BIGSKY))
    return kernel.load_job_scene(name)


def _pilot(scene, **kw):
    s = kernel.RenderSettings(integrator=kernel.AUTO, **kw)
    parts = [kernel.run_pilot(scene, s, j) for j in range(kernel.plan(scene, s).pilot)]
    return s, parts


def _analysis(scene, s):
    return analysis.of(kernel.context(scene, s))


def test_the_pilot_runs_every_candidate_the_analysis_leaves():
    egg = kernel.load_job_scene("egg")  # a spot light through glass: pt cannot see it
    s = kernel.RenderSettings(integrator=kernel.AUTO, width=32, height=32)
    names, pruned = pilot.candidates(_analysis(egg, s))
    assert "pt" in pruned and names == ["bdpt", "pssmlt", "mmlt", "mlt"]
    # the plan needs no analysis: every integrator has its pieces, a pruned one's are empty
    assert kernel.plan(egg, s).pilot == pilot.PIECES * 5
    empty = kernel.run_pilot(egg, s, 0)
    assert (empty.passes, empty.cost, empty.counts) == (0, 0.0, {"pruned": 1.0})
    rough = kernel.load_job_scene("tests/reference/rough.xml")  # an environment light
    names, pruned = pilot.candidates(_analysis(rough, s))
    assert names == ["pt"] and {"bdpt", "mlt"} <= set(pruned)


def test_the_choice_is_a_pure_function_of_the_pieces():
    """The pieces in any order (workers finish as they do) give the same settings, and a
    piece run again (a retry) gives the same bytes."""
    scene = kernel.load_job_scene("cornell")
    s, parts = _pilot(scene, width=32, height=24, spp=4, seed=7)
    chosen, plan = kernel.choose(scene, s, parts)
    shuffled = parts[:]
    random.Random(1).shuffle(shuffled)
    again, plan2 = kernel.choose(scene, s, shuffled)
    assert json.dumps(chosen.to_dict(), sort_keys=True) == json.dumps(again.to_dict(),
                                                                       sort_keys=True)  # fmt: skip
    assert (plan.n_units, plan.unit_cost) == (plan2.n_units, plan2.unit_cost)
    p3 = parts[3]
    assert (
        kernel.run_pilot(scene, s, 3).to_bytes()[: len(p3.to_bytes()) // 2]
        == (p3.to_bytes()[: len(p3.to_bytes()) // 2])
    )  # the second half holds the wall seconds, which is only for refitting the weights
    report = chosen.options["auto"]
    assert report["chosen"] == chosen.integrator and chosen.integrator in report["candidates"]
    # without a time budget the job costs what s.spp samples per pixel of pt cost
    assert report["budget_core_seconds"] == pytest.approx(
        4 * 32 * 24 * report["candidates"]["pt"]["cost_per_work"], rel=1e-12
    )


@pytest.mark.parametrize(
    "name,best",
    [
        pytest.param("bigsky", {"pt"}, id="diffuse-large-light-pt"),
        pytest.param("door", {"mlt"}, marks=[pytest.mark.slow, ci], id="door-ajar-mlt"),
        pytest.param("egg", {"bdpt", "mlt"}, marks=[pytest.mark.slow, ci],
                     id="spot-through-glass-bdpt-or-mlt"),
    ],
)  # fmt: skip
def test_auto_picks_the_clearly_best_candidate(name, best):
    """Over seeds, at a 30 s budget: pt on a diffuse scene under a large light (the
    bidirectional strategies cost more and find nothing new), mlt on the door ajar
    (measured at equal time, docs/benchmarks/full: mlt 10x better than pt at 60 s), and
    bdpt or mlt for the spot light through glass (pt is pruned: it cannot see it)."""
    scene = _scene(name)
    for seed in (0, 1):
        s, parts = _pilot(scene, seed=seed, time_budget=30.0)
        chosen, _ = kernel.choose(scene, s, parts)
        report = chosen.options["auto"]
        assert chosen.integrator in best, (seed, report)
        rel = {n: c["rel_mse"] for n, c in report["candidates"].items()}
        # the winner by a margin beyond the pilot's own scatter (door 30 s, seeds 0-1:
        # mlt 4.6x ahead of mmlt; glass_mirror 60 s: pt 1.36x ahead of bdpt)
        others = [v for n, v in rel.items() if n not in best]
        assert min(rel[n] for n in best if n in rel) * 1.05 < min(others), report


def test_no_specular_surface_never_runs_a_caustic_perturbation():
    """door has no mirror or glass: auto's mlt gets no caustic or multi-chain
    perturbation, and a render with its options proposes none (the mlt default does)."""
    door = kernel.load_job_scene("door")
    base = kernel.RenderSettings(integrator="mlt", width=36, height=20, mpp=2, chains=256,
                                 bootstrap=4096, seed=1)  # fmt: skip
    a = _analysis(door, base)
    assert not a.specular
    auto = dataclasses.replace(base, options=pilot.candidate_options("mlt", a, {}))

    def proposed(s):
        pl = kernel.plan(door, s)
        parts = [kernel.run_bootstrap(door, s, x, y) for x, y in pl.bootstrap_ranges]
        norm = kernel.finish_bootstrap(door, s, parts)
        c = kernel.merge_films([kernel.run_unit(door, s, u, norm)
                                for u in range(pl.n_units)]).counts  # fmt: skip
        return c.get("caustic_proposed", 0.0), c.get("multichain_proposed", 0.0)

    assert proposed(auto) == (0.0, 0.0)
    assert min(proposed(base)) > 0  # the check can fail: the default proposes both


def test_point_lights_only_run_separate_direct_lighting():
    egg = kernel.load_job_scene("egg")  # one spot light
    s = kernel.RenderSettings(integrator="mmlt", width=32, height=32)
    a = _analysis(egg, s)
    assert a.only_delta_lights and not mlt_common.separate_direct(s, egg)
    for name in ("mmlt", "mlt"):
        sd = kernel.RenderSettings(integrator=name, width=32, height=32,
                                   options=pilot.candidate_options(name, a, {}))  # fmt: skip
        assert mlt_common.separate_direct(sd, egg), name


def test_auto_on_the_local_farm_is_bitwise_for_any_worker_count(tmp_path):
    """One worker or two, the same choice and the same EXR; its metadata and the CLI
    summary say what was chosen, the candidates' estimates and what was pruned."""
    p = RenderParams(integrator="auto", spp=2, width=24, height=16, seed=3)
    src = "tests/reference/glass_mirror.xml"
    a = render_local(src, p, tmp_path / "a.exr", workers=1)
    b = render_local(src, p, tmp_path / "b.exr", workers=2)
    assert a.exr.read_bytes() == b.exr.read_bytes()
    _, meta = imageio.read_exr(a.exr)
    report = json.loads(str(meta["auto"]))
    assert report["chosen"] == meta["integrator"] != "auto"
    assert set(report["candidates"]) == {"pt", "bdpt", "pssmlt", "mmlt", "mlt"}
    assert "mlt:caustic" not in report["pruned"]  # glass and a mirror: caustics exist
    line = summary_line(a)
    assert line.startswith(f"auto chose {report['chosen']} (estimated relMSE")


def test_a_sole_candidate_runs_no_pilot_and_renders_as_itself(tmp_path):
    """An environment light leaves only pt: its pilot pieces do no work, and the job is
    the pt render of the same settings, pixel for pixel (the EXR metadata say auto)."""
    src = "tests/reference/rough.xml"
    rough = kernel.load_job_scene(src)
    s, parts = _pilot(rough, width=24, height=16, spp=4, seed=2)
    assert pilot.candidates(_analysis(rough, s))[0] == ["pt"]
    assert all(p.passes == 0 and p.cost == 0.0 for p in parts)
    assert {k for p in parts for k in p.counts} == {"pruned", "sole"}
    chosen, _ = kernel.choose(rough, s, parts)
    assert (chosen.integrator, chosen.spp) == ("pt", 4)
    assert chosen.options["auto"]["sole"].startswith("the only candidate")
    timed, _ = kernel.choose(rough, dataclasses.replace(s, time_budget=20.0), parts)
    assert timed.integrator == "pt" and timed.spp > 1000  # open-ended: the deadline ends it
    p = RenderParams(integrator="auto", spp=4, width=24, height=16, seed=2)
    a = render_local(src, p, tmp_path / "auto.exr", workers=1)
    b = render_local(src, p.model_copy(update={"integrator": "pt"}), tmp_path / "pt.exr",
                     workers=1)  # fmt: skip
    assert imageio.read_exr(a.exr)[0].tobytes() == imageio.read_exr(b.exr)[0].tobytes()
    assert summary_line(a).startswith("auto chose pt (the only candidate")


def test_without_a_pt_estimate_the_job_still_costs_its_spp_of_pt():
    """egg prunes pt (a spot light through glass): without a time budget the job is
    still sized as what s.spp samples per pixel of pt cost, by pilot.PT_SAMPLE_COST
    (a budget of 0 made the chosen integrator render 1 spp or 1 mpp)."""
    egg = kernel.load_job_scene("egg")
    s, parts = _pilot(egg, width=32, height=32, spp=64, seed=1)
    chosen, _ = kernel.choose(egg, s, parts)
    report = chosen.options["auto"]
    assert "pt" not in report["candidates"]
    assert report["budget_core_seconds"] == pytest.approx(
        64 * 32 * 32 * pilot.PT_SAMPLE_COST, rel=1e-12
    )
    per = report["candidates"][chosen.integrator]["cost_per_work"]
    amount = chosen.mpp if chosen.integrator in ("pssmlt", "mmlt", "mlt") else chosen.spp
    fixed = report["candidates"][chosen.integrator]["setup_cost"]
    expect = (report["budget_core_seconds"] - fixed) / per / (32 * 32)
    assert amount > 1 and amount == pytest.approx(max(1.0, expect), rel=0.05, abs=0.5)


def test_a_long_budgets_pilot_does_the_capped_work(monkeypatch):
    """The pilot takes PILOT_SHARE of a time budget up to PILOT_MAX_CORE_SECONDS: a
    budget past the cap gets the same pieces (bytes and all) and gives the main run the
    rest; one under it gets its share. (The cap is lowered so that the test is quick.)"""
    monkeypatch.setattr(pilot, "PILOT_MAX_CORE_SECONDS", 3.0)
    scene = kernel.load_job_scene("cornell")

    def pilot_at(budget):
        s, parts = _pilot(scene, width=32, height=24, seed=3, time_budget=budget)
        return s, parts, kernel.choose(scene, s, parts)[0].options["auto"]

    _, short, r_short = pilot_at(5.0)  # its share, 1 core-second, is under the cap
    _, mid, r_mid = pilot_at(60.0)
    _, long, r_long = pilot_at(3600.0)
    cost = {k: sum(p.cost for p in ps) for k, ps in (("short", short), ("mid", mid),
                                                       ("long", long))}  # fmt: skip
    assert [p.image.tobytes() for p in mid] == [p.image.tobytes() for p in long]
    assert [p.passes for p in mid] == [p.passes for p in long]
    assert cost["short"] < 0.5 * cost["mid"]
    # every piece stops at the first pass past its target: the pilot ends near the cap
    assert 3.0 <= cost["mid"] < 3.0 + sum(p.cost / max(p.passes, 1) for p in mid)
    assert r_long["budget_core_seconds"] == pytest.approx(3600.0 * 2 - 3.0, rel=1e-12)
    assert r_short["budget_core_seconds"] == pytest.approx(5.0 * 2 * 0.9, rel=1e-12)
    assert r_mid["budget_core_seconds"] == pytest.approx(60.0 * 2 - 3.0, rel=1e-12)


def test_a_path_tracer_piece_prices_a_sample_then_fills_its_share_in_one_pass():
    """A pt or bdpt piece runs 1 spp to price a sample and then the rest of its target in
    one more pass (passes of 1 spp cost 2-3x their counted work at the pilot's size): it
    ends just past its target, and its image is the mean of its samples, each pass
    weighted by its spp."""
    scene = kernel.load_job_scene("cornell")
    s = kernel.RenderSettings(integrator=kernel.AUTO, width=32, height=24, seed=5,
                              time_budget=60.0)  # fmt: skip
    a = _analysis(scene, s)
    names = pilot.candidates(a)[0]
    target = pilot.piece_target(pilot.PIECES * len(names), s)
    for name in ("pt", "bdpt"):
        piece = pilot.PIECES * kernel.integrators.names().index(name)
        p = kernel.run_pilot(scene, s, piece)
        # a sample's price from 1 spp is off by the first pass's noise (on cornell at
        # 32x24, a few samples per pixel of the second pass)
        assert 2 <= p.passes <= 3 and target <= p.cost < 1.1 * target, (name, p.passes)
        # the same piece by hand: 1 spp, then what the spent work says the rest costs
        integ = kernel.integrators.get(name)
        total, spent, done = np.zeros_like(p.image), 0.0, 0
        for k in range(p.passes):
            spp = 1 if k == 0 else math.ceil((target - spent) / (spent / done))
            sp = dataclasses.replace(
                kernel.RenderSettings(integrator=name, spp=spp, width=32, height=24,
                                      seed=pilot._seed(s.seed, piece, k),
                                      max_depth=s.max_depth, p_large=s.p_large),
                options=pilot.candidate_options(name, a, s.options))  # fmt: skip
            img, _, chain, _ = pilot._one_pass(kernel.context(scene, sp), scene, sp, integ)
            total += img * spp
            spent += pilot.cost(chain, name)
            done += spp
        assert np.array_equal(p.image, total / done) and spent == pytest.approx(p.cost)


def test_an_open_ended_renders_bootstrap_is_its_share_of_the_budget():
    """An open-ended farm render (a time budget, no spp or mpp) runs its bootstrap for
    BOOTSTRAP_SHARE of the time, so the pilot prices b's error at that many samples, not
    at ``s.bootstrap``; a render of fixed work still gets ``s.bootstrap``."""
    scene = kernel.load_job_scene("door")
    s, parts = _pilot(scene, width=32, height=24, seed=2, time_budget=60.0)
    closed = kernel.choose(scene, s, parts)[0].options["auto"]
    open_ = kernel.choose(scene, kernel.for_time_budget(scene, s, slots=2), parts)[0]
    report = open_.options["auto"]
    chains = [n for n in report["candidates"] if kernel.integrators.get(n).traits.metropolis]
    assert chains, report
    for n in chains:
        c_open, c_closed = report["candidates"][n], closed["candidates"][n]
        assert c_closed["bootstrap"] == s.bootstrap
        per_sample = c_closed["setup_cost"] / s.bootstrap
        share = mlt_common.BOOTSTRAP_SHARE * report["budget_core_seconds"]
        assert c_open["bootstrap"] == pytest.approx(
            min(mlt_common.OPEN_BOOTSTRAP, share / per_sample), rel=1e-9
        )
        assert c_open["setup_cost"] <= share * (1 + 1e-9)
        assert c_open["bootstrap"] > c_closed["bootstrap"]
    # on door b's error is most of mlt's and mmlt's at 60 s (seeds 1-3, with the cost
    # weights of 2026-12-24: 2.9-3.1x and 1.6x less with the farm's bootstrap); pssmlt's
    # is mostly its chains' (1.00-1.01x)
    for n in ("mlt", "mmlt"):
        assert report["candidates"][n]["rel_mse"] < 0.8 * closed["candidates"][n]["rel_mse"]


def test_the_cost_bench_times_main_run_units(monkeypatch):
    """services/bench/pilot_cost fits the weights on what a main run is made of: a chain
    unit of the integrator's default width with MUTATIONS_PER_CHAIN steps, its bootstrap
    parts (the setup rows), and a pt unit; each row is what that unit counted."""
    from mltfarm.services.bench import pilot_cost

    monkeypatch.setattr(pilot_cost, "MUTATIONS_PER_CHAIN", 2)
    monkeypatch.setattr(pilot_cost, "UNIT_SECONDS", 0.05)
    monkeypatch.setitem(pilot_cost.RES, "cornell", (16, 16))
    chain, setup = pilot_cost.measure("cornell", "mmlt", 0)
    ((row, secs),) = chain
    cpu = kernel.integrators.get("mmlt").traits.chains_per_unit
    items = dict(zip(pilot_cost.CHAIN_ITEMS, row, strict=True))
    assert items["mutations"] == 2 * cpu and items["rays"] > 0 and secs > 0
    assert sum(r[1] for r, _ in setup) == 1 << 17  # every bootstrap sample, by its parts
    assert all(r[0] > 0 for r, _ in setup)
    ((row, _),) = pilot_cost.measure("cornell", "pt", 0)[0]
    items = dict(zip(pilot_cost.CHAIN_ITEMS, row, strict=True))
    assert items["samples"] > 0 and items["rays"] >= items["samples"]
    assert pilot_cost.measure("cornell", "pt", 0)[1] == []
    w = pilot_cost._nnls(np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]]), np.array([2.0, 3.0, 5.0]))
    assert w == pytest.approx([2.0, 3.0])

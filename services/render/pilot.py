"""``--integrator auto`` (issue 18): a seeded pilot picks the estimator a scene needs.

1. :mod:`.analysis` prunes what the scene cannot use (:func:`candidates`).
2. The pilot renders each surviving candidate in :data:`PIECES` independent pieces at a
   reduced resolution (:func:`run_piece`; pieces are farm tasks like any other).
3. :func:`choose` estimates each candidate's relMSE at the job's budget from the spread
   between its pieces, with no reference: the per-pixel variance per unit of work, over
   the pooled mean of every candidate squared (pbrt's MRSE, :data:`EPS` as the benchmarks
   use), divided by the work the candidate could do in the budget. The lowest wins.

The cost of a piece is *counted* work (rays, shaded vertices, mutations, bootstrap
samples, each with a weight in :data:`COST_WEIGHTS` or :data:`SETUP_WEIGHTS`, fitted on
main-run units), never wall time, so the choice is a pure function of (scene, settings,
seed) and the EXR stays bitwise reproducible whatever the farm does. The weights turn
counts into estimated core-seconds; refit them with
``python -m mltfarm.services.bench.pilot_cost`` when the kernels' relative speeds change
(a wrong weight costs efficiency, never correctness).

The pilot's own samples are not kept: the main run is a fresh render of the chosen
integrator (keeping pt/bdpt pieces would be unbiased but the pieces are at the pilot's
resolution). When the analysis leaves one candidate (an environment light leaves only
pt), there is nothing to choose: the pieces do no work and the main run gets their time.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from . import analysis, integrators
from .analysis import SceneAnalysis
from .integrators import mlt_common
from .integrators.common import SceneContext
from .job import NoLightError, PilotPart, RenderSettings, UnitResult
from .scene.compiled import CompiledScene

Context = Callable[[CompiledScene, RenderSettings], SceneContext]

PIECES = 4  # independent pieces per candidate; their spread is the variance estimate
PILOT_PIXELS = 64 * 64  # the pilot renders at most this many pixels (same aspect)
PILOT_SHARE = 0.1  # of a time budget, at most
# ... and at most this much counted work in all (core-seconds: the share of 60 s on 2 cores).
# The choice needs pieces of a size, not a share: a smaller pilot misjudges (the MLT family
# looks better the smaller its pieces: with 6 core-seconds pool chose mlt over pt in 2
# seeds of 3, with 3 in 3 of 3, though pt was 1.45-1.9x better), a larger one decides
# nothing more, and a long render should not spend a tenth of itself deciding.
PILOT_MAX_CORE_SECONDS = 12.0
NOMINAL_WORKERS = 2  # core-seconds per second of budget the pilot plans for
PIECE_COST = 0.15  # core-seconds of counted work per piece without a time budget
MAX_PASSES = 64
MLT_PASS = {"mpp": 4.0, "bootstrap": 4096, "chains": 512}  # one mini-render of a chain piece
EPS = 0.01  # relMSE's epsilon, as services/bench/metrics
MISSING_Z = 4.0  # a candidate this many standard errors darker than the others misses light
# core-seconds per counted item and integrator in a main run (their rays cost
# differently: a bdpt ray comes with its connections' shading). COST_WEIGHTS prices the
# work that scales with the job's amount (samples; chain mutations), SETUP_WEIGHTS the
# Metropolis family's bootstrap. Both are the non-negative least-squares fit of main-run
# units and bootstrap parts on cornell, door, egg and pool (services/bench/pilot_cost;
# items not listed weigh 0). One set of weights for all made bdpt look 1.8x cheaper
# against pt than it ran; weights fitted on the pilot's own pieces, which for the MLT
# family are mostly bootstrap, priced a farm's mlt mutations at 0.41x and its pt samples
# at 0.70x of what they cost (door, 60 s), so auto took mlt where pt was 1.5-1.9x better.
COST_WEIGHTS: dict[str, dict[str, float]] = {
    "pt": {"rays": 3.21e-07},
    "bdpt": {"rays": 2.81e-07, "vertices": 5.84e-07},
    "pssmlt": {"rays": 4.45e-07, "mutations": 3.54e-06},
    "mmlt": {"rays": 8.14e-07, "mutations": 3.37e-07},
    "mlt": {"rays": 8.34e-07, "mutations": 1.67e-06},
}  # fmt: skip
SETUP_WEIGHTS: dict[str, dict[str, float]] = {
    "pssmlt": {"rays": 4.83e-07, "bootstrap": 2.33e-06},
    "mmlt": {"rays": 4.14e-07, "bootstrap": 1.67e-06},
    "mlt": {"rays": 4.74e-07, "bootstrap": 1.62e-06},
}  # fmt: skip
# A pt sample where the pilot has no pt estimate (pruned or dark) to price one by: the
# median of the same fit's scenes (1.5-3.1e-6 s; a job's spp must not make it free).
PT_SAMPLE_COST = 2.1e-06


# -- what runs -----------------------------------------------------------------------------
def candidates(a: SceneAnalysis) -> tuple[list[str], dict[str, str]]:
    """The integrators auto may choose for a scene, and what the analysis pruned."""
    pruned = analysis.prune(a)
    names = [n for n in integrators.names() if n not in pruned]
    return names or ["pt"], pruned


def candidate_options(name: str, a: SceneAnalysis, user: dict[str, Any]) -> dict[str, Any]:
    """The options auto gives a candidate: the user's, then what the analysis implies
    (no specular chain to perturb: no caustic or multi-chain perturbation; only point
    or spot lights: direct light from a path tracer)."""
    opts = dict(user)
    opts.pop("auto", None)
    if name == "mlt" and not a.specular:
        mix = dict(opts.get("mlt_mutations") or {})
        mix.update(caustic=0.0, multichain=0.0)
        opts["mlt_mutations"] = mix
    if name in ("mmlt", "mlt") and a.only_delta_lights:
        opts.setdefault("separate_direct", True)
    return opts


def pilot_size(scene: CompiledScene, s: RenderSettings) -> tuple[int, int]:
    """The pilot's (width, height): the job's, shrunk by a whole factor to fit."""
    w, h, _ = s.resolved(scene)
    f = max(1, math.ceil(math.sqrt(w * h / PILOT_PIXELS)))
    return max(1, w // f), max(1, h // f)


def pilot_core_seconds(s: RenderSettings) -> float:
    """The counted work a time budget gives the whole pilot: PILOT_SHARE of it on
    NOMINAL_WORKERS cores, capped at PILOT_MAX_CORE_SECONDS (0 without a budget)."""
    return min(PILOT_SHARE * (s.time_budget or 0.0) * NOMINAL_WORKERS, PILOT_MAX_CORE_SECONDS)


def piece_target(n_pieces: int, s: RenderSettings) -> float:
    """Counted work (core-seconds) per piece: :func:`pilot_core_seconds` shared by the
    pieces, or PIECE_COST without a time budget."""
    if s.time_budget:
        return pilot_core_seconds(s) / max(n_pieces, 1)
    return PIECE_COST


def _seed(seed: int, *key: int) -> int:
    return int(np.random.SeedSequence([seed, 0xA070, *key]).generate_state(1, np.uint32)[0])


# -- one piece -----------------------------------------------------------------------------
def run_piece(context: Context, scene: CompiledScene, s: RenderSettings, piece: int,
              a: SceneAnalysis) -> PilotPart:  # fmt: skip
    """Piece ``piece`` of the pilot: integrator ``piece // PIECES`` of the registry,
    rendered in passes (independent mini-renders) until its counted work reaches the
    target; nothing if the analysis pruned it (the plan needs no analysis, so the API
    that plans a job never builds the scene's BVH)."""
    names, _ = candidates(a)
    name = integrators.names()[piece // PIECES]
    pw, ph = pilot_size(scene, s)
    t0 = time.perf_counter()
    img = np.zeros((ph, pw, 3))
    if name not in names:
        return PilotPart(piece, img, 0.0, 0.0, 0.0, 0.0, 0, {"pruned": 1.0})
    if len(names) == 1:  # nothing to choose between: the main run gets the pilot's share
        return PilotPart(piece, img, 0.0, 0.0, 0.0, 0.0, 0, {"sole": 1.0})
    integ = integrators.get(name)
    target = piece_target(PIECES * len(names), s)
    setup: dict[str, float] = {}
    chain: dict[str, float] = {}
    passes = spp_done = 0
    b_rel_var = 0.0
    while passes < MAX_PASSES and (
        passes == 0 or cost(setup, name, bootstrap=True) + cost(chain, name) < target
    ):
        spp = _pass_spp(integ, target, cost(chain, name), spp_done)
        sp = RenderSettings(
            integrator=name, spp=spp, seed=_seed(s.seed, piece, passes), max_depth=s.max_depth,
            width=pw, height=ph, p_large=s.p_large,
            options=candidate_options(name, a, s.options), **_pass_work(integ))  # fmt: skip
        try:
            im, su, ch, bv = _one_pass(context(scene, sp), scene, sp, integ)
        except NoLightError:
            return PilotPart(piece, np.zeros((ph, pw, 3)), 0.0, 0.0, 0.0, 0.0, 0, {},
                             seconds=time.perf_counter() - t0)  # fmt: skip
        img += im * spp  # an image of spp samples per pixel weighs spp
        b_rel_var += bv
        for acc, new in ((setup, su), (chain, ch)):
            for k, v in new.items():
                acc[k] = acc.get(k, 0.0) + v
        passes += 1
        spp_done += spp
    work = chain.get("mutations", 0.0) or chain.get("samples", 0.0)
    fixed = cost(setup, name, bootstrap=True) / max(setup.get("bootstrap", 0.0), 1.0)
    counts = {**{f"setup_{k}": v for k, v in setup.items()}, **chain}
    c_setup, c_chain = cost(setup, name, bootstrap=True), cost(chain, name)
    return PilotPart(piece, img / spp_done, c_setup + c_chain, c_chain, work,
                     fixed, passes, counts, b_rel_var / passes,
                     time.perf_counter() - t0)  # fmt: skip


def _pass_spp(integ: integrators.Integrator, target: float, spent: float, spp_done: int
              ) -> int:  # fmt: skip
    """Samples per pixel of a piece's next pass, ``spent`` of its ``target`` counted work
    having gone to ``spp_done``. A Metropolis pass is a fixed mini-render (its own
    bootstrap and chains: MLT_PASS), so 1. A pt or bdpt piece runs one pass of 1 spp to
    price a sample, then the rest of its share in one more: passes of 1 spp each cost
    2-3x their counted work in per-pass overhead at the pilot's 48x30 pixels, and pt
    stopped at MAX_PASSES with a third of its share. Counted work only, so the piece
    stays a pure function of its arguments."""
    if integ.traits.metropolis or spp_done == 0 or spent <= 0.0:
        return 1
    return max(1, math.ceil((target - spent) / (spent / spp_done)))


def _pass_work(integ: integrators.Integrator) -> dict[str, Any]:
    return dict(MLT_PASS) if integ.traits.metropolis else {}


def cost(counts: dict[str, float], name: str, bootstrap: bool = False) -> float:
    """Counted work of integrator ``name`` in estimated core-seconds: of its bootstrap
    if ``bootstrap``, else of its samples or chains."""
    table = (SETUP_WEIGHTS if bootstrap else COST_WEIGHTS).get(name, {})
    return float(sum(w * counts.get(k, 0.0) for k, w in table.items()))


def _one_pass(ctx: SceneContext, scene: CompiledScene, s: RenderSettings,
              integ: integrators.Integrator
              ) -> tuple[np.ndarray, dict[str, float], dict[str, float], float]:  # fmt: skip
    """(image, counted setup, counted work that scales with the amount, (b_se / b)^2)
    of one mini-render; setup is the bootstrap (rays and samples) of the MLT family."""
    pl = integ.plan(scene, s)
    rays0 = ctx.accel.rays
    parts = [integ.run_bootstrap(ctx, s, a, b) for a, b in pl.bootstrap_ranges]
    norm = integ.finish_bootstrap(scene, s, parts)
    n_boot = float(sum(b - a for a, b in pl.bootstrap_ranges))
    setup = {"rays": float(ctx.accel.rays - rays0), "bootstrap": n_boot}
    rays1 = ctx.accel.rays
    total: UnitResult | None = None
    for u in range(pl.n_units):
        film, counts = integ.run_unit(ctx, s, u, norm)
        if total is None:
            total = UnitResult(film=film.copy(), counts=dict(counts))
        else:
            total.film += film
            for k, v in counts.items():
                total.counts[k] = total.counts.get(k, 0.0) + float(v)
    assert total is not None
    c = total.counts
    chain = {"rays": float(ctx.accel.rays - rays1), "vertices": c.get("vertices", 0.0),
             "mutations": c.get("mutations", 0.0),
             "samples": c.get("samples", 0.0) + c.get("direct_samples", 0.0)}  # fmt: skip
    b_rel_var = (norm.b_se / norm.b) ** 2 if norm is not None and norm.b > 0 else 0.0
    return integ.image(scene, s, total, norm), setup, chain, float(b_rel_var)


# -- the choice ----------------------------------------------------------------------------
@dataclasses.dataclass
class _Estimate:
    mean: np.ndarray  # (h, w, 3) the work-weighted mean of the pieces
    var_cost: np.ndarray  # (h, w, 3) per-pixel variance times chain cost (variance per work)
    m: np.ndarray  # (PIECES,) image means of the pieces
    fixed: float  # cost per bootstrap sample
    per_work: float  # chain cost per sample or mutation at the pilot's resolution
    b_var_sample: float  # MLT: (b_se / b)^2 times bootstrap samples (b's noise per sample)
    m_b_var: float  # MLT: the relative variance that b's noise gives the mean of m


def _estimate(parts: list[PilotPart]) -> _Estimate:
    """The pieces' mean and variance per unit of work. An MLT piece's image carries its
    small bootstrap's error in b as a scale on the whole image, which the main run's far
    larger bootstrap shrinks and its chains do not: that part is taken out here (each
    piece rescaled to the common mean) and added back at the main run's bootstrap size
    (:func:`choose`)."""
    wts = np.array([p.chain_cost for p in parts])
    imgs = np.stack([p.image for p in parts])
    m = imgs.mean(axis=(1, 2, 3))
    n_boot = np.array([p.counts.get("setup_bootstrap", 0.0) / max(p.passes, 1) for p in parts])
    b_var_sample = float(np.mean([p.b_rel_var for p in parts] * n_boot))
    if b_var_sample > 0 and np.all(m > 0):
        imgs = imgs * (np.dot(wts, m) / wts.sum() / m)[:, None, None, None]
    mean = np.tensordot(wts, imgs, 1) / wts.sum()
    # pieces with more work have less variance: var_r = sigma^2 / W_r
    var_cost = np.tensordot(wts, (imgs - mean) ** 2, 1) / (len(parts) - 1)
    per_work = float(wts.sum() / max(sum(p.work for p in parts), 1.0))
    # a piece's passes each have their own bootstrap: its mean carries their mean b error
    m_b_var = float(np.mean([p.b_rel_var / max(p.passes, 1) for p in parts])) / len(parts)
    return _Estimate(mean, var_cost, m, float(np.mean([p.fixed_per_sample for p in parts])),
                     per_work, b_var_sample, m_b_var)  # fmt: skip


def choose(context: Context, scene: CompiledScene, s: RenderSettings,
           parts: list[PilotPart], a: SceneAnalysis) -> RenderSettings:  # fmt: skip
    """The chosen integrator's settings for the rest of the job, with the report of the
    choice in ``options["auto"]``."""
    names, pruned = candidates(a)
    if len(names) == 1:
        sole = "the only candidate the analysis leaves: no pilot ran"
        report: dict[str, Any] = {"chosen": names[0], "candidates": {}, "pruned": pruned,
                                  "excluded": {}, "sole": sole,
                                  "pilot": {"pieces": 0, "cost_core_seconds": 0.0}}  # fmt: skip
        return _chosen_settings(scene, s, names[0], a, None, 0.0, report)
    parts = sorted(parts, key=lambda p: p.piece)  # as the farm finished them: any order
    index = {n: i for i, n in enumerate(integrators.names())}
    by = {n: [p for p in parts if p.piece // PIECES == index[n]] for n in names}
    excluded: dict[str, str] = {}
    est: dict[str, _Estimate] = {}
    for n, ps in by.items():
        if len(ps) < 2 or any(p.passes == 0 or p.chain_cost <= 0 for p in ps):
            excluded[n] = "its pilot found no light-carrying path"
        else:
            est[n] = _estimate(ps)
    _exclude_dark(est, excluded)
    w, h, _ = s.resolved(scene)
    pw, ph = pilot_size(scene, s)
    ref = np.mean([e.mean for e in est.values()], axis=0) if est else np.zeros(0)
    budget = _budget(s, est, w * h)
    table: dict[str, dict[str, float]] = {}
    for n, e in est.items():
        n_boot = _main_bootstrap(s, n, e, budget)
        fixed = e.fixed * n_boot
        room = max(budget - fixed, 1e-3 * budget)
        # chains: variance per work over the work the budget leaves, at the job's pixels;
        # the bootstrap: b's relative variance at its size, on every pixel alike
        chains = e.var_cost / room * (w * h) / (pw * ph)
        scale = e.mean**2 * e.b_var_sample / max(n_boot, 1)
        rel = float(np.mean((chains + scale) / (ref + EPS) ** 2))
        table[n] = {"rel_mse": rel, "efficiency": 1.0 / max(rel * budget, 1e-300),
                    "cost_per_work": e.per_work, "setup_cost": fixed,
                    "bootstrap": n_boot}  # fmt: skip
    # nothing usable (no piece found light): the path tracer finds whatever can be found
    chosen = min(table, key=lambda n: table[n]["rel_mse"]) if table else "pt"
    report = {"chosen": chosen, "candidates": table, "pruned": pruned, "excluded": excluded,
              "budget_core_seconds": budget,
              "pilot": {"pieces": sum(p.passes > 0 for p in parts), "resolution": [pw, ph],
                        "cost_core_seconds": float(sum(p.cost for p in parts))}}  # fmt: skip
    return _chosen_settings(scene, s, chosen, a, est.get(chosen), budget, report)


def _exclude_dark(est: dict[str, _Estimate], excluded: dict[str, str]) -> None:
    """Drop a candidate whose pieces are significantly darker than the others': it
    misses light that they find (a path tracer and a small light seen via glass). An MLT
    candidate's standard error includes what its bootstraps' own variance says of b:
    4 pieces can agree by chance while sharing a low b (a small bootstrap's mean of
    skewed contributions is more often low than high), and on glass_mirror mmlt's
    pieces were then 5.7 % dark at z -5, though mmlt misses nothing."""
    if len(est) < 2:
        return
    stats = {n: (float(e.m.mean()),
                 math.hypot(float(e.m.std(ddof=1)) / math.sqrt(len(e.m)),
                            float(e.m.mean()) * math.sqrt(e.m_b_var)))
             for n, e in est.items()}  # fmt: skip
    for n, (m, se) in stats.items():
        others = [v for k, v in stats.items() if k != n]
        mo = float(np.mean([v[0] for v in others]))
        se_o = math.sqrt(sum(v[1] ** 2 for v in others)) / len(others)
        z = (m - mo) / max(math.hypot(se, se_o), 1e-300)
        if z < -MISSING_Z and m < 0.95 * mo:
            excluded[n] = f"misses light the others find: image mean {m:.4g} against " \
                          f"{mo:.4g} (z {z:.1f})"  # fmt: skip
    for n in excluded:
        est.pop(n, None)


def _main_bootstrap(s: RenderSettings, name: str, e: _Estimate, budget: float) -> float:
    """The bootstrap samples the main run of MLT-family ``name`` will draw: an open-ended
    farm render (a time budget, no amount of work) runs its bootstrap for BOOTSTRAP_SHARE
    of the time (mlt_common.plan, the scheduler's cut), so that is what ``budget`` buys
    at the pilot's cost per sample; otherwise the job's ``s.bootstrap``. (Taking
    s.bootstrap for both overstated b's error 20-70x at 60-240 s, and at 240 s door's
    choice of mlt over pt, 4x better there, came down to a margin of 3 %.)"""
    if not integrators.get(name).traits.metropolis:
        return 0.0
    if s.time_budget and s.open_slots and e.fixed > 0:
        planned = max(s.bootstrap, mlt_common.OPEN_BOOTSTRAP)
        return float(min(planned, mlt_common.BOOTSTRAP_SHARE * budget / e.fixed))
    return float(s.bootstrap)


def _budget(s: RenderSettings, est: dict[str, _Estimate], n_pix: int) -> float:
    """The main run's counted work: the rest of a time budget, or what ``s.spp``
    samples per pixel of the path tracer cost (by its pilot, else by PT_SAMPLE_COST:
    pt pruned or dark must not make the job free)."""
    if s.time_budget:
        return s.time_budget * NOMINAL_WORKERS - pilot_core_seconds(s)
    pt = est.get("pt")
    per_sample = pt.per_work if pt is not None else PT_SAMPLE_COST
    return float(s.spp * n_pix * per_sample)


def _chosen_settings(scene: CompiledScene, s: RenderSettings, name: str, a: SceneAnalysis,
                     e: _Estimate | None, budget: float, report: dict[str, Any]
                     ) -> RenderSettings:  # fmt: skip
    """With a time budget, the chosen integrator's open-ended settings (the deadline
    ends the render); without, the work its counted cost per sample or mutation buys,
    or (no estimate: the sole candidate, or no piece found light) the job's own spp or
    mpp."""
    integ = integrators.get(name)
    opts = candidate_options(name, a, s.options)
    opts["auto"] = report
    base = dataclasses.replace(s, integrator=name, options=opts)
    if s.time_budget:
        return integ.for_time_budget(scene, base)
    if e is None:
        return base
    w, h, _ = s.resolved(scene)
    per = e.per_work
    room = max(budget - e.fixed * _main_bootstrap(s, name, e, budget), 0.0)
    amount = room / max(per, 1e-300) / (w * h)
    if integ.traits.metropolis:
        return dataclasses.replace(base, mpp=max(1.0, round(amount, 3)))
    return dataclasses.replace(base, spp=max(1, int(round(amount))))

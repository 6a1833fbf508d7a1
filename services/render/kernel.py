"""The render kernel: the pure, seeded functions that farm tasks call.

A job is split into a *plan*: optional bootstrap ranges (MLT family), then
``n_units`` render units. Every unit is a pure function of (scene, settings,
unit index, normalization), and the final image is the sum of the unit films in
unit order, scaled by :func:`assemble`. Any scheduler that runs each unit once
and reduces in unit order reproduces the single-machine image bit for bit.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import analysis, integrators, jit, pilot
from .accel import ACCEL_CACHE
from .integrators import path as pt
from .integrators.common import SceneContext
from .job import (
    AUTO,
    MAX_SAMPLES_PER_UNIT,
    BootstrapPart,
    Budget,
    NoLightError,
    Normalization,
    PilotPart,
    Plan,
    Record,
    RenderSettings,
    UnitResult,
    UnsupportedError,
    unit_rng,
)
from .scene import meshes
from .scene.compiled import CompiledScene

__all__ = [
    "AUTO", "MAX_SAMPLES_PER_UNIT", "BootstrapPart", "Budget", "NoLightError",
    "Normalization", "PilotPart", "Plan", "Record", "RenderSettings", "UnitResult",
    "UnsupportedError", "assemble", "choose", "context", "finish_bootstrap", "fit_to_time",
    "for_time_budget", "load_job_scene", "merge_films", "plan", "run_bootstrap",
    "run_pilot", "run_unit", "timing_summary", "unit_rng", "warm_up",
]  # fmt: skip


# -- scene loading and per-process context ------------------------------------------------
def load_job_scene(source: str | Path) -> CompiledScene:
    from .scene.loader import load_compiled

    return load_compiled(source)


_CONTEXTS: dict[tuple[str, int, int], SceneContext] = {}


def context(scene: CompiledScene, s: RenderSettings) -> SceneContext:
    """The per-process context (BVH, camera, lights), cached by content hash."""
    w, h, _ = s.resolved(scene)
    key = (scene.content_hash, w, h)
    ctx = _CONTEXTS.get(key)
    if ctx is None:
        if len(_CONTEXTS) > 8:
            _CONTEXTS.clear()
        ctx = pt.make_context(scene, ACCEL_CACHE.get(scene), w, h)
        _CONTEXTS[key] = ctx
    return ctx


# -- planning and units ------------------------------------------------------------------
def check_supported(scene: CompiledScene, s: RenderSettings) -> None:
    if s.integrator == AUTO:  # auto never picks what the scene does not support
        return
    if scene.has_environment and not integrators.traits(s).environment:
        raise UnsupportedError(
            f"--integrator {s.integrator} does not support constant environment lights yet; "
            "render this scene with --integrator pt"
        )


def plan(scene: CompiledScene, s: RenderSettings) -> Plan:
    """The job's plan; for auto only its pilot (:func:`choose` plans the rest)."""
    check_supported(scene, s)
    if s.integrator == AUTO:  # a pruned candidate's pieces are empty (no analysis here)
        return Plan([], 0, [], pilot=pilot.PIECES * len(integrators.names()))
    return integrators.get(s.integrator).plan(scene, s)


def run_pilot(scene: CompiledScene, s: RenderSettings, piece: int) -> PilotPart:
    """Piece ``piece`` of an auto job's pilot (a pure function of its arguments)."""
    return pilot.run_piece(context, scene, s, piece, analysis.of(context(scene, s)))


def choose(scene: CompiledScene, s: RenderSettings, parts: list[PilotPart]
           ) -> tuple[RenderSettings, Plan]:  # fmt: skip
    """An auto job's choice from its pilot pieces: the chosen integrator's settings
    (the report in ``options["auto"]``) and its plan for the rest of the job."""
    chosen = pilot.choose(context, scene, s, parts, analysis.of(context(scene, s)))
    return chosen, plan(scene, chosen)


def for_time_budget(scene: CompiledScene, s: RenderSettings, slots: int = 1) -> RenderSettings:
    """For a time budget given without spp or mpp: settings with more work than any farm
    finishes in it, so that the deadline, not a guess of this machine's speed, ends the
    render (each unit stops there and reports the work it did). ``slots`` is how many
    units the farm runs at once, which open-ended chains are planned for."""
    if not s.time_budget:
        raise ValueError("for_time_budget needs settings with a time_budget")
    check_supported(scene, s)
    s = dataclasses.replace(s, open_slots=max(1, int(slots)))
    if s.integrator == AUTO:  # choose() gives the chosen integrator its open settings
        return s
    return integrators.get(s.integrator).for_time_budget(scene, s)


def run_bootstrap(scene: CompiledScene, s: RenderSettings, start: int, stop: int) -> BootstrapPart:
    return integrators.get(s.integrator).run_bootstrap(context(scene, s), s, start, stop)


def finish_bootstrap(
    scene: CompiledScene, s: RenderSettings, parts: list[BootstrapPart]
) -> Normalization | None:
    return integrators.get(s.integrator).finish_bootstrap(scene, s, parts)


def run_unit(
    scene: CompiledScene,
    s: RenderSettings,
    unit: int,
    norm: Normalization | None,
    budget: Budget | None = None,
) -> UnitResult:
    """Unit ``unit``'s film and counts; with a budget, the part done by its deadline."""
    ctx = context(scene, s)
    accel = ctx.accel
    rays0, emb0, t0 = accel.rays, accel.embree_seconds, time.perf_counter()
    film, counts = integrators.get(s.integrator).run_unit(ctx, s, unit, norm, budget)
    counts["rays"] = accel.rays - rays0
    counts["embree_seconds"] = accel.embree_seconds - emb0
    counts["seconds"] = time.perf_counter() - t0
    return UnitResult(film=film, counts=counts)


# -- reduction ----------------------------------------------------------------------------
def merge_films(results: list[UnitResult]) -> UnitResult:
    """Sum unit results in the order given (callers pass canonical unit order)."""
    film = np.zeros_like(results[0].film)
    counts: dict[str, float] = {}
    for r in results:
        film += r.film
        for k, v in r.counts.items():
            counts[k] = counts.get(k, 0.0) + float(v)
    return UnitResult(film=film, counts=counts)


def assemble(
    scene: CompiledScene,
    s: RenderSettings,
    total: UnitResult,
    norm: Normalization | None,
    n_units_done: int,
) -> tuple[np.ndarray, dict[str, object]]:
    """The final image (H, W, 3) float32 and its metadata.

    The metadata hold only what is deterministic for the job (so the EXR is
    bitwise reproducible); timings belong in :func:`timing_summary`'s sidecar.
    """
    from mltfarm import __version__

    _, _, depth = s.resolved(scene)
    c = total.counts
    integrator = integrators.get(s.integrator)
    img = integrator.image(scene, s, total, norm)
    meta: dict[str, object] = {
        "integrator": s.integrator,
        "seed": s.seed,
        "scene_hash": scene.content_hash,
        "scene": scene.name,
        "version": __version__,
        "max_depth": depth,
        "units": n_units_done,
        "samples": int(c.get("samples", 0)),
        "mutations": int(c.get("mutations", 0)),
        "accepted": int(c.get("accepted", 0)),
        "rays": int(c.get("rays", 0)),
        "nonfinite_rejected": int(c.get("nonfinite", 0)),
        "settings": s.to_dict(),
    }
    if norm is not None:
        meta["b"] = norm.b
        meta["bootstrap_samples"] = int(np.sum(norm.b_n))  # an open bootstrap's, as cut
    ctx = context(scene, s)
    if "auto" in (s.options or {}):
        meta["auto"] = s.options["auto"]
    meta.update(integrator.report(ctx) or {})
    meta.update(analysis.report(ctx))
    return img.astype(np.float32), meta


def timing_summary(total: UnitResult, wall_seconds: float) -> dict[str, float]:
    """Non-deterministic performance counters for the CLI summary and sidecar JSON."""
    c = total.counts
    cpu = max(c.get("seconds", 0.0), 1e-12)
    work = c.get("mutations", 0.0) or c.get("samples", 0.0)
    return {
        "wall_seconds": wall_seconds,
        "cpu_seconds": cpu,
        "rays_per_second": c.get("rays", 0.0) / max(wall_seconds, 1e-12),
        "work_per_second": work / max(wall_seconds, 1e-12),
        "vertices_per_second": c.get("vertices", 0.0) / max(wall_seconds, 1e-12),
        "embree_share": c.get("embree_seconds", 0.0) / cpu,
        "acceptance": c.get("accepted", 0.0) / max(c.get("mutations", 0.0), 1.0),
        "nonfinite": c.get("nonfinite", 0.0),
    }


def fit_to_time(scene: CompiledScene, s: RenderSettings, seconds: float, workers: int = 1,
                probe_seconds: float = 2.0) -> RenderSettings:  # fmt: skip
    """Settings whose plan should take about ``seconds`` of wall time on ``workers``
    processes: a short probe measures this machine's throughput for the scene, then
    spp (pt, bdpt) or mpp (MLT family, after the bootstrap's share) is scaled to fit.

    The probe makes the *choice* of spp/mpp machine-dependent; the render for the
    returned settings is still a deterministic function of them. The kernels are
    prepared first, or a cold cache would make the probe time numba's compiler.
    """
    warm_up()
    return integrators.get(s.integrator).fit_to_time(
        context(scene, s), s, seconds, workers, probe_seconds
    )


# -- compiled kernels ---------------------------------------------------------------------
@dataclass(frozen=True)
class WarmUp:
    """What :func:`warm_up` did: kernel specializations compiled now or loaded from the
    numba cache (:func:`~.jit.cache_dir`), and the wall time it took."""

    compiled: int
    loaded: int
    seconds: float

    def describe(self) -> str:
        if self.compiled:
            return f"compiled {self.compiled} render kernels in {self.seconds:.1f} s " \
                   f"(cached in {jit.cache_dir()}; later starts load them)"  # fmt: skip
        return f"loaded {self.loaded} render kernels from the cache in {self.seconds:.1f} s"


_WARM: list[WarmUp] = []  # this process's warm_up, once


def warm_up() -> WarmUp:
    """Compile (first run after an install or an upgrade) or load every render kernel by
    running each integrator once on a tiny built-in scene, and load a one-triangle mesh
    file (trimesh's import, the normals kernel), so that no task pays for it.
    Once per process: later calls return the first call's report."""
    if _WARM:
        return _WARM[0]
    t0 = time.perf_counter()
    c0, l0 = jit.compile_counts()
    with jit.compile_lock():
        meshes.warm_up()
        scene = load_job_scene("cornell")
        tiny = {"width": 8, "height": 8, "seed": 1, "spp": 1, "mpp": 1.0, "bootstrap": 4096,
                "chains": 64}  # fmt: skip
        for name in integrators.names():
            s = RenderSettings(integrator=name, **tiny)  # type: ignore[arg-type]
            pl = plan(scene, s)
            parts = [run_bootstrap(scene, s, a, b) for a, b in pl.bootstrap_ranges]
            norm = finish_bootstrap(scene, s, parts)
            run_unit(scene, s, 0, norm)
    c1, l1 = jit.compile_counts()
    _WARM.append(WarmUp(c1 - c0, l1 - l0, time.perf_counter() - t0))
    return _WARM[0]

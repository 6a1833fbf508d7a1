"""Integrators that take independent samples: ``pt`` and ``bdpt``.

A job of spp samples per pixel is the index space (spp x pixels), cut into units of
:func:`~mltfarm.services.render.job.samples_per_unit` samples; the image is the sum
of the unit films divided by the samples per pixel actually traced. Under a time
budget a unit traces whole passes over the pixels until the deadline, so every pixel
has the same count whatever was cut.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from ..film import Film
from ..job import (
    OPEN_RATE,
    OPEN_UNITS,
    RNG_PROBE,
    RNG_SAMPLES,
    BootstrapPart,
    Budget,
    Normalization,
    Plan,
    RenderSettings,
    UnitResult,
    samples_per_unit,
    unit_rng,
)
from ..scene.compiled import CompiledScene
from . import bdpt
from . import path as pt
from .base import Counts, Traits
from .common import SceneContext

RenderSamples = Callable[..., Any]  # (ctx, film, begin, end, rng, max_depth) -> PathStats


@dataclasses.dataclass(frozen=True)
class SampledIntegrator:
    name: str
    render_samples: RenderSamples
    traits: Traits
    skips: Callable[[SceneContext], list[str]] | None = None  # strategies never evaluated

    def plan(self, scene: CompiledScene, s: RenderSettings) -> Plan:
        w, h, _ = s.resolved(scene)
        total = s.spp * w * h
        n = math.ceil(total / samples_per_unit(total, w * h))
        return Plan([], n, [1.0] * n)

    def for_time_budget(self, scene: CompiledScene, s: RenderSettings) -> RenderSettings:
        w, h, _ = s.resolved(scene)
        assert s.time_budget is not None
        passes = math.ceil(OPEN_RATE * s.time_budget / (w * h))
        per = max(samples_per_unit(passes * w * h, w * h) // (w * h), 1)
        return dataclasses.replace(s, spp=int(min(passes, per * OPEN_UNITS)))

    def run_bootstrap(self, ctx: SceneContext, s: RenderSettings, start: int, stop: int
                      ) -> BootstrapPart:  # fmt: skip
        raise ValueError(f"{self.name} has no bootstrap")

    def finish_bootstrap(self, scene: CompiledScene, s: RenderSettings,
                         parts: list[BootstrapPart]) -> Normalization | None:  # fmt: skip
        return None

    def run_unit(self, ctx: SceneContext, s: RenderSettings, unit: int,
                 norm: Normalization | None, budget: Budget | None = None
                 ) -> tuple[np.ndarray, Counts]:  # fmt: skip
        w, h, depth = s.resolved(ctx.scene)
        total = s.spp * w * h
        per = samples_per_unit(total, w * h)
        film = Film(w, h)
        samples, vertices = trace_passes(
            self.render_samples, ctx, film, (unit * per, min((unit + 1) * per, total)),
            unit_rng(s.seed, RNG_SAMPLES, unit), depth, budget, first=unit == 0)  # fmt: skip
        counts = {"samples": float(samples), "vertices": float(vertices),
                  "nonfinite": float(film.nonfinite)}  # fmt: skip
        return film.data, counts

    def image(self, scene: CompiledScene, s: RenderSettings, total: UnitResult,
              norm: Normalization | None) -> np.ndarray:  # fmt: skip
        w, h, _ = s.resolved(scene)
        return total.film / max(total.counts.get("samples", 0.0) / (w * h), 1e-300)

    def fit_to_time(self, ctx: SceneContext, s: RenderSettings, seconds: float, workers: int,
                    probe_seconds: float) -> RenderSettings:  # fmt: skip
        w, h, depth = s.resolved(ctx.scene)
        n_pix = w * h
        t0 = time.perf_counter()
        done = 0.0
        while time.perf_counter() - t0 < probe_seconds and done < n_pix:
            done += self.probe(ctx, s, w, h, depth)
        rate = done / max(time.perf_counter() - t0, 1e-9)
        spp = max(1, int(rate * seconds * workers / n_pix))
        return dataclasses.replace(s, spp=spp, time_budget=seconds)

    def probe(self, ctx: SceneContext, s: RenderSettings, w: int, h: int, depth: int) -> float:
        """Trace one batch of samples (never part of a render); how many were traced."""
        n = min(w * h, 1 << 15)
        st = self.render_samples(ctx, Film(w, h), 0, n, unit_rng(s.seed, RNG_PROBE, 0), depth)
        return float(st.samples)

    def report(self, ctx: SceneContext) -> dict[str, Any] | None:
        return None if self.skips is None else {"skipped": self.skips(ctx)}


def trace_passes(render_samples: RenderSamples, ctx: SceneContext, film: Film,
                 span: tuple[int, int], rng: np.random.Generator, depth: int,
                 budget: Budget | None, first: bool) -> tuple[int, int]:  # fmt: skip
    """Trace samples span = [begin, end) into film; (samples, vertices) traced.

    Without a budget in one call. With one, pass by pass (n_pix samples, from begin)
    until the deadline: a pass is never cut, so a pixel's count is the same everywhere
    (begin is a multiple of n_pix whenever a unit holds more than one pass). The
    first unit always traces its first pass, so a job always has an image."""
    begin, end = span
    if budget is None:
        st = render_samples(ctx, film, begin, end, rng, depth)
        return st.samples, st.vertices
    n_pix = ctx.camera.n_pixels
    samples = vertices = 0
    for a in range(begin, end, n_pix):
        if budget.over() and not (first and a == begin):
            break
        st = render_samples(ctx, film, a, min(a + n_pix, end), rng, depth)
        samples, vertices = samples + st.samples, vertices + st.vertices
    return samples, vertices


PT = SampledIntegrator("pt", pt.render_samples, Traits(environment=True))
BDPT = SampledIntegrator("bdpt", bdpt.render_samples, Traits(), skips=bdpt.skip_report)

"""Integrators that take independent samples: ``pt`` and ``bdpt``.

A job of spp samples per pixel is the index space (spp x pixels), cut into units of
:func:`~mltfarm.services.render.job.samples_per_unit` samples; the image is the sum
of the unit films divided by the samples per pixel actually traced.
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
    RNG_PROBE,
    RNG_SAMPLES,
    BootstrapPart,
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
        n = math.ceil(total / samples_per_unit(total))
        return Plan([], n, [1.0] * n)

    def run_bootstrap(self, ctx: SceneContext, s: RenderSettings, start: int, stop: int
                      ) -> BootstrapPart:  # fmt: skip
        raise ValueError(f"{self.name} has no bootstrap")

    def finish_bootstrap(self, scene: CompiledScene, s: RenderSettings,
                         parts: list[BootstrapPart]) -> Normalization | None:  # fmt: skip
        return None

    def run_unit(self, ctx: SceneContext, s: RenderSettings, unit: int,
                 norm: Normalization | None) -> tuple[np.ndarray, Counts]:  # fmt: skip
        w, h, depth = s.resolved(ctx.scene)
        total = s.spp * w * h
        per = samples_per_unit(total)
        begin, end = unit * per, min((unit + 1) * per, total)
        film = Film(w, h)
        st = self.render_samples(ctx, film, begin, end, unit_rng(s.seed, RNG_SAMPLES, unit), depth)
        counts = {"samples": float(st.samples), "vertices": float(st.vertices),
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


PT = SampledIntegrator("pt", pt.render_samples, Traits(environment=True))
BDPT = SampledIntegrator("bdpt", bdpt.render_samples, Traits(), skips=bdpt.skip_report)

"""The Metropolis family: ``pssmlt`` (Kelemen et al. over BDPT), ``mmlt`` (multiplexed)
and ``mlt`` (Veach's path-space mutations). A job is a bootstrap that estimates b and
picks chain starts, then units of chains (:mod:`.mlt_common`); the image is the chains'
splats scaled by b * pixels / mutations."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from ..job import OPEN_RATE, BootstrapPart, Budget, Normalization, Plan, RenderSettings, UnitResult
from ..scene.compiled import CompiledScene
from . import mlt_common
from .base import Counts, Traits
from .bdpt import skip_report
from .common import SceneContext


@dataclasses.dataclass(frozen=True)
class MetropolisIntegrator:
    name: str
    traits: Traits

    def plan(self, scene: CompiledScene, s: RenderSettings) -> Plan:
        return mlt_common.plan(scene, s)

    def run_bootstrap(self, ctx: SceneContext, s: RenderSettings, start: int, stop: int
                      ) -> BootstrapPart:  # fmt: skip
        return mlt_common.run_bootstrap(ctx, s, start, stop)

    def finish_bootstrap(self, scene: CompiledScene, s: RenderSettings,
                         parts: list[BootstrapPart]) -> Normalization | None:  # fmt: skip
        return mlt_common.finish_bootstrap(scene, s, parts)

    def run_unit(self, ctx: SceneContext, s: RenderSettings, unit: int,
                 norm: Normalization | None, budget: Budget | None = None
                 ) -> tuple[np.ndarray, Counts]:  # fmt: skip
        if norm is None:
            raise ValueError(f"{self.name} needs the bootstrap normalization")
        return mlt_common.run_unit(ctx, s, unit, norm, budget)

    def for_time_budget(self, scene: CompiledScene, s: RenderSettings) -> RenderSettings:
        # A chain unit for each of the farm's slots (at least the integrator's chains),
        # each with more mutations than it makes, so that every chain runs to the end.
        # More, shorter chains are worse at equal work: 32 units on 2 slots, each run
        # for its share of 60 s, gave mmlt relMSE 0.24 (glass_mirror) and 0.028 (door)
        # against 0.088 and 0.016 for 2 of them run for all of it.
        w, h, _ = s.resolved(scene)
        assert s.time_budget is not None
        chains = max(s.n_chains, s.open_slots * mlt_common.chains_per_unit(s))
        boot = s.bootstrap  # as given for a probe-sized render (mltfarm bench's auto)
        if s.open_slots:  # the farm cuts it at its share of the budget
            boot = max(s.bootstrap, mlt_common.OPEN_BOOTSTRAP)
        return dataclasses.replace(s, chains=chains, bootstrap=boot,
                                   mpp=OPEN_RATE * s.time_budget / (w * h))  # fmt: skip

    def image(self, scene: CompiledScene, s: RenderSettings, total: UnitResult,
              norm: Normalization | None) -> np.ndarray:  # fmt: skip
        assert norm is not None
        w, h, _ = s.resolved(scene)
        c = total.counts
        mutations = max(c.get("mutations", 0.0), 1.0)
        film = total.film
        if film.ndim == 4:  # separate_direct: (chains, direct-lighting samples)
            direct = max(c.get("direct_samples", 0.0), 1.0)
            return film[0] * (norm.b * (w * h) / mutations) + film[1] * ((w * h) / direct)
        return film * (norm.b * (w * h) / mutations)

    def fit_to_time(self, ctx: SceneContext, s: RenderSettings, seconds: float, workers: int,
                    probe_seconds: float) -> RenderSettings:  # fmt: skip
        w, h, _ = s.resolved(ctx.scene)
        rate, boot_rate = mlt_common.probe_rates(ctx, s, probe_seconds)
        boot_time = s.bootstrap / max(boot_rate * workers, 1e-9)
        s, direct_time = mlt_common.fit_direct(ctx, s, seconds, workers)
        left = max(seconds - boot_time - direct_time, 0.25 * seconds)
        mpp = max(rate * left * workers / (w * h), 1.0 / (w * h))
        return dataclasses.replace(s, mpp=float(mpp), time_budget=seconds)

    def report(self, ctx: SceneContext) -> dict[str, Any] | None:
        return {"skipped": skip_report(ctx)}


PSSMLT = MetropolisIntegrator("pssmlt", Traits(metropolis=True))
MMLT = MetropolisIntegrator("mmlt", Traits(metropolis=True, multiplexed=True, per_length_b=True))
# An mlt step traces ~2.4 rays per chain, so at 1024 lanes it is numpy's per-call
# overhead (Embree ~2 % of the time): pool, one core, 1024 / 4096 / 8192 lanes ran
# 27k / 48k / 49k mutations/s. 16384 chains make two units, one per core of 2.
MLT = MetropolisIntegrator(
    "mlt",
    Traits(metropolis=True, multiplexed=True, path_space=True, default_chains=16384,
           chains_per_unit=8192),
)  # fmt: skip

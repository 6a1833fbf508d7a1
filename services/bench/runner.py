"""Render a job in-process across worker processes, timed, and run the benchmark grid.

:class:`Pool` keeps ``workers`` spawned processes alive for a whole benchmark, so the
per-process scene context (BVH, camera, lights) is built once per scene. A render is
the kernel's plan: bootstrap ranges (MLT family), then units, merged in unit order, so
the image is the same as the farm's for the same settings.

The wall time of a render counts from the first bootstrap task to the assembled image;
:func:`fit_to_time`'s probe is not part of it (it is reported as ``probe_seconds``).
"""

from __future__ import annotations

import dataclasses
import math
import multiprocessing as mp
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from mltfarm.services.render import integrators, kernel

# The bootstrap's share of an MLT render's time budget. b's error is part of the
# estimator's error, so the bootstrap grows with the budget (as the mutations do),
# otherwise the error would level off at b's fixed error and the slope test would fail.
BOOTSTRAP_SHARE = 0.2
MIN_BOOTSTRAP = 8192
BLOCK = 4096


def _unit_task(scene: Any, sd: dict[str, Any], unit: int, norm: bytes | None,
               budget: kernel.Budget | None = None) -> bytes:  # fmt: skip
    s = kernel.RenderSettings.from_dict(sd)
    n = kernel.Normalization.from_bytes(norm) if norm is not None else None
    return kernel.run_unit(scene, s, unit, n, budget).to_bytes()


def _boot_task(scene: Any, sd: dict[str, Any], a: int, b: int) -> bytes:
    s = kernel.RenderSettings.from_dict(sd)
    return kernel.run_bootstrap(scene, s, a, b).to_bytes()


def _pilot_task(scene: Any, sd: dict[str, Any], piece: int) -> bytes:
    return kernel.run_pilot(scene, kernel.RenderSettings.from_dict(sd), piece).to_bytes()


def _warm_task(scene: Any, sd: dict[str, Any]) -> float:
    t0 = time.perf_counter()
    kernel.context(scene, kernel.RenderSettings.from_dict(sd))
    return time.perf_counter() - t0


class Pool:
    """``workers`` spawned processes (in-process when workers == 1 and ``inline``)."""

    def __init__(self, workers: int = 2, inline: bool = True) -> None:
        self.workers = max(1, int(workers))
        self.inline = inline and self.workers == 1
        self._ex = (
            None
            if self.inline
            else ProcessPoolExecutor(self.workers, mp_context=mp.get_context("spawn"))
        )

    def map(self, fn: Any, argsets: list[tuple[Any, ...]]) -> list[Any]:
        if self._ex is None:
            return [fn(*a) for a in argsets]
        futs = [self._ex.submit(fn, *a) for a in argsets]
        return [f.result() for f in futs]

    def warm(self, scene: Any, s: kernel.RenderSettings) -> None:
        """Build the scene context in every process (not part of any timed render)."""
        self.map(_warm_task, [(scene, s.to_dict())] * (self.workers * 2))

    def close(self) -> None:
        if self._ex is not None:
            self._ex.shutdown(cancel_futures=True)
            self._ex = None

    def __enter__(self) -> Pool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass
class Render:
    image: np.ndarray  # (H, W, 3) float32
    meta: dict[str, object]
    counts: dict[str, float]
    settings: kernel.RenderSettings
    wall_seconds: float
    bootstrap_seconds: float = 0.0
    probe_seconds: float = 0.0
    timing: dict[str, float] = field(default_factory=dict)

    @property
    def work(self) -> float:
        """Mutations (MLT family) or samples (pt, bdpt)."""
        return self.counts.get("mutations", 0.0) or self.counts.get("samples", 0.0)


def render(pool: Pool, scene: Any, s: kernel.RenderSettings) -> Render:
    """Run the plan for ``s`` on the pool and assemble the image."""
    sd = s.to_dict()
    pl = kernel.plan(scene, s)
    t0 = time.perf_counter()
    norm = None
    if pl.bootstrap_ranges:
        parts = pool.map(_boot_task, [(scene, sd, a, b) for a, b in pl.bootstrap_ranges])
        norm = kernel.finish_bootstrap(
            scene, s, [kernel.BootstrapPart.from_bytes(p) for p in parts]
        )
    t_boot = time.perf_counter() - t0
    nb = norm.to_bytes() if norm is not None else None
    order = pl.order or range(pl.n_units)
    done = dict(zip(order, pool.map(_unit_task, [(scene, sd, u, nb) for u in order]),
                    strict=True))  # fmt: skip
    total = kernel.merge_films([kernel.UnitResult.from_bytes(done[u]) for u in range(pl.n_units)])
    img, meta = kernel.assemble(scene, s, total, norm, pl.n_units)
    wall = time.perf_counter() - t0
    timing = kernel.timing_summary(total, wall)
    return Render(img, meta, dict(total.counts), s, wall, t_boot, 0.0, timing)


def bootstrap_rate(scene: Any, s: kernel.RenderSettings) -> float:
    """Bootstrap samples/s on one core (one block, after a warm-up).

    The block is the second one: the first also estimates the directly seen emitters
    from ~1M camera rays (once per job), which made this rate 5x low on pool, and the
    bootstrap 4 % of the budget instead of BOOTSTRAP_SHARE."""
    kernel.run_bootstrap(scene, s, BLOCK, BLOCK + 256)
    t0 = time.perf_counter()
    kernel.run_bootstrap(scene, s, BLOCK, 2 * BLOCK)
    return BLOCK / max(time.perf_counter() - t0, 1e-9)


def settings_for_budget(scene: Any, s: kernel.RenderSettings, seconds: float, workers: int,
                        probe_seconds: float = 1.0) -> kernel.RenderSettings:  # fmt: skip
    """fit_to_time, with an MLT bootstrap sized to BOOTSTRAP_SHARE of the budget."""
    if integrators.traits(s).metropolis:
        rate = bootstrap_rate(scene, s)
        n = BOOTSTRAP_SHARE * seconds * workers * rate
        n = max(MIN_BOOTSTRAP, int(math.ceil(n / BLOCK)) * BLOCK)
        s = dataclasses.replace(s, bootstrap=n)
    return kernel.fit_to_time(scene, s, seconds=seconds, workers=workers,
                              probe_seconds=probe_seconds)  # fmt: skip


def scale_work(s: kernel.RenderSettings, factor: float) -> kernel.RenderSettings:
    """The same render with ``factor`` times the work: spp, or mpp and the bootstrap."""
    if not integrators.traits(s).metropolis:
        return dataclasses.replace(s, spp=max(1, round(s.spp * factor)))
    boot = max(MIN_BOOTSTRAP, int(math.ceil(s.bootstrap * factor / BLOCK)) * BLOCK)
    budget = s.time_budget * factor if s.time_budget else None
    opts = dict(s.options or {})
    if "direct_spp" in opts:  # separate_direct's path-traced part scales too
        opts["direct_spp"] = max(1, round(opts["direct_spp"] * factor))
    return dataclasses.replace(s, mpp=s.mpp * factor, bootstrap=boot, time_budget=budget,
                               options=opts)  # fmt: skip


def render_for_budget(pool: Pool, scene: Any, s: kernel.RenderSettings, seconds: float,
                      probe_seconds: float = 1.0) -> Render:  # fmt: skip
    if s.integrator == kernel.AUTO:
        return _auto_for_budget(pool, scene, s, seconds, probe_seconds)
    t0 = time.perf_counter()
    fitted = settings_for_budget(scene, s, seconds, pool.workers, probe_seconds)
    probe = time.perf_counter() - t0
    r = render(pool, scene, fitted)
    r.probe_seconds = probe
    return r


def _auto_for_budget(pool: Pool, scene: Any, s: kernel.RenderSettings, seconds: float,
                     probe_seconds: float) -> Render:  # fmt: skip
    """auto in the budget: its pilot (planned for a ``seconds`` budget, so the same
    choice as the farm's), then the chosen integrator fit to the time left, as every
    fixed integrator is. The wall time and the image include the pilot."""
    t0 = time.perf_counter()
    sa = dataclasses.replace(s, time_budget=seconds)
    sd = sa.to_dict()
    parts = pool.map(_pilot_task, [(scene, sd, j) for j in range(kernel.plan(scene, sa).pilot)])
    chosen, _ = kernel.choose(scene, sa, [kernel.PilotPart.from_bytes(p) for p in parts])
    pilot = time.perf_counter() - t0
    rest = dataclasses.replace(chosen, time_budget=None, spp=s.spp, mpp=s.mpp)
    r = render_for_budget(pool, scene, rest, max(seconds - pilot, 0.1 * seconds), probe_seconds)
    r.wall_seconds += pilot
    r.timing["pilot_seconds"] = pilot
    r.meta["auto"] = chosen.options["auto"]
    return r

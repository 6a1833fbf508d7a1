"""The render kernel: the pure, seeded functions that farm tasks call.

A job is split into a *plan*: optional bootstrap ranges (MLT family), then
``n_units`` render units. Every unit is a pure function of (scene, settings,
unit index, normalization), and the final image is the sum of the unit films in
unit order, scaled by :func:`assemble`. Any scheduler that runs each unit once
and reduces in unit order reproduces the single-machine image bit for bit.
"""

from __future__ import annotations

import io
import math
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from .accel import ACCEL_CACHE
from .integrators import path as pt
from .integrators.common import SceneContext
from .scene.compiled import CompiledScene

INTEGRATORS = ("pt", "bdpt", "pssmlt", "mmlt", "mlt")
MLT_FAMILY = ("pssmlt", "mmlt", "mlt")
MAX_SAMPLES_PER_UNIT = 1 << 22


class NoLightError(RuntimeError):
    """The bootstrap found no light-carrying path: the image would be black."""


@dataclass(frozen=True)
class RenderSettings:
    integrator: str = "pt"
    spp: int = 16
    mpp: float = 16.0
    chains: int | None = None  # None: the integrator's default (default_chains)
    bootstrap: int = 100_000
    p_large: float = 0.3
    seed: int = 0
    max_depth: int | None = None
    width: int | None = None
    height: int | None = None
    time_budget: float | None = None
    options: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.integrator not in INTEGRATORS:
            raise ValueError(f"unknown integrator '{self.integrator}' (known: {INTEGRATORS})")
        if self.chains is None:
            object.__setattr__(self, "chains", default_chains(self.integrator))  # frozen

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict[str, Any]) -> RenderSettings:
        names = {f.name for f in fields(RenderSettings)}
        return RenderSettings(**{k: v for k, v in d.items() if k in names})

    def resolved(self, scene: CompiledScene) -> tuple[int, int, int]:
        """(width, height, max_depth) after applying the scene's defaults."""
        return (
            self.width or scene.width,
            self.height or scene.height,
            self.max_depth or scene.max_depth,
        )


def default_chains(integrator: str) -> int:
    """mlt runs 8192 chains per unit (mlt_common.chains_per_unit), so its default makes
    two units (one per core of a 2-core machine); the others run 1024 per unit."""
    return 16384 if integrator == "mlt" else 2048


@dataclass
class Plan:
    bootstrap_ranges: list[tuple[int, int]]
    n_units: int
    unit_cost: list[float]


class _Blob:
    """npz (de)serialization for the small result dataclasses."""

    def to_bytes(self) -> bytes:
        buf = io.BytesIO()
        arrays = {k: np.asarray(v) for k, v in asdict(self).items() if k != "counts"}  # type: ignore[call-overload]
        counts = getattr(self, "counts", None)
        if counts is not None:
            arrays["__counts_keys"] = np.array(sorted(counts), dtype=str)
            arrays["__counts_vals"] = np.array([counts[k] for k in sorted(counts)], np.float64)
        np.savez(buf, **arrays)
        return buf.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes) -> Any:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            kw: dict[str, Any] = {}
            for f in fields(cls):  # type: ignore[arg-type]
                if f.name == "counts":
                    keys = [str(k) for k in z["__counts_keys"]]
                    kw["counts"] = {
                        k: float(v) for k, v in zip(keys, z["__counts_vals"], strict=True)
                    }
                elif f.name in z.files:  # fields added later keep their defaults
                    v = z[f.name]
                    kw[f.name] = v.item() if v.ndim == 0 else v
            return cls(**kw)


@dataclass
class UnitResult(_Blob):
    film: np.ndarray  # (H, W, 3) float64 sum of splats
    counts: dict[str, float]


@dataclass
class BootstrapPart(_Blob):
    start: int
    weights: np.ndarray  # (stop-start,) float64 chain-start resampling weights I(x)
    estimates: np.ndarray  # (stop-start,) float64 per-sample estimates of b (paths > 1 edge)
    direct: float = 0.0  # b's share from directly visible emitters (the part at 0 only)
    direct_var: float = 0.0  # the variance of that estimate (collapsed strata, see b_se)


@dataclass
class Normalization(_Blob):
    b: float  # the normalization: the mean of I over primary sample space
    chain_start: np.ndarray  # (chains,) int64 bootstrap sample index per chain
    chain_depth: np.ndarray  # (chains,) int64 (mmlt), else zeros
    direct: float = 0.0  # b's share from directly visible emitters
    b_sum: np.ndarray = field(default_factory=lambda: np.zeros(1))  # (M+1,) per path length
    b_n: np.ndarray = field(default_factory=lambda: np.zeros(1))  # (M+1,) sample counts
    # (chains,) float64 splat gain per chain (mmlt: b_d n / (b n_d)); empty means all 1
    chain_gain: np.ndarray = field(default_factory=lambda: np.ones(0))
    b_se: float = 0.0  # standard error of b from the bootstrap samples' spread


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


def unit_rng(seed: int, kind: int, index: int) -> np.random.Generator:
    """A counter-based stream for (job seed, kind of work, index)."""
    return np.random.Generator(np.random.Philox(np.random.SeedSequence([seed, kind, index])))


# -- planning -----------------------------------------------------------------------------
def _samples_per_unit(total: int) -> int:
    # At least 8 units for parallelism, at most ~4M samples (~20 s on a core) each.
    per = max(math.ceil(total / 8), 1 << 14)
    return min(per, MAX_SAMPLES_PER_UNIT)


class UnsupportedError(ValueError):
    """The scene uses a feature the chosen integrator does not support."""


def check_supported(scene: CompiledScene, s: RenderSettings) -> None:
    if s.integrator != "pt" and scene.has_environment:
        raise UnsupportedError(
            f"--integrator {s.integrator} does not support constant environment lights yet; "
            "render this scene with --integrator pt"
        )


def plan(scene: CompiledScene, s: RenderSettings) -> Plan:
    check_supported(scene, s)
    w, h, _ = s.resolved(scene)
    if s.integrator in ("pt", "bdpt"):
        total = s.spp * w * h
        per = _samples_per_unit(total)
        n = math.ceil(total / per)
        return Plan([], n, [1.0] * n)
    from .integrators import mlt_common

    return mlt_common.plan(scene, s)


def run_bootstrap(scene: CompiledScene, s: RenderSettings, start: int, stop: int) -> BootstrapPart:
    from .integrators import mlt_common

    return mlt_common.run_bootstrap(context(scene, s), s, start, stop)


def finish_bootstrap(
    scene: CompiledScene, s: RenderSettings, parts: list[BootstrapPart]
) -> Normalization | None:
    if s.integrator not in MLT_FAMILY:
        return None
    from .integrators import mlt_common

    return mlt_common.finish_bootstrap(scene, s, parts)


def run_unit(
    scene: CompiledScene, s: RenderSettings, unit: int, norm: Normalization | None
) -> UnitResult:
    ctx = context(scene, s)
    w, h, depth = s.resolved(scene)
    accel = ctx.accel
    rays0, emb0, t0 = accel.rays, accel.embree_seconds, time.perf_counter()
    if s.integrator in ("pt", "bdpt"):
        film, counts = _run_sample_unit(ctx, s, unit, w, h, depth)
    else:
        from .integrators import mlt_common

        assert norm is not None, f"{s.integrator} needs the bootstrap normalization"
        film, counts = mlt_common.run_unit(ctx, s, unit, norm)
    counts["rays"] = accel.rays - rays0
    counts["embree_seconds"] = accel.embree_seconds - emb0
    counts["seconds"] = time.perf_counter() - t0
    return UnitResult(film=film, counts=counts)


def _run_sample_unit(
    ctx: SceneContext, s: RenderSettings, unit: int, w: int, h: int, depth: int
) -> tuple[np.ndarray, dict[str, float]]:
    from .film import Film

    total = s.spp * w * h
    per = _samples_per_unit(total)
    begin, end = unit * per, min((unit + 1) * per, total)
    film = Film(w, h)
    rng = unit_rng(s.seed, 0, unit)
    if s.integrator == "pt":
        st = pt.render_samples(ctx, film, begin, end, rng, depth)
    else:
        from .integrators import bdpt

        st = bdpt.render_samples(ctx, film, begin, end, rng, depth)
    counts = {"samples": float(st.samples), "vertices": float(st.vertices),
              "nonfinite": float(film.nonfinite)}  # fmt: skip
    return film.data, counts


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

    w, h, depth = s.resolved(scene)
    c = total.counts
    if s.integrator in ("pt", "bdpt"):
        img = total.film / max(c.get("samples", 0.0) / (w * h), 1e-300)
    else:
        assert norm is not None
        mutations = max(c.get("mutations", 0.0), 1.0)
        film = total.film
        if film.ndim == 4:  # separate_direct: (chains, direct-lighting samples)
            direct = max(c.get("direct_samples", 0.0), 1.0)
            img = film[0] * (norm.b * (w * h) / mutations) + film[1] * ((w * h) / direct)
        else:
            img = film * (norm.b * (w * h) / mutations)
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
    if s.integrator != "pt":
        from .integrators.bdpt import skip_report

        meta["skipped"] = skip_report(context(scene, s))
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
    returned settings is still a deterministic function of them.
    """
    import dataclasses

    w, h, _ = s.resolved(scene)
    n_pix = w * h
    ctx = context(scene, s)
    t0 = time.perf_counter()
    if s.integrator in ("pt", "bdpt"):
        probe = dataclasses.replace(s, spp=1)
        done = 0.0
        while time.perf_counter() - t0 < probe_seconds and done < n_pix:
            done += _run_probe(ctx, probe, w, h)
        rate = done / max(time.perf_counter() - t0, 1e-9)
        spp = max(1, int(rate * seconds * workers / n_pix))
        return dataclasses.replace(s, spp=spp, time_budget=seconds)
    from .integrators import mlt_common

    rate, boot_rate = mlt_common.probe_rates(ctx, s, probe_seconds)
    boot_time = s.bootstrap / max(boot_rate * workers, 1e-9)
    s, direct_time = mlt_common.fit_direct(ctx, s, seconds, workers)
    left = max(seconds - boot_time - direct_time, 0.25 * seconds)
    mpp = max(rate * left * workers / n_pix, 1.0 / n_pix)
    return dataclasses.replace(s, mpp=float(mpp), time_budget=seconds)


def _run_probe(ctx: SceneContext, s: RenderSettings, w: int, h: int) -> float:
    """Trace one batch of samples and return how many were traced."""
    from .film import Film

    film = Film(w, h)
    n = min(w * h, 1 << 15)
    rng = unit_rng(s.seed, 99, 0)
    if s.integrator == "pt":
        st = pt.render_samples(ctx, film, 0, n, rng, s.resolved(ctx.scene)[2])
    else:
        from .integrators import bdpt

        st = bdpt.render_samples(ctx, film, 0, n, rng, s.resolved(ctx.scene)[2])
    return float(st.samples)

"""The embedded local farm behind ``mltfarm render``: an in-process queue and state store,
the same scheduler, worker and merger code as the Redis farm, and one executor process per
core. The EXR it writes is bitwise identical to what the farm produces for the same job."""

from __future__ import annotations

import dataclasses
import os
import shutil
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mltfarm.services.jobs import (
    MLT_INTEGRATORS,
    Job,
    JobState,
    RenderParams,
    check_limits,
    make_job,
)
from mltfarm.services.kernel_api import Kernel
from mltfarm.services.merger import Merger
from mltfarm.services.queue.base import QueueConfig
from mltfarm.services.queue.memory import MemoryBackend
from mltfarm.services.scheduler import Scheduler
from mltfarm.services.settings import FarmSettings, load_kernel
from mltfarm.services.storage import Storage


@dataclass
class LocalResult:
    job: Job
    exr: Path
    png: Path
    wall_seconds: float
    counts: dict[str, float] = field(default_factory=dict)


def prepare(kernel: Kernel, source: str | Path, params: RenderParams, fs: FarmSettings,
            workers: int | None = None, overrides: dict[str, Any] | None = None
            ) -> tuple[Any, Any, Any]:  # fmt: skip
    """Load the scene, check limits, and build kernel settings and the plan.

    With a time budget and neither spp nor mpp given, the plan holds more work than
    fits (``for_time_budget``) and the deadline ends the render; with either given,
    the deadline is only a guard. ``overrides``: kernel settings beyond what users may
    give (benchmarks' ``--set``, as ``services.bench.overrides`` parses them), applied
    before the plan; ``options`` is merged into the settings' options.
    """
    scene = kernel.load_job_scene(source)
    check_limits(params, scene.width, scene.height, fs)
    s = kernel.RenderSettings.from_dict(params.to_settings_dict())
    if overrides:
        extra = dict(overrides)
        s = dataclasses.replace(s, options={**s.options, **extra.pop("options", {})}, **extra)
    if params.time_budget and not ({"spp", "mpp"} & params.model_fields_set):
        s = kernel.for_time_budget(scene, s, workers or os.cpu_count() or 1)
    return scene, s, kernel.plan(scene, s)


def scene_label(source: str | Path) -> str:
    p = Path(str(source))
    return p.stem if p.suffix else str(source)


def render_local(
    source: str | Path,
    params: RenderParams,
    out: str | Path,
    workers: int | None = None,
    settings: FarmSettings | None = None,
    on_progress: Callable[[Job], None] | None = None,
    poll: float = 0.2,
    on_status: Callable[[str], None] | None = None,
    overrides: dict[str, Any] | None = None,
) -> LocalResult:
    """Render one job on an embedded farm. ``on_status`` hears what takes time before the
    first task: compiling the render kernels (the first run after an install or upgrade)
    or loading them from the cache.

    A time budget counts from this call to the written EXR, less a first-time compile
    of the kernels (the clock restarts once the first worker is ready, and says so)."""
    fs = settings or FarmSettings()
    kernel = load_kernel(fs.kernel_module)
    t0 = time.perf_counter()
    t0_wall = time.time()
    say = on_status or (lambda _msg: None)
    scene, s, plan = prepare(kernel, source, params, fs, workers, overrides)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".mltfarm-", dir=out.parent))
    fs = fs.model_copy(update={"storage_dir": tmp, "preview_interval_seconds": 1e9})
    backend = MemoryBackend(QueueConfig.from_settings(fs))
    stop = threading.Event()
    from mltfarm.worker.agent import WorkerAgent  # the local farm runs the same worker code

    first_ready = threading.Event()
    compiled: list[bool] = []

    def ready(slot: int, what: str) -> None:
        if slot == 0:
            say(f"kernels: {what}")
        if not first_ready.is_set():
            compiled.append(what.startswith("compiled"))
            first_ready.set()

    agent = WorkerAgent(backend, fs, procs=workers or os.cpu_count() or 1, worker_id="local",
                        on_ready=ready)  # fmt: skip
    threads: list[threading.Thread] = []
    try:
        storage = Storage(tmp)
        storage.save_scene(scene)
        job, plan_rec = make_job(scene, s, plan, params, 5, scene_label(source))
        if params.time_budget:
            say("preparing the render kernels (compiled once after an install)...")
            agent.start()
            t_warm = time.monotonic()
            while not first_ready.wait(0.2):
                if (
                    not agent.alive()
                    or time.monotonic() - t_warm > fs.kernel_warmup_timeout_seconds
                ):
                    raise RuntimeError("no local worker got its render kernels ready")
            if compiled and compiled[0]:
                say(f"the {params.time_budget:g} s time budget starts now, after the compile")
                t0_wall = time.time()
            job.deadline = t0_wall + params.time_budget - fs.finish_margin(params.time_budget)
        backend.create_job(job, plan_rec)
        sched = Scheduler(backend, fs)
        merger = Merger(backend, fs, kernel)
        for target in (sched.run, merger.run):
            th = threading.Thread(target=target, args=(stop,), daemon=True)
            th.start()
            threads.append(th)
        if not params.time_budget:
            say("preparing the render kernels (compiled once after an install)...")
            agent.start()
        while True:
            j = backend.get_job(job.id)
            assert j is not None
            if on_progress:
                on_progress(j)
            if j.terminal:
                break
            if not agent.alive():
                raise RuntimeError("every local worker process died; see the log above")
            time.sleep(poll)
        if j.state != JobState.DONE:
            raise RuntimeError(j.error or f"job {j.state}")
        exr = out.with_suffix(".exr")
        png = out.with_suffix(".png")
        storage.export(j.result_exr, exr)
        storage.export(j.result_png, png)
        return LocalResult(j, exr, png, time.perf_counter() - t0, dict(j.counts))
    finally:
        agent.hard_stop()
        stop.set()
        agent.join(10)
        for th in threads:
            th.join(5)
        shutil.rmtree(tmp, ignore_errors=True)


def summary_line(r: LocalResult) -> str:
    c, wall = r.counts, max(r.wall_seconds, 1e-9)
    if r.job.settings.get("integrator") in MLT_INTEGRATORS:
        work = f"{c.get('mutations', 0) / wall / 1e6:.3g} M mutations/s"
    else:
        work = f"{c.get('samples', 0) / wall / 1e6:.3g} M samples/s"
    rays = f"{c.get('rays', 0) / wall / 1e6:.3g} M rays/s"
    secs = c.get("seconds", 0.0)
    embree = f"{100 * c.get('embree_seconds', 0.0) / secs:.0f}% in Embree" if secs > 0 else "n/a"
    line = f"{r.wall_seconds:.1f} s, {work}, {rays}, {embree} -> {r.exr}"
    auto = (r.job.settings.get("options") or {}).get("auto")
    return f"{describe_auto(auto)}\n{line}" if auto else line


def describe_auto(auto: dict[str, Any]) -> str:
    """What auto chose and why, in a few lines (the CLI summary)."""
    cands = auto.get("candidates") or {}
    ranked = sorted(cands.items(), key=lambda kv: kv[1]["rel_mse"])
    est = ", ".join(f"{n} {c['rel_mse']:.3g}" for n, c in ranked)
    reason = auto.get("sole") or f"estimated relMSE at this budget: {est}"
    lines = [f"auto chose {auto.get('chosen')} ({reason})"]
    for what, why in {**(auto.get("pruned") or {}), **(auto.get("excluded") or {})}.items():
        lines.append(f"  not {what}: {why}")
    return "\n".join(lines)


__all__ = ["render_local", "prepare", "summary_line", "describe_auto", "LocalResult",
           "scene_label", "Any"]  # fmt: skip

"""Pydantic schemas of the REST API (request bodies and responses)."""

from __future__ import annotations

import math
import time
from typing import Any, Literal

from mltfarm.services.jobs import (
    DEFAULT_PRIORITY,
    MLT_INTEGRATORS,
    MUTATIONS,
    PRIORITIES,
    Job,
    RenderParams,
)
from pydantic import BaseModel, ConfigDict, Field

JobStateName = Literal[
    "queued", "piloting", "bootstrapping", "rendering", "merging", "done", "failed", "canceled"
]


class JobSettings(RenderParams):
    """Render settings plus the job's priority (multipart uploads send these as ``job``)."""

    priority: int = Field(DEFAULT_PRIORITY, ge=0, le=PRIORITIES - 1, description="9 = most urgent")
    scene: str | dict[str, Any] | None = Field(
        None,
        description="A built-in scene name, or a native scene inline (a JSON object). "
        "Multipart uploads give the scene as a file instead.",
    )


class JobCreate(JobSettings):
    """``POST /v1/jobs`` with ``Content-Type: application/json``."""

    scene: str | dict[str, Any] = Field(
        description="A built-in scene name (e.g. 'cornell'), or a native scene inline."
    )


class JobProgress(BaseModel):
    tasks_done: int
    tasks_total: int
    units_done: int
    units_total: int
    work_unit: Literal["samples", "mutations"]
    work_done: float
    work_total: float
    eta_seconds: float | None


class MergeCounts(BaseModel):
    units_folded: int = Field(description="units in the final image")
    folded_twice: int = Field(description="units added more than once (always 0)")
    lost: int = Field(description="planned units (not dropped by a time budget) missing")
    duplicates_ignored: int = Field(description="replayed results the merger skipped")


class MutationStats(BaseModel):
    proposed: float
    accepted: float
    failed: float = Field(0.0, description="proposals rejected before the acceptance ratio")
    acceptance: float | None = Field(description="accepted / proposed")


class JobStats(BaseModel):
    """Throughput and, for MLT jobs, the Markov chains' statistics (sums over accepted units)."""

    b: float | None = Field(None, description="MLT normalization b")
    b_se: float | None = Field(
        None, description="standard error of b from the bootstrap samples' spread"
    )
    acceptance: float | None = Field(None, description="accepted / proposed mutations")
    large_step_acceptance: float | None = Field(None, description="pssmlt/mmlt large steps")
    mutations: dict[str, MutationStats] = Field(
        default_factory=dict, description="mlt: per mutation kind"
    )
    work_per_second: float | None = Field(
        None, description="mutations (or samples) per wall-clock second since the start"
    )
    work_per_cpu_second: float | None = Field(None, description="per second of unit compute")
    cpu_seconds: float = 0.0
    rays: float = 0.0
    nonfinite: float = Field(0.0, description="NaN/Inf samples rejected before the film")

    @classmethod
    def from_job(cls, j: Job, now: float) -> JobStats:
        c = j.counts
        unit = "mutations" if j.settings.get("integrator") in MLT_INTEGRATORS else "samples"
        work, cpu = c.get(unit, 0.0), c.get("seconds", 0.0)
        wall = ((j.finished_at or now) - j.started_at) if j.started_at else 0.0
        kinds = {}
        for kind in MUTATIONS:
            prop = c.get(f"{kind}_proposed")
            if prop is None:
                continue
            acc = c.get(f"{kind}_accepted", 0.0)
            kinds[kind] = MutationStats(
                proposed=prop,
                accepted=acc,
                failed=c.get(f"{kind}_failed", 0.0),
                acceptance=_ratio(acc, prop),
            )
        return cls(
            b=j.b,
            b_se=j.b_se,
            acceptance=_ratio(c.get("accepted", 0.0), c.get("mutations", 0.0)),
            large_step_acceptance=_ratio(c.get("large_accepted", 0.0), c.get("large_steps", 0.0)),
            mutations=kinds,
            work_per_second=_ratio(work, wall),
            work_per_cpu_second=_ratio(work, cpu),
            cpu_seconds=cpu,
            rays=c.get("rays", 0.0),
            nonfinite=c.get("nonfinite", 0.0),
        )


def _ratio(a: float, b: float) -> float | None:
    return a / b if b > 0 and math.isfinite(a / b) else None


class JobPublic(BaseModel):
    model_config = ConfigDict(json_schema_extra={"description": "A job and its progress."})

    id: str
    state: JobStateName
    priority: int
    scene: str
    scene_hash: str
    settings: dict[str, Any]
    width: int
    height: int
    created_at: float
    started_at: float | None
    finished_at: float | None
    progress: JobProgress
    b: float | None = Field(None, description="MLT normalization (mean path contribution)")
    workers_busy: int = Field(description="tasks of this job running now")
    error: str | None
    result_exr: str | None = Field(None, description="URL path of the EXR once done")
    preview_png: str | None = Field(None, description="URL path of the latest preview")
    merge: MergeCounts | None = Field(None, description="the merger's own counts, once done")
    stats: JobStats
    counts: dict[str, float] = Field(description="sums of the kernel's unit counts")
    auto: dict[str, Any] | None = Field(
        None,
        description="integrator auto, once its pilot is done: the chosen integrator, each "
        "candidate's estimated relMSE and efficiency, and what was pruned or excluded, why",
    )

    @classmethod
    def from_job(cls, j: Job, now: float | None = None) -> JobPublic:
        now = time.time() if now is None else now
        base = f"/v1/jobs/{j.id}"
        return cls(
            id=j.id,
            state=j.state,
            priority=j.priority,
            scene=j.scene_name,
            scene_hash=j.scene_hash,
            settings=j.settings,
            width=j.width,
            height=j.height,
            created_at=j.created_at,
            started_at=j.started_at,
            finished_at=j.finished_at,
            progress=JobProgress(**j.progress(now)),
            b=j.b,
            workers_busy=max(0, j.running),
            error=j.error or None,
            result_exr=f"{base}/result.exr" if j.result_exr else None,
            preview_png=f"{base}/preview.png" if (j.preview_png or j.result_png) else None,
            merge=MergeCounts(
                units_folded=j.merge_units,
                folded_twice=j.merge_twice,
                lost=j.merge_lost,
                duplicates_ignored=j.merge_duplicates,
            )
            if j.state == "done"
            else None,
            stats=JobStats.from_job(j, now),
            counts={k: v for k, v in j.counts.items() if math.isfinite(v)},
            auto=(j.settings.get("options") or {}).get("auto"),
        )


class JobList(BaseModel):
    jobs: list[JobPublic]
    count: int


class TaskPublic(BaseModel):
    """One task of a job: a bootstrap range (b), the normalization (n) or a render unit (u)."""

    id: str = Field(description="b<i>, n0 or u<i>")
    kind: Literal["pilot", "choose", "bootstrap", "normalize", "unit"]
    index: int
    state: str = Field(
        description="waiting (not enqueued yet), queued, running, done, failed or dropped"
    )
    worker: str | None = Field(description="holder of the latest attempt")
    attempts: int = Field(description="claims so far (the fencing token)")
    failures: int
    cost: float | None = Field(None, description="relative cost (units)")
    claimed_at: float | None = Field(description="unix time of the latest claim")
    seconds: float | None = Field(description="compute time of the accepted attempt")
    finished_at: float | None = Field(description="claimed_at + seconds, once done")
    error: str | None


class TaskList(BaseModel):
    job_id: str
    tasks: list[TaskPublic]
    count: int
    total: int = Field(description="tasks of the job (before offset/limit/state)")
    by_state: dict[str, int]


class ProgressPoint(BaseModel):
    t: float = Field(description="unix time")
    tasks_done: int
    units_done: int
    fraction: float = Field(description="share of the render units' cost done, 0..1")


class ProgressHistory(BaseModel):
    """Progress over time, from the finish times of the job's tasks."""

    job_id: str
    created_at: float
    started_at: float | None
    points: list[ProgressPoint]


class SceneList(BaseModel):
    scenes: list[str] = Field(description="built-in scene names for POST /v1/jobs")


class ResultMetadata(BaseModel):
    """The final EXR's header: size, channels and attributes (``mltfarm:*`` and others)."""

    job_id: str
    width: int
    height: int
    channels: list[str]
    attributes: dict[str, Any]


class WorkerPublic(BaseModel):
    id: str
    host: str
    state: Literal["idle", "busy", "draining", "stopped", "lost"]
    procs: int
    current_task: str | None
    current_tasks: list[str]
    last_heartbeat: float | None
    tasks_done: int
    tasks_failed: int
    fenced: int = Field(
        0,
        description="calls about an attempt superseded by another (the host was cut off "
        "past its lease) that the farm answered LOST or STALE",
    )


class ComponentPublic(BaseModel):
    name: str = Field(description="api, scheduler, merger, worker, redis")
    supervisor: str | None = Field(None, description="the farm up that runs it, if any")
    instance: str | None = Field(None, description="host-pid of a self-reporting service")
    host: str
    state: Literal[
        "starting",
        "running",
        "restarting",
        "crash-looping",
        "stopped",
        "active",
        "standby",
        "lost",
        "unknown",
    ]
    pid: int | None = None
    restarts: int = 0
    restarts_last_window: int = Field(0, description="restarts within window_seconds")
    window_seconds: float | None = None
    last_exit: str | None = Field(None, description="e.g. 'killed by SIGKILL'")
    last_exit_at: float | None = None
    updated_at: float


class Health(BaseModel):
    status: Literal["ok", "degraded"]
    redis: bool
    crash_looping: list[str] = Field(
        default_factory=list,
        description="components restarted too often (supervisor/name); the farm still serves",
    )


class Error(BaseModel):
    detail: str

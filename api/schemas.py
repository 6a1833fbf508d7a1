"""Pydantic schemas of the REST API (request bodies and responses)."""

from __future__ import annotations

from typing import Any, Literal

from mltfarm.services.jobs import Job, RenderParams
from mltfarm.services.redis_keys import DEFAULT_PRIORITY, PRIORITIES
from pydantic import BaseModel, ConfigDict, Field

JobStateName = Literal[
    "queued", "bootstrapping", "rendering", "merging", "done", "failed", "canceled"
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

    @classmethod
    def from_job(cls, j: Job) -> JobPublic:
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
            progress=JobProgress(**j.progress()),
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
        )


class JobList(BaseModel):
    jobs: list[JobPublic]
    count: int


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

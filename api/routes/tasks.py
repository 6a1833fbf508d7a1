"""/v1/jobs/{id}/tasks, /history and /metadata: what a monitor shows about one job.

Tasks are read one record each from the state store, so a job's task records are read at
most once per ``TASKS_TTL`` seconds per API process, however many pages watch the job
(:class:`~mltfarm.api.conditional.SnapshotCache`); answers may be that much behind.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from typing import Annotated, Any

from fastapi import APIRouter, Depends, HTTPException, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from mltfarm.services.jobs import Job, JobState
from pydantic import BaseModel

from ..conditional import SnapshotCache, json_response, lazy_json, weak_etag
from ..deps import BackendDep, StorageDep, require_token
from ..schemas import (
    ProgressHistory,
    ProgressPoint,
    ResultMetadata,
    TaskList,
    TaskPublic,
)
from .jobs import COND, ERRORS, JobId, _get

router = APIRouter(prefix="/v1/jobs", tags=["jobs"], dependencies=[Depends(require_token)])
TASKS_TTL = 1.0
KINDS = {"p": "pilot", "c": "choose", "b": "bootstrap", "n": "normalize", "u": "unit"}
_tasks = SnapshotCache(TASKS_TTL, size=32)
_bodies = SnapshotCache(TASKS_TTL, size=128)
_metadata = SnapshotCache(math.inf, size=256)  # a finished job's EXR never changes


def task_ids(job: Job) -> list[str]:
    """Every task of the job in run order: p0.., c0 (auto), b0.., n0 (MLT), u0.."""
    tids = [f"p{i}" for i in range(job.n_pilot)] + (["c0"] if job.n_pilot else [])
    tids += [f"b{i}" for i in range(job.n_bootstrap)]
    if job.is_mlt:
        tids.append("n0")
    return tids + [f"u{i}" for i in range(job.n_units)]


def _num(rec: dict[str, str], key: str) -> float | None:
    try:
        v = float(rec[key])
    except (KeyError, ValueError):
        return None
    return v if math.isfinite(v) else None


def task_public(tid: str, rec: dict[str, str]) -> TaskPublic:
    state = rec.get("state") or "waiting"  # no record yet: its phase has not started
    seconds = _num(rec, "seconds") if state == "done" else None
    claimed = _num(rec, "claimed_at")
    return TaskPublic(
        id=tid,
        kind=KINDS[tid[0]],
        index=int(tid[1:]),
        state=state,
        worker=rec.get("worker") or None,
        attempts=int(_num(rec, "attempt") or 0),
        failures=int(_num(rec, "failures") or 0),
        cost=_num(rec, "cost"),
        claimed_at=claimed,
        seconds=seconds,
        finished_at=claimed + seconds if claimed is not None and seconds is not None else None,
        error=rec.get("error") or None,
    )


def _key(job: Job) -> tuple:
    # the job's counters: a change the API can see refreshes the snapshot at once
    return (job.id, job.state, job.bootstrap_done, job.units_done, job.running, job.norm)


def read_tasks(backend, job: Job) -> list[TaskPublic]:
    def compute() -> list[TaskPublic]:
        return [task_public(t, backend.task_info(job.id, t)) for t in task_ids(job)]

    return _tasks.get(_key(job), compute)


def cached_json(key: tuple, make: Callable[[], BaseModel]) -> tuple[bytes, str]:
    """(body, ETag) of a view of the tasks snapshot, serialized once per snapshot."""

    def compute() -> tuple[bytes, str]:
        body = make().model_dump_json().encode()
        return body, weak_etag(body)

    return _bodies.get(key, compute)


@router.get(
    "/{job_id}/tasks",
    response_model=TaskList,
    responses={**ERRORS, **COND},
    summary="The job's tasks: state, worker, attempts and duration of each",
    description=f"At most {TASKS_TTL:g} s behind the state store. Answers 304 to a matching "
    "If-None-Match.",
)
async def list_tasks(
    request: Request,
    job_id: JobId,
    backend: BackendDep,
    state: Annotated[str | None, Query(pattern=r"^[a-z]{1,16}$")] = None,
    offset: Annotated[int, Query(ge=0, le=1_000_000)] = 0,
    limit: Annotated[int, Query(ge=1, le=5000)] = 1000,
) -> Response:
    job = await run_in_threadpool(_get, backend, job_id)
    tasks = await run_in_threadpool(read_tasks, backend, job)

    def make() -> TaskList:
        by_state: dict[str, int] = {}
        for t in tasks:
            by_state[t.state] = by_state.get(t.state, 0) + 1
        sel = [t for t in tasks if state is None or t.state == state][offset : offset + limit]
        return TaskList(
            job_id=job.id, tasks=sel, count=len(sel), total=len(tasks), by_state=by_state
        )

    body, etag = cached_json(("tasks", *_key(job), state, offset, limit), make)
    return lazy_json(request, etag, lambda: body)


def history(job: Job, tasks: list[TaskPublic]) -> ProgressHistory:
    """Cumulative progress at each task's finish time (render units weighted by cost)."""
    done = sorted(
        ((t.finished_at, t) for t in tasks if t.state == "done" and t.finished_at is not None),
        key=lambda x: (x[0], x[1].id),
    )
    total = job.cost_total or float(job.n_units) or 1.0
    points: list[ProgressPoint] = []
    if job.started_at:
        points.append(ProgressPoint(t=job.started_at, tasks_done=0, units_done=0, fraction=0.0))
    n_tasks = n_units = 0
    cost = 0.0
    for at, t in done:
        n_tasks += 1
        if t.kind == "unit":
            n_units += 1
            cost += t.cost if t.cost is not None else 1.0
        frac = min(1.0, cost / total)
        points.append(ProgressPoint(t=at, tasks_done=n_tasks, units_done=n_units,
                                    fraction=frac))  # fmt: skip
    if job.state == JobState.DONE and job.finished_at:
        points.append(ProgressPoint(t=job.finished_at, tasks_done=n_tasks, units_done=n_units,
                                    fraction=1.0))  # fmt: skip
    return ProgressHistory(
        job_id=job.id, created_at=job.created_at, started_at=job.started_at, points=points
    )


@router.get(
    "/{job_id}/history",
    response_model=ProgressHistory,
    responses={**ERRORS, **COND},
    summary="Progress over time",
    description="One point per finished task. A time-budget job that stops early reaches "
    "fraction 1 when it is done. Answers 304 to a matching If-None-Match.",
)
async def progress_history(request: Request, job_id: JobId, backend: BackendDep) -> Response:
    job = await run_in_threadpool(_get, backend, job_id)
    tasks = await run_in_threadpool(read_tasks, backend, job)
    body, etag = cached_json(("history", *_key(job)), lambda: history(job, tasks))
    return lazy_json(request, etag, lambda: body)


def _jsonable(v: Any) -> Any:
    if isinstance(v, str):
        s = v.strip()
        if s[:1] in "{[":
            try:
                return json.loads(s)
            except ValueError:
                return v
        return v
    if isinstance(v, int | bool):
        return v
    if isinstance(v, float):
        return v if math.isfinite(v) else str(v)
    if isinstance(v, tuple | list):
        return [_jsonable(x) for x in v]
    return str(v)


def read_metadata(path: str, job_id: str) -> ResultMetadata:
    import OpenImageIO as oiio

    inp = oiio.ImageInput.open(path)
    if inp is None:
        raise HTTPException(404, detail="the EXR cannot be read")
    try:
        spec = inp.spec()
        attrs = {a.name: _jsonable(a.value) for a in spec.extra_attribs}
        return ResultMetadata(
            job_id=job_id,
            width=spec.width,
            height=spec.height,
            channels=list(spec.channelnames),
            attributes=attrs,
        )
    finally:
        inp.close()


@router.get(
    "/{job_id}/metadata",
    response_model=ResultMetadata,
    responses={**ERRORS, **COND},
    summary="The final EXR's header attributes",
)
async def result_metadata(
    request: Request, job_id: JobId, backend: BackendDep, storage: StorageDep
) -> Response:
    job = await run_in_threadpool(_get, backend, job_id)
    if job.state != JobState.DONE:
        raise HTTPException(409, detail=f"job is {job.state}, not done")
    if not job.result_exr or not storage.exists(job.result_exr):
        raise HTTPException(404, detail="not available yet")

    def read() -> Any:
        with storage.as_file(job.result_exr) as path:
            return read_metadata(str(path), job.id)

    meta = await run_in_threadpool(_metadata.get, (job.id, job.result_exr), read)
    return json_response(request, meta)

"""/v1/jobs: submit, list, inspect, download, cancel and delete jobs."""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Depends, HTTPException, Query, Request, Response
from fastapi import Path as PathParam
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse
from mltfarm.services.jobs import TERMINAL, JobState
from mltfarm.services.queue.base import live_slots
from pydantic import ValidationError
from starlette.datastructures import UploadFile

from ..conditional import NO_CACHE, lazy_json, matches, not_modified, records_etag, weak_etag
from ..deps import BackendDep, SettingsDep, StorageDep, get_kernel, require_token
from ..intake import InputError, Intake, validation_message
from ..schemas import (
    Error,
    JobCreate,
    JobList,
    JobPublic,
    JobSettings,
    JobStateName,
)

router = APIRouter(prefix="/v1/jobs", tags=["jobs"], dependencies=[Depends(require_token)])
JobId = Annotated[str, PathParam(pattern=r"^[A-Za-z0-9_.-]{1,64}$")]
ERRORS: dict[int | str, dict[str, Any]] = {
    s: {"model": Error} for s in (400, 401, 404, 409, 413, 415, 422)
}

_MULTIPART_SCHEMA = {
    "type": "object",
    "properties": {
        "job": {"type": "string", "description": "JobSettings as JSON (settings, priority)"},
        "scene": {"type": "string", "format": "binary", "description": "a .json or .xml"},
        "bundle": {
            "type": "string",
            "format": "binary",
            "description": ".zip or .tar(.gz) with the scene file and its meshes",
        },
        "scene_file": {"type": "string", "description": "the scene's path inside the bundle"},
    },
}


def _get(backend, job_id: str):
    job = backend.get_job(job_id)
    if job is None:
        raise HTTPException(404, detail=f"no job {job_id}")
    return job


def _params(obj: Any, model: type[JobSettings]) -> JobSettings:
    if not isinstance(obj, dict):
        raise InputError(422, "the job must be a JSON object")
    try:
        return model.model_validate(obj)
    except ValidationError as e:
        raise InputError(422, validation_message(e)) from e


async def _read_json(request: Request) -> Any:
    body = await request.body()
    try:
        return json.loads(body)
    except (ValueError, UnicodeDecodeError) as e:
        raise InputError(400, f"malformed JSON: {e}") from e
    except RecursionError as e:
        raise InputError(400, "malformed JSON: nested too deeply") from e


@router.post(
    "",
    status_code=201,
    response_model=JobPublic,
    responses=ERRORS,
    summary="Submit a job",
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {
                "application/json": {"schema": {"$ref": "#/components/schemas/JobCreate"}},
                "multipart/form-data": {"schema": _MULTIPART_SCHEMA},
            },
        }
    },
)
async def create_job(
    request: Request, backend: BackendDep, storage: StorageDep, fs: SettingsDep
) -> JobPublic:
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    tmpdir = None
    try:
        if ctype == "application/json":
            params = _params(await _read_json(request), JobCreate)
            scene = params.scene
            source: dict[str, Any] = (
                {"name": scene} if isinstance(scene, str) else {"inline": scene}
            )
        elif ctype == "multipart/form-data":
            try:
                form = await request.form(max_files=4, max_fields=16, max_part_size=1 << 20)
            except HTTPException:
                raise
            except Exception as e:
                raise InputError(400, f"malformed multipart body: {e}") from e
            raw = form.get("job") or "{}"
            if not isinstance(raw, str):
                raise InputError(400, "'job' must be a form field with JSON, not a file")
            try:
                obj = json.loads(raw)
            except (ValueError, RecursionError) as e:
                raise InputError(400, f"malformed JSON in 'job': {e}") from e
            params = _params(obj, JobSettings)
            tmpdir = tempfile.TemporaryDirectory(prefix="mltfarm-upload-")
            source = await _upload_source(form, params, Path(tmpdir.name))
        else:
            raise InputError(415, "send application/json or multipart/form-data")
        intake = Intake(storage, get_kernel(request), fs)
        slots = 1
        if params.time_budget:
            slots = await run_in_threadpool(live_slots, backend, fs.worker_silence)
        job, plan = await run_in_threadpool(intake.submit, params, source, slots)
        await run_in_threadpool(backend.create_job, job, plan)
        return JobPublic.from_job(job)
    except InputError as e:
        raise HTTPException(e.status, detail=e.detail) from e
    except RecursionError as e:
        raise HTTPException(400, detail="input nested too deeply") from e
    finally:
        if tmpdir is not None:
            tmpdir.cleanup()


async def _upload_source(form, params: JobSettings, tmp: Path) -> dict[str, Any]:
    files = {k: v for k, v in form.items() if isinstance(v, UploadFile)}
    if "bundle" in files:
        path = tmp / "bundle"
        await _save(files["bundle"], path)
        sf = form.get("scene_file")
        return {"bundle": path, "scene_file": sf if isinstance(sf, str) and sf else None}
    if "scene" in files:
        path = tmp / "scene"
        await _save(files["scene"], path)
        return {"file": path, "filename": files["scene"].filename or ""}
    if isinstance(params.scene, str):
        return {"name": params.scene}
    if isinstance(params.scene, dict):
        return {"inline": params.scene}
    raise InputError(400, "no scene: send a 'scene' file, a 'bundle', or a scene name in 'job'")


async def _save(up: UploadFile, path: Path) -> None:
    with open(path, "wb") as f:
        while chunk := await up.read(1 << 20):
            f.write(chunk)


COND: dict[int | str, dict[str, Any]] = {
    304: {"description": "Not modified (If-None-Match matched the ETag)"}
}


@router.get(
    "",
    response_model=JobList,
    responses={**ERRORS, **COND},
    summary="List jobs, newest first",
    description="Answers 304 to an If-None-Match with the current (weak) ETag.",
)
def list_jobs(
    request: Request,
    backend: BackendDep,
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    offset: Annotated[int, Query(ge=0, le=1_000_000)] = 0,
    state: JobStateName | None = None,
) -> Response:
    jobs = backend.list_jobs(limit=limit if state is None else 10_000, offset=offset)
    if state is not None:
        jobs = [j for j in jobs if j.state == state][:limit]

    def body() -> bytes:
        now = time.time()
        out = JobList(jobs=[JobPublic.from_job(j, now) for j in jobs], count=len(jobs))
        return out.model_dump_json().encode()

    # a job's public view is a function of its record (and the clock, for the ETA alone)
    return lazy_json(request, records_etag(j.to_fields() for j in jobs), body)


@router.get(
    "/{job_id}",
    response_model=JobPublic,
    responses={**ERRORS, **COND},
    summary="A job's state",
    description="Answers 304 to an If-None-Match with the current (weak) ETag.",
)
def get_job(request: Request, job_id: JobId, backend: BackendDep) -> Response:
    job = _get(backend, job_id)
    return lazy_json(
        request,
        records_etag([job.to_fields()]),
        lambda: JobPublic.from_job(job).model_dump_json().encode(),
    )


def _file(storage, rel: str, media: str, name: str) -> Response:
    """A file store serves the file; the Redis store, its bytes."""
    if not rel or not storage.exists(rel):
        raise HTTPException(404, detail="not available yet")
    path = storage.local_path(rel)
    if path is not None:
        return FileResponse(path, media_type=media, filename=name)
    try:
        data = storage.read_bytes(rel)
    except FileNotFoundError as e:
        raise HTTPException(404, detail="not available yet") from e
    disp = {"Content-Disposition": f'attachment; filename="{name}"'}
    return Response(data, media_type=media, headers=disp)


@router.get(
    "/{job_id}/result.exr",
    response_class=FileResponse,
    summary="The final EXR",
    responses={**ERRORS, 200: {"content": {"image/x-exr": {}}}},
)
def result_exr(job_id: JobId, backend: BackendDep, storage: StorageDep) -> Response:
    job = _get(backend, job_id)
    if job.state != JobState.DONE:
        raise HTTPException(409, detail=f"job is {job.state}, not done")
    return _file(storage, job.result_exr, "image/x-exr", f"{job.id}.exr")


@router.get(
    "/{job_id}/result.png",
    response_class=FileResponse,
    summary="The final PNG",
    responses={**ERRORS, 200: {"content": {"image/png": {}}}},
)
def result_png(job_id: JobId, backend: BackendDep, storage: StorageDep) -> Response:
    job = _get(backend, job_id)
    if job.state != JobState.DONE:
        raise HTTPException(409, detail=f"job is {job.state}, not done")
    return _file(storage, job.result_png, "image/png", f"{job.id}.png")


@router.get(
    "/{job_id}/preview.png",
    response_class=FileResponse,
    summary="The progressive preview (the final image once done)",
    description="Answers 304 to an If-None-Match with the current ETag, so a page can poll it.",
    responses={**ERRORS, **COND, 200: {"content": {"image/png": {}}}},
)
def preview_png(
    request: Request, job_id: JobId, backend: BackendDep, storage: StorageDep
) -> Response:
    job = _get(backend, job_id)
    rel = job.result_png if job.state == JobState.DONE else job.preview_png
    if not rel or not storage.exists(rel):
        raise HTTPException(404, detail="not available yet")
    try:
        etag = _preview_etag(rel, storage.stamp(rel))
        if matches(request, etag):
            return not_modified(etag)
        # The merger replaces the preview while pages read it: the bytes and the ETag come
        # from one version (one open file, or one read of the Redis store).
        data, stamp = storage.read_stamped(rel)
        etag = _preview_etag(rel, stamp)
    except FileNotFoundError as e:
        raise HTTPException(404, detail="not available yet") from e
    headers = {"ETag": etag, "Cache-Control": NO_CACHE,
               "Content-Disposition": f'inline; filename="{job.id}-preview.png"'}  # fmt: skip
    return Response(data, media_type="image/png", headers=headers)


def _preview_etag(rel: str, stamp: str) -> str:
    return weak_etag(f"{rel}:{stamp}".encode())


@router.post(
    "/{job_id}/cancel",
    response_model=JobPublic,
    responses=ERRORS,
    summary="Cancel: stop dispatching, drop queued tasks, stop running ones",
)
def cancel_job(job_id: JobId, backend: BackendDep) -> JobPublic:
    job = _get(backend, job_id)
    if job.state not in TERMINAL:
        backend.cancel_job(job_id)
    return JobPublic.from_job(_get(backend, job_id))


@router.delete(
    "/{job_id}",
    status_code=204,
    responses=ERRORS,
    summary="Delete a job (canceling it first) and its files",
)
def delete_job(job_id: JobId, backend: BackendDep, storage: StorageDep) -> Response:
    if not backend.delete_job(job_id):
        raise HTTPException(404, detail=f"no job {job_id}")
    storage.delete_job(job_id)
    return Response(status_code=204)

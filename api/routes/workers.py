"""/v1/workers: the farm's workers and what they run."""

from __future__ import annotations

import time

from fastapi import APIRouter, Depends, Request, Response
from pydantic import TypeAdapter

from ..conditional import conditional_json
from ..deps import BackendDep, SettingsDep, require_token
from ..schemas import Error, WorkerPublic

router = APIRouter(prefix="/v1/workers", tags=["workers"], dependencies=[Depends(require_token)])


@router.get(
    "",
    response_model=list[WorkerPublic],
    responses={401: {"model": Error}, 304: {"description": "Not modified"}},
    summary="Workers seen in the last day",
    description="A worker whose heartbeat is older than 3 heartbeat periods + 5 s is 'lost'. "
    "Answers 304 to an If-None-Match with the current ETag.",
)
def list_workers(request: Request, backend: BackendDep, fs: SettingsDep) -> Response:
    return conditional_json(request, _LIST.dump_json(worker_list(backend, fs)))


_LIST = TypeAdapter(list[WorkerPublic])


def worker_list(backend, fs) -> list[WorkerPublic]:
    now = time.time()
    out = []
    for w in backend.list_workers():
        state = w.get("state", "idle")
        hb = w.get("last_heartbeat")
        if state != "stopped" and hb is not None and now - float(hb) > fs.worker_silence:
            state = "lost"
        cur = list(w.get("current") or [])
        out.append(
            WorkerPublic(
                id=w["id"],
                host=w.get("host", ""),
                state=state,
                procs=int(w.get("procs", 1)),
                current_task=cur[0] if cur else None,
                current_tasks=cur,
                last_heartbeat=float(hb) if hb is not None else None,
                tasks_done=int(w.get("tasks_done", 0)),
                tasks_failed=int(w.get("tasks_failed", 0)),
                fenced=int(w.get("fenced", 0)),
            )
        )
    return out

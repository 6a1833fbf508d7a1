"""/healthz (open) and /metrics (Prometheus text, needs the token)."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse
from mltfarm.services.queue.base import TRANSIENT

from ..deps import BackendDep, require_token
from ..metrics import render_metrics
from ..schemas import Error, Health
from .components import component_views

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Health, responses={503: {"model": Health}})
def healthz(backend: BackendDep):
    """200 while the API can serve (a crash-looping component makes it ``degraded`` and is
    named, but the API and the rest of the farm still work); 503 without the state store."""
    ok = backend.ping()
    looping: list[str] = []
    if ok:
        try:
            looping = [
                f"{c.supervisor or c.instance}/{c.name}"
                for c in component_views(backend.list_components())
                if c.state == "crash-looping"
            ]
        except TRANSIENT:
            ok = False
    status = "ok" if ok and not looping else "degraded"
    body = Health(status=status, redis=ok, crash_looping=looping)
    return body if ok else JSONResponse(body.model_dump(), status_code=503)


@router.get(
    "/metrics",
    dependencies=[Depends(require_token)],
    response_class=Response,
    responses={200: {"content": {"text/plain": {}}}, 401: {"model": Error}},
)
async def metrics(request: Request) -> Response:
    body, ctype = await run_in_threadpool(render_metrics, request.app.state.backend)
    return Response(body, media_type=ctype)

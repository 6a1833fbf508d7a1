"""/healthz (open) and /metrics (Prometheus text, needs the token)."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse

from ..deps import BackendDep, require_token
from ..metrics import render_metrics
from ..schemas import Error, Health

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Health, responses={503: {"model": Health}})
def healthz(backend: BackendDep):
    ok = backend.ping()
    body = Health(status="ok" if ok else "degraded", redis=ok)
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

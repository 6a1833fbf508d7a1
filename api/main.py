"""The mltfarm REST API (``uvicorn --factory mltfarm.api.main:create_app``).

It stores jobs in the state store and files in the result store; it never imports worker
code. Scene files are validated here (compiled once), so bad input is a 4xx before any
worker sees it.
"""

from __future__ import annotations

from fastapi import FastAPI, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from mltfarm.services.queue import backend_for
from mltfarm.services.queue.base import TRANSIENT
from mltfarm.services.settings import FarmSettings
from mltfarm.services.storage import Storage
from starlette.types import ASGIApp, Message, Receive, Scope, Send

import mltfarm

from . import ui
from .routes import components, health, jobs, scenes, tasks, workers

DESCRIPTION = """Submit Metropolis light transport jobs, watch them render, download EXRs.

Every endpoint except `/healthz` needs `Authorization: Bearer $MLTFARM_API_TOKEN`."""


class BodyTooLarge(HTTPException):
    def __init__(self, limit: int) -> None:
        super().__init__(413, detail=f"request body is larger than {limit} bytes")


class BodyLimit:
    """Refuse bodies over ``limit`` bytes: by Content-Length up front, else while reading."""

    def __init__(self, app: ASGIApp, limit: int) -> None:
        self.app, self.limit = app, limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        for k, v in scope.get("headers", []):
            if k == b"content-length":
                try:
                    too_big = int(v) > self.limit
                except ValueError:
                    too_big = True
                if too_big:
                    resp = JSONResponse({"detail": BodyTooLarge(self.limit).detail}, 413)
                    return await resp(scope, receive, send)
        seen = 0

        async def limited() -> Message:
            nonlocal seen
            msg = await receive()
            if msg["type"] == "http.request":
                seen += len(msg.get("body", b""))
                if seen > self.limit:
                    raise BodyTooLarge(self.limit)
            return msg

        await self.app(scope, limited, send)


def create_app(settings: FarmSettings | None = None, backend=None) -> FastAPI:
    fs = settings or FarmSettings()
    if not fs.api_token:
        raise RuntimeError("MLTFARM_API_TOKEN is not set: the API refuses to run without one")
    app = FastAPI(title="mltfarm", version=mltfarm.__version__, description=DESCRIPTION)
    app.state.settings = fs
    app.state.backend = backend or backend_for(fs)
    app.state.storage = Storage.from_settings(fs)
    app.state.kernel = None
    app.include_router(health.router)
    app.include_router(jobs.router)
    app.include_router(tasks.router)
    app.include_router(scenes.router)
    app.include_router(workers.router)
    app.include_router(components.router)
    ui.install(app)
    app.add_middleware(BodyLimit, limit=fs.max_upload_bytes)

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        parts = []
        for err in exc.errors()[:5]:
            loc = ".".join(str(x) for x in err.get("loc", ()) if x != "body")
            parts.append(f"{loc}: {err.get('msg')}")
        return JSONResponse({"detail": "; ".join(parts) or "invalid request"}, 422)

    async def _unavailable(request: Request, exc: Exception) -> JSONResponse:
        return JSONResponse({"detail": f"state store unavailable: {exc}"}, 503)

    for exc_type in TRANSIENT:
        app.add_exception_handler(exc_type, _unavailable)

    _install_openapi(app)
    return app


def _install_openapi(app: FastAPI) -> None:
    from fastapi.openapi.utils import get_openapi

    from .schemas import JobCreate

    def openapi() -> dict:
        if app.openapi_schema:
            return app.openapi_schema
        spec = get_openapi(
            title=app.title, version=app.version, description=app.description, routes=app.routes
        )
        comps = spec.setdefault("components", {}).setdefault("schemas", {})
        js = JobCreate.model_json_schema(ref_template="#/components/schemas/{model}")
        for name, d in js.pop("$defs", {}).items():
            comps.setdefault(name, d)
        comps["JobCreate"] = js
        app.openapi_schema = spec
        return spec

    app.openapi = openapi  # type: ignore[method-assign]

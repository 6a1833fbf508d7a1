"""The web dashboard: static files served by the API at ``/ui/`` (``/`` redirects there).

Plain HTML, CSS and JavaScript modules, no build step. The page talks to the public REST
API only, with the bearer token the user types in (kept in the tab's sessionStorage).
Every response under ``/ui/`` carries a strict Content-Security-Policy: scripts and styles
from this origin only, nothing inline, no framing.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import FastAPI
from fastapi.responses import RedirectResponse
from fastapi.staticfiles import StaticFiles
from starlette.types import ASGIApp, Message, Receive, Scope, Send

STATIC = Path(__file__).resolve().parent / "static"

CSP = "; ".join(
    [
        "default-src 'none'",
        "script-src 'self'",
        "style-src 'self'",
        "img-src 'self' blob: data:",
        "connect-src 'self'",
        "base-uri 'none'",
        "form-action 'none'",
        "frame-ancestors 'none'",
    ]
)
HEADERS = [
    (b"content-security-policy", CSP.encode()),
    (b"x-content-type-options", b"nosniff"),
    (b"referrer-policy", b"no-referrer"),
    (b"x-frame-options", b"DENY"),
    (b"cache-control", b"no-cache"),  # revalidate (ETag) so an upgrade shows at once
]


class SecureHeaders:
    """Adds :data:`HEADERS` to every response of the wrapped app."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        async def send_with_headers(msg: Message) -> None:
            if msg["type"] == "http.response.start":
                names = {h for h, _ in HEADERS}
                kept = [(k, v) for k, v in msg.get("headers", []) if k.lower() not in names]
                msg["headers"] = kept + HEADERS
            await send(msg)

        await self.app(scope, receive, send_with_headers)


def install(app: FastAPI) -> None:
    """Mount the dashboard on ``app``: ``/ui/`` and the redirect from ``/``."""

    @app.get("/", include_in_schema=False)
    def root() -> RedirectResponse:
        return RedirectResponse("/ui/", status_code=307)

    app.mount("/ui", SecureHeaders(StaticFiles(directory=STATIC, html=True)), name="ui")

"""Conditional GETs (ETag / If-None-Match) and a short-lived snapshot cache.

Dashboards poll. A poll whose answer has not changed gets ``304 Not Modified`` with no
body, so a page left open costs a request, not a download and a re-render.

The ETags are weak (``W/"..."``): they identify the *state* of a resource. A job's ETag
comes from its state-store record, so a poll that matches costs one read and no
serialization, and fields derived from the clock alone (``eta_seconds``,
``stats.work_per_second``) do not change it. A client that gets a 304 keeps its copy and
counts the ETA down itself.
"""

from __future__ import annotations

import hashlib
import json
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable
from typing import Any

from fastapi import Request, Response
from pydantic import BaseModel

import mltfarm

NO_CACHE = "no-cache"  # the browser may store it but must revalidate every time


def weak_etag(data: bytes) -> str:
    return 'W/"' + hashlib.blake2b(data, digest_size=12).hexdigest() + '"'


def matches(request: Request, etag: str) -> bool:
    """If-None-Match against ``etag`` with the weak comparison (RFC 9110 13.1.2)."""
    header = request.headers.get("if-none-match")
    if not header:
        return False
    if header.strip() == "*":
        return True
    bare = etag.removeprefix("W/")
    return any(t.strip().removeprefix("W/") == bare for t in header.split(","))


def not_modified(etag: str) -> Response:
    return Response(status_code=304, headers={"ETag": etag, "Cache-Control": NO_CACHE})


def conditional_json(request: Request, body: bytes, state: bytes | None = None) -> Response:
    """``body`` (JSON), or a 304 when the ETag of ``state`` (default: the body) matches."""
    etag = weak_etag(body if state is None else state)
    if matches(request, etag):
        return not_modified(etag)
    return Response(
        body, media_type="application/json", headers={"ETag": etag, "Cache-Control": NO_CACHE}
    )


def lazy_json(request: Request, etag: str, body: Callable[[], bytes]) -> Response:
    """A 304 when ``etag`` matches, else ``body()`` (so a match costs no serialization)."""
    if matches(request, etag):
        return not_modified(etag)
    return Response(
        body(), media_type="application/json", headers={"ETag": etag, "Cache-Control": NO_CACHE}
    )


def records_etag(records: Iterable[dict[str, str]]) -> str:
    """The ETag of a view computed from state-store records alone (with the API version,
    since a new version may present the same records differently)."""
    h = hashlib.blake2b(mltfarm.__version__.encode(), digest_size=12)
    for r in records:
        h.update(json.dumps(r, sort_keys=True).encode())
        h.update(b"\0")
    return 'W/"' + h.hexdigest() + '"'


def json_response(request: Request, model: BaseModel) -> Response:
    """The model as JSON, or a 304 when it is unchanged."""
    return conditional_json(request, model.model_dump_json().encode())


class SnapshotCache:
    """Values computed at most once per ``ttl`` seconds per key, shared by all callers.

    For reads that cost one state-store round trip per task (a job's units): however many
    dashboards watch a job, the API reads its tasks at most once per ``ttl``. Bounded to
    ``size`` keys, least recently used out first.
    """

    def __init__(self, ttl: float, size: int = 64) -> None:
        self.ttl, self.size = ttl, size
        self._data: OrderedDict[Any, tuple[float, Any]] = OrderedDict()
        self._lock = threading.Lock()
        self._key_locks: dict[Any, threading.Lock] = {}

    def get(self, key: Any, compute: Callable[[], Any]) -> Any:
        hit = self._fresh(key)
        if hit is not None:
            return hit[1]
        with self._lock:
            klock = self._key_locks.setdefault(key, threading.Lock())
        with klock:  # concurrent misses on one key compute it once
            hit = self._fresh(key)
            if hit is not None:
                return hit[1]
            value = compute()
            with self._lock:
                self._data[key] = (time.monotonic(), value)
                self._data.move_to_end(key)
                while len(self._data) > self.size:
                    old, _ = self._data.popitem(last=False)
                    self._key_locks.pop(old, None)
            return value

    def _fresh(self, key: Any) -> tuple[float, Any] | None:
        with self._lock:
            hit = self._data.get(key)
            if hit is None or time.monotonic() - hit[0] > self.ttl:
                return None
            self._data.move_to_end(key)
            return hit

    def invalidate(self, key: Any) -> None:
        with self._lock:
            self._data.pop(key, None)

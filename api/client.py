"""A small HTTP client for the API (used by ``mltfarm submit`` and the tests)."""

from __future__ import annotations

import io
import json
import time
import zipfile
from pathlib import Path
from typing import Any

import httpx


class ApiError(RuntimeError):
    def __init__(self, status: int, detail: str) -> None:
        super().__init__(f"HTTP {status}: {detail}")
        self.status, self.detail = status, detail


def referenced_files(scene: Path) -> list[Path]:
    """Mesh files a .json or .xml scene refers to (relative to its folder)."""
    import re

    text = scene.read_text(errors="replace")
    if scene.suffix.lower() == ".json":
        names = re.findall(r'"filename"\s*:\s*"([^"]+)"', text)
    else:
        names = re.findall(r'name\s*=\s*"filename"\s+value\s*=\s*"([^"]+)"', text)
        names += re.findall(r'value\s*=\s*"([^"]+)"\s+name\s*=\s*"filename"', text)
    return [Path(n) for n in dict.fromkeys(names)]


def make_bundle(scene: Path) -> bytes:
    """A zip with the scene file and the files it refers to, paths relative to its folder."""
    buf = io.BytesIO()
    base = scene.parent
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.write(scene, scene.name)
        for rel in referenced_files(scene):
            p = (base / rel).resolve()
            if p.is_file() and base.resolve() in p.parents:
                zf.write(p, p.relative_to(base.resolve()).as_posix())
    return buf.getvalue()


class FarmClient:
    def __init__(self, api: str, token: str | None, timeout: float = 60.0) -> None:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.http = httpx.Client(base_url=api.rstrip("/"), headers=headers, timeout=timeout)

    def _check(self, r: httpx.Response) -> httpx.Response:
        if r.status_code >= 400:
            try:
                detail = r.json().get("detail", r.text)
            except ValueError:
                detail = r.text
            raise ApiError(r.status_code, str(detail))
        return r

    def submit(self, scene: str, settings: dict[str, Any]) -> dict[str, Any]:
        path = Path(scene)
        if path.suffix.lower() in (".json", ".xml"):
            if not path.is_file():
                raise FileNotFoundError(f"scene file not found: {path}")
            job = json.dumps(settings)
            if referenced_files(path):
                files = {"bundle": ("scene.zip", make_bundle(path), "application/zip")}
                data = {"job": job, "scene_file": path.name}
            else:
                files = {"scene": (path.name, path.read_bytes(), "application/octet-stream")}
                data = {"job": job}
            return self._check(self.http.post("/v1/jobs", data=data, files=files)).json()
        return self._check(self.http.post("/v1/jobs", json={**settings, "scene": scene})).json()

    def job(self, job_id: str) -> dict[str, Any]:
        return self._check(self.http.get(f"/v1/jobs/{job_id}")).json()

    def cancel(self, job_id: str) -> dict[str, Any]:
        return self._check(self.http.post(f"/v1/jobs/{job_id}/cancel")).json()

    def download(self, job_id: str, name: str, out: Path) -> Path:
        r = self._check(self.http.get(f"/v1/jobs/{job_id}/{name}"))
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_bytes(r.content)
        return out

    def wait(self, job_id: str, on_update=None, poll: float = 1.0, timeout: float | None = None):
        t0 = time.monotonic()
        while True:
            j = self.job(job_id)
            if on_update:
                on_update(j)
            if j["state"] in ("done", "failed", "canceled"):
                return j
            if timeout is not None and time.monotonic() - t0 > timeout:
                raise TimeoutError(f"job {job_id} still {j['state']} after {timeout} s")
            time.sleep(poll)

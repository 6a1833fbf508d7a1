"""A real ``mltfarm farm up`` on loopback (its own redis-server on a free port) for the
dashboard's browser tests and the polling-load measurement."""

from __future__ import annotations

import contextlib
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


TOKEN = "dashboard-test-token"
FAST = {
    # A worker that stops heartbeating is "lost" after 3 heartbeats + 5 s = 8 s.
    "MLTFARM_LEASE_SECONDS": "3",
    "MLTFARM_IDLE_WAIT_SECONDS": "0.5",
    "MLTFARM_TICK_SECONDS": "0.2",
    "MLTFARM_PREVIEW_INTERVAL_SECONDS": "0.5",
    "MLTFARM_CHECKPOINT_INTERVAL_SECONDS": "1",
    "MLTFARM_SHUTDOWN_GRACE_SECONDS": "3",
}


class FarmUp:
    def __init__(self, tmp: Path, workers: int = 2, **env: str) -> None:
        self.tmp = tmp
        self.port = free_port()
        self.env = {**os.environ, "MLTFARM_API_TOKEN": TOKEN, **FAST, **env}
        self.env.pop("MLTFARM_REDIS_URL", None)
        self.workers = workers
        self.proc: subprocess.Popen | None = None
        self.extra: dict[str, subprocess.Popen] = {}
        self.redis_url = ""

    @property
    def api(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def headers(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {TOKEN}"}

    def start(self, timeout: float = 90) -> FarmUp:
        log = open(self.tmp / "farm.log", "w")  # noqa: SIM115 (the child owns it)
        cmd = [sys.executable, "-m", "mltfarm.cli", "farm", "up", "--workers", str(self.workers)]
        cmd += ["--port", str(self.port), "--data", str(self.tmp / "data")]
        self.proc = subprocess.Popen(
            cmd, env=self.env, stdout=subprocess.PIPE, stderr=log, text=True,
            start_new_session=True,
        )  # fmt: skip
        assert self.proc.stdout is not None
        first = self.proc.stdout.readline()
        m = re.search(r"redis (redis://\S+)", first)
        if not m:
            self.stop()
            raise RuntimeError(f"farm up said {first!r}: {self.log()}")
        self.redis_url = m.group(1)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(self.api + "/healthz", timeout=2).status_code == 200:
                    return self
            if self.proc.poll() is not None:
                break
            time.sleep(0.2)
        self.stop()
        raise RuntimeError("farm up did not serve /healthz: " + self.log())

    def log(self) -> str:
        p = self.tmp / "farm.log"
        return p.read_text()[-4000:] if p.exists() else ""

    def get(self, path: str, **kw) -> httpx.Response:
        return httpx.get(self.api + path, headers=self.headers, timeout=30, **kw)

    def post(self, path: str, **kw) -> httpx.Response:
        return httpx.post(self.api + path, headers=self.headers, timeout=120, **kw)

    def submit(self, **job) -> dict:
        r = self.post("/v1/jobs", json=job)
        assert r.status_code == 201, r.text
        return r.json()

    def wait_job(self, job_id: str, states: set[str], timeout: float = 300) -> dict:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            j = self.get(f"/v1/jobs/{job_id}").json()
            if j["state"] in states:
                return j
            time.sleep(0.3)
        raise AssertionError(f"job {job_id} still {j['state']} after {timeout} s")

    def start_worker(self, name: str, procs: int = 1) -> subprocess.Popen:
        """One more ``mltfarm worker`` on the farm's Redis (farm up does not watch it)."""
        env = {**self.env, "MLTFARM_REDIS_URL": self.redis_url,
               "MLTFARM_STORAGE_DIR": str(self.tmp / "data" / "results")}  # fmt: skip
        log = open(self.tmp / f"{name}.log", "w")  # noqa: SIM115
        p = subprocess.Popen(
            [sys.executable, "-m", "mltfarm.cli", "worker", "--procs", str(procs)],
            env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
        )  # fmt: skip
        self.extra[name] = p
        return p

    def stop(self) -> None:
        for p in self.extra.values():
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGKILL)
                p.wait(10)
        if self.proc and self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(60)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(10)

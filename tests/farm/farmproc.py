"""A farm of real processes for integration tests: api (uvicorn), scheduler, merger, workers."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
from mltfarm.api.client import FarmClient

from .conftest import free_port

TOKEN = "farm-test-token"


# Long enough for a 0.5 s fake task to finish on a loaded machine, far shorter than
# the 30 s one that must be handed back.
GRACE_SECONDS = 5.0


class Farm:
    def __init__(
        self, tmp: Path, redis_url: str, kernel: str, lease: float = 2.0, **env: str
    ) -> None:
        self.tmp = tmp
        self.tmp.mkdir(parents=True, exist_ok=True)
        self.storage = tmp / "results"
        self.redis_url = redis_url
        self.env = dict(os.environ)
        self.env.update(
            {
                "MLTFARM_REDIS_URL": redis_url,
                "MLTFARM_STORAGE_DIR": str(self.storage),
                "MLTFARM_API_TOKEN": TOKEN,
                "MLTFARM_KERNEL_MODULE": kernel,
                "MLTFARM_LEASE_SECONDS": str(lease),
                "MLTFARM_IDLE_WAIT_SECONDS": "0.5",
                "MLTFARM_TICK_SECONDS": "0.2",
                "MLTFARM_PREVIEW_INTERVAL_SECONDS": "0.5",
                "MLTFARM_CHECKPOINT_INTERVAL_SECONDS": "0.5",
                "MLTFARM_SHUTDOWN_GRACE_SECONDS": str(GRACE_SECONDS),
                "MLTFARM_LOG_LEVEL": "INFO",
            }
        )
        self.env.update(env)
        self.own_dirs = env.get("MLTFARM_RESULT_STORE") == "redis"
        self.procs: dict[str, subprocess.Popen] = {}
        self.port = 0
        self._n = 0

    @property
    def api(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def client(self, token: str | None = TOKEN) -> FarmClient:
        return FarmClient(self.api, token)

    def start(self, name: str, *args: str) -> subprocess.Popen:
        self._n += 1
        log = open(self.tmp / f"{name}.{self._n}.log", "w")  # noqa: SIM115 (the child owns it)
        env = dict(self.env)
        if self.own_dirs:  # a folder of its own: proves that nothing is shared on disk
            env["MLTFARM_STORAGE_DIR"] = str(self.tmp / f"disk-{name}")
        p = subprocess.Popen(
            [sys.executable, "-m", "mltfarm.cli", *args],
            env=env,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        self.procs[name] = p
        return p

    def start_api(self) -> None:
        self.port = free_port()
        self.start("api", "api", "--host", "127.0.0.1", "--port", str(self.port))
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            try:
                if httpx.get(self.api + "/healthz", timeout=1).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        raise RuntimeError("API did not come up: " + self.logs("api"))

    def start_worker(self, name: str, procs: int = 1) -> subprocess.Popen:
        return self.start(name, "worker", "--procs", str(procs))

    def up(self, workers: int = 2) -> Farm:
        self.start_api()
        self.start("scheduler", "scheduler")
        self.start("merger", "merger")
        for i in range(workers):
            self.start_worker(f"worker{i}")
        return self

    def signal(self, name: str, sig: int) -> None:
        p = self.procs[name]
        os.killpg(p.pid, sig)
        if sig == signal.SIGKILL:
            p.wait(10)

    def logs(self, name: str) -> str:
        return "\n".join(p.read_text()[-3000:] for p in sorted(self.tmp.glob(f"{name}.*.log")))

    def down(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGTERM)
        for p in self.procs.values():
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(5)

    def workers(self) -> list[dict]:
        r = httpx.get(self.api + "/v1/workers", headers={"Authorization": f"Bearer {TOKEN}"})
        r.raise_for_status()
        return r.json()

    def wait_for(self, cond, timeout: float, what: str, poll: float = 0.1):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            v = cond()
            if v:
                return v
            time.sleep(poll)
        raise AssertionError(f"timed out waiting for {what}")


_REF: dict[str, bytes] = {}


def reference(tmp_path_factory, kernel: str, scene: str, settings: dict) -> bytes:
    """The EXR ``mltfarm render`` writes for the same job (the embedded local farm)."""
    import json

    from mltfarm.services.jobs import RenderParams
    from mltfarm.services.settings import FarmSettings

    from mltfarm.local import render_local

    key = json.dumps([kernel, scene, settings], sort_keys=True)
    if key not in _REF:
        out = tmp_path_factory.mktemp("ref") / "ref.exr"
        fs = FarmSettings(kernel_module=kernel, lease_seconds=5, idle_wait_seconds=0.5)
        r = render_local(scene, RenderParams(**settings), out, workers=2, settings=fs)
        _REF[key] = r.exr.read_bytes()
    return _REF[key]


def result_exr(farm: Farm, job_id: str) -> bytes:
    r = httpx.get(f"{farm.api}/v1/jobs/{job_id}/result.exr",
                  headers={"Authorization": f"Bearer {TOKEN}"}, timeout=60)  # fmt: skip
    assert r.status_code == 200, r.text
    return r.content


def run_job(farm: Farm, scene: str, settings: dict, timeout: float = 120) -> tuple[dict, bytes]:
    c = farm.client()
    job = c.submit(scene, settings)
    done = c.wait(job["id"], poll=0.2, timeout=timeout)
    assert done["state"] == "done", done
    return done, result_exr(farm, job["id"])


def assert_merged_once(job: dict) -> None:
    """The merger's own counts: every planned unit in the image once, none lost."""
    m = job["merge"]
    assert m is not None, job
    n = job["progress"]["units_total"]
    assert (m["units_folded"], m["folded_twice"], m["lost"]) == (n, 0, 0), m

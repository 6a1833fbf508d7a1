"""A farm spread over namespaces: Redis (AOF), API, scheduler and merger on the server host,
one ``mltfarm worker`` per worker host. No folder is shared: results go through Redis and
every process gets its own empty MLTFARM_STORAGE_DIR."""

from __future__ import annotations

import contextlib
import os
import shutil
import sys
import time
from pathlib import Path
from typing import Any

from .hosts import Topology

TOKEN = "netns-token"
FAKE = "tests.farm.fake_kernel"
REPO = Path(__file__).resolve().parents[2]


class HostFarm:
    def __init__(self, tmp: Path, topo: Topology, lease: float = 3.0, unit_seconds: float = 2.0):
        self.tmp, self.topo = tmp, topo
        self.tmp.mkdir(parents=True, exist_ok=True)
        self.env = {
            **os.environ,
            "PYTHONPATH": str(REPO),
            "MLTFARM_API_TOKEN": TOKEN,
            "MLTFARM_KERNEL_MODULE": FAKE,
            "MLTFARM_RESULT_STORE": "redis",
            "MLTFARM_LEASE_SECONDS": str(lease),
            "MLTFARM_IDLE_WAIT_SECONDS": "0.5",
            "MLTFARM_TICK_SECONDS": "0.2",
            "MLTFARM_CHECKPOINT_INTERVAL_SECONDS": "0.5",
            "MLTFARM_PREVIEW_INTERVAL_SECONDS": "1",
            "MLTFARM_FAKE_UNIT_SECONDS": str(unit_seconds),
            "MLTFARM_LOG_LEVEL": "INFO",
        }
        self.redis_args = [shutil.which("redis-server") or "redis-server", "--port", "6379",
                           "--bind", "0.0.0.0", "--protected-mode", "no", "--dir",
                           str(tmp / "redis"), "--appendonly", "yes", "--appendfsync", "always",
                           "--save", ""]  # fmt: skip
        self.redis: Any = None
        self.lease = lease

    def _env(self, name: str, redis_ip: str) -> dict[str, str]:
        return {**self.env, "MLTFARM_REDIS_URL": f"redis://{redis_ip}:6379/0",
                "MLTFARM_STORAGE_DIR": str(self.tmp / f"disk-{name}")}  # fmt: skip

    def _start(self, ns: str, name: str, redis_ip: str, *args: str):
        return self.topo.run(ns, [sys.executable, "-m", "mltfarm.cli", *args],
                             self._env(name, redis_ip), self.tmp / f"{name}.log")  # fmt: skip

    def start_redis(self) -> None:
        (self.tmp / "redis").mkdir(exist_ok=True)
        self.redis = self.topo.run(self.topo.server, self.redis_args, self.env,
                                   self.tmp / "redis.log")  # fmt: skip
        self.wait(lambda: self.inside(lambda r: r.ping()), 30, "redis")

    def up(self) -> HostFarm:
        srv = self.topo.server
        self.start_redis()
        self._start(srv, "api", "127.0.0.1", "api", "--host", "0.0.0.0", "--port", "8000")
        self._start(srv, "scheduler", "127.0.0.1", "scheduler")
        self._start(srv, "merger", "127.0.0.1", "merger")
        for i, h in enumerate(self.topo.hosts, start=1):
            self._start(h, f"w{i}", self.topo.server_ip(h), "worker", "--procs", "1",
                        "--id", f"w{i}")  # fmt: skip
        self.wait(lambda: self.api("GET", "/healthz").status_code == 200, 60, "the API")
        self.wait(lambda: len(self.inside(lambda r: r.zrange("{mltfarm}:workers", 0, -1))) ==
                  len(self.topo.hosts), 60, "the workers")  # fmt: skip
        return self

    # -- talking to the farm from the server host ------------------------------------------------
    def inside(self, fn):
        """``fn(redis_client)`` on the server host."""

        def call():
            import redis

            if not hasattr(self, "_r"):
                self._r = redis.Redis(host="127.0.0.1", port=6379, decode_responses=True,
                                      socket_timeout=10)  # fmt: skip
            return fn(self._r)

        return self.topo.inside(call)

    def api(self, method: str, path: str, **kw):
        def call():
            import httpx

            if not hasattr(self, "_http"):
                self._http = httpx.Client(base_url="http://127.0.0.1:8000", timeout=30,
                                          headers={"Authorization": f"Bearer {TOKEN}"})  # fmt: skip
            return self._http.request(method, path, **kw)

        return self.topo.inside(call)

    def backend(self, fn):
        """``fn(RedisBackend)`` on the server host."""

        def call(_r):
            from mltfarm.services.queue.redis_backend import RedisBackend

            if not hasattr(self, "_b"):
                self._b = RedisBackend("redis://127.0.0.1:6379/0")
            return fn(self._b)

        return self.inside(call)

    def submit(self, **job) -> str:
        r = self.api("POST", "/v1/jobs", json=job)
        assert r.status_code == 201, r.text
        return r.json()["id"]

    def job(self, jid: str) -> dict:
        r = self.api("GET", f"/v1/jobs/{jid}")
        r.raise_for_status()
        return r.json()

    def wait_job(self, jid: str, timeout: float = 180) -> dict:
        def done():
            try:
                j = self.job(jid)
            except Exception:
                return None  # the API may be reconnecting to a restarted Redis
            return j if j["state"] in ("done", "failed", "canceled") else None

        return self.wait(done, timeout, f"job {jid}")

    def exr(self, jid: str) -> bytes:
        r = self.api("GET", f"/v1/jobs/{jid}/result.exr")
        assert r.status_code == 200, r.text
        return r.content

    def wait(self, cond, timeout: float, what: str, poll: float = 0.1):
        deadline = time.monotonic() + timeout
        last: Exception | None = None
        while time.monotonic() < deadline:
            try:
                v = cond()
            except Exception as e:  # a host or Redis is down on purpose
                v, last = None, e
            if v:
                return v
            time.sleep(poll)
        self.dump_stacks()
        raise AssertionError(f"timed out waiting for {what} (last error: {last})\n"
                             + self.state() + "\n" + self.logs())  # fmt: skip

    def state(self) -> str:
        """The dispatch index and every job's counters, queue and leases (for failures)."""

        def read(r) -> str:
            out = [f"ready: {r.zrange('{mltfarm}:ready', 0, -1, withscores=True)}"]
            for jid in r.zrange("{mltfarm}:jobs", 0, -1):
                k = f"mltfarm:job:{{{jid}}}"
                j = r.hmget(k, ["state", "running", "queued", "units_done"])
                out.append(f"{jid}: state/running/queued/done {j} queue {r.llen(k + ':queue')}"
                           f" leases {r.zrange(k + ':leases', 0, -1, withscores=True)}"
                           f" wfail {r.hgetall(k + ':wfail')}")  # fmt: skip
            return "\n".join(out)

        try:
            return self.inside(read)
        except Exception as e:
            return f"(state unreadable: {e})"

    def dump_stacks(self) -> None:
        """Every farm process prints its threads' stacks to its log (SIGUSR1)."""
        import signal

        for p in self.topo.procs:
            with contextlib.suppress(ProcessLookupError):
                if p is not self.redis:
                    os.kill(p.pid, signal.SIGUSR1)
        time.sleep(1.0)

    def logs(self) -> str:
        return "\n".join(f"--- {p.name}\n" + p.read_text(errors="replace")[-6000:]
                         for p in sorted(self.tmp.glob("*.log")))  # fmt: skip

    def disk_used(self) -> list[Path]:
        return [p for d in self.tmp.glob("disk-*") for p in d.rglob("*") if p.is_file()]

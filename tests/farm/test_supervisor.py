"""farm up supervises: restarts with backoff, crash-loop reports, and a SIGKILLed worker agent
that costs the job nothing (bitwise the local render, 0 units lost, 0 folded twice)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import warnings

import httpx
import pytest
from mltfarm.api.main import create_app
from mltfarm.services.queue.memory import MemoryBackend
from mltfarm.services.settings import FarmSettings
from mltfarm.services.supervisor import ComponentSpec, Supervisor, SupervisorConfig, describe_exit

from .conftest import FAKE, free_port

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from fastapi.testclient import TestClient

PY = sys.executable


def _until(cond, timeout: float, what: str, poll: float = 0.05):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = cond()
        if v:
            return v
        time.sleep(poll)
    raise AssertionError(f"timed out waiting for {what}")


def _drive(sup: Supervisor, stop_when, timeout: float):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        sup.poll()
        if stop_when():
            return
        time.sleep(0.02)
    raise AssertionError("supervisor condition not reached")


# -- the supervisor itself ---------------------------------------------------------------------
def test_exit_status_is_described():
    assert describe_exit(-9) == "killed by SIGKILL"
    assert describe_exit(3) == "exited with code 3"


def test_a_dead_component_is_restarted_with_backoff_and_the_others_keep_running():
    published: list[list[dict]] = []
    cfg = SupervisorConfig(backoff_initial=0.1, backoff_max=0.4, crash_loop_restarts=100)
    sup = Supervisor(
        [
            ComponentSpec("flaky", [PY, "-c", "import sys; sys.exit(3)"]),
            ComponentSpec("steady", [PY, "-c", "import time; time.sleep(60)"]),
        ],
        cfg,
        publish=lambda recs, final: published.append(recs),
    )
    sup.start()
    try:
        steady = sup.children[1].proc
        starts: list[float] = []
        delays: list[float] = []
        last = None
        while len(starts) < 5:
            sup.poll()
            p = sup.children[0].proc
            if p is not None and p is not last:
                starts.append(time.monotonic())
                delays.append(sup.children[0].backoff)
                last = p
            time.sleep(0.01)
        assert delays == [0.0, 0.1, 0.2, 0.4, 0.4]  # doubling, capped at backoff_max
        gaps = [b - a for a, b in zip(starts, starts[1:], strict=False)]
        assert all(g >= d for g, d in zip(gaps, delays[1:], strict=True)), (gaps, delays)
        st = {r["name"]: r for r in sup.status()}
        assert st["flaky"]["restarts"] >= 3 and st["flaky"]["last_exit"] == "exited with code 3"
        assert st["steady"]["restarts"] == 0 and sup.children[1].proc is steady
        assert steady.poll() is None
    finally:
        sup.shutdown()
    assert sup.children[1].proc.returncode is not None
    assert published


def test_crash_looping_is_reported_and_cleared_once_stable(monkeypatch):
    cfg = SupervisorConfig(
        backoff_initial=0.02, backoff_max=0.05, crash_loop_restarts=3, crash_loop_window=1.0
    )
    flag = os.environ.get("TMPDIR", "/tmp") + f"/mltfarm-sup-{os.getpid()}"
    code = (
        f"import os, sys, time\np = {flag!r}\nif os.path.exists(p): time.sleep(60)\nsys.exit(1)\n"
    )
    sup = Supervisor([ComponentSpec("worker", [PY, "-c", code])], cfg)
    sup.start()
    try:
        _drive(sup, lambda: sup.status()[0]["state"] == "crash-looping", 20)
        rec = sup.status()[0]
        assert rec["restarts_last_window"] >= 3 and rec["last_exit"] == "exited with code 1"
        open(flag, "w").close()  # the next start stays up
        _drive(sup, lambda: sup.status()[0]["state"] == "running", 20)
    finally:
        sup.shutdown()
        os.unlink(flag)


# -- what the API makes of the published states ------------------------------------------------
def test_healthz_names_a_crash_looping_component_and_still_serves(tmp_path):
    b = MemoryBackend()
    fs = FarmSettings(api_token="t", storage_dir=tmp_path)
    now = time.time()
    base = {"supervisor": "host-1", "host": "host", "updated_at": now, "heartbeat_seconds": 2}
    b.report_components(
        [
            {**base, "name": "api", "state": "running", "pid": 10},
            {
                **base,
                "name": "worker",
                "state": "crash-looping",
                "restarts": 7,
                "restarts_last_window": 6,
                "last_exit": "killed by SIGKILL",
            },  # fmt: skip
            {
                "name": "merger",
                "instance": "h-5",
                "host": "h",
                "state": "active",
                "updated_at": now - 60,
                "heartbeat_seconds": 2,
            },  # fmt: skip
        ]
    )
    with TestClient(create_app(fs, b)) as c:
        h = c.get("/healthz")
        assert h.status_code == 200
        assert h.json() == {"status": "degraded", "redis": True, "crash_looping": ["host-1/worker"]}
        comps = c.get("/v1/components", headers={"Authorization": "Bearer t"}).json()
        by = {x["name"]: x for x in comps}
        assert by["worker"]["state"] == "crash-looping" and by["worker"]["restarts"] == 7
        assert by["merger"]["state"] == "lost"  # stopped beating a minute ago
        assert c.get("/v1/components").status_code == 401
        b.remove_components("host-1")
        assert c.get("/healthz").json()["status"] == "ok"


# -- farm up end to end ------------------------------------------------------------------------
SLOW = ["--integrator", "pt", "--spp", "40", "--seed", "5"]  # 10 fake units of 0.5 s


def _farm_env(tmp_path, **extra) -> dict[str, str]:
    return {
        **os.environ,
        "MLTFARM_API_TOKEN": "up-token",
        "MLTFARM_KERNEL_MODULE": FAKE,
        "MLTFARM_LEASE_SECONDS": "2",
        "MLTFARM_IDLE_WAIT_SECONDS": "0.5",
        "MLTFARM_TICK_SECONDS": "0.2",
        "MLTFARM_CHECKPOINT_INTERVAL_SECONDS": "0.5",
        "MLTFARM_SHUTDOWN_GRACE_SECONDS": "3",
        "MLTFARM_LOG_LEVEL": "INFO",
        **extra,
    }


class FarmUp:
    def __init__(self, tmp_path, **env: str) -> None:
        self.port = free_port()
        self.env = _farm_env(tmp_path, **env)
        self.log = open(tmp_path / "farm-up.log", "w")  # noqa: SIM115
        self.logpath = tmp_path / "farm-up.log"
        self.p = subprocess.Popen(
            [PY, "-m", "mltfarm.cli", "farm", "up", "--workers", "2", "--port", str(self.port),
             "--data", str(tmp_path / "data")],
            env=self.env, stdout=self.log, stderr=subprocess.STDOUT, start_new_session=True,
        )  # fmt: skip
        self.h = {"Authorization": "Bearer up-token"}
        self.api = f"http://127.0.0.1:{self.port}"
        _until(self._healthy, 90, "the API of farm up")

    def _healthy(self) -> bool:
        try:
            return httpx.get(self.api + "/healthz", timeout=1).status_code == 200
        except httpx.HTTPError:
            return False

    def get(self, path: str):
        r = httpx.get(self.api + path, headers=self.h, timeout=30)
        r.raise_for_status()
        return r.json()

    def component(self, name: str) -> dict | None:
        try:
            return next((c for c in self.get("/v1/components") if c["name"] == name), None)
        except httpx.HTTPError:
            return None

    def submit(self, **settings) -> str:
        r = httpx.post(self.api + "/v1/jobs", headers=self.h, json=settings, timeout=60)
        assert r.status_code == 201, r.text
        return r.json()["id"]

    def wait(self, jid: str, timeout: float = 120) -> dict:
        return _until(
            lambda: (lambda j: j if j["state"] in ("done", "failed", "canceled") else None)(
                self.get(f"/v1/jobs/{jid}")
            ),
            timeout,
            f"job {jid}",
            poll=0.2,
        )

    def stop(self) -> int:
        if self.p.poll() is None:
            os.killpg(self.p.pid, signal.SIGTERM)
        try:
            return self.p.wait(90)
        finally:
            self.log.close()
            if self.p.poll() is None:
                os.killpg(self.p.pid, signal.SIGKILL)


def _local_render(tmp_path, env) -> bytes:
    out = tmp_path / "local.exr"
    r = subprocess.run([PY, "-m", "mltfarm.cli", "render", "slow", *SLOW, "-q", "-o", str(out)],
                       env=env, capture_output=True, text=True, timeout=180)  # fmt: skip
    assert r.returncode == 0, r.stderr
    return out.read_bytes()


def _sigkill_worker_agent(farm: FarmUp) -> int:
    w = _until(lambda: farm.component("worker"), 30, "the worker component")
    assert w["state"] == "running" and w["pid"]
    os.kill(w["pid"], signal.SIGKILL)  # the agent itself, not one of its slot processes
    return w["pid"]


@pytest.mark.redis
@pytest.mark.timeout(300)
def test_sigkill_the_worker_agent_mid_job_under_farm_up(tmp_path):
    farm = FarmUp(tmp_path)
    try:
        jid = farm.submit(scene="slow", integrator="pt", spp=40, seed=5)
        _until(lambda: farm.get(f"/v1/jobs/{jid}")["progress"]["units_done"] >= 2, 60, "2 units")
        old = _sigkill_worker_agent(farm)
        w = _until(
            lambda: (lambda c: c if c and c["pid"] not in (None, old) else None)(
                farm.component("worker")
            ),
            30,
            "the restarted worker",
        )
        assert w["restarts"] == 1 and w["last_exit"] == "killed by SIGKILL"
        job = farm.wait(jid)
        assert job["state"] == "done", (job, farm.logpath.read_text()[-4000:])
        m = job["merge"]
        assert (m["units_folded"], m["folded_twice"], m["lost"]) == (10, 0, 0)
        exr = httpx.get(f"{farm.api}/v1/jobs/{jid}/result.exr", headers=farm.h).content
        assert exr == _local_render(tmp_path, farm.env)
        assert httpx.get(farm.api + "/healthz").json()["status"] == "ok"
    finally:
        rc = farm.stop()
    assert rc == 0, farm.logpath.read_text()[-3000:]
    assert "farm component 'worker' killed by SIGKILL; restarting" in farm.logpath.read_text()


@pytest.mark.redis
@pytest.mark.timeout(300)
def test_a_crash_looping_worker_is_reported_and_the_farm_keeps_serving(tmp_path):
    farm = FarmUp(tmp_path, MLTFARM_CRASH_LOOP_RESTARTS="3", MLTFARM_RESTART_BACKOFF_SECONDS="0.2")
    try:
        for _ in range(3):
            old = _sigkill_worker_agent(farm)
            _until(
                lambda old=old: (lambda c: c and c["pid"] not in (None, old))(
                    farm.component("worker")
                ),
                30,
                "a restart",
            )
        health = httpx.get(farm.api + "/healthz").json()
        assert health["status"] == "degraded" and health["redis"] is True
        assert [n.split("/")[-1] for n in health["crash_looping"]] == ["worker"]
        assert farm.component("worker")["state"] == "crash-looping"
        jid = farm.submit(scene="tiny", spp=8)  # the API, scheduler, merger and worker serve
        assert farm.wait(jid)["state"] == "done"
        assert {c["name"] for c in farm.get("/v1/components")} >= {
            "api", "scheduler", "merger", "worker", "redis"
        }  # fmt: skip
    finally:
        assert farm.stop() == 0

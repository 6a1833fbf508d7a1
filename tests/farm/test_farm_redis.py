"""The farm end to end against real Redis, a real uvicorn and worker processes on loopback."""

from __future__ import annotations

import io
import json
import signal
import time
import zipfile

import httpx
import pytest
import redis as redislib
from mltfarm.api.client import ApiError
from mltfarm.services.jobs import RenderParams
from mltfarm.services.queue.base import ClaimedTask, QueueConfig
from mltfarm.services.queue.redis_backend import RedisBackend

from .conftest import FAKE, RedisServer
from .farmproc import GRACE_SECONDS, TOKEN, Farm, assert_merged_once, reference, run_job

pytestmark = [pytest.mark.redis, pytest.mark.timeout(300)]
REAL = "mltfarm.services.render.kernel"


def busy_worker(farm: Farm, job_id: str) -> str | None:
    for w in farm.workers():
        if any(t.startswith(job_id + "/u") for t in w["current_tasks"]):
            return w["id"]
    return None


@pytest.fixture(scope="module")
def real_farm(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("realfarm")
    rs = RedisServer(tmp / "redis").start()
    farm = Farm(
        tmp,
        rs.url,
        REAL,
        lease=3.0,
        MLTFARM_MAX_UPLOAD_BYTES=str(4 << 20),
        MLTFARM_MAX_BUNDLE_UNCOMPRESSED=str(2 << 20),
        MLTFARM_MAX_WIDTH="1024",
        MLTFARM_MAX_HEIGHT="1024",
    )
    try:
        yield farm.up(workers=2)
    finally:
        farm.down()
        rs.kill()


@pytest.fixture(scope="module")
def fake_farm(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fakefarm")
    rs = RedisServer(tmp / "redis").start()
    farm = Farm(tmp, rs.url, FAKE, lease=2.0)
    try:
        yield farm.up(workers=2)
    finally:
        farm.down()
        rs.kill()


# -- end to end with the real kernel -------------------------------------------------------------
def test_end_to_end_bitwise_equal_to_local_render(real_farm, tmp_path_factory):
    settings = {"integrator": "pt", "spp": 16, "width": 64, "height": 48, "seed": 7}
    job, exr = run_job(real_farm, "cornell", settings)
    assert (
        job["progress"]["units_total"] >= 3
        and job["progress"]["units_done"] == job["progress"]["units_total"]
    )
    assert exr == reference(tmp_path_factory, REAL, "cornell", settings)
    assert _direct_pixels(settings, "cornell").tobytes() == _exr_pixels(exr, tmp_path_factory)
    r = httpx.get(
        f"{real_farm.api}/v1/jobs/{job['id']}/preview.png",
        headers={"Authorization": f"Bearer {TOKEN}"},
    )
    assert r.status_code == 200 and r.content[:4] == b"\x89PNG"
    m = httpx.get(f"{real_farm.api}/metrics", headers={"Authorization": f"Bearer {TOKEN}"}).text
    assert 'mltfarm_jobs{state="done"}' in m and "mltfarm_workers 2.0" in m


def _direct_pixels(settings: dict, scene_name: str):
    """The image straight from the kernel: every unit, merge_films in unit order, assemble."""
    from mltfarm.services.render import kernel as k

    scene = k.load_job_scene(scene_name)
    s = k.RenderSettings.from_dict(RenderParams(**settings).to_settings_dict())
    plan = k.plan(scene, s)
    parts = [k.run_bootstrap(scene, s, a, b) for a, b in plan.bootstrap_ranges]
    norm = k.finish_bootstrap(scene, s, parts) if parts else None
    total = k.merge_films([k.run_unit(scene, s, u, norm) for u in range(plan.n_units)])
    return k.assemble(scene, s, total, norm, plan.n_units)[0]


def _exr_pixels(exr: bytes, tmp_path_factory) -> bytes:
    from mltfarm.services.render.imageio import read_exr

    p = tmp_path_factory.mktemp("exr") / "x.exr"
    p.write_bytes(exr)
    return read_exr(p)[0].tobytes()


def test_mlt_end_to_end_bitwise(real_farm, tmp_path_factory):
    settings = {
        "integrator": "pssmlt",
        "mpp": 2,
        "chains": 16,
        "bootstrap": 2000,
        "width": 32,
        "height": 24,
        "seed": 3,
    }
    job, exr = run_job(real_farm, "cornell", settings, timeout=240)
    assert job["b"] is not None and job["b"] > 0
    assert exr == reference(tmp_path_factory, REAL, "cornell", settings)
    assert _direct_pixels(settings, "cornell").tobytes() == _exr_pixels(exr, tmp_path_factory)


def test_auto_end_to_end_bitwise(real_farm, tmp_path_factory):
    """auto on the farm: the pilot pieces and the choice go through the queue, the job goes
    on as the chosen integrator's, and its EXR is the local render's, bit for bit."""
    from .farmproc import assert_merged_once

    settings = {"integrator": "auto", "spp": 4, "width": 32, "height": 24, "seed": 2}
    job, exr = run_job(real_farm, "cornell", settings, timeout=240)
    auto = job["auto"]
    assert auto and auto["chosen"] == job["settings"]["integrator"] != "auto"
    assert set(auto["candidates"]) | set(auto["excluded"]) >= {"pt", "bdpt"}
    assert job["progress"]["tasks_done"] == job["progress"]["tasks_total"]
    assert_merged_once(job)
    assert exr == reference(tmp_path_factory, REAL, "cornell", settings)


def test_auth_over_http(real_farm):
    for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": "Basic eDp5"}):
        for path in ("/v1/jobs", "/v1/workers", "/metrics"):
            assert httpx.get(real_farm.api + path, headers=headers).status_code == 401
        r = httpx.post(real_farm.api + "/v1/jobs", json={"scene": "cornell"}, headers=headers)
        assert r.status_code == 401
    assert httpx.get(real_farm.api + "/healthz").json()["status"] == "ok"


def _zip(members: dict[str, bytes], link: str | None = None) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for n, d in members.items():
            zf.writestr(n, d)
        if link:
            info = zipfile.ZipInfo(link)
            info.external_attr = 0o120777 << 16
            zf.writestr(info, "/etc/passwd")
    return buf.getvalue()


def test_bad_input_gets_4xx_and_leaves_the_farm_alone(real_farm):
    c = real_farm.client()
    good = c.submit("cornell", {"integrator": "pt", "spp": 4, "width": 32, "height": 24})
    auth = {"Authorization": f"Bearer {TOKEN}"}
    jh = {**auth, "content-type": "application/json"}
    scene = {
        "materials": {"w": {"type": "diffuse"}},
        "shapes": [{"type": "rectangle", "material": "w", "emission": [1, 1, 1]}],
    }
    mesh_scene = {**scene, "shapes": [{"type": "file", "material": "w", "filename": "m.obj"}]}
    nan_body = json.dumps(
        {
            "scene": {
                **scene,
                "shapes": [
                    {
                        "type": "mesh",
                        "material": "w",
                        "vertices": [[0, 0, 0], [1, 0, 0], [0, 1, 0]],
                        "indices": [[0, 1, 2]],
                    }
                ],
            }
        }
    ).replace("[0, 1, 0]", "[0, NaN, 0]")
    sj = json.dumps(scene).encode()

    def bundle(data):
        return {"files": {"bundle": ("b.zip", data)}, "data": {"job": "{}"}}

    cases = {
        "malformed JSON": {"content": b'{"scene": ', "headers": jh},
        "unknown integrator": {"json": {"scene": "cornell", "integrator": "magic"}},
        "resolution over limit": {"json": {"scene": "cornell", "width": 9000, "height": 10}},
        "mutations over limit": {"json": {"scene": "cornell", "integrator": "pssmlt", "mpp": 5e5}},
        "oversized upload": bundle(b"\0" * (5 << 20)),
        "zip bomb": bundle(_zip({"s.json": sj, "z": b"\0" * (8 << 20)})),
        "traversal": bundle(_zip({"s.json": sj, "../../etc/passwd": b"x"})),
        "absolute path": bundle(_zip({"s.json": sj, "/etc/passwd": b"x"})),
        "symlink": bundle(_zip({"s.json": sj}, link="m.obj")),
        "NaN in vertices": {"content": nan_body.encode(), "headers": jh},
        "missing mesh": bundle(_zip({"s.json": json.dumps(mesh_scene).encode()})),
    }
    for what, kw in cases.items():
        kw.setdefault("headers", auth)
        r = httpx.post(real_farm.api + "/v1/jobs", timeout=60, **kw)
        assert 400 <= r.status_code < 500, (what, r.status_code, r.text)
        assert r.json()["detail"], what
    done = c.wait(good["id"], poll=0.2, timeout=120)
    assert done["state"] == "done"
    assert all(p.poll() is None for n, p in real_farm.procs.items()), "a component died"
    assert {w["state"] for w in real_farm.workers()} <= {"idle", "busy"}


def test_submit_cli_waits_and_downloads(real_farm, tmp_path):
    import subprocess
    import sys

    out = tmp_path / "sub.exr"
    env = {**real_farm.env}
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "mltfarm.cli",
            "submit",
            "cornell",
            "--api",
            real_farm.api,
            "--spp",
            "2",
            "--width",
            "16",
            "--height",
            "12",
            "--wait",
            "-o",
            str(out),
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    assert out.exists() and out.with_suffix(".png").exists()
    bad = subprocess.run(
        [
            sys.executable,
            "-m",
            "mltfarm.cli",
            "submit",
            "cornell",
            "--api",
            real_farm.api,
            "--token",
            "wrong",
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert bad.returncode == 2 and "401" in bad.stderr and "Traceback" not in bad.stderr


# -- faults with the fake kernel (units that take a while) ----------------------------------------
SLOW = {"integrator": "pt", "spp": 40, "seed": 5}  # 10 units of 0.5 s


def test_sigkill_a_worker_mid_task(fake_farm, tmp_path_factory):
    c = fake_farm.client()
    job = c.submit("slow", SLOW)
    wid = fake_farm.wait_for(lambda: busy_worker(fake_farm, job["id"]), 30, "a busy worker")
    name = next(
        n for n, p in fake_farm.procs.items() if n.startswith("worker") and str(p.pid) in wid
    )
    fake_farm.signal(name, signal.SIGKILL)
    done = c.wait(job["id"], poll=0.2, timeout=120)
    assert done["state"] == "done"
    exr = httpx.get(
        f"{fake_farm.api}/v1/jobs/{job['id']}/result.exr",
        headers={"Authorization": f"Bearer {TOKEN}"},
    ).content
    assert exr == reference(tmp_path_factory, FAKE, "slow", SLOW)
    r = redislib.Redis.from_url(fake_farm.redis_url, decode_responses=True)
    assert int(float(r.hget("{mltfarm}:metrics", "leases_expired") or 0)) >= 1
    fake_farm.start_worker(name)


def test_stale_worker_result_is_rejected(fake_farm, tmp_path_factory):
    """A worker that stalls past its lease: the task is redone, its late result is fenced."""
    c = fake_farm.client()
    b = RedisBackend(fake_farm.redis_url, config=QueueConfig(lease_ms=2000))
    job = c.submit("slow", {**SLOW, "priority": 9})
    zombie = fake_farm.wait_for(
        lambda: (lambda t: t if isinstance(t, ClaimedTask) else None)(
            b.claim("zombie", "zombie/0", False)
        ),
        30,
        "a task for the zombie",
    )
    assert zombie.job_id == job["id"] and zombie.attempt == 1
    done = c.wait(job["id"], poll=0.2, timeout=120)  # the lease expires, another worker redoes it
    assert done["state"] == "done"
    assert b.task_info(job["id"], zombie.tid)["attempt"] != "1"
    from mltfarm.services.storage import Storage

    st = Storage(fake_farm.storage)
    rel = st.task_result_rel(job["id"], zombie.tid, zombie.attempt)
    st.write_bytes(rel, b"garbage")
    assert b.complete(zombie, rel, {"samples": 1e9}, 1.0).value == "STALE"
    assert b.heartbeat(zombie).value == "LOST"
    exr = httpx.get(
        f"{fake_farm.api}/v1/jobs/{job['id']}/result.exr",
        headers={"Authorization": f"Bearer {TOKEN}"},
    ).content
    assert exr == reference(tmp_path_factory, FAKE, "slow", SLOW)
    assert c.job(job["id"])["progress"]["work_done"] < 1e9


def test_sigterm_finishes_a_short_task_and_hands_back_a_long_one(fake_farm):
    c = fake_farm.client()
    b = RedisBackend(fake_farm.redis_url)

    def holder(job_id):
        for w in fake_farm.workers():
            for t in w["current_tasks"]:
                if t.startswith(job_id + "/") and w["state"] == "busy":
                    return w["id"], t
        return None

    def name_of(wid):
        return next(
            n for n, p in fake_farm.procs.items() if n.startswith("worker") and f"-{p.pid}-" in wid
        )

    # a 30 s task: the grace period runs out, the task goes back to the queue
    long = c.submit("veryslow", {"integrator": "pt", "spp": 4, "priority": 9})
    wid, cur = fake_farm.wait_for(lambda: holder(long["id"]), 90, "the long task to start")
    name = name_of(wid)
    t0 = time.monotonic()
    fake_farm.signal(name, signal.SIGTERM)
    assert fake_farm.procs[name].wait(15) == 0
    assert time.monotonic() - t0 < GRACE_SECONDS + 6
    tid = cur.split("/")[1].split("#")[0]
    info = fake_farm.wait_for(
        lambda: (lambda i: i if i.get("attempt") != "1" or i.get("state") == "queued" else None)(
            b.task_info(long["id"], tid)
        ),
        10,
        "the hand-back",
    )
    assert info["failures"] == "0"
    c.cancel(long["id"])
    fake_farm.start_worker(name)
    # a 0.5 s task: the worker finishes it before it exits
    short = c.submit("slow", {"integrator": "pt", "spp": 4, "priority": 9})
    wid, cur = fake_farm.wait_for(lambda: holder(short["id"]), 90, "the short task to start")
    name = name_of(wid)
    fake_farm.signal(name, signal.SIGTERM)
    assert fake_farm.procs[name].wait(15) == 0
    info = b.task_info(short["id"], cur.split("/")[1].split("#")[0])
    assert info["state"] == "done" and info["attempt"] == "1"
    fake_farm.start_worker(name)
    assert c.wait(short["id"], poll=0.2, timeout=60)["state"] == "done"


def test_merger_restart_mid_job(fake_farm, tmp_path_factory):
    c = fake_farm.client()
    job = c.submit("slow", SLOW)
    fake_farm.wait_for(lambda: c.job(job["id"])["progress"]["units_done"] >= 3, 60, "3 units")
    fake_farm.signal("merger", signal.SIGKILL)
    time.sleep(0.5)
    fake_farm.start("merger", "merger")
    done = c.wait(job["id"], poll=0.2, timeout=120)
    assert done["state"] == "done"
    exr = httpx.get(
        f"{fake_farm.api}/v1/jobs/{job['id']}/result.exr",
        headers={"Authorization": f"Bearer {TOKEN}"},
    ).content
    assert exr == reference(tmp_path_factory, FAKE, "slow", SLOW)


def test_cancel_stops_the_work_within_one_lease(fake_farm):
    c = fake_farm.client()
    job = c.submit("veryslow", {"integrator": "pt", "spp": 32})  # 8 units of 30 s
    fake_farm.wait_for(
        lambda: (
            sum(
                any(t.startswith(job["id"]) for t in w["current_tasks"])
                for w in fake_farm.workers()
            )
            == 2
        ),
        90,
        "both workers busy",
    )
    t0 = time.monotonic()
    assert c.cancel(job["id"])["state"] == "canceled"
    fake_farm.wait_for(
        lambda: (
            not any(
                w["current_tasks"] for w in fake_farm.workers() if w["state"] in ("busy", "idle")
            )
        ),
        2.0 + 1.5,
        "workers to stop",
    )
    assert time.monotonic() - t0 < 3.5
    b = RedisBackend(fake_farm.redis_url)
    states = {b.task_info(job["id"], f"u{i}")["state"] for i in range(8)}
    assert states <= {"dropped"}, states
    t1 = time.monotonic()
    nxt = c.submit("tiny", {"integrator": "pt", "spp": 4})
    assert c.wait(nxt["id"], poll=0.1, timeout=30)["state"] == "done"
    assert time.monotonic() - t1 < 15
    with pytest.raises(ApiError) as e:
        c.download(job["id"], "result.exr", fake_farm.tmp / "x.exr")
    assert e.value.status == 409


# -- Redis restart with AOF ----------------------------------------------------------------------
def test_redis_restart_with_aof_loses_no_job(tmp_path, tmp_path_factory):
    rs = RedisServer(tmp / "redis" if (tmp := tmp_path) else tmp, aof=True, fsync="always").start()
    farm = Farm(tmp_path / "farm", rs.url, FAKE, lease=2.0)
    try:
        farm.up(workers=1)
        c = farm.client()
        jobs = [c.submit("slow", SLOW) for _ in range(2)]
        farm.wait_for(lambda: c.job(jobs[0]["id"])["progress"]["units_done"] >= 1, 60, "a unit")
        late = c.submit("tiny", {"integrator": "pt", "spp": 8})
        rs.kill()  # SIGKILL: no shutdown save, only the AOF survives
        rs.start()
        for j in [*jobs, late]:
            got = farm.wait_for(lambda j=j: _try_job(c, j["id"]), 30, "the API after restart")
            assert got["id"] == j["id"]
        for j in jobs:
            done = c.wait(j["id"], poll=0.2, timeout=120)
            assert done["state"] == "done", done
            exr = httpx.get(
                f"{farm.api}/v1/jobs/{j['id']}/result.exr",
                headers={"Authorization": f"Bearer {TOKEN}"},
            ).content
            assert exr == reference(tmp_path_factory, FAKE, "slow", SLOW)
        assert c.wait(late["id"], poll=0.2, timeout=60)["state"] == "done"
    finally:
        farm.down()
        rs.kill()


def _try_job(c, job_id):
    try:
        return c.job(job_id)
    except (ApiError, httpx.HTTPError):
        return None


def test_a_farm_on_a_unix_socket_renders_bitwise(tmp_path, tmp_path_factory):
    """Redis given as ``unix://``, the way a merger beside its Redis reaches it: every
    component connects (no TCP-only client options), and the Redis result store reads
    its values from that socket too."""
    rs = RedisServer(tmp_path / "redis")
    sock = tmp_path / "redis" / "r.sock"
    rs.extra = ["--unixsocket", str(sock), "--unixsocketperm", "700"]
    rs.start()
    url = f"unix://{sock}?db=0"
    farm = Farm(tmp_path, url, FAKE, lease=2.0, MLTFARM_RESULT_STORE="redis")
    try:
        farm.up(workers=1)
        done, exr = run_job(farm, "tiny", {"integrator": "pt", "spp": 8, "seed": 3})
        assert exr == reference(tmp_path_factory, FAKE, "tiny", {"integrator": "pt", "spp": 8,
                                                                 "seed": 3})  # fmt: skip
        assert_merged_once(done)
    finally:
        farm.down()
        rs.kill()

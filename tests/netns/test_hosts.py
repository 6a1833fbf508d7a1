"""The farm across hosts (network namespaces): a worker host cut off mid-task, its late
result fenced when it comes back, and Redis restarted (AOF) under two working hosts. Each
fault ends with the EXR bitwise equal to ``mltfarm render`` and, by the merger's own
counts, every unit in the image once. Requeue latency after a cut is measured."""

from __future__ import annotations

import json
import os
import signal
import time

import pytest

from tests.farm.farmproc import reference

from .farmhosts import FAKE, HostFarm
from .hosts import Topology

pytestmark = [pytest.mark.netns, pytest.mark.timeout(600)]
JOB = {"scene": "tiny", "integrator": "pt", "spp": 48, "seed": 11}  # 12 units of 2 s
MLT = {"scene": "tiny", "integrator": "pssmlt", "mpp": 16, "seed": 4}


def _settings(job: dict) -> dict:
    return {k: v for k, v in job.items() if k != "scene"}


@pytest.fixture
def farm(tmp_path):
    topo = Topology(workers=2).create()
    f = HostFarm(tmp_path, topo)
    try:
        yield f.up()
    finally:
        topo.destroy()
    assert not f.disk_used(), "a process wrote to its own folder: " + str(f.disk_used())


def _report(name: str, data: dict) -> None:
    """Numbers for the closing note (``MLTFARM_NETNS_REPORT`` collects them)."""
    line = json.dumps({"test": name, **data})
    print(line)
    path = os.environ.get("MLTFARM_NETNS_REPORT")
    if path:
        with open(path, "a") as f:
            f.write(line + "\n")


def _running(farm: HostFarm, jid: str, wid: str, avoid=()) -> tuple[str, int] | None:
    """A unit of ``jid`` that ``wid`` runs now, by the task records (the worker's own record
    lags by a heartbeat). A unit already cut before is avoided: max_attempts (3) lost
    leases fail the job, as they should."""
    recs = farm.inside(lambda r: r.hgetall(f"mltfarm:job:{{{jid}}}:tasks"))
    for tid, v in sorted(recs.items()):
        t = json.loads(v)
        mine = t.get("state") == "running" and t.get("worker") == wid
        if mine and tid.startswith("u") and tid not in avoid and int(t.get("failures", 0)) == 0:
            return tid, int(t["attempt"])
    return None


def _busy(farm: HostFarm, wid: str) -> bool:
    rec = farm.backend(lambda b: b.worker_record(wid)) or {}
    return bool(rec.get("current"))


def _stale(farm: HostFarm) -> float:
    return farm.inside(lambda r: float(r.hget("{mltfarm}:metrics", "stale_rejected") or 0))


def _fenced(farm: HostFarm, wid: str) -> int:
    """How many of ``wid``'s calls the server answered LOST or STALE (its worker record)."""
    return int(farm.backend(lambda b: (b.worker_record(wid) or {}).get("fenced", 0)))


def _late_complete(farm: HostFarm, host: str, jid: str, tid: str, attempt: int) -> str:
    """From ``host``: write a (wrong) result for the old attempt and complete it."""

    def call() -> str:
        from mltfarm.services.blobs import RedisBlobs
        from mltfarm.services.queue.base import ClaimedTask
        from mltfarm.services.queue.redis_backend import RedisBackend
        from mltfarm.services.storage import Storage

        url = f"redis://{farm.topo.server_ip(host)}:6379/0"
        st = Storage(blobs=RedisBlobs(url))
        rel = st.task_result_rel(jid, tid, attempt)
        st.write_bytes(rel, b"not a film")
        t = ClaimedTask(jid, tid, attempt, f"{host}/0", "w1")
        return RedisBackend(url).complete(t, rel, {"samples": 1e9}, 1.0).value

    return farm.topo.inside(call, ns=host)


def _assert_bitwise_once(farm: HostFarm, jid: str, job: dict, tmp_path_factory) -> dict:
    done = farm.wait_job(jid)
    assert done["state"] == "done", (done, farm.logs())
    m, n = done["merge"], done["progress"]["units_total"]
    assert (m["units_folded"], m["folded_twice"], m["lost"]) == (n, 0, 0), m
    assert farm.exr(jid) == reference(tmp_path_factory, FAKE, job["scene"], _settings(job))
    return done


def cut_and_redeliver(farm: HostFarm, jid: str, host: str, wid: str) -> dict:
    """Cut ``host`` while its worker runs a unit of ``jid``; return the task, when its lease
    ran out and when the unit was handed out again (server clock)."""
    for _ in range(10):
        tid, attempt = farm.wait(lambda: _running(farm, jid, wid), 60, f"{wid} to run a unit")
        t_cut = time.time()
        farm.topo.cut(host)
        still = _running(farm, jid, wid)
        if still == (tid, attempt):
            break
        farm.topo.heal(host)  # it finished just before the cut: try the next one
    else:
        raise AssertionError(f"could not cut {host} in the middle of a unit")
    expiry = farm.inside(lambda r: r.zscore(f"mltfarm:job:{{{jid}}}:leases", tid))
    info = farm.wait(
        lambda: (lambda i: i if int(i.get("attempt", 0)) > attempt else None)(
            farm.backend(lambda b: b.task_info(jid, tid))
        ),
        60,
        f"{tid} redelivered",
        poll=0.02,
    )
    claimed = float(info["claimed_at"])
    return {"tid": tid, "attempt": attempt, "t_cut": t_cut, "lease_expiry": (expiry or 0) / 1e3,
            "redelivered_at": claimed, "worker": info["worker"]}  # fmt: skip


@pytest.mark.ci
def test_a_cut_host_is_redelivered_and_its_late_result_fenced(farm, tmp_path_factory):
    jid = farm.submit(**JOB)
    w1, w2 = farm.topo.hosts
    cut = cut_and_redeliver(farm, jid, w1, "w1")
    assert cut["worker"] == "w2"
    farm.topo.heal(w1)  # w1 still holds its stale attempt
    done = _assert_bitwise_once(farm, jid, JOB, tmp_path_factory)
    # Whatever w1 was doing with that attempt when its link came back (renewing its lease,
    # completing it, failing it or handing it back), the server answers LOST or STALE and
    # counts it against w1, and w1 drops the attempt:
    fenced = f"{jid}/{cut['tid']} attempt {cut['attempt']} is fenced"
    farm.wait(lambda: fenced in (farm.tmp / "w1.log").read_text() and _fenced(farm, "w1") > 0,
              120, "w1 to learn that its attempt is stale")  # fmt: skip
    # and a late result from that host, for that attempt, as a worker sends it:
    stale0 = _stale(farm)
    late = _late_complete(farm, w1, jid, cut["tid"], cut["attempt"])
    assert late == "STALE" and _stale(farm) == stale0 + 1
    after = farm.job(jid)
    assert farm.exr(jid) == reference(tmp_path_factory, FAKE, "tiny", _settings(JOB))
    assert after["progress"] == done["progress"] and after["merge"] == done["merge"]
    info = farm.backend(lambda b: b.task_info(jid, cut["tid"]))
    assert int(info["attempt"]) > cut["attempt"] and info["state"] == "done"
    _report("cut", {
        "lease_seconds": farm.lease,
        "cut_to_redelivery_s": round(cut["redelivered_at"] - cut["t_cut"], 3),
        "lease_expiry_to_redelivery_s": round(cut["redelivered_at"] - cut["lease_expiry"], 3),
    })  # fmt: skip


@pytest.mark.ci
def test_redis_restart_with_aof_under_two_working_hosts(farm, tmp_path_factory):
    jobs = [(farm.submit(**JOB), JOB), (farm.submit(**MLT), MLT)]
    farm.wait(lambda: farm.job(jobs[0][0])["progress"]["units_done"] >= 2, 120, "2 units")
    farm.wait(lambda: _busy(farm, "w1") and _busy(farm, "w2"), 60, "both hosts busy")
    os.kill(farm.redis.pid, signal.SIGKILL)  # no shutdown save: only the AOF survives
    farm.redis.wait(10)
    t0 = time.monotonic()
    farm.start_redis()
    back = time.monotonic() - t0
    for jid, job in jobs:
        _assert_bitwise_once(farm, jid, job, tmp_path_factory)
    _report("redis_restart", {"redis_back_after_s": round(back, 2)})


def test_repeated_cuts_of_either_host(farm, tmp_path_factory):
    """A longer run (not in CI): three cuts, alternating hosts, one job."""
    job = {**JOB, "spp": 96}  # 24 units
    jid = farm.submit(**job)
    lat = []
    for k in range(3):
        host, wid = (farm.topo.hosts[k % 2], f"w{k % 2 + 1}")
        cut = cut_and_redeliver(farm, jid, host, wid)
        lat.append(cut["redelivered_at"] - cut["lease_expiry"])
        farm.topo.heal(host)
    _assert_bitwise_once(farm, jid, job, tmp_path_factory)
    _report("repeated_cuts", {"lease_expiry_to_redelivery_s": [round(x, 3) for x in lat]})

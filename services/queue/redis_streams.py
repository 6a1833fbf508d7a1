"""The Redis Streams backend: consumer groups, leases, fencing and events (see redis_keys)."""

from __future__ import annotations

import contextlib
import json
import time
from typing import Any

import redis

from ..jobs import TERMINAL, Job
from ..redis_keys import (
    COMPONENT_TTL_SECONDS,
    EVENT_GROUPS,
    WORKER_GROUP,
    WORKER_TTL_SECONDS,
    Keys,
)
from . import lua
from .base import ClaimedTask, Outcome, QueueConfig, component_key, seconds_bucket


class RedisBackend:
    def __init__(
        self, url: str, namespace: str = "mltfarm", config: QueueConfig | None = None
    ) -> None:
        self.url = url
        self.r = redis.Redis.from_url(
            url, decode_responses=True, socket_connect_timeout=5, health_check_interval=10
        )
        self.k = Keys(namespace)
        self.config = config or QueueConfig()
        self._s = {
            name: self.r.register_script(getattr(lua, name))
            for name in (
                "CLAIM",
                "HEARTBEAT",
                "COMPLETE",
                "FAIL",
                "RELEASE",
                "ENQUEUE",
                "TRANSITION",
                "CANCEL",
                "DROP_QUEUED",
                "REQUEUE_DONE",
                "LOCK",
                "UNLOCK",
            )
        }
        self._groups_ready = False
        self._read_pending: set[tuple[str, str]] = set()
        self._waitaof: bool | None = None

    # -- plumbing ----------------------------------------------------------------------------
    def ensure_groups(self) -> None:
        for key, groups in [(s, (WORKER_GROUP,)) for s in self.k.streams] + [
            (self.k.events, EVENT_GROUPS)
        ]:
            for g in groups:
                try:
                    self.r.xgroup_create(key, g, id="0", mkstream=True)
                except redis.ResponseError as e:
                    if "BUSYGROUP" not in str(e):
                        raise
        self._groups_ready = True

    def _run(self, name: str, keys: list[str], args: list[Any]) -> Any:
        if not self._groups_ready:
            self.ensure_groups()
        argv = [self.k.ns, self.config.events_maxlen, *args]
        try:
            return self._s[name](keys=keys, args=argv)
        except redis.ResponseError as e:
            if "NOGROUP" not in str(e):
                raise
            self.ensure_groups()  # the server lost its data (no persistence): recreate
            return self._s[name](keys=keys, args=argv)

    def ping(self) -> bool:
        try:
            return bool(self.r.ping())
        except redis.RedisError:
            return False

    def close(self) -> None:
        self.r.close()

    def _durable(self) -> None:
        """With AOF on a 7.2+ server, wait until the last write is fsynced (WAITAOF)."""
        if self._waitaof is None:
            try:
                info = self.r.info()
                ver = tuple(int(x) for x in str(info.get("redis_version", "0")).split(".")[:2])
                self._waitaof = ver >= (7, 2) and int(info.get("aof_enabled", 0)) == 1
            except redis.RedisError:
                self._waitaof = False
        if self._waitaof:
            with contextlib.suppress(redis.RedisError):
                self.r.execute_command("WAITAOF", 1, 0, 2000)

    # -- jobs ----------------------------------------------------------------------------------
    def create_job(self, job: Job, plan: dict[str, Any]) -> None:
        if not self._groups_ready:
            self.ensure_groups()
        p = self.r.pipeline(transaction=True)
        p.hset(self.k.job(job.id), mapping=job.to_fields())
        p.set(self.k.plan(job.id), json.dumps(plan))
        p.zadd(self.k.jobs, {job.id: job.created_at})
        p.sadd(self.k.active, job.id)
        p.xadd(
            self.k.events,
            {"type": "created", "job": job.id},
            maxlen=self.config.events_maxlen,
            approximate=True,
        )
        p.execute()
        self._durable()

    def get_job(self, job_id: str) -> Job | None:
        f = self.r.hgetall(self.k.job(job_id))
        return Job.from_fields(f) if f else None

    def get_plan(self, job_id: str) -> dict[str, Any] | None:
        v = self.r.get(self.k.plan(job_id))
        return json.loads(v) if v else None

    def list_jobs(self, limit: int = 100, offset: int = 0) -> list[Job]:
        ids = self.r.zrevrange(self.k.jobs, offset, offset + limit - 1)
        p = self.r.pipeline(transaction=False)
        for i in ids:
            p.hgetall(self.k.job(i))
        return [Job.from_fields(f) for f in p.execute() if f]

    def active_job_ids(self) -> list[str]:
        return sorted(self.r.smembers(self.k.active))

    def transition(self, job_id, expect, new, fields=None) -> bool:
        args = [job_id, ",".join(str(e) for e in expect), str(new)]
        for k, v in (fields or {}).items():
            args += [k, _fmt(v)]
        return bool(self._run("TRANSITION", [], args))

    def update_job(self, job_id: str, fields: dict[str, Any]) -> None:
        if self.r.exists(self.k.job(job_id)):
            self.r.hset(self.k.job(job_id), mapping={k: _fmt(v) for k, v in fields.items()})

    def fail_job(self, job_id: str, error: str) -> bool:
        return self._run("CANCEL", [], [job_id, error, "failed"]) == "failed"

    def cancel_job(self, job_id: str) -> str | None:
        r = self._run("CANCEL", [], [job_id, "", "canceled"])
        return r or None

    def delete_job(self, job_id: str) -> bool:
        job = self.get_job(job_id)
        if job is None:
            return False
        if job.state not in TERMINAL:
            self.cancel_job(job_id)
            job = self.get_job(job_id) or job
        keys = [
            self.k.job(job_id),
            self.k.plan(job_id),
            self.k.done(job_id, "b"),
            self.k.done(job_id, "u"),
            self.k.wfail(job_id),
        ]
        tids = [f"b{i}" for i in range(job.n_bootstrap)] + [f"u{i}" for i in range(job.n_units)]
        if job.n_bootstrap:
            tids.append("n0")
        for t in tids:
            keys += [self.k.task(job_id, t), self.k.lease(job_id, t)]
        p = self.r.pipeline(transaction=True)
        for i in range(0, len(keys), 500):
            p.delete(*keys[i : i + 500])
        p.zrem(self.k.jobs, job_id)
        p.srem(self.k.active, job_id)
        p.xadd(
            self.k.events,
            {"type": "deleted", "job": job_id},
            maxlen=self.config.events_maxlen,
            approximate=True,
        )
        p.execute()
        return True

    # -- tasks ---------------------------------------------------------------------------------
    def enqueue(self, job_id: str, kind: str, indices: list[int], costs: list[float]) -> int:
        total = 0
        for i in range(0, len(indices), 1000):
            args: list[Any] = [job_id, kind]
            for idx, c in zip(indices[i : i + 1000], costs[i : i + 1000], strict=True):
                args += [int(idx), repr(float(c))]
            n = int(self._run("ENQUEUE", [], args))
            if n < 0:
                return n
            total += n
        return total

    def task_info(self, job_id: str, tid: str) -> dict[str, str]:
        return self.r.hgetall(self.k.task(job_id, tid))

    def done_indices(self, job_id: str, kind: str) -> list[int]:
        return sorted(int(x) for x in self.r.smembers(self.k.done(job_id, kind)))

    def drop_queued(self, job_id: str, kind: str, keep_one: bool = False) -> int:
        return int(self._run("DROP_QUEUED", [], [job_id, kind, "1" if keep_one else "0"]))

    def requeue_done(self, job_id: str, tid: str, reason: str) -> bool:
        return bool(self._run("REQUEUE_DONE", [], [job_id, tid, reason]))

    # -- worker side ---------------------------------------------------------------------------
    def claim(self, worker: str, consumer: str, reclaim: bool = True) -> ClaimedTask | str:
        c = self.config
        r = self._run(
            "CLAIM",
            [*self.k.streams, self.k.doorbell],
            [consumer, worker, c.lease_ms, "1" if reclaim else "0", c.max_attempts, c.ban_after],
        )
        if isinstance(r, list):
            j, tid, attempt, eid, stream = r
            return ClaimedTask(j, tid, int(attempt), consumer, worker, eid, stream)
        return str(r)

    def wait_for_work(self, token: str, timeout: float) -> None:
        self.r.xread({self.k.doorbell: token or "0-0"}, count=1, block=max(1, int(timeout * 1e3)))

    def heartbeat(self, t: ClaimedTask) -> Outcome:
        r = self._run(
            "HEARTBEAT", [], [t.job_id, t.tid, t.consumer, t.attempt, self.config.lease_ms]
        )
        return Outcome(r)

    def complete(self, t, result, counts, seconds, extra=None) -> Outcome:
        args: list[Any] = [
            t.job_id,
            t.tid,
            t.attempt,
            result,
            repr(float(seconds)),
            t.worker,
            seconds_bucket(seconds),
            len(counts),
        ]
        for k, v in counts.items():
            args += [k, repr(float(v))]
        for k, v in (extra or {}).items():
            args += [k, str(v)]
        return Outcome(self._run("COMPLETE", [], args))

    def fail(self, t: ClaimedTask, error: str, fatal: bool = False) -> Outcome:
        args = [
            t.job_id,
            t.tid,
            t.attempt,
            t.worker,
            error[:2000],
            "1" if fatal else "0",
            self.config.max_attempts,
        ]
        return Outcome(self._run("FAIL", [], args))

    def release(self, t: ClaimedTask) -> Outcome:
        return Outcome(self._run("RELEASE", [], [t.job_id, t.tid, t.attempt]))

    def worker_heartbeat(self, info: dict[str, Any]) -> None:
        wid = info["id"]
        now = time.time()
        fields = {
            k: (json.dumps(v) if isinstance(v, list | dict) else str(v)) for k, v in info.items()
        }
        fields["last_heartbeat"] = repr(now)
        p = self.r.pipeline(transaction=False)
        p.hset(self.k.worker(wid), mapping=fields)
        p.hsetnx(self.k.worker(wid), "tasks_done", 0)
        p.hsetnx(self.k.worker(wid), "tasks_failed", 0)
        p.expire(self.k.worker(wid), WORKER_TTL_SECONDS)
        p.zadd(self.k.workers, {wid: now})
        p.execute()

    def worker_stopped(self, wid: str) -> None:
        p = self.r.pipeline(transaction=False)
        p.hset(self.k.worker(wid), mapping={"state": "stopped", "current": "[]"})
        p.zadd(self.k.workers, {wid: time.time()})
        p.execute()

    def list_workers(self) -> list[dict[str, Any]]:
        self.r.zremrangebyscore(self.k.workers, 0, time.time() - WORKER_TTL_SECONDS)
        ids = self.r.zrevrange(self.k.workers, 0, 999)
        p = self.r.pipeline(transaction=False)
        for i in ids:
            p.hgetall(self.k.worker(i))
        return [_worker_record(f) for f in p.execute() if f]

    def live_worker_ids(self, max_age: float) -> list[str]:
        live = self.r.zrangebyscore(self.k.workers, time.time() - max_age, "+inf")
        if not live:
            return []
        p = self.r.pipeline(transaction=False)
        for w in live:
            p.hget(self.k.worker(w), "state")
        return [w for w, s in zip(live, p.execute(), strict=True) if s and s != "stopped"]

    def worker_failures(self, job_id: str) -> dict[str, int]:
        return {k: int(v) for k, v in self.r.hgetall(self.k.wfail(job_id)).items()}

    # -- components ------------------------------------------------------------------------------
    def report_components(self, records: list[dict[str, Any]]) -> None:
        if records:
            self.r.hset(
                self.k.components,
                mapping={component_key(r): json.dumps(r) for r in records},
            )

    def remove_components(self, supervisor: str) -> None:
        names = [f for f in self.r.hkeys(self.k.components) if f.startswith(supervisor + "/")]
        if names:
            self.r.hdel(self.k.components, *names)

    def list_components(self) -> list[dict[str, Any]]:
        out, old = [], []
        now = time.time()
        for f, v in self.r.hgetall(self.k.components).items():
            try:
                rec = json.loads(v)
            except ValueError:
                rec = {}
            if not rec or now - float(rec.get("updated_at", 0)) > COMPONENT_TTL_SECONDS:
                old.append(f)
            else:
                out.append(rec)
        if old:
            self.r.hdel(self.k.components, *old)
        return sorted(out, key=component_key)

    # -- events, locks, metrics ------------------------------------------------------------------
    def read_events(self, group, consumer, count, block_ms):
        if not self._groups_ready:
            self.ensure_groups()
        start = ">"
        if (group, consumer) not in self._read_pending:
            start = "0"  # first read after a (re)start: my own unacknowledged events
        try:
            r = self.r.xreadgroup(
                group,
                consumer,
                {self.k.events: start},
                count=count,
                block=None if start == "0" else block_ms,
            )
        except redis.ResponseError as e:
            if "NOGROUP" not in str(e):
                raise
            self.ensure_groups()
            return []
        out = [(eid, f) for _, entries in (r or []) for eid, f in entries if f]
        if start == "0" and len(out) < count:
            self._read_pending.add((group, consumer))
        return out

    def ack_events(self, group: str, ids: list[str]) -> None:
        if ids:
            self.r.xack(self.k.events, group, *ids)

    def acquire_lock(self, name: str, owner: str, ttl_ms: int) -> bool:
        return bool(self._s["LOCK"](keys=[self.k.lock(name)], args=[owner, int(ttl_ms)]))

    def release_lock(self, name: str, owner: str) -> None:
        self._s["UNLOCK"](keys=[self.k.lock(name)], args=[owner])

    def incr_metrics(self, values: dict[str, float]) -> None:
        p = self.r.pipeline(transaction=False)
        for k, v in values.items():
            p.hincrbyfloat(self.k.metrics, k, v)
        p.execute()

    def metrics(self) -> dict[str, Any]:
        ids = self.r.zrevrange(self.k.jobs, 0, 9999)
        p = self.r.pipeline(transaction=False)
        for i in ids:
            p.hget(self.k.job(i), "state")
        by_state: dict[str, int] = {}
        for s in p.execute():
            if s:
                by_state[s] = by_state.get(s, 0) + 1
        depth: dict[int, int] = {}
        for key in self.k.streams:
            prio = int(key.rsplit(":", 1)[1])
            try:
                n = self.r.xlen(key)
                pend = self.r.xpending(key, WORKER_GROUP)
                depth[prio] = max(0, int(n) - int(pend.get("pending", 0) or 0))
            except redis.ResponseError:
                depth[prio] = 0
        return {
            "jobs_by_state": by_state,
            "queue_depth": depth,
            "workers": len(self.live_worker_ids(max_age=3 * self.config.lease_ms / 1e3)),
            "counters": {k: float(v) for k, v in self.r.hgetall(self.k.metrics).items()},
        }


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, list | dict):
        return json.dumps(v)
    return str(v)


def _worker_record(f: dict[str, str]) -> dict[str, Any]:
    out: dict[str, Any] = dict(f)
    for k in ("tasks_done", "tasks_failed", "procs", "pid"):
        if k in out:
            out[k] = int(float(out[k]))
    if "last_heartbeat" in out:
        out["last_heartbeat"] = float(out["last_heartbeat"])
    try:
        out["current"] = json.loads(out.get("current") or "[]")
    except ValueError:
        out["current"] = []
    return out

"""The Redis backend: per-job queues and leases in one hash slot, fencing in Lua, and
farm-wide events, dispatch index and counters (see :mod:`mltfarm.services.redis_keys`).

Works on a single Redis and on Redis Cluster (detected, or ``MLTFARM_REDIS_CLUSTER``):
every script touches one job's keys, passed as KEYS; what a script changes outside its
job's slot comes back as effects (``fx``) that :meth:`RedisBackend._apply` writes next.
"""

from __future__ import annotations

import contextlib
import json
import logging
import secrets
import time
from typing import Any

import redis

from ..jobs import PRIORITIES, TERMINAL, Job
from ..redis_keys import (
    COMPONENT_TTL_SECONDS,
    DOORBELL_MAXLEN,
    EVENT_GROUPS,
    WORKER_TTL_SECONDS,
    Keys,
    ready_score,
)
from . import lua
from .base import ClaimedTask, Outcome, QueueConfig, component_key, seconds_bucket

_ACTIVE_STATES = ("piloting", "bootstrapping", "rendering")
log = logging.getLogger("mltfarm.queue")


def connect(url: str, cluster: bool | None = None, decode: bool = True,
            read_size: int = 65536) -> Any:  # fmt: skip
    """A client for ``url``: a RedisCluster when the server is a cluster node (None: ask
    the server), else a plain one. ``read_size``: bytes per socket read (large values)."""
    # A read that hangs (a host cut off the network) fails after 30 s instead of blocking a
    # worker forever; the blocking reads the farm makes wait at most a few seconds.
    kw: dict[str, Any] = dict(
        decode_responses=decode, socket_connect_timeout=5, socket_timeout=30,
        socket_read_size=read_size,
    )  # fmt: skip
    if not url.startswith("unix://"):  # keepalive is a TCP option (a unix socket refuses it)
        kw["socket_keepalive"] = True
    if cluster is None:
        probe = redis.Redis.from_url(url, **kw)
        try:
            cluster = int(probe.info("cluster").get("cluster_enabled", 0)) == 1
        finally:
            probe.close()
    if cluster:
        return redis.RedisCluster.from_url(url, **kw)
    return redis.Redis.from_url(url, health_check_interval=10, **kw)


class RedisBackend:
    def __init__(
        self,
        url: str,
        namespace: str = "mltfarm",
        config: QueueConfig | None = None,
        cluster: bool | None = None,
    ) -> None:
        self.url = url
        self.k = Keys(namespace)
        self.config = config or QueueConfig()
        self._cluster = cluster
        self._r: Any = None
        self._s: dict[str, Any] = {}
        self._groups_ready = False
        self._read_pending: set[tuple[str, str]] = set()
        self._waitaof: bool | None = None
        # consumer -> (job id, nonce) of a claim that raised instead of answering
        self._unanswered: dict[str, tuple[str, str]] = {}

    # -- plumbing ----------------------------------------------------------------------------
    @property
    def r(self) -> Any:
        """The client, made on first use (the server may still be starting)."""
        if self._r is None:
            r = connect(self.url, self._cluster)
            self._s = {n: r.register_script(src) for n, src in lua.SCRIPTS.items()}
            self._r = r
        return self._r

    def _script(self, name: str) -> Any:
        if self._r is None:
            self.r  # noqa: B018 (connects and registers the scripts)
        return self._s[name]

    @property
    def is_cluster(self) -> bool:
        return isinstance(self.r, redis.RedisCluster)

    def ensure_groups(self) -> None:
        for g in EVENT_GROUPS:
            try:
                self.r.xgroup_create(self.k.events, g, id="0", mkstream=True)
            except redis.ResponseError as e:
                if "BUSYGROUP" not in str(e):
                    raise
        self._groups_ready = True

    def _job(
        self, name: str, job_id: str, args: list[Any], keep_reply: bool = False
    ) -> dict[str, Any]:
        """Run a job script; apply its effects; return its reply.

        ``keep_reply``: the reply matters more than the effects (a claim: the script has
        taken the task, and a caller that saw an error would claim again, leaving this
        attempt to run out its lease unrun). Effects that cannot be written then are
        dropped (the scheduler's tick repairs the index; a counter or wake-up is lost)."""
        out = json.loads(self._script(name)(keys=self.k.job_keys(job_id), args=args))
        try:
            self._apply(job_id, out.get("fx") or {})
        except (redis.ConnectionError, redis.TimeoutError) as e:
            if not keep_reply:
                raise
            log.warning("%s %s: its effects were not written (%s)", name, job_id, e)
        return out

    def _apply(self, job_id: str, fx: dict[str, Any]) -> None:
        """A script's effects outside its job's slot (all in the ``{ns}`` slot)."""
        evs = fx.get("ev") or []
        m, w = fx.get("m") or {}, fx.get("w") or {}
        ready, terminal = fx.get("ready"), fx.get("terminal")
        if not (evs or m or w or ready or terminal or fx.get("ring")):
            return
        p = self.r.pipeline(transaction=False)
        for ev in evs:
            p.xadd(self.k.events, {k: str(v) for k, v in ev.items()},
                   maxlen=self.config.events_maxlen, approximate=True)  # fmt: skip
        for name, v in m.items():
            p.hincrbyfloat(self.k.metrics, name, v)
        for wid, counts in w.items():
            for name, v in counts.items():
                p.hincrby(self.k.worker(wid), name, int(v))
            p.expire(self.k.worker(wid), WORKER_TTL_SECONDS)
        if terminal:
            p.srem(self.k.active, job_id)
            p.zrem(self.k.ready, job_id)
        elif ready == "rem":
            p.zrem(self.k.ready, job_id)
        elif ready == "add":
            score = ready_score(int(fx["priority"]), float(fx["created_at"]))
            p.zadd(self.k.ready, {job_id: score})
        if fx.get("ring"):
            p.xadd(self.k.doorbell, {"r": "1"}, maxlen=DOORBELL_MAXLEN, approximate=True)
        p.execute()

    def ping(self) -> bool:
        try:
            return bool(self.r.ping())
        except redis.RedisError:
            return False

    def close(self) -> None:
        if self._r is not None:
            self._r.close()

    def _durable(self) -> None:
        """With AOF on a 7.2+ server, wait until the last write is fsynced (WAITAOF)."""
        if self._waitaof is None:
            try:
                info = self.r.info() if not self.is_cluster else {}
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
        # the job's own keys first: a crash before the listing leaves an invisible orphan,
        # never a listed job without a record
        p = self.r.pipeline(transaction=True)
        p.hset(self.k.job(job.id), mapping=job.to_fields())
        p.set(self.k.plan(job.id), json.dumps(plan))
        p.execute()
        p = self.r.pipeline(transaction=True)
        p.zadd(self.k.jobs, {job.id: job.created_at})
        p.sadd(self.k.active, job.id)
        p.xadd(self.k.events, {"type": "created", "job": job.id},
               maxlen=self.config.events_maxlen, approximate=True)  # fmt: skip
        p.execute()
        self._durable()

    def get_job(self, job_id: str) -> Job | None:
        f = self.r.hgetall(self.k.job(job_id))
        return Job.from_fields(f) if f else None

    def get_plan(self, job_id: str) -> dict[str, Any] | None:
        v = self.r.get(self.k.plan(job_id))
        return json.loads(v) if v else None

    def set_plan(self, job_id: str, plan: dict[str, Any]) -> None:
        # xx: a job deleted meanwhile gets no orphan plan key
        self.r.set(self.k.plan(job_id), json.dumps(plan), xx=True)
        self._durable()

    def list_jobs(self, limit: int = 100, offset: int = 0) -> list[Job]:
        ids = self.r.zrevrange(self.k.jobs, offset, offset + limit - 1)
        return [j for j in self._jobs(ids) if j is not None]

    def _jobs(self, ids: list[str]) -> list[Job | None]:
        p = self.r.pipeline(transaction=False)
        for i in ids:
            p.hgetall(self.k.job(i))
        return [Job.from_fields(f) if f else None for f in p.execute()]

    def active_job_ids(self) -> list[str]:
        return sorted(self.r.smembers(self.k.active))

    def transition(self, job_id, expect, new, fields=None) -> bool:
        args = [",".join(str(e) for e in expect), str(new)]
        for k, v in (fields or {}).items():
            args += [k, _fmt(v)]
        return bool(self._job("transition", job_id, args)["r"])

    def update_job(self, job_id: str, fields: dict[str, Any]) -> None:
        if self.r.exists(self.k.job(job_id)):
            self.r.hset(self.k.job(job_id), mapping={k: _fmt(v) for k, v in fields.items()})

    def fail_job(self, job_id: str, error: str) -> bool:
        return self._job("cancel", job_id, [error, "failed"])["r"] == "failed"

    def cancel_job(self, job_id: str) -> str | None:
        return self._job("cancel", job_id, ["", "canceled"])["r"] or None

    def delete_job(self, job_id: str) -> bool:
        job = self.get_job(job_id)
        if job is None:
            return False
        if job.state not in TERMINAL:
            self.cancel_job(job_id)
        p = self.r.pipeline(transaction=True)
        p.delete(*self.k.job_keys(job_id), self.k.plan(job_id))
        p.execute()
        p = self.r.pipeline(transaction=True)
        p.zrem(self.k.jobs, job_id)
        p.srem(self.k.active, job_id)
        p.zrem(self.k.ready, job_id)
        p.xadd(self.k.events, {"type": "deleted", "job": job_id},
               maxlen=self.config.events_maxlen, approximate=True)  # fmt: skip
        p.execute()
        return True

    def repair_index(self, job_id: str) -> None:
        """Put the farm-wide index right for one job (after a crash between a script and
        its effects): finished jobs leave the active set and the dispatch index, a job with
        queued or running tasks is back in the dispatch index."""
        f = self.r.hmget(self.k.job(job_id), ["state", "queued", "running", "priority",
                                              "created_at"])  # fmt: skip
        state = f[0]
        if state is None or state in TERMINAL:
            p = self.r.pipeline(transaction=True)
            p.srem(self.k.active, job_id)
            p.zrem(self.k.ready, job_id)
            p.execute()
        elif state in _ACTIVE_STATES and (int(f[1] or 0) > 0 or int(f[2] or 0) > 0):
            score = ready_score(int(f[3] or 5), float(f[4] or 0))
            self.r.zadd(self.k.ready, {job_id: score}, nx=True)

    # -- tasks ---------------------------------------------------------------------------------
    def enqueue(self, job_id: str, kind: str, indices: list[int], costs: list[float]) -> int:
        total = 0
        for i in range(0, len(indices), 1000):
            args: list[Any] = [kind]
            for idx, c in zip(indices[i : i + 1000], costs[i : i + 1000], strict=True):
                args += [int(idx), repr(float(c))]
            n = int(self._job("enqueue", job_id, args)["r"])
            if n < 0:
                return n
            total += n
        return total

    def task_info(self, job_id: str, tid: str) -> dict[str, str]:
        return _task_record(tid, self.r.hget(self.k.tasks(job_id), tid))

    def task_infos(self, job_id: str, tids: list[str]) -> list[dict[str, str]]:
        """:meth:`task_info` of several tasks of one job, in one round trip."""
        if not tids:
            return []
        vs = self.r.hmget(self.k.tasks(job_id), tids)
        return [_task_record(tid, v) for tid, v in zip(tids, vs, strict=True)]

    def done_indices(self, job_id: str, kind: str) -> list[int]:
        return sorted(int(x) for x in self.r.smembers(self.k.done(job_id, kind)))

    def drop_queued(self, job_id: str, kind: str, keep_one: bool = False) -> int:
        return int(self._job("drop_queued", job_id, [kind, "1" if keep_one else "0"])["r"])

    def requeue_done(self, job_id: str, tid: str, reason: str) -> bool:
        return bool(self._job("requeue_done", job_id, [tid, reason])["r"])

    # -- worker side ---------------------------------------------------------------------------
    def claim(self, worker: str, consumer: str, reclaim: bool = True) -> ClaimedTask | str:
        """The next task of the most urgent, oldest job that has one, else a doorbell token
        for :meth:`wait_for_work` (read first, so a ring during the scan still wakes us)."""
        c = self.config
        last = self.r.xrevrange(self.k.doorbell, "+", "-", count=1)
        token = last[0][0] if last else "0-0"
        args = [consumer, worker, c.lease_ms, "1" if reclaim else "0", c.max_attempts,
                c.ban_after]  # fmt: skip
        lost = self._unanswered.get(consumer)
        if lost is not None:  # the last claim raised: the server may have taken a task
            out = self._claim_in(lost[0], consumer, args, lost[1])
            if out["r"] == "OK":
                return ClaimedTask(lost[0], out["tid"], int(out["attempt"]), consumer, worker)
        nonce = secrets.token_hex(8)
        start = 0
        while True:
            ids = self.r.zrange(self.k.ready, start, start + 99)
            for job_id in ids:
                out = self._claim_in(job_id, consumer, args, nonce)
                if out["r"] == "OK":
                    return ClaimedTask(job_id, out["tid"], int(out["attempt"]), consumer, worker)
            if len(ids) < 100:
                return token
            start += 100

    def _claim_in(self, job_id: str, consumer: str, args: list[Any], nonce: str
                  ) -> dict[str, Any]:  # fmt: skip
        """One job's claim script. Its nonce makes it idempotent: sent again (redis-py
        retries a command whose reply was lost; a claim that raised is tried again first
        by the next one), it returns the task it took the first time."""
        self._unanswered[consumer] = (job_id, nonce)
        out = self._job("claim", job_id, [*args, nonce], keep_reply=True)
        self._unanswered.pop(consumer, None)
        return out

    def wait_for_work(self, token: str, timeout: float) -> None:
        self.r.xread({self.k.doorbell: token or "0-0"}, count=1, block=max(1, int(timeout * 1e3)))

    def heartbeat(self, t: ClaimedTask) -> Outcome:
        args = [t.tid, t.attempt, self.config.lease_ms, t.worker]
        return Outcome(self._job("heartbeat", t.job_id, args)["r"])

    def complete(self, t, result, counts, seconds, extra=None) -> Outcome:
        args: list[Any] = [t.tid, t.attempt, result, repr(float(seconds)), t.worker,
                           seconds_bucket(seconds), len(counts)]  # fmt: skip
        for k, v in counts.items():
            args += [k, repr(float(v))]
        for k, v in (extra or {}).items():
            args += [k, str(v)]
        return Outcome(self._job("complete", t.job_id, args)["r"])

    def fail(self, t: ClaimedTask, error: str, fatal: bool = False) -> Outcome:
        args = [t.tid, t.attempt, t.worker, error[:2000], "1" if fatal else "0",
                self.config.max_attempts]  # fmt: skip
        return Outcome(self._job("fail", t.job_id, args)["r"])

    def release(self, t: ClaimedTask) -> Outcome:
        return Outcome(self._job("release", t.job_id, [t.tid, t.attempt, t.worker])["r"])

    def expire_worker(self, wid: str, job_ids: list[str]) -> int:
        """End the leases a dead worker process (id ``wid``) held in these jobs now."""
        args = [wid, self.config.max_attempts]
        return sum(int(self._job("expire_worker", j, args)["r"]) for j in job_ids)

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

    def worker_record(self, wid: str) -> dict[str, Any] | None:
        f = self.r.hgetall(self.k.worker(wid))
        return _worker_record(f) if f else None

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
            self.r.hset(self.k.components,
                        mapping={component_key(r): json.dumps(r) for r in records})  # fmt: skip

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
            r = self.r.xreadgroup(group, consumer, {self.k.events: start}, count=count,
                                  block=None if start == "0" else block_ms)  # fmt: skip
        except redis.ResponseError as e:
            if "NOGROUP" not in str(e):
                raise
            self.ensure_groups()  # the server lost its data (no persistence): recreate
            return []
        out = [(eid, f) for _, entries in (r or []) for eid, f in entries if f]
        if start == "0" and len(out) < count:
            self._read_pending.add((group, consumer))
        return out

    def ack_events(self, group: str, ids: list[str]) -> None:
        if ids:
            self.r.xack(self.k.events, group, *ids)

    def acquire_lock(self, name: str, owner: str, ttl_ms: int) -> bool:
        return bool(self._script("lock")(keys=[self.k.lock(name)], args=[owner, int(ttl_ms)]))

    def release_lock(self, name: str, owner: str) -> None:
        self._script("unlock")(keys=[self.k.lock(name)], args=[owner])

    def incr_metrics(self, values: dict[str, float]) -> None:
        p = self.r.pipeline(transaction=False)
        for k, v in values.items():
            p.hincrbyfloat(self.k.metrics, k, v)
        p.execute()

    def metrics(self) -> dict[str, Any]:
        by_state: dict[str, int] = {}
        depth = dict.fromkeys(range(PRIORITIES), 0)
        for j in self._jobs(self.r.zrevrange(self.k.jobs, 0, 9999)):
            if j is None:
                continue
            by_state[j.state] = by_state.get(j.state, 0) + 1
            if j.state not in TERMINAL:
                depth[j.priority] = depth.get(j.priority, 0) + max(0, j.queued)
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


def _task_record(tid: str, v: str | None) -> dict[str, str]:
    if not v:
        return {}
    t = json.loads(v)
    t.setdefault("kind", tid[0])
    return {k: str(x) for k, x in t.items()}


def _worker_record(f: dict[str, str]) -> dict[str, Any]:
    out: dict[str, Any] = dict(f)
    for k in ("tasks_done", "tasks_failed", "fenced", "procs", "pid"):
        if k in out:
            out[k] = int(float(out[k]))
    if "last_heartbeat" in out:
        out["last_heartbeat"] = float(out["last_heartbeat"])
    try:
        out["current"] = json.loads(out.get("current") or "[]")
    except ValueError:
        out["current"] = []
    return out

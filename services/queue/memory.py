"""An in-process backend with the same semantics as the Redis one (the embedded local farm,
and unit tests). Thread-safe; leases are deadlines checked when a worker claims.

Like the Redis backend, every job has its own queue (units in index order, retries at the
end); a claim tries the most urgent, then the oldest job first.
"""

from __future__ import annotations

import copy
import threading
import time
from collections import deque
from typing import Any

from ..jobs import PRIORITIES, TERMINAL, Job
from .base import ClaimedTask, Outcome, QueueConfig, component_key, seconds_bucket

_NOT_RUNNING = "NOT_RUNNING"


class MemoryBackend:
    def __init__(self, config: QueueConfig | None = None) -> None:
        self.config = config or QueueConfig()
        self._lock = threading.RLock()
        self._bell = threading.Condition(self._lock)
        self._seq = 0
        self.jobs: dict[str, Job] = {}
        self.plans: dict[str, dict[str, Any]] = {}
        self.order: list[str] = []
        self.tasks: dict[tuple[str, str], dict[str, Any]] = {}
        self.queues: dict[str, deque[tuple[str, int]]] = {}
        self.running: dict[str, set[str]] = {}
        self.wfail: dict[str, dict[str, int]] = {}
        self.done: dict[tuple[str, str], set[int]] = {}
        self.workers: dict[str, dict[str, Any]] = {}
        self.events: list[tuple[str, dict[str, str]]] = []
        self.cursors: dict[str, int] = {}
        self.locks: dict[str, tuple[str, float]] = {}
        self.counters: dict[str, float] = {}
        self.components: dict[str, dict[str, Any]] = {}

    # -- helpers ---------------------------------------------------------------------------------
    def _emit(self, **f: Any) -> None:
        self.events.append((f"{len(self.events) + 1}-0", {k: str(v) for k, v in f.items()}))
        self._bell.notify_all()

    def _ring(self) -> None:
        self._seq += 1
        self._bell.notify_all()

    def _count(self, name: str, v: float = 1.0) -> None:
        self.counters[name] = self.counters.get(name, 0.0) + v

    def _push(self, job: Job, tid: str, first: bool = False) -> None:
        t = self.tasks[(job.id, tid)]
        t["entry"] = t.get("entry", 0) + 1
        t["state"] = "queued"
        q = self.queues.setdefault(job.id, deque())
        (q.appendleft if first else q.append)((tid, t["entry"]))
        job.queued += 1
        self._ring()

    def _purge(self, job: Job, kind: str, keep_one: bool) -> int:
        n, kept = 0, not keep_one
        keep: deque[tuple[str, int]] = deque()
        for tid, entry in self.queues.get(job.id, ()):
            t = self.tasks.get((job.id, tid))
            if not t or t["state"] != "queued" or t["entry"] != entry:
                continue  # stale entry
            if kind and tid[0] != kind:
                keep.append((tid, entry))
            elif not kept:
                kept = True
                keep.append((tid, entry))
            else:
                t["state"] = "dropped"
                n += 1
                job.queued -= 1
                if tid[0] == "u":
                    job.units_dropped += 1
        self.queues[job.id] = keep
        return n

    def _terminal(self, job: Job, state: str, err: str | None) -> None:
        job.state = state
        job.finished_at = time.time()
        if err:
            job.error = err
        self._purge(job, "", False)
        self._emit(type="state", job=job.id, state=state)

    def _fail_task(self, job: Job, tid: str, t: dict, err: str, fatal: bool) -> bool:
        """Count a failure of the task's attempt; True if that failed the job."""
        t["failures"] += 1
        t["error"] = err
        self._emit(type="task_failed", job=job.id, tid=tid, error=err)
        if fatal or t["failures"] >= self.config.max_attempts:
            t["state"] = "failed"
            msg = err if fatal else f"task {tid} failed {t['failures']} times; last error: {err}"
            self._terminal(job, "failed", msg)
            return True
        return False

    # -- jobs ----------------------------------------------------------------------------------
    def create_job(self, job: Job, plan: dict[str, Any]) -> None:
        with self._lock:
            self.jobs[job.id] = copy.deepcopy(job)
            self.plans[job.id] = copy.deepcopy(plan)
            self.order.append(job.id)
            self._emit(type="created", job=job.id)

    def get_job(self, job_id: str) -> Job | None:
        with self._lock:
            j = self.jobs.get(job_id)
            return copy.deepcopy(j) if j else None

    def get_plan(self, job_id: str) -> dict[str, Any] | None:
        with self._lock:
            return copy.deepcopy(self.plans.get(job_id))

    def set_plan(self, job_id: str, plan: dict[str, Any]) -> None:
        with self._lock:
            if job_id in self.jobs:
                self.plans[job_id] = copy.deepcopy(plan)

    def list_jobs(self, limit: int = 100, offset: int = 0) -> list[Job]:
        with self._lock:
            ids = list(reversed(self.order))[offset : offset + limit]
            return [copy.deepcopy(self.jobs[i]) for i in ids]

    def active_job_ids(self) -> list[str]:
        with self._lock:
            return sorted(i for i, j in self.jobs.items() if j.state not in TERMINAL)

    def transition(self, job_id, expect, new, fields=None) -> bool:
        with self._lock:
            job = self.jobs.get(job_id)
            if job is None or job.state not in [str(e) for e in expect]:
                return False
            for k, v in (fields or {}).items():
                setattr(job, k, v)
            if new in TERMINAL:
                self._terminal(job, str(new), None)
            else:
                job.state = str(new)
                self._emit(type="state", job=job_id, state=new)
            return True

    def update_job(self, job_id: str, fields: dict[str, Any]) -> None:
        with self._lock:
            job = self.jobs.get(job_id)
            if job:
                for k, v in fields.items():
                    setattr(job, k, v)

    def _end(self, job_id: str, state: str, err: str | None) -> str | None:
        with self._lock:
            job = self.jobs.get(job_id)
            if job is None:
                return None
            if job.state in TERMINAL:
                return job.state
            self._terminal(job, state, err)
            if state == "canceled":
                self._emit(type="canceled", job=job_id)
            return state

    def fail_job(self, job_id: str, error: str) -> bool:
        return self._end(job_id, "failed", error) == "failed"

    def cancel_job(self, job_id: str) -> str | None:
        return self._end(job_id, "canceled", None)

    def delete_job(self, job_id: str) -> bool:
        with self._lock:
            job = self.jobs.get(job_id)
            if job is None:
                return False
            self._end(job_id, "canceled", None)
            for key in [k for k in self.tasks if k[0] == job_id]:
                del self.tasks[key]
            for d in (self.queues, self.running, self.plans, self.wfail):
                d.pop(job_id, None)
            del self.jobs[job_id]
            self.order.remove(job_id)
            self._emit(type="deleted", job=job_id)
            return True

    def repair_index(self, job_id: str) -> None:
        """Nothing to repair: this backend changes everything under one lock."""

    # -- tasks ---------------------------------------------------------------------------------
    def enqueue(self, job_id: str, kind: str, indices: list[int], costs: list[float]) -> int:
        with self._lock:
            job = self.jobs.get(job_id)
            if job is None or job.state in TERMINAL:
                return -1
            n = 0
            for i, c in zip(indices, costs, strict=True):
                tid = f"{kind}{int(i)}"
                if (job_id, tid) in self.tasks:
                    continue
                self.tasks[(job_id, tid)] = {"kind": kind, "index": int(i), "attempt": 0,
                                             "failures": 0, "cost": float(c), "entry": 0,
                                             "result": "", "error": ""}  # fmt: skip
                self._push(job, tid)
                n += 1
            return n

    def task_info(self, job_id: str, tid: str) -> dict[str, str]:
        with self._lock:
            t = self.tasks.get((job_id, tid))
            return {k: str(v) for k, v in t.items() if k != "lease_until"} if t else {}

    def task_infos(self, job_id: str, tids: list[str]) -> list[dict[str, str]]:
        return [self.task_info(job_id, tid) for tid in tids]

    def done_indices(self, job_id: str, kind: str) -> list[int]:
        with self._lock:
            return sorted(self.done.get((job_id, kind), set()))

    def drop_queued(self, job_id: str, kind: str, keep_one: bool = False) -> int:
        with self._lock:
            job = self.jobs.get(job_id)
            return self._purge(job, kind, keep_one) if job else 0

    def requeue_done(self, job_id: str, tid: str, reason: str) -> bool:
        with self._lock:
            job, t = self.jobs.get(job_id), self.tasks.get((job_id, tid))
            if not job or not t or job.state in TERMINAL or t["state"] != "done":
                return False
            if t["kind"] == "u":
                job.units_done -= 1
                job.cost_done -= t["cost"]
                self.done[(job_id, "u")].discard(t["index"])
            elif t["kind"] == "b":
                job.bootstrap_done -= 1
                self.done[(job_id, "b")].discard(t["index"])
            else:
                job.norm = ""
            t.update(result="", error=reason)
            self._push(job, tid)
            if job.state == "merging":
                job.state = "rendering"
            return True

    # -- worker side ---------------------------------------------------------------------------
    def _take(self, job: Job, tid: str, worker: str, consumer: str) -> ClaimedTask:
        t = self.tasks[(job.id, tid)]
        t["attempt"] += 1
        t.update(state="running", worker=worker, consumer=consumer, claimed_at=time.time())
        t["lease_until"] = time.monotonic() + self.config.lease_ms / 1e3
        self.running.setdefault(job.id, set()).add(tid)
        job.running += 1
        return ClaimedTask(job.id, tid, t["attempt"], consumer, worker)

    def _claim_in(self, job: Job, worker: str, consumer: str, reclaim: bool):
        banned = self.wfail.get(job.id, {}).get(worker, 0) >= self.config.ban_after
        if reclaim:
            now = time.monotonic()
            for tid in sorted(self.running.get(job.id, ())):
                t = self.tasks[(job.id, tid)]
                if t["lease_until"] >= now:
                    continue
                self.running[job.id].discard(tid)
                job.running -= 1
                self._count("leases_expired")
                prev = t.get("worker", "")
                wf = self.wfail.setdefault(job.id, {})
                wf[prev] = wf.get(prev, 0) + 1
                err = f"lease expired: worker {prev} stopped renewing it"
                if self._fail_task(job, tid, t, err, False):
                    return None
                if not banned:
                    return self._take(job, tid, worker, consumer)
                self._push(job, tid)
        if banned:
            return None
        q = self.queues.get(job.id, deque())
        while q:
            tid, entry = q.popleft()
            rec = self.tasks.get((job.id, tid))
            if rec and rec["state"] == "queued" and rec["entry"] == entry:
                job.queued -= 1
                return self._take(job, tid, worker, consumer)
        return None

    def claim(self, worker: str, consumer: str, reclaim: bool = True) -> ClaimedTask | str:
        with self._lock:
            token = str(self._seq)
            live = [j for j in self.jobs.values() if j.state not in TERMINAL]
            rank = {jid: i for i, jid in enumerate(self.order)}
            for job in sorted(live, key=lambda j: (-j.priority, rank[j.id])):
                r = self._claim_in(job, worker, consumer, reclaim)
                if r is not None:
                    return r
            return token

    def wait_for_work(self, token: str, timeout: float) -> None:
        with self._bell:
            if self._seq <= int(token or 0):
                self._bell.wait(timeout)

    def _fence(self, t: ClaimedTask) -> tuple[Job | None, dict | None, str | None]:
        """The fencing check of complete, fail and release (the Lua prelude's ``fence``).

        ``why`` is None when ``t`` is the task's running attempt, else CANCELED (the job or
        task is gone), STALE (another attempt owns it) or NOT_RUNNING (this attempt ended)."""
        job, task = self.jobs.get(t.job_id), self.tasks.get((t.job_id, t.tid))
        if not job or not task:
            return None, None, Outcome.CANCELED
        if task["attempt"] != t.attempt:
            return job, task, Outcome.STALE
        if task["state"] != "running":
            return job, task, _NOT_RUNNING
        return job, task, None

    def _fenced(self, worker: str, report: bool = True) -> None:
        """The worker was told its attempt is superseded (see prelude.lua's ``fenced``)."""
        w = self.workers.get(worker)
        if w is not None:
            w["fenced"] = w.get("fenced", 0) + 1
        if report:
            self._count("stale_rejected")

    def _end_attempt(self, job: Job, tid: str, task: dict) -> bool:
        """The end of a running attempt; False if the job is over (the task is dropped)."""
        self.running.get(job.id, set()).discard(tid)
        job.running -= 1
        if job.state in TERMINAL:
            task["state"] = "dropped"
            return False
        return True

    def heartbeat(self, t: ClaimedTask) -> Outcome:
        with self._lock:
            job, task, why = self._fence(t)
            if why is not None or job is None or task is None:
                if task is not None:
                    self._fenced(t.worker, report=False)
                return Outcome.LOST
            if job.state in TERMINAL:
                return Outcome.CANCEL
            task["lease_until"] = time.monotonic() + self.config.lease_ms / 1e3
            return Outcome.OK

    def complete(self, t, result, counts, seconds, extra=None) -> Outcome:
        with self._lock:
            job, task, why = self._fence(t)
            if why == Outcome.STALE:
                self._fenced(t.worker)
            if why == _NOT_RUNNING and task is not None and task["state"] == "done":
                if task["result"] == result:
                    return Outcome.DUPLICATE
                self._fenced(t.worker)
                return Outcome.STALE
            if why is not None or job is None or task is None:
                return Outcome.STALE if why == Outcome.STALE else Outcome.CANCELED
            if not self._end_attempt(job, t.tid, task):
                return Outcome.CANCELED
            task.update(state="done", result=result, seconds=seconds)
            kind, idx = task["kind"], task["index"]
            if kind == "u":
                job.units_done += 1
                job.cost_done += task["cost"]
                self.done.setdefault((t.job_id, "u"), set()).add(idx)
                for k, v in counts.items():
                    job.counts[k] = job.counts.get(k, 0.0) + float(v)
            elif kind == "b":
                job.bootstrap_done += 1
                self.done.setdefault((t.job_id, "b"), set()).add(idx)
            elif kind == "p":
                job.pilot_done += 1
            elif kind == "c":
                job.choice = result
            else:
                job.norm = result
            for k, v in (extra or {}).items():
                setattr(job, k, Job.parse_field(k, str(v)))
            w = self.workers.get(t.worker)
            if w is not None:
                w["tasks_done"] = w.get("tasks_done", 0) + 1
            self._count("tasks_done")
            self._count("task_seconds_sum", seconds)
            self._count("task_seconds_count")
            self._count(f"task_seconds_le:{seconds_bucket(seconds)}")
            self._emit(type="task_done", job=t.job_id, tid=t.tid, kind=kind, index=idx,
                       attempt=t.attempt, result=result)  # fmt: skip
            return Outcome.OK

    def fail(self, t: ClaimedTask, error: str, fatal: bool = False) -> Outcome:
        with self._lock:
            job, task, why = self._fence(t)
            if why is not None or job is None or task is None:
                if why == Outcome.CANCELED:
                    return Outcome.CANCELED
                self._fenced(t.worker)
                return Outcome.STALE
            if not self._end_attempt(job, t.tid, task):
                return Outcome.CANCELED
            wf = self.wfail.setdefault(t.job_id, {})
            wf[t.worker] = wf.get(t.worker, 0) + 1
            w = self.workers.get(t.worker)
            if w is not None:
                w["tasks_failed"] = w.get("tasks_failed", 0) + 1
            self._count("tasks_failed")
            if self._fail_task(job, t.tid, task, error, fatal):
                return Outcome.JOB_FAILED
            self._push(job, t.tid)
            return Outcome.RETRY

    def release(self, t: ClaimedTask) -> Outcome:
        with self._lock:
            job, task, why = self._fence(t)
            if why is not None or job is None or task is None:
                if why == Outcome.CANCELED:
                    return Outcome.CANCELED
                self._fenced(t.worker)
                return Outcome.STALE
            if not self._end_attempt(job, t.tid, task):
                return Outcome.CANCELED
            self._push(job, t.tid)
            return Outcome.OK

    def expire_worker(self, wid: str, job_ids: list[str]) -> int:
        with self._lock:
            n = 0
            for j in job_ids:
                job = self.jobs.get(j)
                if job is None or job.state in TERMINAL:
                    continue
                for tid in sorted(self.running.get(j, ()), reverse=True):
                    t = self.tasks[(j, tid)]
                    if t.get("worker") != wid:
                        continue
                    self.running[j].discard(tid)
                    job.running -= 1
                    self._count("leases_expired")
                    n += 1
                    err = f"worker {wid} died (its process was replaced)"
                    if self._fail_task(job, tid, t, err, False):
                        break
                    self._push(job, tid, first=True)
            return n

    def worker_heartbeat(self, info: dict[str, Any]) -> None:
        with self._lock:
            w = self.workers.setdefault(info["id"], {"tasks_done": 0, "tasks_failed": 0})
            w.update(info)
            w["last_heartbeat"] = time.time()

    def worker_stopped(self, wid: str) -> None:
        with self._lock:
            if wid in self.workers:
                self.workers[wid].update(state="stopped", current=[])

    def worker_record(self, wid: str) -> dict[str, Any] | None:
        with self._lock:
            w = self.workers.get(wid)
            return copy.deepcopy(w) if w else None

    def list_workers(self) -> list[dict[str, Any]]:
        with self._lock:
            return [copy.deepcopy(w) for w in self.workers.values()]

    def live_worker_ids(self, max_age: float) -> list[str]:
        with self._lock:
            now = time.time()
            return [
                i
                for i, w in self.workers.items()
                if w.get("state") != "stopped" and now - w["last_heartbeat"] <= max_age
            ]

    def worker_failures(self, job_id: str) -> dict[str, int]:
        with self._lock:
            return dict(self.wfail.get(job_id, {}))

    # -- components ------------------------------------------------------------------------------
    def report_components(self, records: list[dict[str, Any]]) -> None:
        with self._lock:
            for r in records:
                self.components[component_key(r)] = copy.deepcopy(r)

    def remove_components(self, supervisor: str) -> None:
        with self._lock:
            for k in [k for k in self.components if k.startswith(supervisor + "/")]:
                del self.components[k]

    def list_components(self) -> list[dict[str, Any]]:
        with self._lock:
            return [copy.deepcopy(self.components[k]) for k in sorted(self.components)]

    # -- events, locks, metrics ------------------------------------------------------------------
    def read_events(self, group, consumer, count, block_ms):
        with self._bell:
            cur = self.cursors.get(group, 0)
            if cur >= len(self.events) and block_ms:
                self._bell.wait(block_ms / 1e3)
            cur = self.cursors.get(group, 0)
            out = self.events[cur : cur + count]
            self.cursors[group] = cur + len(out)
            return list(out)

    def ack_events(self, group: str, ids: list[str]) -> None:
        pass

    def acquire_lock(self, name: str, owner: str, ttl_ms: int) -> bool:
        with self._lock:
            cur = self.locks.get(name)
            if cur is None or cur[0] == owner or cur[1] < time.monotonic():
                self.locks[name] = (owner, time.monotonic() + ttl_ms / 1e3)
                return True
            return False

    def release_lock(self, name: str, owner: str) -> None:
        with self._lock:
            if self.locks.get(name, ("",))[0] == owner:
                del self.locks[name]

    def incr_metrics(self, values: dict[str, float]) -> None:
        with self._lock:
            for k, v in values.items():
                self._count(k, v)

    def metrics(self) -> dict[str, Any]:
        with self._lock:
            by_state: dict[str, int] = {}
            depth = dict.fromkeys(range(PRIORITIES), 0)
            for j in self.jobs.values():
                by_state[j.state] = by_state.get(j.state, 0) + 1
                if j.state not in TERMINAL:
                    depth[j.priority] += j.queued
            return {
                "jobs_by_state": by_state,
                "queue_depth": depth,
                "workers": len(self.live_worker_ids(3 * self.config.lease_ms / 1e3)),
                "counters": dict(self.counters),
            }

    def ping(self) -> bool:
        return True

    def wake_all(self) -> None:
        """Wake every waiting worker (used when a local farm shuts down)."""
        with self._lock:
            self._ring()

    def close(self) -> None:
        pass

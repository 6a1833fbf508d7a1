"""The queue/state protocol shared by the Redis and in-memory backends.

Semantics (both backends, checked by the same contract tests):

* ``claim`` hands out at most one task; it increments the task's ``attempt`` (the fencing
  token) and gives the caller a lease of ``lease_ms``. Jobs of more urgent priorities come
  first, then older jobs; within a job, first in first out (units in index order, retries
  and hand-backs at the end). A task whose lease expired is handed out again (a new
  attempt) and the expiry counts as a failure of the previous holder.
* ``heartbeat`` renews a lease: ``OK``, ``LOST`` (another attempt owns the task: stop,
  the result would be rejected) or ``CANCEL`` (the job is canceled or failed: stop now).
* ``complete``/``fail``/``release`` carry the attempt; a mismatch answers ``STALE`` and
  changes nothing. ``complete`` accepts a task's result exactly once.
* ``fail`` retries the task until it has failed ``max_attempts`` times (or at once if
  ``fatal``), then fails the job. A worker with ``ban_after`` failures on a job is not
  given its tasks any more.
* ``release`` hands a task back (graceful shutdown) without counting a failure.
* ``expire_worker`` ends the leases of a worker process that died and was replaced under
  the same id, so its tasks are redelivered at once instead of after the lease.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from typing import Any, Protocol

from ..jobs import Job


def _transient_errors() -> tuple[type[BaseException], ...]:
    errs: list[type[BaseException]] = [ConnectionError, TimeoutError]
    try:
        import redis

        errs += [redis.ConnectionError, redis.TimeoutError]
    except ImportError:  # pragma: no cover
        pass
    return tuple(errs)


TRANSIENT = _transient_errors()
"""Errors that mean "the state store is unreachable right now": retry, don't fail tasks."""


class Outcome(StrEnum):
    OK = "OK"
    DUPLICATE = "DUPLICATE"  # the same attempt completed before (a retried call)
    STALE = "STALE"  # fenced: another attempt owns the task
    CANCELED = "CANCELED"  # the job is canceled, failed or deleted
    LOST = "LOST"
    CANCEL = "CANCEL"
    RETRY = "RETRY"
    JOB_FAILED = "JOB_FAILED"


TASK_SECONDS_BUCKETS = (1, 5, 10, 30, 60, 120, 300, 600)


def seconds_bucket(secs: float) -> str:
    """The task-latency histogram bucket (upper bound) of a duration."""
    for b in TASK_SECONDS_BUCKETS:
        if secs <= b:
            return str(b)
    return "+Inf"


def component_key(rec: dict[str, Any]) -> str:
    """``<supervisor>/<name>`` for supervised processes, ``<instance>/<name>`` for the
    heartbeats services write themselves."""
    return f"{rec.get('supervisor') or rec.get('instance') or 'self'}/{rec['name']}"


@dataclass(frozen=True)
class ClaimedTask:
    job_id: str
    tid: str
    attempt: int
    consumer: str
    worker: str
    entry: str = ""
    stream: str = ""

    @property
    def kind(self) -> str:
        return self.tid[0]

    @property
    def index(self) -> int:
        return int(self.tid[1:])


@dataclass
class QueueConfig:
    lease_ms: int = 30_000
    max_attempts: int = 3
    ban_after: int = 2
    events_maxlen: int = 100_000

    @staticmethod
    def from_settings(fs) -> QueueConfig:
        return QueueConfig(
            lease_ms=int(fs.lease_seconds * 1000),
            max_attempts=fs.max_attempts,
            ban_after=fs.ban_after_failures,
            events_maxlen=fs.events_maxlen,
        )


class Backend(Protocol):
    config: QueueConfig

    # jobs ------------------------------------------------------------------------------------
    def create_job(self, job: Job, plan: dict[str, Any]) -> None: ...
    def get_job(self, job_id: str) -> Job | None: ...
    def get_plan(self, job_id: str) -> dict[str, Any] | None: ...
    # auto's choice replaces the pilot's plan record (the same record on any retry)
    def set_plan(self, job_id: str, plan: dict[str, Any]) -> None: ...
    def list_jobs(self, limit: int = 100, offset: int = 0) -> list[Job]: ...
    def active_job_ids(self) -> list[str]: ...
    def transition(
        self, job_id: str, expect: tuple[str, ...], new: str, fields: dict[str, Any] | None = None
    ) -> bool: ...
    def update_job(self, job_id: str, fields: dict[str, Any]) -> None: ...
    def fail_job(self, job_id: str, error: str) -> bool: ...
    def cancel_job(self, job_id: str) -> str | None: ...
    def delete_job(self, job_id: str) -> bool: ...

    # tasks -----------------------------------------------------------------------------------
    def enqueue(self, job_id: str, kind: str, indices: list[int], costs: list[float]) -> int: ...
    def task_info(self, job_id: str, tid: str) -> dict[str, str]: ...
    def task_infos(self, job_id: str, tids: list[str]) -> list[dict[str, str]]: ...
    def done_indices(self, job_id: str, kind: str) -> list[int]: ...
    def drop_queued(self, job_id: str, kind: str, keep_one: bool = False) -> int: ...
    def requeue_done(self, job_id: str, tid: str, reason: str) -> bool: ...
    def repair_index(self, job_id: str) -> None: ...

    # worker side -----------------------------------------------------------------------------
    def claim(self, worker: str, consumer: str, reclaim: bool = True) -> ClaimedTask | str: ...
    def wait_for_work(self, token: str, timeout: float) -> None: ...
    def heartbeat(self, t: ClaimedTask) -> Outcome: ...
    def complete(
        self,
        t: ClaimedTask,
        result: str,
        counts: dict[str, float],
        seconds: float,
        extra: dict[str, str] | None = None,
    ) -> Outcome: ...
    def fail(self, t: ClaimedTask, error: str, fatal: bool = False) -> Outcome: ...
    def release(self, t: ClaimedTask) -> Outcome: ...
    def expire_worker(self, wid: str, job_ids: list[str]) -> int: ...
    def worker_record(self, wid: str) -> dict[str, Any] | None: ...
    def worker_heartbeat(self, info: dict[str, Any]) -> None: ...
    def worker_stopped(self, wid: str) -> None: ...
    def list_workers(self) -> list[dict[str, Any]]: ...
    def live_worker_ids(self, max_age: float) -> list[str]: ...
    def worker_failures(self, job_id: str) -> dict[str, int]: ...

    # components (farm up's supervisor, scheduler and merger heartbeats) ------------------------
    def report_components(self, records: list[dict[str, Any]]) -> None: ...
    def remove_components(self, supervisor: str) -> None: ...
    def list_components(self) -> list[dict[str, Any]]: ...

    # events, locks, metrics --------------------------------------------------------------------
    def read_events(
        self, group: str, consumer: str, count: int, block_ms: int
    ) -> list[tuple[str, dict[str, str]]]: ...
    def ack_events(self, group: str, ids: list[str]) -> None: ...
    def acquire_lock(self, name: str, owner: str, ttl_ms: int) -> bool: ...
    def release_lock(self, name: str, owner: str) -> None: ...
    def incr_metrics(self, values: dict[str, float]) -> None: ...
    def metrics(self) -> dict[str, Any]: ...
    def ping(self) -> bool: ...
    def close(self) -> None: ...


def live_slots(backend: Backend, max_age: float) -> int:
    """Task slots of the workers heard from in the last ``max_age`` seconds (at least 1):
    what a time budget's open-ended chains are planned for."""
    live = set(backend.live_worker_ids(max_age))
    procs = (int(w.get("procs") or 1) for w in backend.list_workers() if w.get("id") in live)
    return max(1, sum(procs))

"""Every Redis key the farm uses, and what it means. This is the one place they are named.

All keys start with a namespace (``MLTFARM_NAMESPACE``, default ``mltfarm``), written ``ns``
below. The keys are Redis Cluster-safe: the Lua scripts in
:mod:`mltfarm.services.queue.lua` touch only the keys they are given (``KEYS``), and each
script touches one job's keys, which share the hash tag ``{<job id>}`` and so one slot.
Farm-wide keys share the tag ``{ns}`` (one slot), so they too can change in one
transaction. ``<id>`` is a job id, ``<tid>`` a task id (``b<i>`` bootstrap range i, ``n0``
the normalization, ``u<i>`` unit i), ``<wid>`` a worker id.

One job (slot of ``{<id>}``)
  ``ns:job:{<id>}`` (hash)
      The job record, see :class:`mltfarm.services.jobs.Job`: ``state``, ``priority``,
      ``settings`` (JSON), ``scene_hash``, ``scene_name``, ``n_bootstrap``, ``n_units``,
      ``bootstrap_ranges`` (JSON), ``bootstrap_done``, ``units_done``, ``units_dropped``,
      ``running`` (tasks holding a lease), ``queued`` (tasks waiting), ``cost_total``/
      ``cost_done`` (relative unit cost, for the ETA), ``norm`` (name of the normalization
      in the result store), ``b`` and ``b_se`` (its standard error), ``created_at``/
      ``started_at``/``finished_at``/``deadline``/``bootstrap_until`` (unix seconds; the
      last is when an open bootstrap is cut), ``error``, ``result_exr``/
      ``result_png``/``preview_png`` (result store names), ``c:<name>`` (sums of the
      kernel's unit counts: samples, mutations, rays, ...), ``merge_*`` (the merger's own
      counts once done).
  ``ns:job:{<id>}:plan`` (string, JSON)   the kernel plan: ``bootstrap_ranges``,
      ``n_units``, ``unit_cost``, optionally ``order`` and ``bootstrap_window``.
  ``ns:job:{<id>}:tasks`` (hash)   ``<tid>`` -> JSON task record: ``index``, ``state``
      (queued, running, done, dropped, failed), ``attempt`` (incremented by every claim: the
      fencing token), ``worker``/``consumer`` (holder of the current attempt), ``failures``,
      ``error``, ``entry`` (number of the queue entry that stands for the task; any other is
      stale), ``cost``, ``result`` (name in the result store), ``claimed_at``, ``seconds``.
  ``ns:job:{<id>}:queue`` (list)   ``<tid>|<entry>`` of queued tasks, first out first:
      units in index order (so the merger's canonical prefix grows), retries at the end.
  ``ns:job:{<id>}:leases`` (sorted set)   ``<tid>`` -> lease expiry (server ms) of a running
      task; heartbeats push it on; a claim takes over an expired one (a failure of the
      holder's attempt).
  ``ns:job:{<id>}:done:b`` / ``ns:job:{<id>}:done:u`` (sets)   indices of bootstrap ranges /
      units whose result was accepted (at most once: the attempt must match).
  ``ns:job:{<id>}:wfail`` (hash)   worker id -> failures of that worker on this job; a
      worker with ``ban_after_failures`` or more is kept away from the job.
  ``ns:job:{<id>}:claims`` (hash)   consumer (worker slot) -> ``<nonce>|<tid>|<attempt>``
      of its last claim in this job: a claim sent again with the same nonce (its reply
      was lost) gets that task back instead of taking a second one.
  ``ns:blob:{<id>}:<name>`` (hash), ``ns:blob:{<id>}:index`` (set)   the result store's
      data of the job when it goes through Redis (see :mod:`mltfarm.services.storage`).

Farm-wide (slot of ``{ns}``)
  ``{ns}:jobs`` (sorted set)   every job id, scored by creation time (listing).
  ``{ns}:jobs:active`` (set)   ids of jobs not yet done, failed or canceled.
  ``{ns}:ready`` (sorted set)   the dispatch index: jobs that may have work (queued tasks
      or running ones whose lease may expire), scored ``(9 - priority) * 1e10 + created``
      so a claim tries the most urgent, then the oldest job first. A hint: the scripts say
      when to add or drop a job, and the scheduler's tick puts back any job a crash lost.
  ``{ns}:doorbell`` (stream, MAXLEN ~1000)   one entry per enqueue, retry or hand-back; idle
      workers block on it (XREAD BLOCK from the last id they saw) instead of polling.
  ``{ns}:events`` (stream, MAXLEN ~events_maxlen; consumer groups ``scheduler``, ``merger``)
      ``type`` = created | task_done | task_failed | state | canceled | deleted, with ``job``
      and, for tasks, ``tid``/``kind``/``index``/``attempt``/``result``. Events are wake-ups:
      the scheduler and the merger rebuild their state from the keys above, so a lost,
      trimmed or replayed event loses nothing and counts nothing twice.
  ``{ns}:worker:<wid>`` (hash, EXPIRE 1 day)   ``id``, ``host``, ``pid``, ``procs``,
      ``state`` (idle, busy, draining, stopped), ``started_at``, ``last_heartbeat``,
      ``current`` (JSON list of held tasks), ``tasks_done``, ``tasks_failed``, ``fenced``.
  ``{ns}:workers`` (sorted set)   worker id -> last heartbeat (unix seconds).
  ``{ns}:components`` (hash)   ``<supervisor>/<name>`` -> JSON status of a farm component:
      what ``farm up``'s supervisor publishes (running, restarting, crash-looping; restarts,
      last exit) and the scheduler's and merger's own heartbeats (``<host>-<pid>/<name>``).
      Read by ``/healthz`` and ``/v1/components``; records a day old are pruned.
  ``{ns}:lock:merger`` (string, PX TTL)   owner token of the active merger; a standby takes
      over when it expires.
  ``{ns}:metrics`` (hash)   farm-wide counters: ``tasks_done``, ``tasks_failed``,
      ``leases_expired``, ``stale_rejected``, ``merged_results``, ``merge_seconds``,
      ``task_seconds_sum``, ``task_seconds_count``, ``task_seconds_le:<bound>``
      (``stale_rejected``: complete, fail or release calls of a superseded attempt; the
      worker's own record counts those and LOST heartbeats as ``fenced``).
  ``ns:scene:{<hash>}`` (hash)   a compiled scene in the Redis result store, by content hash.
"""

from __future__ import annotations

EVENT_GROUPS = ("scheduler", "merger")
WORKER_TTL_SECONDS = 86400
COMPONENT_TTL_SECONDS = 86400
DOORBELL_MAXLEN = 1000


def ready_score(priority: int, created_at: float) -> float:
    """Most urgent first, then oldest (ZRANGE ascending)."""
    return (9 - int(priority)) * 1e10 + float(created_at)


class Keys:
    """Builds key names for one namespace."""

    def __init__(self, ns: str = "mltfarm") -> None:
        self.ns = ns
        self.g = "{" + ns + "}"

    # -- one job ----------------------------------------------------------------------------
    def job(self, job_id: str) -> str:
        return f"{self.ns}:job:{{{job_id}}}"

    def plan(self, job_id: str) -> str:
        return self.job(job_id) + ":plan"

    def tasks(self, job_id: str) -> str:
        return self.job(job_id) + ":tasks"

    def queue(self, job_id: str) -> str:
        return self.job(job_id) + ":queue"

    def leases(self, job_id: str) -> str:
        return self.job(job_id) + ":leases"

    def done(self, job_id: str, kind: str) -> str:
        return self.job(job_id) + f":done:{kind}"

    def wfail(self, job_id: str) -> str:
        return self.job(job_id) + ":wfail"

    def claims(self, job_id: str) -> str:
        return self.job(job_id) + ":claims"

    def job_keys(self, job_id: str) -> list[str]:
        """The KEYS of every job script, in the order the Lua prelude names them."""
        return [
            self.job(job_id),
            self.tasks(job_id),
            self.queue(job_id),
            self.leases(job_id),
            self.done(job_id, "b"),
            self.done(job_id, "u"),
            self.wfail(job_id),
            self.claims(job_id),
        ]

    def blob(self, job_id: str, name: str) -> str:
        return f"{self.ns}:blob:{{{job_id}}}:{name}"

    def blob_index(self, job_id: str) -> str:
        return f"{self.ns}:blob:{{{job_id}}}:index"

    def scene(self, content_hash: str) -> str:
        return f"{self.ns}:scene:{{{content_hash}}}"

    # -- farm-wide --------------------------------------------------------------------------
    @property
    def jobs(self) -> str:
        return f"{self.g}:jobs"

    @property
    def active(self) -> str:
        return f"{self.g}:jobs:active"

    @property
    def ready(self) -> str:
        return f"{self.g}:ready"

    @property
    def doorbell(self) -> str:
        return f"{self.g}:doorbell"

    @property
    def events(self) -> str:
        return f"{self.g}:events"

    def worker(self, wid: str) -> str:
        return f"{self.g}:worker:{wid}"

    @property
    def workers(self) -> str:
        return f"{self.g}:workers"

    @property
    def components(self) -> str:
        return f"{self.g}:components"

    def lock(self, name: str) -> str:
        return f"{self.g}:lock:{name}"

    @property
    def metrics(self) -> str:
        return f"{self.g}:metrics"

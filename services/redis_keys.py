"""Every Redis key the farm uses, and what it means. This is the one place they are named.

All keys start with a namespace (``MLTFARM_NAMESPACE``, default ``mltfarm``), written ``{ns}``
below. The Lua scripts in :mod:`mltfarm.services.queue.lua` build the same names from the
namespace they receive (single Redis instance; not Redis Cluster safe). ``{id}`` is a job id,
``{tid}`` a task id (``b<i>`` bootstrap range i, ``n0`` the normalization, ``u<i>`` unit i),
``{wid}`` a worker id, ``{p}`` a priority 0..9 (9 is the most urgent).

Jobs
  ``{ns}:job:{id}`` (hash)
      The job record, see :class:`mltfarm.services.jobs.Job`: ``state``, ``priority``,
      ``settings`` (JSON), ``scene_hash``, ``scene_name``, ``n_bootstrap``, ``n_units``,
      ``bootstrap_ranges`` (JSON), ``bootstrap_done``, ``units_done``, ``units_dropped``,
      ``running`` (tasks holding a lease), ``cost_total``/``cost_done`` (relative unit cost,
      for the ETA), ``norm`` (path of the normalization in the result store), ``b`` and
      ``b_se`` (its standard error),
      ``created_at``/``started_at``/``finished_at``/``deadline`` (unix seconds), ``error``,
      ``result_exr``/``result_png``/``preview_png`` (paths relative to the result store),
      ``c:<name>`` (sums of the kernel's unit counts: samples, mutations, rays, ...).
  ``{ns}:job:{id}:plan`` (string, JSON)
      The kernel plan: ``bootstrap_ranges``, ``n_units``, ``unit_cost``.
  ``{ns}:jobs`` (sorted set)   every job id, scored by creation time (listing).
  ``{ns}:jobs:active`` (set)   ids of jobs not yet done, failed or canceled (scheduler,
      merger and metrics iterate it).
  ``{ns}:job:{id}:done:b`` / ``{ns}:job:{id}:done:u`` (sets)
      Indices of bootstrap ranges / units whose result was accepted. A unit is accepted at
      most once (the first attempt whose complete call matches the task's attempt).
  ``{ns}:job:{id}:wfail`` (hash)   worker id -> failures of that worker on this job. A worker
      with ``ban_after_failures`` or more is kept away from the job.

Tasks
  ``{ns}:job:{id}:task:{tid}`` (hash)
      ``kind``, ``index``, ``state`` (queued, running, done, dropped, failed), ``attempt``
      (incremented by every claim: the fencing token), ``worker``/``consumer`` (holder of the
      current attempt), ``failures``, ``error``, ``entry``/``stream`` (the stream entry that
      currently represents the task; any other entry for it is stale), ``cost``,
      ``result`` (path in the result store), ``claimed_at``, ``seconds``.
  ``{ns}:job:{id}:lease:{tid}`` (string, PX TTL = lease)
      ``<consumer>|<attempt>`` while a worker holds the task; heartbeats renew it.
  ``{ns}:tasks:{p}`` (streams; consumer group ``workers``)
      Task entries ``{job, tid}`` for priority p. A worker's claim script reads the most urgent
      stream first (XREADGROUP), reclaims entries idle longer than a lease (XAUTOCLAIM),
      heartbeats reset the idle time (XCLAIM ... JUSTID), and completion XACKs and XDELs them.
      Retries and hand-backs add a fresh entry, so a stream holds only live work.
  ``{ns}:doorbell`` (stream, MAXLEN ~1000)
      One entry per enqueue; idle workers block on it (XREAD BLOCK from the id the claim
      script returned) instead of polling.

Events
  ``{ns}:events`` (stream, MAXLEN ~events_maxlen; consumer groups ``scheduler`` and ``merger``)
      ``type`` = created | task_done | task_failed | state | canceled | deleted, with ``job``
      and, for tasks, ``tid``/``kind``/``index``/``attempt``/``result``. Events are wake-ups:
      the scheduler and the merger rebuild their state from the keys above, so a trimmed or
      replayed event loses nothing and counts nothing twice.

Workers
  ``{ns}:worker:{wid}`` (hash, EXPIRE 1 day)
      ``id``, ``host``, ``pid``, ``procs``, ``state`` (idle, busy, draining, stopped),
      ``started_at``, ``last_heartbeat``, ``current`` (JSON list of held tasks),
      ``tasks_done``, ``tasks_failed``.
  ``{ns}:workers`` (sorted set)   worker id -> last heartbeat (unix seconds).

Components
  ``{ns}:components`` (hash)
      ``<supervisor>/<name>`` -> JSON status of a farm component: the states ``farm up``'s
      supervisor publishes (running, restarting, crash-looping; restarts, last exit) and the
      scheduler's and merger's own heartbeats (``supervisor`` = ``self``). Read by
      ``/healthz`` and ``/v1/components``; records a day old are pruned.

Coordination and metrics
  ``{ns}:lock:merger`` / ``{ns}:lock:scheduler`` (string, PX TTL)
      Owner token of the active merger / scheduler; a standby takes over when it expires.
  ``{ns}:metrics`` (hash)
      Farm-wide counters: ``tasks_done``, ``tasks_failed``, ``leases_expired``,
      ``stale_rejected``, ``merged_results``, ``merge_seconds``, ``task_seconds_sum``,
      ``task_seconds_count``, ``task_seconds_le:<bound>`` (histogram buckets, cumulative at
      export time).
"""

from __future__ import annotations

PRIORITIES = 10  # priority levels 0..9, 9 = most urgent
DEFAULT_PRIORITY = 5
WORKER_GROUP = "workers"
EVENT_GROUPS = ("scheduler", "merger")
TASK_SECONDS_BUCKETS = (1, 5, 10, 30, 60, 120, 300, 600)
WORKER_TTL_SECONDS = 86400
COMPONENT_TTL_SECONDS = 86400


class Keys:
    """Builds key names for one namespace."""

    def __init__(self, ns: str = "mltfarm") -> None:
        self.ns = ns

    def job(self, job_id: str) -> str:
        return f"{self.ns}:job:{job_id}"

    def plan(self, job_id: str) -> str:
        return f"{self.ns}:job:{job_id}:plan"

    @property
    def jobs(self) -> str:
        return f"{self.ns}:jobs"

    @property
    def active(self) -> str:
        return f"{self.ns}:jobs:active"

    def done(self, job_id: str, kind: str) -> str:
        return f"{self.ns}:job:{job_id}:done:{kind}"

    def wfail(self, job_id: str) -> str:
        return f"{self.ns}:job:{job_id}:wfail"

    def task(self, job_id: str, tid: str) -> str:
        return f"{self.ns}:job:{job_id}:task:{tid}"

    def lease(self, job_id: str, tid: str) -> str:
        return f"{self.ns}:job:{job_id}:lease:{tid}"

    def stream(self, priority: int) -> str:
        return f"{self.ns}:tasks:{int(priority)}"

    @property
    def streams(self) -> list[str]:
        """Task streams, most urgent first."""
        return [self.stream(p) for p in reversed(range(PRIORITIES))]

    @property
    def doorbell(self) -> str:
        return f"{self.ns}:doorbell"

    @property
    def events(self) -> str:
        return f"{self.ns}:events"

    def worker(self, wid: str) -> str:
        return f"{self.ns}:worker:{wid}"

    @property
    def workers(self) -> str:
        return f"{self.ns}:workers"

    @property
    def components(self) -> str:
        return f"{self.ns}:components"

    def lock(self, name: str) -> str:
        return f"{self.ns}:lock:{name}"

    @property
    def metrics(self) -> str:
        return f"{self.ns}:metrics"

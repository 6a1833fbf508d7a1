"""The scheduler: turns jobs into tasks and moves them through their states.

``reconcile(job)`` is idempotent and looks only at the state store, so the scheduler can be
restarted (or run twice) at any time:

* ``queued``: enqueue the pilot pieces (auto), the bootstrap ranges (MLT) or the units
  (pt/bdpt); start the clock.
* ``piloting`` (auto): once every piece is done, enqueue the choice ``c0``. Its worker
  rebases the job onto the chosen integrator's settings and plan (stored with the job, so
  a restart never decides again); then go on as from ``queued``.
* ``bootstrapping``: once every range is done, enqueue the normalization task ``n0`` (a
  worker runs ``finish_bootstrap``: b and the chain start states); once it is done, enqueue
  the units, each a batch of chains x mutations sized by the kernel's plan. An open-ended
  bootstrap (the plan's ``bootstrap_window``) is cut at ``bootstrap_until``: its queued
  ranges are dropped, the running ones finish, and ``n0`` uses the prefix done.
* ``rendering``: when every unit is done (or, with a time budget, when the deadline has
  passed: queued units are dropped and running ones finish), move to ``merging``.

Priorities are honoured by the queue (a stream per priority level). Events wake the
scheduler; a periodic tick catches deadlines and anything an event missed.
"""

from __future__ import annotations

import logging
import socket
import threading
import time

from .jobs import Job, JobState
from .queue.base import TRANSIENT, Backend
from .settings import FarmSettings
from .supervisor import ServiceHeartbeat

log = logging.getLogger("mltfarm.scheduler")


class Scheduler:
    def __init__(self, backend: Backend, settings: FarmSettings) -> None:
        self.backend = backend
        self.settings = settings
        self.consumer = f"scheduler-{socket.gethostname()}"

    def reconcile(self, job_id: str) -> None:
        b = self.backend
        job = b.get_job(job_id)
        if job is None or job.terminal:
            return
        now = time.time()
        if job.state == JobState.QUEUED:
            budget = job.settings.get("time_budget")
            fields = {"started_at": now}
            if budget and not job.deadline:  # the local farm sets its own, from its start
                fields["deadline"] = now + float(budget) - self.settings.finish_margin(budget)
            if job.n_pilot and not job.choice:
                b.enqueue(job_id, "p", list(range(job.n_pilot)), [1.0] * job.n_pilot)
                b.transition(job_id, (JobState.QUEUED,), JobState.PILOTING, fields)
            else:
                self._start(job, JobState.QUEUED, fields)
            return
        if job.state == JobState.PILOTING:
            if job.pilot_done < job.n_pilot:
                return
            if not job.choice:
                b.enqueue(job_id, "c", [0], [1.0])
                return
            self._start(job, JobState.PILOTING, {})
            return
        if job.state == JobState.BOOTSTRAPPING:
            if job.bootstrap_done < job.n_bootstrap and not self._bootstrap_cut(job, now):
                return
            if not job.norm:
                b.enqueue(job_id, "n", [0], [1.0])
                return
            self._enqueue_units(job)
            b.transition(job_id, (JobState.BOOTSTRAPPING,), JobState.RENDERING)
            return
        if job.state == JobState.RENDERING:
            self._check_banned(job)
            if (
                job.deadline
                and now >= job.deadline
                and job.units_done + job.units_dropped < job.n_units
            ):
                keep = job.units_done + job.running == 0
                n = b.drop_queued(job_id, "u", keep_one=keep)
                if n:
                    log.info("job %s: time budget over, dropped %d queued units", job_id, n)
                job = b.get_job(job_id) or job
            if job.units_done + job.units_dropped >= job.n_units and job.running == 0:
                if job.units_done == 0:
                    b.fail_job(job_id, "no unit finished within the time budget")
                    return
                b.transition(job_id, (JobState.RENDERING,), JobState.MERGING)

    def _bootstrap_cut(self, job: Job, now: float) -> bool:
        """Whether an open bootstrap is over: past ``bootstrap_until``, with its queued
        ranges dropped and none running. The normalization needs range 0 (the prefix
        starts there): while it is not done (its attempt failed), nothing is dropped."""
        if not job.bootstrap_until or now < job.bootstrap_until:
            return False
        done = self.backend.done_indices(job.id, "b")
        if not done or done[0] != 0:
            return False
        if job.queued:
            n = self.backend.drop_queued(job.id, "b")
            if n:
                log.info("job %s: bootstrap window over, dropped %d queued ranges", job.id, n)
            job = self.backend.get_job(job.id) or job
        return job.queued == 0 and job.running == 0

    def _start(self, job: Job, state: JobState, fields: dict) -> None:
        """Enqueue the bootstrap ranges (MLT) or the units and leave ``state``."""
        if job.n_bootstrap:
            window = float((self.backend.get_plan(job.id) or {}).get("bootstrap_window") or 0)
            deadline = fields.get("deadline") or job.deadline
            if window and deadline:
                now = time.time()
                fields = {**fields, "bootstrap_until": now + window * max(deadline - now, 0)}
            self.backend.enqueue(job.id, "b", list(range(job.n_bootstrap)),
                                 [1.0] * job.n_bootstrap)  # fmt: skip
            self.backend.transition(job.id, (state,), JobState.BOOTSTRAPPING, fields)
        else:
            self._enqueue_units(job)
            self.backend.transition(job.id, (state,), JobState.RENDERING, fields)

    def _enqueue_units(self, job: Job) -> None:
        plan = self.backend.get_plan(job.id) or {}
        costs = list(plan.get("unit_cost") or [1.0] * job.n_units)
        if len(costs) != job.n_units:
            costs = [1.0] * job.n_units
        order = list(plan.get("order") or range(job.n_units))
        if sorted(order) != list(range(job.n_units)):
            order = list(range(job.n_units))
        self.backend.enqueue(job.id, "u", order, [costs[i] for i in order])

    def _check_banned(self, job: Job) -> None:
        """Fail a job that no live worker may run any more (all of them failed on it)."""
        fails = self.backend.worker_failures(job.id)
        if not fails:
            return
        live = self.backend.live_worker_ids(max_age=self.settings.worker_silence)
        ban = self.settings.ban_after_failures
        if live and all(fails.get(w, 0) >= ban for w in live):
            info = [self.backend.task_info(job.id, f"u{i}") for i in range(min(job.n_units, 64))]
            errs = [t["error"] for t in info if t.get("error")]
            self.backend.fail_job(
                job.id,
                f"every live worker failed on this job {ban}+ times; last error: "
                + (errs[-1] if errs else "unknown"),
            )

    def tick(self) -> None:
        for job_id in self.backend.active_job_ids():
            try:
                self.backend.repair_index(job_id)
                self.reconcile(job_id)
            except Exception:
                log.exception("reconcile %s failed", job_id)

    def run(self, stop: threading.Event) -> None:
        last_tick = 0.0
        block_ms = max(1, int(self.settings.tick_seconds * 1000))
        hb = ServiceHeartbeat(self.backend, "scheduler")
        while not stop.is_set():
            hb.beat()
            try:
                events = self.backend.read_events("scheduler", self.consumer, 200, block_ms)
                seen = []
                for _, ev in events:
                    j = ev.get("job")
                    if j and j not in seen and ev.get("type") != "deleted":
                        seen.append(j)
                for j in seen:
                    self.reconcile(j)
                self.backend.ack_events("scheduler", [eid for eid, _ in events])
                if time.monotonic() - last_tick >= self.settings.tick_seconds:
                    last_tick = time.monotonic()
                    self.tick()
            except TRANSIENT as e:
                log.warning("scheduler: state store unreachable (%s); retrying", e)
                stop.wait(1.0)
            except Exception:
                log.exception("scheduler loop error")
                stop.wait(1.0)
        hb.stop()

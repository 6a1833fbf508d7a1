"""A worker: one slot per core, each a thread that claims tasks and drives an executor
child process, renewing the task's lease while the kernel runs.

Shutdown: :meth:`WorkerAgent.drain` stops claiming and lets running tasks finish for
``grace`` seconds; then (or on :meth:`hard_stop`) executors are killed and their tasks handed
back to the queue (``release``), so another worker picks them up at once.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import os
import secrets
import socket
import threading
import time
from collections.abc import Callable
from typing import Any

from mltfarm.services.queue.base import TRANSIENT, Backend, ClaimedTask, Outcome, live_slots
from mltfarm.services.settings import FarmSettings
from mltfarm.services.storage import Storage

from .executor import Executor

log = logging.getLogger("mltfarm.worker")


class WorkerAgent:
    def __init__(
        self,
        backend: Backend,
        settings: FarmSettings,
        procs: int | None = None,
        worker_id: str | None = None,
        on_ready: Callable[[int, str], None] | None = None,
    ) -> None:
        self.backend = backend
        self.settings = settings
        self.storage = Storage.from_settings(settings)
        self.procs = max(1, int(procs or os.cpu_count() or 1))
        self.host = socket.gethostname()
        # an explicit id names a worker that survives restarts (farm up gives one): a new
        # process under it takes over from a dead one, see _take_over
        self._named = worker_id is not None
        self.id = worker_id or f"{self.host}-{os.getpid()}-{secrets.token_hex(3)}"
        self.started_at = time.time()
        self._draining = threading.Event()
        self._hard = threading.Event()
        self._done = threading.Event()
        self._on_ready = on_ready  # (slot, what its kernel process did to get ready)
        self.current: list[ClaimedTask | None] = [None] * self.procs
        self.stats = {"tasks_done": 0, "tasks_failed": 0, "stale": 0, "handed_back": 0}
        self._threads: list[threading.Thread] = []

    # -- lifecycle ----------------------------------------------------------------------------
    def start(self) -> None:
        self._take_over()
        self._heartbeat_once()
        for i in range(self.procs):
            t = threading.Thread(target=self._slot, args=(i,), name=f"slot-{i}", daemon=True)
            t.start()
            self._threads.append(t)
        hb = threading.Thread(target=self._heartbeat_loop, name="worker-hb", daemon=True)
        hb.start()

    def run(self) -> None:
        self.start()
        self.join()

    def join(self, timeout: float | None = None) -> None:
        for t in self._threads:
            t.join(timeout)
        self._done.set()
        with contextlib.suppress(*TRANSIENT):
            self.backend.worker_stopped(self.id)

    def drain(self, grace: float | None = None) -> None:
        """Stop claiming; kill and hand back whatever still runs after ``grace`` seconds."""
        self._draining.set()
        grace = self.settings.shutdown_grace_seconds if grace is None else grace
        timer = threading.Timer(grace, self._hard.set)
        timer.daemon = True
        timer.start()
        self._wake()

    def _wake(self) -> None:
        wake = getattr(self.backend, "wake_all", None)
        if wake is not None:
            wake()

    def hard_stop(self) -> None:
        self._draining.set()
        self._hard.set()
        self._wake()

    def _take_over(self) -> None:
        """A named worker that starts while its record says it is alive replaces a process
        that died (SIGKILL, OOM): end that one's leases now, so its tasks are redelivered at
        once rather than after a lease. (Two live processes must not share an id: the
        older one's results would be fenced off.)"""
        if not self._named:
            return
        try:
            rec = self.backend.worker_record(self.id)
            if rec is None or rec.get("state") == "stopped":
                return
            n = self.backend.expire_worker(self.id, self.backend.active_job_ids())
        except TRANSIENT as e:
            log.warning("worker %s: cannot take over from its previous process: %s", self.id, e)
            return
        if n:
            log.warning("worker %s: took over %d task(s) of its previous process", self.id, n)

    # -- heartbeats -------------------------------------------------------------------------------
    def _info(self) -> dict[str, Any]:
        cur = [f"{t.job_id}/{t.tid}#{t.attempt}" for t in self.current if t is not None]
        state = "draining" if self._draining.is_set() else ("busy" if cur else "idle")
        return {
            "id": self.id,
            "host": self.host,
            "pid": os.getpid(),
            "procs": self.procs,
            "state": state,
            "started_at": repr(self.started_at),
            "current": cur,
        }

    def _heartbeat_once(self) -> None:
        try:
            self.backend.worker_heartbeat(self._info())
        except TRANSIENT as e:
            log.warning("worker heartbeat failed: %s", e)

    def _heartbeat_loop(self) -> None:
        while not self._done.wait(self.settings.heartbeat):
            self._heartbeat_once()

    # -- slots ---------------------------------------------------------------------------------
    def _retry(self, fn, *args, what: str = "call"):
        delay = 0.2
        deadline = time.monotonic() + 600
        while True:
            try:
                return fn(*args)
            except TRANSIENT as e:
                if time.monotonic() > deadline or self._hard.is_set():
                    log.error("%s failed, giving up: %s", what, e)
                    return None
                log.warning("%s failed (%s); retrying", what, e)
                time.sleep(delay)
                delay = min(delay * 2, 5.0)

    def alive(self) -> int:
        """How many slots are running."""
        return sum(t.is_alive() for t in self._threads)

    def _slot(self, i: int) -> None:
        ex = Executor(self.storage.spec(), self.settings.kernel_module)
        try:
            # Side by side: the kernel's warm-up takes a file lock while the cache is cold,
            # so that one process compiles and the others wait and load
            # (services/render/jit.compile_lock).
            ex.start()
            ready = ex.wait_ready(self.settings.kernel_warmup_timeout_seconds)
            log.info("slot %d: %s", i, ready.get("warm", "ready"))
            if self._on_ready is not None:
                self._on_ready(i, str(ready.get("warm", "ready")))
        except Exception:
            log.exception("slot %d: cannot start an executor process", i)
            ex.kill()
            return
        consumer = f"{self.id}/{i}"
        try:
            while not self._draining.is_set():
                try:
                    r = self.backend.claim(self.id, consumer, True)
                    if isinstance(r, str):
                        self.backend.wait_for_work(r, self.settings.idle_wait_seconds)
                        continue
                except TRANSIENT as e:
                    log.warning("claim failed: %s", e)
                    time.sleep(1.0)
                    continue
                self.current[i] = r
                try:
                    self._run_task(ex, r)
                except Exception:
                    log.exception("slot %d: task %s/%s crashed the slot", i, r.job_id, r.tid)
                    ex.kill()
                    self._hand_back(r)
                finally:
                    self.current[i] = None
        finally:
            ex.stop()

    def _request(self, t: ClaimedTask) -> dict[str, Any] | None:
        job = self.backend.get_job(t.job_id)
        if job is None:
            return None
        req: dict[str, Any] = {
            "scene_hash": job.scene_hash,
            "settings": job.settings,
            "out": self.storage.task_result_rel(t.job_id, t.tid, t.attempt),
        }
        if t.kind == "p":
            req.update(op="pilot", piece=t.index)
        elif t.kind == "c":
            parts = [self.backend.task_info(t.job_id, f"p{i}").get("result", "")
                     for i in range(job.n_pilot)]  # fmt: skip
            if not all(parts):
                raise RuntimeError("the choice started before every pilot piece was done")
            req.update(op="choose", parts=parts)
        elif t.kind == "b":
            start, stop = job.bootstrap_ranges[t.index]
            req.update(op="bootstrap", start=start, stop=stop)
        elif t.kind == "n":
            req.update(op="normalize", parts=self._bootstrap_parts(job))
        else:
            req.update(op="unit", unit=t.index, norm=job.norm or None)
            if job.deadline:  # a time budget: the unit stops at the deadline
                start = float(job.started_at or job.created_at)
                slots = max(live_slots(self.backend, self.settings.worker_silence), self.procs)
                req["budget"] = [start, float(job.deadline), job.slot_share(slots)]
        return req

    def _bootstrap_parts(self, job: Any) -> list[str]:
        """The bootstrap results the normalization reads: all of them, or with a cut
        (``bootstrap_until``) the ranges done before the first that is not."""
        infos = self.backend.task_infos(job.id, [f"b{i}" for i in range(job.n_bootstrap)])
        parts = [i.get("result", "") if i.get("state") == "done" else "" for i in infos]
        if job.bootstrap_until:
            parts = list(itertools.takewhile(bool, parts))
        if not parts or not all(parts):
            raise RuntimeError("normalization started before every bootstrap part was done")
        return parts

    def _fenced(self, t: ClaimedTask, call: str, out: Outcome | None) -> None:
        """What the farm answered a call about attempt ``t``, when it is not "go on"."""
        if out in (Outcome.STALE, Outcome.LOST):
            # another attempt owns the task (this host was cut off past its lease): the
            # server has fenced this attempt off; whatever it produced is dropped
            self.stats["stale"] += 1
            log.info("%s/%s attempt %d is fenced (%s answered %s); dropping it",
                     t.job_id, t.tid, t.attempt, call, out)  # fmt: skip
        elif out is None:
            log.error("%s/%s attempt %d: %s never got through", t.job_id, t.tid, t.attempt, call)
        else:
            log.info("%s/%s attempt %d: %s answered %s", t.job_id, t.tid, t.attempt, call, out)

    def _hand_back(self, t: ClaimedTask) -> None:
        out = self._retry(self.backend.release, t, what="release")
        if out != Outcome.OK:
            self._fenced(t, "release", out)

    def _run_task(self, ex: Executor, t: ClaimedTask) -> None:
        # the store may be unreachable right now (a cut link): wait for it rather than
        # crash the slot; if this takes past the lease, the heartbeat below is answered LOST
        req = self._retry(self._request, t, what="read the job")
        if req is None:
            self._hand_back(t)
            return
        log.info("running %s/%s attempt %d", t.job_id, t.tid, t.attempt)
        ex.submit(req)
        hb_every = self.settings.heartbeat
        next_hb = time.monotonic() + hb_every
        while True:
            try:
                msg = ex.poll(min(0.25, hb_every))
            except EOFError as e:
                ex.close()
                self.stats["tasks_failed"] += 1
                out = self._retry(self.backend.fail, t, f"executor crashed: {e}", what="fail")
                if out not in (Outcome.RETRY, Outcome.JOB_FAILED):
                    self._fenced(t, "fail", out)
                return
            if msg is not None:
                break
            if self._hard.is_set():
                ex.kill()
                self.stats["handed_back"] += 1
                self._hand_back(t)
                return
            if time.monotonic() >= next_hb:
                next_hb = time.monotonic() + hb_every
                try:
                    st = self.backend.heartbeat(t)
                except TRANSIENT as e:
                    log.warning("lease renewal failed: %s", e)
                    continue
                if st in (Outcome.LOST, Outcome.CANCEL):
                    ex.kill()
                    self._fenced(t, "heartbeat", st)
                    if st == Outcome.CANCEL:
                        self._hand_back(t)
                    return
        if msg.get("ok"):
            if msg.get("plan") is not None:  # auto's choice: its plan record goes first
                self._retry(self.backend.set_plan, t.job_id, msg["plan"], what="set the plan")
            out = self._retry(
                self.backend.complete,
                t,
                req["out"],
                msg["counts"],
                msg["seconds"],
                msg["extra"],
                what="complete",
            )
            if out in (Outcome.OK, Outcome.DUPLICATE):
                self.stats["tasks_done"] += 1
            else:
                self._fenced(t, "complete", out)
                self.storage.delete(req["out"])
        else:
            self.stats["tasks_failed"] += 1
            log.warning("%s/%s failed: %s", t.job_id, t.tid, msg.get("error"))
            out = self._retry(
                self.backend.fail, t, msg.get("error", "error"), bool(msg.get("fatal")), what="fail"
            )
            if out not in (Outcome.RETRY, Outcome.JOB_FAILED):
                self._fenced(t, "fail", out)

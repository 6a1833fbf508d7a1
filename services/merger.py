"""The merger: adds every accepted unit result exactly once, keeps a progressive preview and
writes the final EXR and PNG.

Exactly once, and bitwise reproducible:

* The state store accepts one attempt per unit (fencing), and records the result's path.
  The merger dedups events by unit index, so a replayed event changes nothing.
* The final image is a left fold over units in canonical order ``0..n-1`` (``acc += u_i``,
  bitwise what ``merge_films(units)`` gives), whatever order results arrived in. Units that
  arrive early wait on disk (or in a bounded cache) until their turn; the running prefix sum
  is checkpointed to the result store (every ``checkpoint_interval_seconds``, or once
  ``checkpoint_bytes`` of folded results wait there), and only then are the folded unit
  files deleted.
* A restarted merger loads the checkpoint (units ``0..k-1``), re-reads the accepted units
  ``>= k`` from the store and carries on; nothing is lost or counted twice.

The preview is the prefix plus the early units held in memory (any order does for it).
"""

from __future__ import annotations

import contextlib
import logging
import os
import secrets
import socket
import struct
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .jobs import JobState
from .kernel_api import Kernel
from .prefetch import Prefetcher, reuse_freed_buffers
from .queue.base import TRANSIENT, Backend
from .settings import FarmSettings, load_kernel
from .storage import Storage
from .supervisor import ServiceHeartbeat

log = logging.getLogger("mltfarm.merger")
_HDR = struct.Struct("<8sQQ")
_MAGIC = b"MLTFMRG2"  # then n int32 fold counts, then the prefix's result bytes
_MAGIC_V1 = b"MLTFMRG1"
MIN_CHECKPOINT_UNITS = 4  # a checkpoint by bytes frees at least this many results


@dataclass
class JobMerge:
    job_id: str
    scene: Any
    settings: Any
    norm: Any
    n_units: int
    prefix_k: int = 0
    prefix: Any = None
    seen: set[int] = field(default_factory=set)
    cache: dict[int, Any] = field(default_factory=dict)
    cache_bytes: int = 0
    paths: dict[int, str] = field(default_factory=dict)  # results seen but not read yet
    dirty: bool = False
    ckpt_k: int = 0
    unsaved_bytes: int = 0  # of the units folded since the checkpoint (still in the store)
    last_preview: float = 0.0
    last_ckpt: float = 0.0
    # how often each unit was added into the canonical sum (checkpointed with it): the
    # merger's own count of units lost (0) and folded twice (> 1)
    folds: Any = None
    duplicates: int = 0
    # the checkpoint being written in the background, and the k it covers (see _settle)
    ckpt_task: tuple[Future, int] | None = None


class Merger:
    def __init__(self, backend: Backend, settings: FarmSettings, kernel: Kernel | None = None
                 ) -> None:  # fmt: skip
        self.backend = backend
        self.settings = settings
        self.kernel = kernel or load_kernel(settings.kernel_module)
        self.storage = Storage.from_settings(settings)
        self.jobs: dict[str, JobMerge] = {}
        self._scenes: dict[str, Any] = {}
        # a stable consumer name: a restarted merger re-reads its own unacknowledged events
        self.consumer = f"merger-{socket.gethostname()}"
        self.owner = f"{self.consumer}-{os.getpid()}-{secrets.token_hex(3)}"
        self.merged = 0
        self.merge_seconds = 0.0
        self.duplicates = 0
        self._flushed = (0, 0.0)
        # three readers, four results ahead: with two, the fold waited on them ~65 % of
        # its time on a busy 2-core machine (the reads wait on Redis, which is shared)
        self.prefetch = Prefetcher(self._read, depth=4, threads=3)
        # one writer: checkpoints are written (and the results they cover deleted) while
        # the fold goes on; each job has at most one in flight
        self._ckpt_pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="merge-ckpt")

    def _drop(self, job_id: str | None) -> None:
        """Forget a job's merge state (None: every job's); it is rebuilt from the store."""
        gone = list(self.jobs.values()) if job_id is None else \
            [self.jobs[job_id]] if job_id in self.jobs else []  # fmt: skip
        for js in gone:
            # its checkpoint in flight ends first: a rebuilt state must not read the old
            # checkpoint while the results the new one covers are being deleted
            self._settle(js, quiet=True)
        if job_id is None:
            self.jobs.clear()
        else:
            self.jobs.pop(job_id, None)
        self.prefetch.forget(job_id)

    # -- loading ----------------------------------------------------------------------------------
    def _scene(self, h: str):
        if h not in self._scenes:
            if len(self._scenes) >= 4:
                self._scenes.pop(next(iter(self._scenes)))
            self._scenes[h] = self.storage.load_scene(h)
        return self._scenes[h]

    def _read(self, job_id: str, idx: int, path: str | None):
        """One unit result from the store (also run by the prefetch threads)."""
        path = path or self.backend.task_info(job_id, f"u{idx}").get("result", "")
        return self.kernel.UnitResult.from_bytes(self.storage.read_bytes(path))

    def _load(self, js: JobMerge, idx: int, path: str | None = None):
        if idx in js.cache:
            r = js.cache.pop(idx)
            js.cache_bytes -= r.film.nbytes
            return r
        tid = f"u{idx}"
        fut = self.prefetch.take(js.job_id, idx)
        try:
            if fut is not None:
                return fut.result()
            return self._read(js.job_id, idx, path or js.paths.get(idx))
        except (OSError, ValueError) as e:
            log.error("job %s: result of %s unreadable (%s); running it again", js.job_id, tid, e)
            self.backend.requeue_done(js.job_id, tid, f"result file lost: {e}")
            js.seen.discard(idx)
            return None

    def state(self, job_id: str) -> JobMerge | None:
        js = self.jobs.get(job_id)
        if js is not None:
            return js
        job = self.backend.get_job(job_id)
        if job is None or job.terminal or job.state not in (JobState.RENDERING, JobState.MERGING):
            return None
        k = self.kernel
        norm = None
        if job.norm:
            norm = k.Normalization.from_bytes(self.storage.read_bytes(job.norm))
        js = JobMerge(
            job_id,
            self._scene(job.scene_hash),
            k.RenderSettings.from_dict(job.settings),
            norm,
            job.n_units,
        )
        js.folds = np.zeros(job.n_units, np.int32)
        ck = self.storage.checkpoint_rel(job_id)
        if self.storage.exists(ck):
            self._load_checkpoint(js, self.storage.read_bytes(ck))
        self.jobs[job_id] = js
        for i in self.backend.done_indices(job_id, "u"):
            if i >= js.prefix_k:
                self._add(js, i)
        log.info(
            "job %s: merge state ready (%d units folded, %d seen)",
            job_id,
            js.prefix_k,
            len(js.seen),
        )
        return js

    def _load_checkpoint(self, js: JobMerge, data: bytes) -> None:
        magic, kk, n = _HDR.unpack_from(data)
        if magic == _MAGIC and n == js.n_units:
            off = _HDR.size + 4 * n
            js.folds = np.frombuffer(data, np.int32, n, _HDR.size).copy()
        elif magic == _MAGIC_V1:  # written before the fold counts: units 0..k-1 once each
            kk, off = struct.unpack_from("<Q", data, 8)[0], 16
            js.folds[:kk] = 1
        else:
            raise ValueError(f"job {js.job_id}: unknown merge checkpoint format {magic!r}")
        js.prefix_k = js.ckpt_k = int(kk)
        js.prefix = self.fold(None, self.kernel.UnitResult.from_bytes(data[off:]))
        js.seen = set(range(js.prefix_k))

    # -- merging ----------------------------------------------------------------------------------
    def _add(self, js: JobMerge, idx: int, path: str | None = None, defer: bool = False
             ) -> None:  # fmt: skip
        """Take result ``idx`` (once). ``defer``: with the Redis store, only note it (and
        start reading it if it is next): the caller folds with :meth:`_catch_up` once it
        has noted a whole batch of events, so that the read-ahead sees every result that
        arrived, not only those noted before the next one's turn came."""
        if idx in js.seen:
            self.duplicates += 1
            js.duplicates += 1
            return
        t0 = time.perf_counter()
        if self.storage.root is None and (defer or idx != js.prefix_k):
            # Redis store: an early result waits there, and is read once, at its turn
            # (constant merger memory; a cache would only hold what was read twice)
            js.seen.add(idx)
            js.paths[idx] = path or ""
            self._ahead(js)
            js.dirty = True
            self.merged += 1
            self.merge_seconds += time.perf_counter() - t0
            return
        r = self._load(js, idx, path)
        if r is None:
            return
        js.seen.add(idx)
        if idx == js.prefix_k:
            self._fold_unit(js, idx, r)
        elif js.cache_bytes + r.film.nbytes <= self.settings.merge_cache_bytes:
            js.cache[idx] = r
            js.cache_bytes += r.film.nbytes
        self._advance(js)
        self._ahead(js)
        js.dirty = True
        self.merged += 1
        self.merge_seconds += time.perf_counter() - t0

    def fold(self, acc, r):
        """``acc + r`` in place; from None it starts with ``merge_films([r])``.

        For the kernel's ``merge_films`` (a left fold from zeros) this gives bitwise what
        ``merge_films([r0, r1, ...])`` gives, at one pass over the film per result."""
        if acc is None:
            return self.kernel.merge_films([r])
        acc.film += r.film
        for k, v in r.counts.items():
            acc.counts[k] = acc.counts.get(k, 0.0) + float(v)
        return acc

    def _fold_unit(self, js: JobMerge, idx: int, r) -> None:
        """Unit ``idx`` (the next in canonical order) into the prefix sum."""
        js.prefix = self.fold(js.prefix, r)
        js.folds[idx] += 1
        js.prefix_k += 1
        js.unsaved_bytes += r.film.nbytes

    def _advance(self, js: JobMerge) -> None:
        while js.prefix_k in js.seen:
            self._ahead(js, start=js.prefix_k + 1)
            r = self._load(js, js.prefix_k)
            if r is None:
                return
            self._fold_unit(js, js.prefix_k, r)
            del r  # its film is not held through the checkpoint
            if self._checkpoint_due(js):  # as folds go: a batch may fold a hundred
                self.checkpoint(js, wait=False)

    def _catch_up(self, pending: dict[str, JobMerge]) -> None:
        """Fold what the deferred adds of ``pending``'s jobs made foldable."""
        for job_id, js in list(pending.items()):
            pending.pop(job_id)
            if self.jobs.get(job_id) is not js:
                continue  # dropped meanwhile
            t0 = time.perf_counter()
            try:
                self._ahead(js)
                self._advance(js)
            except TRANSIENT:
                raise
            except Exception:
                log.exception("merger: folding job %s failed", job_id)
                self._drop(job_id)  # rebuilt from the store next time
            self.merge_seconds += time.perf_counter() - t0

    def _ahead(self, js: JobMerge, start: int | None = None) -> None:
        """Start reading the next results the fold will need (seen, not yet in memory)."""
        k = js.prefix_k if start is None else start
        for i in range(k, k + self.prefetch.depth):
            if i in js.seen and i not in js.cache:
                self.prefetch.want(js.job_id, i, js.paths.get(i) or None)

    def checkpoint(self, js: JobMerge, wait: bool = True) -> None:
        """Write the prefix sum (units ``0..k-1``), then delete the results it covers.
        ``wait=False``: in the background, from a copy of the prefix (the fold goes on;
        a checkpoint was ~40 % of the folding thread's time with the Redis store). Until
        :meth:`_settle` sees it written, ``ckpt_k`` stays at the last one written."""
        self._settle(js)
        if js.prefix is None or js.prefix_k == js.ckpt_k:
            return
        k = js.prefix_k
        head = _HDR.pack(_MAGIC, k, len(js.folds)) + js.folds.tobytes()
        prefix = js.prefix
        if not wait:
            prefix = type(prefix)(film=prefix.film.copy(), counts=dict(prefix.counts))
        doomed: list[str] = []
        if not self.settings.keep_unit_results:
            infos = self.backend.task_infos(js.job_id, [f"u{i}" for i in range(js.ckpt_k, k)])
            doomed = [t.get("result", "") for t in infos]
        fut = self._ckpt_pool.submit(self._write_checkpoint, js.job_id, head, prefix, doomed)
        js.ckpt_task = (fut, k)
        js.unsaved_bytes = 0
        js.last_ckpt = time.monotonic()
        if wait:
            self._settle(js)

    def _write_checkpoint(self, job_id: str, head: bytes, prefix: Any, doomed: list[str]
                          ) -> None:  # fmt: skip
        data = head + prefix.to_bytes()
        # Uncompressed: a checkpoint is written once per checkpoint_bytes of results and
        # read only after a restart, and compressing a 800x500 film cost the merger 6 ms
        # of CPU (~0.4 ms per result merged) to save 17 % of one value in Redis.
        self.storage.write_bytes(self.storage.checkpoint_rel(job_id), data, fsync=True,
                                 compress=False)  # fmt: skip
        self.storage.delete_many(doomed)  # only once the checkpoint that covers them is in

    def _settle(self, js: JobMerge, quiet: bool = False) -> None:
        """Wait for ``js``'s checkpoint in flight; once it is written, the units it covers
        are checkpointed. A failed one is raised (``quiet``: logged); the next checkpoint
        covers its units again."""
        if js.ckpt_task is None:
            return
        fut, k = js.ckpt_task
        js.ckpt_task = None
        try:
            fut.result()
        except Exception:
            if not quiet:
                raise
            log.exception("job %s: checkpoint of units 0..%d failed", js.job_id, k - 1)
            return
        js.ckpt_k = max(js.ckpt_k, k)

    def _checkpoint_due(self, js: JobMerge) -> bool:
        """Enough folded results wait in the store for a checkpoint to free them (and at
        least a few: a checkpoint is a film too, of huge films it would double the bytes
        written)."""
        limit = self.settings.checkpoint_bytes
        if not limit or self.settings.keep_unit_results:
            return False
        return js.unsaved_bytes >= limit and js.prefix_k - js.ckpt_k >= MIN_CHECKPOINT_UNITS

    def preview(self, js: JobMerge, final=None) -> None:
        """The preview: the canonical prefix plus the early units held in memory."""
        total, n = final, len(js.seen)
        if total is None:
            for r in ([js.prefix] if js.prefix is not None else []) + list(js.cache.values()):
                total = self.fold(None, r) if total is None else self.fold(total, r)
            n = js.prefix_k + len(js.cache)
        if total is None:
            return
        img, _ = self.kernel.assemble(js.scene, js.settings, total, js.norm, n)
        rel = self.storage.preview_rel(js.job_id)
        tmp = self.storage.tmp_path(rel)
        try:
            self._imageio().write_png(str(tmp), img)
            self.storage.commit(tmp, rel)
        finally:
            tmp.unlink(missing_ok=True)
        self.backend.update_job(js.job_id, {"preview_png": rel})
        js.dirty = False
        js.last_preview = time.monotonic()

    def _imageio(self):
        mod = getattr(self.kernel, "_farm_imageio", None)  # test kernels bring their own
        if mod is None:
            from mltfarm.services.render import imageio

            mod = imageio
        return mod

    def finalize(self, job_id: str) -> bool:
        job = self.backend.get_job(job_id)
        if job is None or job.state != JobState.MERGING:
            return False
        js = self.state(job_id)
        if js is None:
            return False
        self._settle(js)  # no checkpoint is written after the cleanup below
        done = self.backend.done_indices(job_id, "u")
        for i in done:
            self._add(js, i)
        if len(js.seen) != len(done):
            return False  # a result was lost and requeued: the job went back to rendering
        total = js.prefix
        for i in sorted(i for i in js.seen if i >= js.prefix_k):  # gaps (time budget only)
            r = self._load(js, i)
            if r is None:
                return False
            total = self.fold(total, r)
            js.folds[i] += 1
        if total is None:
            self.backend.fail_job(job_id, "no unit results to merge")
            return False
        img, meta = self.kernel.assemble(js.scene, js.settings, total, js.norm, len(done))
        meta = dict(meta or {})  # deterministic only: the EXR is bitwise reproducible
        io = self._imageio()
        out: dict[str, Any] = {}
        for ext, write in (
            ("exr", lambda p: io.write_exr(p, img, meta)),
            ("png", lambda p: io.write_png(p, img)),
        ):
            rel = self.storage.result_rel(job_id, ext)
            tmp = self.storage.tmp_path(rel)
            try:
                write(str(tmp))
                self.storage.commit(tmp, rel)
            finally:
                tmp.unlink(missing_ok=True)
            out[f"result_{ext}"] = rel
        self.preview(js, final=total)  # the final image as the last preview
        out["preview_png"] = self.storage.preview_rel(job_id)
        out.update(self._merge_counts(js, job.n_units - job.units_dropped))
        ok = self.backend.transition(job_id, (JobState.MERGING,), JobState.DONE, out)
        if ok and not self.settings.keep_unit_results:
            self.storage.cleanup_intermediates(job_id)
        self._drop(job_id)
        log.info("job %s: done (%d units) -> %s", job_id, len(done), out["result_exr"])
        return ok

    @staticmethod
    def _merge_counts(js: JobMerge, expected: int) -> dict[str, int]:
        folded = int(np.count_nonzero(js.folds))
        return {
            "merge_units": folded,
            "merge_twice": int(np.count_nonzero(js.folds > 1)),
            "merge_lost": max(0, expected - folded),
            "merge_duplicates": js.duplicates,
        }

    # -- loop -------------------------------------------------------------------------------------
    def handle(self, ev: dict[str, str], defer: bool = False) -> JobMerge | None:
        """One event; for a unit result, the job's merge state (``defer``: see _add)."""
        typ, job_id = ev.get("type"), ev.get("job", "")
        if typ == "task_done" and ev.get("kind") == "u":
            js = self.state(job_id)
            if js is not None:
                self._add(js, int(ev["index"]), ev.get("result") or None, defer)
            return js
        elif typ == "state" and ev.get("state") == JobState.MERGING:
            self.finalize(job_id)
        elif typ in ("canceled", "deleted") or (
            typ == "state" and ev.get("state") in (JobState.FAILED, JobState.CANCELED)
        ):
            self._drop(job_id)
        return None

    def tick(self) -> None:
        active = set(self.backend.active_job_ids())
        for j in list(self.jobs):
            if j not in active:
                self._drop(j)
        for j in sorted(active):
            self._guarded(j, self._tick_job, j)
        now = time.monotonic()
        for js in list(self.jobs.values()):
            if js.dirty and now - js.last_preview >= self.settings.preview_interval_seconds:
                js.last_preview = now  # a failed preview waits its interval like any other
                self._guarded(js.job_id, self.preview, js, keep=True)
            if now - js.last_ckpt >= self.settings.checkpoint_interval_seconds:
                self._guarded(js.job_id, self.checkpoint, js)  # one per interval at most
        n, secs = self.merged - self._flushed[0], self.merge_seconds - self._flushed[1]
        if n:
            self.backend.incr_metrics({"merged_results": n, "merge_seconds": secs})
            self._flushed = (self.merged, self.merge_seconds)

    def _tick_job(self, job_id: str) -> None:
        job = self.backend.get_job(job_id)
        if job is None:
            return
        if job.state == JobState.MERGING:
            self.finalize(job_id)
        elif job.state == JobState.RENDERING:
            self.state(job_id)

    def _guarded(self, job_id: str, fn: Any, *args: Any, keep: bool = False) -> None:
        """fn(*args) for one job, so that a job the merger cannot assemble (settings its
        kernel rejects, a corrupt checkpoint) never stalls the others. Such a job fails
        with the error once it is merging; storage errors (OSError) are retried. The
        job's merge state is rebuilt from the store next time, unless ``keep`` (a failed
        preview leaves the folded results as they were)."""
        try:
            fn(*args)
        except TRANSIENT:
            raise
        except OSError:
            log.exception("merger: job %s: storage error; retrying", job_id)
        except Exception as e:
            log.exception("merger: job %s failed", job_id)
            if not keep:
                self._drop(job_id)
            job = self.backend.get_job(job_id)
            if job is not None and job.state == JobState.MERGING:
                self.backend.fail_job(job_id, f"merge failed: {type(e).__name__}: {e}")

    def step(self, block_ms: int) -> int:
        events = self.backend.read_events("merger", self.consumer, 100, block_ms)
        pending: dict[str, JobMerge] = {}  # jobs with results noted and not yet folded
        for _, ev in events:
            try:
                unit = ev.get("type") == "task_done" and ev.get("kind") == "u"
                if not unit:
                    self._catch_up(pending)  # in event order: fold before what follows
                js = self.handle(ev, defer=unit)
                if unit and js is not None:
                    pending[js.job_id] = js
            except TRANSIENT:
                raise
            except Exception:
                log.exception("merger: event %s failed", ev)
                pending.pop(ev.get("job", ""), None)
                self._drop(ev.get("job", ""))  # rebuilt from the store next time
        self._catch_up(pending)
        self.backend.ack_events("merger", [eid for eid, _ in events])
        for js in list(self.jobs.values()):
            if not events:
                self._settle(js)  # idle: the checkpoints in flight are written by now
            if self._checkpoint_due(js):
                self.checkpoint(js, wait=False)
        return len(events)

    def run(self, stop: threading.Event) -> None:
        reuse_freed_buffers()  # the merger process reads a film per result
        ttl = int(self.settings.lease_seconds * 1000)
        block_ms = max(1, int(min(self.settings.tick_seconds, 1.0) * 1000))
        last_tick, have_lock = 0.0, False
        hb = ServiceHeartbeat(self.backend, "merger")
        while not stop.is_set():
            hb.beat("active" if have_lock else "standby")
            try:
                if not self.backend.acquire_lock("merger", self.owner, ttl):
                    if have_lock:
                        log.warning("merger lock lost; standing by")
                        self._drop(None)
                    have_lock = False
                    stop.wait(min(1.0, ttl / 3000))
                    continue
                if not have_lock:
                    log.info("merger %s active", self.owner)
                    have_lock = True
                self.step(block_ms)
                if time.monotonic() - last_tick >= self.settings.tick_seconds:
                    last_tick = time.monotonic()
                    self.tick()
            except TRANSIENT as e:
                log.warning("merger: state store unreachable (%s); retrying", e)
                self._drop(None)
                stop.wait(1.0)
            except Exception:
                log.exception("merger loop error")
                stop.wait(1.0)
        for js in list(self.jobs.values()):
            try:
                self.checkpoint(js)
            except Exception:
                log.exception("final checkpoint of %s failed", js.job_id)
        with contextlib.suppress(*TRANSIENT):
            self.backend.release_lock("merger", self.owner)
        hb.stop()

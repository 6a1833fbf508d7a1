"""Reads the merger's next unit results in background threads, so fetching and decoding
(network, decompression: both release the GIL) overlap the fold. Bounded: at most
``depth`` results are held (and each reading thread keeps one receive buffer, see
:mod:`.blobs`), whatever the job's size."""

from __future__ import annotations

import ctypes
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

Key = tuple[str, int]  # (job id, unit index)


class Prefetcher:
    def __init__(self, load: Callable[[str, int, str | None], Any], depth: int = 3,
                 threads: int = 2) -> None:  # fmt: skip
        self.load, self.depth = load, depth
        self.pool = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="merge-fetch")
        self.pending: dict[Key, Future] = {}

    def want(self, job_id: str, idx: int, path: str | None) -> None:
        key = (job_id, idx)
        if key not in self.pending and len(self.pending) < self.depth:
            self.pending[key] = self.pool.submit(self.load, job_id, idx, path)

    def take(self, job_id: str, idx: int) -> Future | None:
        return self.pending.pop((job_id, idx), None)

    def forget(self, job_id: str | None = None) -> None:
        """Drop what was fetched for one job (or all): it is read again if needed."""
        for key in [k for k in self.pending if job_id is None or k[0] == job_id]:
            self.pending.pop(key).cancel()

    def close(self) -> None:
        self.forget()
        self.pool.shutdown(wait=False, cancel_futures=True)


def reuse_freed_buffers() -> None:
    """Let this process reuse the memory of freed films (glibc malloc; elsewhere a no-op).

    By default glibc gives each ~10 MB buffer (a film, its compressed chunks) its own
    mmap and unmaps it when freed, so every film read faults ~2,400 fresh zeroed pages in
    (costly in a VM). With buffers up to 32 MiB from the heap, and up to 128 MiB of free
    heap kept, the merger's read path faulted 15-40 pages per film instead of 400-650,
    and used a quarter less CPU (in-process read-ahead bench, 800x500 films). Memory
    stays bounded: what is kept is reused by the next films."""
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return
    m_trim_threshold, m_mmap_threshold = -1, -3
    mallopt(m_mmap_threshold, 32 << 20)
    mallopt(m_trim_threshold, 128 << 20)

"""Reads the merger's next unit results in background threads, so fetching and decoding
(network, decompression: both release the GIL) overlap the fold. Bounded: at most
``depth`` results are held, whatever the job's size."""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

Key = tuple[str, int]  # (job id, unit index)


class Prefetcher:
    def __init__(self, load: Callable[[str, int, str | None], Any], depth: int = 3) -> None:
        self.load, self.depth = load, depth
        self.pool = ThreadPoolExecutor(max_workers=2, thread_name_prefix="merge-fetch")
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

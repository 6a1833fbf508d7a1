"""The kernel cache's warm-up lock (services/render/jit.compile_lock): while the cache is
cold, one process warms up at a time, so that one compiles and the others then load; once
a warm-up has finished under this package hash, processes start side by side."""

from __future__ import annotations

import fcntl
import threading

import pytest
from mltfarm.services.render import jit


def _enters(done: threading.Event) -> threading.Thread:
    def run() -> None:
        with jit.compile_lock():
            done.set()

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t


def test_a_cold_cache_lets_one_warm_up_at_a_time(tmp_path, monkeypatch):
    monkeypatch.setenv(jit.CACHE_ENV, str(tmp_path))
    marker = tmp_path / jit.package_hash() / jit.WARM_MARKER
    with pytest.raises(RuntimeError), jit.compile_lock():
        raise RuntimeError("a compile that failed")
    assert not marker.exists()  # a failed warm-up does not make the cache warm
    second = threading.Event()
    with jit.compile_lock():  # the first process, compiling
        t = _enters(second)  # another descriptor of the lock file: another process
        assert not second.wait(0.3)
    assert second.wait(10)
    t.join(10)
    assert marker.exists()


def test_a_warm_cache_takes_no_lock(tmp_path, monkeypatch):
    monkeypatch.setenv(jit.CACHE_ENV, str(tmp_path))
    d = tmp_path / jit.package_hash()
    d.mkdir(parents=True)
    (d / jit.WARM_MARKER).touch()
    with open(d / ".compile.lock", "a+") as f:
        fcntl.flock(f, fcntl.LOCK_EX)  # a process warming up a stale copy, say
        entered = threading.Event()
        _enters(entered).join(10)
        assert entered.is_set()

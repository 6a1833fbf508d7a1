"""A worker whose attempt was superseded while it was cut off learns it from whichever call
gets through first, and says so: a heartbeat answered LOST, a result or a failure answered
STALE. (The multi-host test cuts a real link; these drive each path on purpose.)"""

from __future__ import annotations

import logging
import time

import pytest
from mltfarm.services.queue.base import ClaimedTask, Outcome, QueueConfig
from mltfarm.services.queue.memory import MemoryBackend
from mltfarm.services.settings import FarmSettings
from mltfarm.worker.agent import WorkerAgent

from .conftest import FAKE
from .test_queue_contract import _job


class Finished:
    """An executor whose unit ended (``msg``), or is still running (``None``)."""

    def __init__(self, msg):
        self.msg, self.killed = msg, False

    def submit(self, req):
        pass

    def poll(self, timeout):
        if self.msg is None:
            time.sleep(timeout)
        return self.msg

    def kill(self):
        self.killed = True


OK = {"ok": True, "counts": {"samples": 1.0}, "seconds": 0.1, "extra": {}}
ERR = {"ok": False, "fatal": False, "error": "ConnectionError: the link was cut"}


@pytest.mark.parametrize("msg,call,answer", [(None, "heartbeat", "LOST"),
                                             (OK, "complete", "STALE"),
                                             (ERR, "fail", "STALE")])  # fmt: skip
def test_a_superseded_attempt_is_dropped_and_said_so(tmp_path, caplog, msg, call, answer):
    b = MemoryBackend(QueueConfig(lease_ms=200))
    j = _job(b, n_units=1)
    fs = FarmSettings(storage_dir=tmp_path, lease_seconds=0.3, kernel_module=FAKE)
    agent = WorkerAgent(b, fs, procs=1, worker_id="A")
    agent._heartbeat_once()
    t1 = b.claim("A", "A/0")
    assert isinstance(t1, ClaimedTask)
    time.sleep(0.3)  # A was cut off past its lease: B is handed the task
    t2 = b.claim("B", "B/0")
    assert isinstance(t2, ClaimedTask) and t2.attempt == t1.attempt + 1
    ex = Finished(msg)
    with caplog.at_level(logging.INFO, logger="mltfarm.worker"):
        agent._run_task(ex, t1)  # type: ignore[arg-type]
    said = f"{j.id}/u0 attempt {t1.attempt} is fenced ({call} answered {answer})"
    assert said in caplog.text
    assert agent.stats["stale"] == 1 and b.worker_record("A")["fenced"] == 1
    assert ex.killed == (msg is None)  # a running attempt is stopped at once
    assert b.complete(t2, "good", {}, 1.0) == Outcome.OK  # B's attempt was never disturbed


def test_a_unit_under_a_deadline_is_told_its_share_of_the_time_left(tmp_path):
    # 32 units on 2 slots: each claimed unit may take 1/16 of the time left, so that
    # the farm reaches all 32 by the deadline instead of running 2 to it and dropping 30
    b = MemoryBackend()
    j = _job(b, n_units=32)
    b.update_job(j.id, {"deadline": time.time() + 60.0})
    fs = FarmSettings(storage_dir=tmp_path, kernel_module=FAKE)
    agent = WorkerAgent(b, fs, procs=2, worker_id="A")
    t1, t2 = b.claim("A", "A/0"), b.claim("A", "A/1")
    assert isinstance(t1, ClaimedTask) and isinstance(t2, ClaimedTask)
    req = agent._request(t2)
    assert req is not None and req["budget"][2] == pytest.approx(2 / 32)
    for _ in range(30):
        b.complete(t1, "r", {}, 1.0)
        t1 = b.claim("A", "A/0")
        assert isinstance(t1, ClaimedTask)
    # the last two: nothing waits behind them, they run to the deadline
    req = agent._request(t1)
    assert req is not None and req["budget"][2] == 1.0


def test_a_jobs_first_unit_counts_the_slots_that_take_the_others(tmp_path):
    # 2 units on a worker of 2 slots: the first is claimed while the second still waits
    # for the slot beside it, a moment away, so both run to the deadline; had the farm
    # one slot, the first would take half the time and leave the rest to the second
    b = MemoryBackend()
    j = _job(b, n_units=2)
    b.update_job(j.id, {"deadline": time.time() + 60.0})
    fs = FarmSettings(storage_dir=tmp_path, kernel_module=FAKE)
    two, one = (WorkerAgent(b, fs, procs=n, worker_id=f"W{n}") for n in (2, 1))
    t1 = b.claim("W2", "W2/0")
    assert isinstance(t1, ClaimedTask)
    req = two._request(t1)
    assert req is not None and req["budget"][2] == 1.0
    req = one._request(t1)
    assert req is not None and req["budget"][2] == pytest.approx(0.5)
    two._heartbeat_once()  # a live 2-slot worker elsewhere: the 1-slot one counts it
    req = one._request(t1)
    assert req is not None and req["budget"][2] == 1.0


def test_an_executor_survives_a_sigterm_while_it_starts(tmp_path):
    """A graceful stop (SIGTERM to the worker's process group) can arrive while an
    executor is being started for the next task (after a cancel killed the last one).
    The child starts with SIGTERM blocked, so it lives on and becomes ready; the worker
    alone decides when it stops. (Unblocked, the signal killed it within its start-up.)"""
    import os
    import signal

    from mltfarm.worker.executor import Executor

    ex = Executor({"kind": "file", "root": str(tmp_path)}, FAKE)
    ex.start()
    try:
        os.kill(ex.proc.pid, signal.SIGTERM)  # at once: the child's interpreter is starting
        ready = ex.wait_ready(60)
        assert "ready" in ready and ex.proc.is_alive()
        os.kill(ex.proc.pid, signal.SIGTERM)  # and once it runs, SIGTERM is ignored
        time.sleep(0.5)
        assert ex.proc.is_alive()
    finally:
        ex.kill()

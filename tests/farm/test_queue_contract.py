"""The queue contract, run against the in-memory backend and Redis (single and cluster) alike."""

from __future__ import annotations

import threading
import time

import pytest
from mltfarm.services.jobs import Job, JobState, new_job_id
from mltfarm.services.queue.base import ClaimedTask, Outcome, QueueConfig


def _job(b, n_units=3, priority=5, n_bootstrap=0) -> Job:
    j = Job(
        id=new_job_id(),
        priority=priority,
        n_units=n_units,
        n_bootstrap=n_bootstrap,
        settings={"integrator": "pt", "spp": 4},
        created_at=time.time(),
        width=4,
        height=3,
    )
    b.create_job(j, {"bootstrap_ranges": [], "n_units": n_units, "unit_cost": [1.0] * n_units})
    b.transition(j.id, (JobState.QUEUED,), JobState.RENDERING, {"started_at": time.time()})
    b.enqueue(j.id, "u", list(range(n_units)), [1.0] * n_units)
    return j


def _claim(b, worker="w1", slot=0, reclaim=True) -> ClaimedTask | None:
    r = b.claim(worker, f"{worker}/{slot}", reclaim)
    return r if isinstance(r, ClaimedTask) else None


def test_claim_complete_in_order_and_exactly_once(make_backend):
    b = make_backend()
    j = _job(b)
    got = [_claim(b) for _ in range(3)]
    assert [t.tid for t in got] == ["u0", "u1", "u2"]
    assert all(t.attempt == 1 for t in got)
    assert _claim(b) is None
    assert b.get_job(j.id).running == 3
    for t in got:
        assert b.complete(t, f"r/{t.tid}", {"samples": 10}, 0.5) == Outcome.OK
    assert b.complete(got[0], "r/u0", {"samples": 10}, 0.5) == Outcome.DUPLICATE
    job = b.get_job(j.id)
    assert (job.units_done, job.running, job.counts["samples"]) == (3, 0, 30.0)
    assert b.done_indices(j.id, "u") == [0, 1, 2]
    assert b.task_info(j.id, "u1")["result"] == "r/u1"


def test_every_answer_that_fences_a_stale_attempt_is_counted_against_its_worker(make_backend):
    """A cut-off host learns that its attempt is superseded from whichever call gets through
    first; the server counts each such answer on the worker's record (``fenced``) and the
    late reports (complete, fail, release) farm-wide (``stale_rejected``)."""
    b = make_backend(QueueConfig(lease_ms=300))
    j = _job(b, n_units=1)
    for w in ("A", "B"):
        b.worker_heartbeat({"id": w, "host": "h", "procs": 1, "state": "busy", "current": []})
    t1 = _claim(b, "A")
    time.sleep(0.45)
    t2 = _claim(b, "B")
    assert t2 is not None and t2.attempt == t1.attempt + 1

    def counts():
        return (b.worker_record("A").get("fenced", 0), b.worker_record("B").get("fenced", 0),
                b.metrics()["counters"].get("stale_rejected", 0))  # fmt: skip

    assert counts() == (0, 0, 0)
    assert b.heartbeat(t1) == Outcome.LOST
    assert counts() == (1, 0, 0)  # a heartbeat is not a report: only the worker's count
    assert b.complete(t1, "late", {}, 1.0) == Outcome.STALE
    assert b.fail(t1, "late error") == Outcome.STALE
    assert b.release(t1) == Outcome.STALE
    assert counts() == (4, 0, 3)
    assert b.heartbeat(t2) == Outcome.OK and b.complete(t2, "good", {}, 1.0) == Outcome.OK
    assert b.complete(t2, "good", {}, 1.0) == Outcome.DUPLICATE  # a retried call: not fenced
    assert counts() == (4, 0, 3)
    assert b.task_info(j.id, "u0")["result"] == "good"


def test_enqueue_is_idempotent(make_backend):
    b = make_backend()
    j = _job(b, n_units=2)
    assert b.enqueue(j.id, "u", [0, 1], [1.0, 1.0]) == 0
    assert [_claim(b).tid, _claim(b).tid] == ["u0", "u1"] and _claim(b) is None


def test_priorities(make_backend):
    b = make_backend()
    low = _job(b, n_units=2, priority=1)
    high = _job(b, n_units=2, priority=8)
    order = [_claim(b).job_id for _ in range(4)]
    assert order == [high.id, high.id, low.id, low.id]


def test_lease_expiry_redelivers_and_fences_the_stale_attempt(make_backend):
    b = make_backend(QueueConfig(lease_ms=300))
    j = _job(b, n_units=1)
    t1 = _claim(b, "A")
    assert _claim(b, "B") is None  # leased
    time.sleep(0.45)
    t2 = _claim(b, "B")
    assert t2 is not None and t2.tid == "u0" and t2.attempt == 2
    assert b.heartbeat(t1) == Outcome.LOST
    assert b.complete(t1, "late", {}, 1.0) == Outcome.STALE  # fenced
    assert b.complete(t2, "good", {}, 1.0) == Outcome.OK
    assert b.complete(t1, "late", {}, 1.0) == Outcome.STALE
    info = b.task_info(j.id, "u0")
    assert info["result"] == "good" and int(info["failures"]) == 1
    assert b.get_job(j.id).units_done == 1
    assert b.worker_failures(j.id) == {"A": 1}


def test_heartbeat_keeps_the_lease(make_backend):
    b = make_backend(QueueConfig(lease_ms=400))
    _job(b, n_units=1)
    t = _claim(b, "A")
    for _ in range(4):
        time.sleep(0.15)
        assert b.heartbeat(t) == Outcome.OK
        assert _claim(b, "B") is None
    assert b.complete(t, "x", {}, 1.0) == Outcome.OK


def test_failures_retry_then_fail_the_job(make_backend):
    b = make_backend(QueueConfig(max_attempts=3, ban_after=10))
    j = _job(b, n_units=2)
    outcomes = []
    for attempt in (1, 2, 3):
        t = _claim(b)
        if t.tid == "u1":
            b.release(t)
            t = _claim(b)
        assert t.tid == "u0"
        outcomes.append(b.fail(t, f"boom {attempt}"))
    assert outcomes == [Outcome.RETRY, Outcome.RETRY, Outcome.JOB_FAILED]
    job = b.get_job(j.id)
    assert job.state == JobState.FAILED and "boom 3" in job.error and "u0" in job.error
    assert _claim(b) is None  # queued work of a failed job is gone


def test_fatal_failure_fails_at_once(make_backend):
    b = make_backend()
    j = _job(b, n_units=2)
    t = _claim(b)
    assert b.fail(t, "NoLightError: dark", fatal=True) == Outcome.JOB_FAILED
    assert b.get_job(j.id).error == "NoLightError: dark"


def test_a_failing_worker_is_kept_away_from_the_job(make_backend):
    b = make_backend(QueueConfig(max_attempts=10, ban_after=2))
    j = _job(b, n_units=1)
    for _ in range(2):
        t = _claim(b, "bad")
        assert b.fail(t, "oops") == Outcome.RETRY
    assert _claim(b, "bad") is None  # banned from this job
    other = _job(b, n_units=1)
    t = _claim(b, "bad")
    assert t is not None and t.job_id == other.id  # other jobs still fine
    t2 = _claim(b, "good")
    assert t2 is not None and t2.job_id == j.id and t2.attempt == 3


def test_release_hands_back_without_a_failure(make_backend):
    b = make_backend()
    j = _job(b, n_units=1)
    t = _claim(b, "A")
    assert b.release(t) == Outcome.OK
    assert b.release(t) == Outcome.STALE
    t2 = _claim(b, "B")
    assert t2.attempt == 2 and int(b.task_info(j.id, "u0")["failures"]) == 0


def test_cancel_drops_queued_and_stops_running(make_backend):
    b = make_backend()
    j = _job(b, n_units=5)
    t = _claim(b)
    assert b.cancel_job(j.id) == "canceled"
    assert b.cancel_job(j.id) == "canceled"
    assert _claim(b) is None
    assert b.heartbeat(t) == Outcome.CANCEL
    assert b.complete(t, "x", {}, 1.0) == Outcome.CANCELED
    job = b.get_job(j.id)
    assert job.state == JobState.CANCELED and job.units_done == 0 and job.running == 0
    assert j.id not in b.active_job_ids()


def test_transition_is_compare_and_set(make_backend):
    b = make_backend()
    j = _job(b, n_units=1)
    assert not b.transition(j.id, (JobState.QUEUED,), JobState.BOOTSTRAPPING)
    assert b.transition(j.id, (JobState.RENDERING,), JobState.MERGING)
    assert b.transition(j.id, (JobState.MERGING,), JobState.DONE, {"result_exr": "a.exr"})
    job = b.get_job(j.id)
    assert job.state == JobState.DONE and job.result_exr == "a.exr" and job.finished_at


def test_drop_queued_keeps_one_when_asked(make_backend):
    b = make_backend()
    j = _job(b, n_units=4)
    assert b.drop_queued(j.id, "u", keep_one=True) == 3
    assert b.get_job(j.id).units_dropped == 3
    assert _claim(b).tid == "u0" and _claim(b) is None


def test_requeue_done_runs_a_lost_result_again(make_backend):
    b = make_backend()
    j = _job(b, n_units=1)
    t = _claim(b)
    b.complete(t, "r", {}, 1.0)
    assert b.requeue_done(j.id, "u0", "file lost")
    assert b.get_job(j.id).units_done == 0 and b.done_indices(j.id, "u") == []
    t2 = _claim(b)
    assert t2.tid == "u0" and t2.attempt == 2


def test_delete_removes_everything(make_backend):
    b = make_backend()
    j = _job(b, n_units=2)
    t = _claim(b)
    assert b.delete_job(j.id)
    assert b.get_job(j.id) is None and not b.delete_job(j.id)
    assert b.heartbeat(t) == Outcome.LOST
    assert _claim(b) is None


def test_wait_for_work_wakes_on_enqueue(make_backend):
    b = make_backend()
    token = b.claim("w", "w/0", True)
    assert isinstance(token, str)
    woke = threading.Event()

    def waiter():
        b2 = make_backend()
        b2.wait_for_work(token, 5.0)
        woke.set()

    th = threading.Thread(target=waiter)
    th.start()
    time.sleep(0.2)
    _job(b, n_units=1)
    th.join(6)
    assert woke.is_set()
    t0 = time.monotonic()
    b.wait_for_work(b.claim("w", "w/0", True) if False else token, 0.2)  # already rung: returns
    assert time.monotonic() - t0 < 0.5


def test_events_for_scheduler_and_merger(make_backend):
    b = make_backend()
    j = _job(b, n_units=1)
    t = _claim(b)
    b.complete(t, "r", {}, 1.0)
    for group in ("scheduler", "merger"):
        evs = b.read_events(group, "c1", 100, 100)
        evs += b.read_events(group, "c1", 100, 100)
        types = [e["type"] for _, e in evs if e.get("job") == j.id]
        assert "created" in types and "task_done" in types
        b.ack_events(group, [i for i, _ in evs])


def test_workers_registry_and_metrics(make_backend):
    b = make_backend()
    b.worker_heartbeat(
        {"id": "w1", "host": "h", "pid": 1, "procs": 2, "state": "idle", "current": []}
    )
    assert "w1" in b.live_worker_ids(10)
    ws = {w["id"]: w for w in b.list_workers()}
    assert ws["w1"]["procs"] == 2
    b.worker_stopped("w1")
    assert "w1" not in b.live_worker_ids(10)
    j = _job(b, n_units=2)
    m = b.metrics()
    assert m["jobs_by_state"].get("rendering", 0) >= 1 and m["queue_depth"][j.priority] >= 2


@pytest.mark.redis
def test_redis_backend_survives_losing_its_data(redis_server):
    from mltfarm.services.queue.redis_backend import RedisBackend

    rs = redis_server()
    b = RedisBackend(rs.url)
    _job(b, n_units=1)
    b.r.flushall()  # a server without persistence restarted
    assert isinstance(b.claim("w", "w/0", True), str)
    assert b.read_events("merger", "m", 10, 10) == []
    j = _job(b, n_units=1)
    assert _claim(b).job_id == j.id


def test_same_priority_jobs_go_oldest_first_and_retries_stay_in_their_job(make_backend):
    b = make_backend(QueueConfig(max_attempts=5, ban_after=10))
    old, new = _job(b, n_units=2), _job(b, n_units=2)
    t = _claim(b)
    assert (t.job_id, t.tid) == (old.id, "u0")
    assert b.fail(t, "boom") == Outcome.RETRY  # to the end of its own job's queue
    got = [(x.job_id, x.tid) for x in (_claim(b) for _ in range(4))]
    assert got == [(old.id, "u1"), (old.id, "u0"), (new.id, "u0"), (new.id, "u1")]


def test_a_replaced_worker_hands_over_its_leases_at_once(make_backend):
    b = make_backend(QueueConfig(lease_ms=60_000))
    j = _job(b, n_units=2)
    t = _claim(b, "w")
    assert _claim(b, "other", slot=1).tid == "u1"
    assert _claim(b, "other", slot=2) is None  # u0 is leased for a minute
    assert b.expire_worker("nobody", [j.id]) == 0
    assert b.expire_worker("w", [j.id]) == 1
    t2 = _claim(b, "w", slot=3)  # the same id again: a new process, not banned
    assert (t2.tid, t2.attempt) == ("u0", 2)
    assert b.complete(t, "late", {}, 1.0) == Outcome.STALE
    assert int(b.task_info(j.id, "u0")["failures"]) == 1
    assert b.worker_failures(j.id).get("w", 0) == 0


@pytest.mark.redis
def test_the_dispatch_index_is_repaired_after_lost_effects(redis_ns):
    """A client that died between a script and its effects: the job is queued but not in
    the dispatch index, or over but still listed; the scheduler's repair puts it right."""
    from mltfarm.services.queue.redis_backend import RedisBackend

    from .conftest import SHARED_REDIS

    b = RedisBackend(SHARED_REDIS, namespace=redis_ns)
    j = _job(b, n_units=1)
    b.r.zrem(b.k.ready, j.id)
    assert _claim(b) is None
    b.repair_index(j.id)
    t = _claim(b)
    assert t is not None and t.job_id == j.id
    b.complete(t, "r", {}, 1.0)
    b.transition(j.id, (JobState.RENDERING,), JobState.MERGING)
    b.transition(j.id, (JobState.MERGING,), JobState.DONE)
    b.r.sadd(b.k.active, j.id)
    b.repair_index(j.id)
    assert j.id not in b.active_job_ids()


@pytest.mark.redis
def test_every_key_of_a_job_is_in_its_hash_slot(redis_ns):
    from mltfarm.services.queue.redis_backend import RedisBackend
    from redis.crc import key_slot

    from .conftest import SHARED_REDIS

    b = RedisBackend(SHARED_REDIS, namespace=redis_ns)
    j = _job(b, n_units=2, n_bootstrap=0)
    t = _claim(b)
    b.complete(t, "r", {"samples": 1}, 1.0)
    keys = [k for k in b.r.scan_iter(f"{redis_ns}:*", count=1000)]
    keys += [k for k in b.r.scan_iter("{" + redis_ns + "}:*", count=1000)]
    job_keys = [k for k in keys if j.id in k]
    assert len(job_keys) >= 5
    assert {key_slot(k.encode()) for k in job_keys} == {key_slot(j.id.encode())}
    farm = [k for k in keys if j.id not in k]
    assert farm and {key_slot(k.encode()) for k in farm} == {key_slot(redis_ns.encode())}


@pytest.mark.redis
def test_a_claim_whose_reply_was_lost_gets_the_task_it_took(redis_ns):
    """redis-py sends a command again when its reply is lost (a reset connection, a read
    timeout), and the worker calls claim again when claim raised. The lost claim did run
    on the server: sent again, it must return the task it took, not take a second one and
    leave the first leased to nobody until its lease ran out (and then count as a failure
    of this worker)."""
    import redis
    from mltfarm.services.queue.redis_backend import RedisBackend
    from redis.backoff import NoBackoff
    from redis.retry import Retry

    from .conftest import SHARED_REDIS

    b = RedisBackend(SHARED_REDIS, namespace=redis_ns, config=QueueConfig(lease_ms=60_000))
    j = _job(b, n_units=4)
    b.r.set_retry(Retry(NoBackoff(), 2))  # one call: 3 tries
    parse, lose = b.r.parse_response, [0]

    def lossy(conn, command_name, **options):
        reply = parse(conn, command_name, **options)  # the server ran the command
        if command_name == "EVALSHA" and lose[0] > 0:
            lose[0] -= 1
            raise redis.ConnectionError("connection reset before the reply was read")
        return reply

    b.r.parse_response = lossy
    lose[0] = 1  # redis-py's own retry sends the claim again
    t = _claim(b, "w1", 0)
    assert (t.tid, t.attempt) == ("u0", 1)
    lose[0] = 3  # every try of one claim call: it raises, and the worker claims again
    with pytest.raises(redis.ConnectionError):
        b.claim("w1", "w1/1", True)
    t1 = _claim(b, "w1", 1)
    assert (t1.tid, t1.attempt) == ("u1", 1)
    job = b.get_job(j.id)
    assert (job.running, job.queued) == (2, 2)  # no task leased to nobody
    assert [x.tid for x in (_claim(b, "w1", 0), _claim(b, "w1", 1))] == ["u2", "u3"]
    assert b.complete(t, "r0", {}, 1.0) == Outcome.OK  # the attempts handed out are live
    assert b.complete(t1, "r1", {}, 1.0) == Outcome.OK

"""The scheduler's state machine on the in-memory backend (tasks finished by hand)."""

from __future__ import annotations

import time

from mltfarm.services.jobs import TRANSITIONS, Job, JobState, can_transition, new_job_id
from mltfarm.services.queue.base import ClaimedTask, QueueConfig
from mltfarm.services.queue.memory import MemoryBackend
from mltfarm.services.scheduler import Scheduler
from mltfarm.services.settings import FarmSettings


def _job(b, n_units=3, n_bootstrap=0, budget=None) -> Job:
    settings = {"integrator": "pssmlt" if n_bootstrap else "pt", "spp": 4, "mpp": 4}
    if budget:
        settings["time_budget"] = budget
    j = Job(id=new_job_id(), n_units=n_units, n_bootstrap=n_bootstrap, settings=settings,
            bootstrap_ranges=[[i, i + 1] for i in range(n_bootstrap)], created_at=time.time(),
            width=4, height=3, cost_total=float(n_units))  # fmt: skip
    b.create_job(j, {"bootstrap_ranges": j.bootstrap_ranges, "n_units": n_units,
                     "unit_cost": [1.0] * n_units})  # fmt: skip
    return j


def _finish_all(b, worker="w", extra=None) -> list[str]:
    done = []
    while isinstance(t := b.claim(worker, worker + "/0", True), ClaimedTask):
        b.complete(t, f"r/{t.tid}", {"samples": 1}, 0.1, extra if t.kind == "n" else None)
        done.append(t.tid)
    return done


def test_transition_table():
    assert can_transition("queued", "bootstrapping") and can_transition("rendering", "canceled")
    assert not can_transition("done", "rendering") and not TRANSITIONS[JobState.FAILED]


def test_pt_job_goes_straight_to_rendering_then_merging():
    b = MemoryBackend()
    s = Scheduler(b, FarmSettings())
    j = _job(b)
    s.tick()
    got = b.get_job(j.id)
    assert got.state == JobState.RENDERING and got.started_at and got.deadline is None
    assert _finish_all(b) == ["u0", "u1", "u2"]
    s.tick()
    assert b.get_job(j.id).state == JobState.MERGING


def test_mlt_job_bootstraps_then_normalizes_then_renders():
    b = MemoryBackend()
    s = Scheduler(b, FarmSettings())
    j = _job(b, n_units=2, n_bootstrap=3)
    s.tick()
    assert b.get_job(j.id).state == JobState.BOOTSTRAPPING
    assert _finish_all(b) == ["b0", "b1", "b2"]
    s.tick()
    assert _finish_all(b, extra={"b": "0.25"}) == ["n0"]
    s.tick()
    got = b.get_job(j.id)
    assert got.state == JobState.RENDERING and got.b == 0.25 and got.norm == "r/n0"
    assert _finish_all(b) == ["u0", "u1"]
    s.tick()
    assert b.get_job(j.id).state == JobState.MERGING
    s.tick()  # idempotent
    assert b.get_job(j.id).state == JobState.MERGING


def test_time_budget_drops_queued_units_and_merges_what_is_done():
    b = MemoryBackend()
    s = Scheduler(b, FarmSettings())
    j = _job(b, n_units=10, budget=0.2)
    s.tick()
    t = b.claim("w", "w/0", True)
    b.complete(t, "r", {}, 0.1)
    time.sleep(0.25)
    s.tick()
    got = b.get_job(j.id)
    assert got.units_dropped == 9 and got.state == JobState.MERGING


def test_a_job_no_live_worker_may_run_fails():
    b = MemoryBackend(QueueConfig(max_attempts=10, ban_after=1))
    s = Scheduler(b, FarmSettings(ban_after_failures=1))
    j = _job(b, n_units=1)
    s.tick()
    b.worker_heartbeat({"id": "w", "host": "h", "pid": 1, "procs": 1, "state": "idle"})
    t = b.claim("w", "w/0", True)
    b.fail(t, "segfault in the kernel")
    s.tick()
    got = b.get_job(j.id)
    assert got.state == JobState.FAILED and "segfault" in got.error


def test_auto_job_pilots_chooses_once_and_continues_as_the_chosen_job():
    """p0.. then c0, whose result rebases the job onto the chosen settings and plan
    (as the worker does: the plan record first, then the job fields with the result);
    a restarted scheduler never enqueues the pilot or the choice again."""
    import json

    from mltfarm.services.jobs import plan_fields
    from mltfarm.services.render.kernel import Plan, RenderSettings

    b = MemoryBackend()
    s = Scheduler(b, FarmSettings())
    j = Job(id=new_job_id(), n_pilot=3, settings={"integrator": "auto", "spp": 4},
            created_at=time.time(), width=4, height=3)  # fmt: skip
    b.create_job(j, {"bootstrap_ranges": [], "n_units": 0, "unit_cost": []})
    s.tick()
    assert b.get_job(j.id).state == JobState.PILOTING
    assert _finish_all(b) == ["p0", "p1", "p2"]
    s.tick()
    chosen = RenderSettings(integrator="pssmlt", mpp=4, options={"auto": {"chosen": "pssmlt"}})
    fields, rec = plan_fields(chosen, Plan([(0, 10), (10, 20)], 2, [1.0, 2.0], [1, 0]))
    t = b.claim("w", "w/0", True)
    assert t.tid == "c0" and not isinstance(b.claim("w", "w/1", True), ClaimedTask)
    b.set_plan(j.id, rec)
    b.complete(t, "r/c0", {}, 0.1, fields)
    Scheduler(b, FarmSettings()).tick()  # a restarted scheduler goes on, it does not re-decide
    got = b.get_job(j.id)
    assert got.state == JobState.BOOTSTRAPPING and got.choice == "r/c0"
    assert got.settings["integrator"] == "pssmlt" and got.n_units == 2 and got.n_bootstrap == 2
    assert json.dumps(got.settings["options"]) == json.dumps(chosen.options)
    assert _finish_all(b) == ["b0", "b1"]
    s.tick()
    assert _finish_all(b, extra={"b": "0.5"}) == ["n0"]
    s.tick()
    assert _finish_all(b) == ["u1", "u0"]  # the chosen plan's dispatch order
    s.tick()
    got = b.get_job(j.id)
    progress = got.progress()
    assert got.state == JobState.MERGING and got.pilot_done == 3
    assert progress["tasks_done"] == progress["tasks_total"] == 3 + 1 + 2 + 1 + 2


def test_an_open_bootstrap_is_cut_at_its_window_and_normalized_from_the_prefix(
    make_backend, tmp_path
):
    # a time budget's open bootstrap (the plan's bootstrap_window): past bootstrap_until
    # the queued ranges go, the running one finishes, and n0 reads the ranges done
    # before the first that is not (b0, b1; b3 finished, but after a gap)
    from mltfarm.worker.agent import WorkerAgent

    b = make_backend()
    s = Scheduler(b, FarmSettings())
    j = _open_bootstrap_job(b)
    s.tick()
    got = b.get_job(j.id)
    assert got.state == JobState.BOOTSTRAPPING
    assert 5.0 < got.bootstrap_until - time.time() <= 10.0  # 10 % of the time left
    t = [b.claim("w", f"w/{i}", True) for i in range(4)]
    assert [x.tid for x in t] == ["b0", "b1", "b2", "b3"]
    for i in (0, 1, 3):
        b.complete(t[i], f"r/b{i}", {}, 0.1)
    s.tick()
    assert b.get_job(j.id).queued == 2  # the window is still open
    b.update_job(j.id, {"bootstrap_until": time.time() - 1.0})
    s.tick()
    got = b.get_job(j.id)
    assert got.state == JobState.BOOTSTRAPPING and got.queued == 0 and got.running == 1
    b.fail(t[2], "the worker's link was cut")  # b2 goes back to the queue, and is dropped
    s.tick()
    s.tick()
    n0 = b.claim("w", "w/0", True)
    assert isinstance(n0, ClaimedTask) and n0.tid == "n0"
    fs = FarmSettings(storage_dir=tmp_path, kernel_module="tests.farm.fake_kernel")
    req = WorkerAgent(b, fs, procs=1, worker_id="w")._request(n0)
    assert req is not None and req["parts"] == ["r/b0", "r/b1"]


def test_a_cut_bootstrap_waits_for_its_first_range(make_backend, tmp_path):
    from mltfarm.worker.agent import WorkerAgent

    b = make_backend()
    s = Scheduler(b, FarmSettings())
    j = _open_bootstrap_job(b)
    s.tick()
    t0, t1 = b.claim("w", "w/0", True), b.claim("w", "w/1", True)
    b.complete(t1, "r/b1", {}, 0.1)
    b.update_job(j.id, {"bootstrap_until": time.time() - 1.0})
    b.fail(t0, "the worker crashed")  # b0 is queued again after the cut
    s.tick()
    got = b.get_job(j.id)
    assert got.state == JobState.BOOTSTRAPPING and got.queued == 5  # none dropped yet
    # ranges run in the queue's order until b0 is done; then the rest go, and n0 comes
    while isinstance(n0 := b.claim("w", "w/0", True), ClaimedTask) and n0.kind == "b":
        b.complete(n0, f"r/{n0.tid}", {}, 0.1)
        s.tick()
    done = b.done_indices(j.id, "b")
    assert done[:2] == [0, 1]  # (a failed b0 goes to the back: here every range ran)
    assert isinstance(n0, ClaimedTask) and n0.tid == "n0"
    fs = FarmSettings(storage_dir=tmp_path, kernel_module="tests.farm.fake_kernel")
    req = WorkerAgent(b, fs, procs=1, worker_id="w")._request(n0)
    prefix = next(i for i in range(7) if i not in done)
    assert req is not None and req["parts"] == [f"r/b{i}" for i in range(prefix)]


def _open_bootstrap_job(b) -> Job:
    """An mmlt job with a time budget and 6 open bootstrap ranges (window 10 %)."""
    j = Job(id=new_job_id(), n_units=2, n_bootstrap=6, created_at=time.time(),
            settings={"integrator": "mmlt", "mpp": 4, "time_budget": 100.0},
            bootstrap_ranges=[[i, i + 1] for i in range(6)], width=4, height=3,
            deadline=time.time() + 100.0)  # fmt: skip
    b.create_job(j, {"bootstrap_ranges": j.bootstrap_ranges, "n_units": 2,
                     "unit_cost": [1.0, 1.0], "bootstrap_window": 0.1})  # fmt: skip
    return j

"""The merger with the fake kernel: canonical order, dedup, restarts, lost files."""

from __future__ import annotations

import hashlib
import json
import uuid

import numpy as np
import pytest
from mltfarm.services.jobs import JobState, RenderParams, make_job
from mltfarm.services.merger import Merger
from mltfarm.services.queue.base import ClaimedTask, QueueConfig
from mltfarm.services.queue.memory import MemoryBackend
from mltfarm.services.settings import FarmSettings
from mltfarm.services.storage import Storage

from tests.farm import fake_kernel as fk

from .conftest import SHARED_REDIS, redis_available


@pytest.fixture(params=["file", "redis"])
def farm(tmp_path, request):
    """A job on the in-memory state store, its results in a folder or in Redis (where the
    merger leaves early results until their turn and reads ahead)."""
    if request.param == "redis" and not redis_available():
        pytest.skip("no Redis at " + SHARED_REDIS)
    fs = FarmSettings(
        storage_dir=tmp_path / "store",
        kernel_module="tests.farm.fake_kernel",
        preview_interval_seconds=0,
        checkpoint_interval_seconds=0,
        result_store=request.param,
        redis_url=SHARED_REDIS,
        namespace=f"mltfarm-test-{uuid.uuid4().hex[:8]}",
    )
    b = MemoryBackend(QueueConfig())
    st = Storage.from_settings(fs)
    if request.param == "redis":
        request.addfinalizer(lambda: _drop_namespace(st, fs.namespace))
    scene = fk.load_job_scene("tiny")
    st.save_scene(scene)
    s, job = _rendering_job(b, scene, spp=32)
    return fs, b, st, scene, s, job


def _rendering_job(b, scene, spp: int):
    """A pt job on ``scene``, rendering, its units queued: (settings, job)."""
    params = RenderParams(integrator="pt", spp=spp)
    s = fk.RenderSettings.from_dict(params.to_settings_dict())
    job, plan = make_job(scene, s, fk.plan(scene, s), params, 5, "tiny")
    b.create_job(job, plan)
    b.transition(job.id, (JobState.QUEUED,), JobState.RENDERING)
    b.enqueue(job.id, "u", list(range(job.n_units)), [1.0] * job.n_units)
    return s, job


def _drop_namespace(st, ns: str) -> None:
    r = st.blobs.r
    keys = list(r.scan_iter(f"{ns}:*", count=1000))
    if keys:
        r.delete(*keys)


def _read_exr(st, rel):
    with st.as_file(rel) as p:
        return fk._farm_imageio.read_exr(str(p))


def _units_left(st, job_id: str) -> list[str]:
    if st.root is not None:
        d = st.path(f"jobs/{job_id}/units")
        return sorted(p.name for p in d.iterdir()) if d.exists() else []
    b = st.blobs
    names = [n.decode() for n in b.r.smembers(b.index(f"jobs/{job_id}/units/"))]
    return sorted(n for n in names if n.startswith(f"jobs/{job_id}/units/"))


def _run(b, st, scene, s, job, order):
    """Run units in the given completion order (as workers would), results into storage."""
    claimed = {}
    while True:
        t = b.claim("w", "w/0", False)
        if not isinstance(t, ClaimedTask):
            break
        claimed[t.index] = t
    for i in order:
        t = claimed[i]
        rel = st.task_result_rel(job.id, t.tid, t.attempt)
        r = fk.run_unit(scene, s, i, None)
        st.write_bytes(rel, r.to_bytes())
        b.complete(t, rel, r.counts, 0.1)


def _reference(scene, s, n):
    total = None
    for i in range(n):
        r = fk.run_unit(scene, s, i, None)
        total = r if total is None else fk.merge_films([total, r])
    return fk.assemble(scene, s, total, None, n)[0]


def _pump(m, b, n=50):
    for _ in range(n):
        if not m.step(0):
            break
    m.tick()


def test_out_of_order_results_fold_in_canonical_order(farm):
    fs, b, st, scene, s, job = farm
    m = Merger(b, fs, fk)
    order = list(reversed(range(job.n_units)))
    _run(b, st, scene, s, job, order)
    _pump(m, b)
    assert b.transition(job.id, (JobState.RENDERING,), JobState.MERGING)
    _pump(m, b)
    j = b.get_job(job.id)
    assert j.state == JobState.DONE
    img, _ = _read_exr(st, j.result_exr)
    ref = _reference(scene, s, job.n_units)
    assert img.tobytes() == ref.tobytes()
    assert _units_left(st, job.id) == []  # intermediates cleaned up


def test_duplicate_events_count_once(farm):
    fs, b, st, scene, s, job = farm
    m = Merger(b, fs, fk)
    _run(b, st, scene, s, job, range(job.n_units))
    events = b.read_events("merger", "x", 1000, 0)
    b.cursors["merger"] = 0
    for _, ev in events * 3:
        m.handle(ev)
    js = m.jobs[job.id]
    assert js.prefix_k == job.n_units and m.duplicates >= 2 * job.n_units
    ref = _reference(scene, s, job.n_units)
    got, _ = fk.assemble(scene, s, js.prefix, None, job.n_units)
    assert got.tobytes() == ref.tobytes()


def test_restart_mid_job_loses_and_doubles_nothing(farm):
    fs, b, st, scene, s, job = farm
    n = job.n_units
    m1 = Merger(b, fs, fk)
    claimed = {}
    while isinstance(t := b.claim("w", "w/0", False), ClaimedTask):
        claimed[t.index] = t

    def finish(i):
        t = claimed[i]
        rel = st.task_result_rel(job.id, t.tid, t.attempt)
        r = fk.run_unit(scene, s, i, None)
        st.write_bytes(rel, r.to_bytes())
        b.complete(t, rel, r.counts, 0.1)

    for i in [0, 1, 3, 2, 5]:
        finish(i)
    _pump(m1, b)  # checkpoint interval 0: prefix 0..3 checkpointed, unit files deleted
    assert m1.jobs[job.id].prefix_k == 4
    assert not st.exists(b.task_info(job.id, "u0")["result"])
    if st.root is None:  # the Redis store keeps the checkpoint as it is (the merger's CPU)
        meta = st.blobs.r.hget(st.blobs.key(st.checkpoint_rel(job.id)), "meta")
        assert json.loads(meta)["codec"] == "raw"
    del m1  # crash: in-memory state gone
    m2 = Merger(b, fs, fk)
    for i in range(n):
        if i not in (0, 1, 2, 3, 5):
            finish(i)
    _pump(m2, b)
    b.transition(job.id, (JobState.RENDERING,), JobState.MERGING)
    _pump(m2, b)
    j = b.get_job(job.id)
    assert j.state == JobState.DONE
    img, _ = _read_exr(st, j.result_exr)
    assert img.tobytes() == _reference(scene, s, n).tobytes()
    # the merger's own counts, carried through its checkpoint across the crash
    assert (j.merge_units, j.merge_twice, j.merge_lost) == (n, 0, 0)


def test_lost_result_file_is_run_again(farm):
    fs, b, st, scene, s, job = farm
    m = Merger(b, fs.model_copy(update={"checkpoint_interval_seconds": 1e9}), fk)
    _run(b, st, scene, s, job, range(job.n_units))
    st.delete(b.task_info(job.id, "u1")["result"])
    _pump(m, b)
    assert b.task_info(job.id, "u1")["state"] == "queued"
    assert b.get_job(job.id).units_done == job.n_units - 1


@pytest.mark.parametrize("limit_films", [4, 0, 0.5])
def test_folded_results_leave_the_store_once_enough_wait(farm, limit_films):
    """A fast farm folds many results between two timed checkpoints, and each stays in the
    store until a checkpoint covers it: ``checkpoint_bytes`` of them bring the checkpoint
    forward (0: by time only), but each frees at least MIN_CHECKPOINT_UNITS results (of
    films larger than the limit, a checkpoint per unit would double the bytes written)."""
    from mltfarm.services.merger import MIN_CHECKPOINT_UNITS

    fs, b, st, scene, s, job = farm
    film_bytes = fk.run_unit(scene, s, 0, None).film.nbytes
    fs = fs.model_copy(update={"checkpoint_interval_seconds": 1e9,
                               "checkpoint_bytes": int(limit_films * film_bytes)})  # fmt: skip
    every = max(limit_films, MIN_CHECKPOINT_UNITS) if limit_films else 0
    m = Merger(b, fs, fk)
    claimed = {}
    while isinstance(t := b.claim("w", "w/0", False), ClaimedTask):
        claimed[t.index] = t
    rels = {}
    for i in range(job.n_units):
        t = claimed[i]
        rels[i] = st.task_result_rel(job.id, t.tid, t.attempt)
        st.write_bytes(rels[i], fk.run_unit(scene, s, i, None).to_bytes())
        b.complete(t, rels[i], {}, 0.1)
        while m.step(0):
            pass
        js = m.jobs[job.id]
        assert js.prefix_k == i + 1
        kept = [k for k in range(i + 1) if st.exists(rels[k])]
        covered = (i + 1) // every * every if every else 0
        assert js.ckpt_k == covered and kept == list(range(covered, i + 1))
    assert job.n_units >= 2 * MIN_CHECKPOINT_UNITS  # the trigger fired more than once


def test_preview_is_written_while_rendering(farm):
    fs, b, st, scene, s, job = farm
    m = Merger(b, fs, fk)
    _run(b, st, scene, s, job, [0])
    _pump(m, b)
    j = b.get_job(job.id)
    assert j.preview_png and st.exists(j.preview_png)
    # The fake kernel's PNG is a digest of the image it was given: the preview must be
    # the image of exactly the unit folded so far (unit 0, normalized by one unit).
    img, _ = fk.assemble(scene, s, fk.run_unit(scene, s, 0, None), None, 1)
    assert st.read_bytes(j.preview_png) == b"\x89PNG fake " + hashlib.sha256(img.tobytes()).digest()
    assert b.get_job(job.id).state == JobState.RENDERING  # a preview, not the result


def test_fold_equals_the_kernels_merge_films_bitwise(tmp_path):
    # Our own kernel: a broken import must fail this test, not skip it.
    from mltfarm.services.render import kernel as k

    fs = FarmSettings(storage_dir=tmp_path, kernel_module="mltfarm.services.render.kernel")
    m = Merger(MemoryBackend(), fs, k)
    rng = np.random.default_rng(0)
    rs = []
    for i in range(7):
        film = rng.random((5, 4, 3)) * 10.0 ** rng.integers(-8, 8)
        film[0, 0, 0] = -0.0
        rs.append(k.UnitResult(film=film, counts={"samples": float(i + 1), "rays": 0.5 * i}))
    acc = None
    for r in rs:
        acc = m.fold(acc, r)
    ref = k.merge_films(rs)
    assert acc.film.tobytes() == ref.film.tobytes() and acc.counts == ref.counts
    assert rs[0].film[0, 0, 0] == 0 and np.signbit(rs[0].film[0, 0, 0])  # inputs untouched


def test_merge_counts_see_a_unit_folded_twice_and_one_missing():
    from mltfarm.services.merger import JobMerge

    js = JobMerge("j", None, None, None, 4, folds=np.array([1, 2, 0, 1], np.int32), duplicates=3)
    assert Merger._merge_counts(js, expected=4) == {
        "merge_units": 3,
        "merge_twice": 1,
        "merge_lost": 1,
        "merge_duplicates": 3,
    }


def test_the_fake_kernel_uses_the_kernels_settings_and_plan_types():
    """The farm parses job settings with the kernel's RenderSettings; a copy in the fake
    kernel had drifted from it (its chains default was 256, the kernel's is per integrator)."""
    from mltfarm.services.render import integrators, kernel

    assert fk.RenderSettings is kernel.RenderSettings and fk.Plan is kernel.Plan
    assert fk.UnitResult is kernel.UnitResult  # one codec for unit results
    s = fk.RenderSettings.from_dict({"integrator": "pssmlt", "mpp": 8, "seed": 3})
    assert s.chains == integrators.get("pssmlt").traits.default_chains


def test_a_batch_of_results_is_read_ahead_and_each_once(farm):
    """With the Redis store the merger notes a whole batch of events before it folds, so
    its read-ahead threads fetch even results that arrived in order (before, each was
    read by the folding thread when its event came, with nothing read ahead), and every
    result is read exactly once."""
    import threading

    fs, b, st, scene, s, job = farm
    if st.root is not None:
        pytest.skip("the file store reads results when they arrive")
    m = Merger(b, fs, fk)
    reads: list[tuple[int, str]] = []
    real = m._read

    def counted(job_id, idx, path):
        reads.append((idx, threading.current_thread().name))
        return real(job_id, idx, path)

    m._read = counted  # type: ignore[method-assign]
    m.prefetch.load = counted
    m.state(job.id)  # the merge state exists before the results come
    _run(b, st, scene, s, job, range(job.n_units))
    assert m.step(0) >= job.n_units  # one batch of events (the job's own, and the results)
    assert m.jobs[job.id].prefix_k == job.n_units
    assert sorted(i for i, _ in reads) == list(range(job.n_units))
    assert all(name.startswith("merge-fetch") for _, name in reads), reads


def test_a_job_the_merger_cannot_assemble_fails_alone(farm, monkeypatch):
    """A job whose settings its kernel rejects at assembly (as bench_farm's jobs did when
    the default integrator became auto) fails with the error; before, the merger retried
    it every tick, and the jobs after it in the tick got no preview and never finished."""
    fs, b, st, scene, s, job = farm
    m = Merger(b, fs, fk)
    real = fk.assemble

    def assemble(scene, s, total, norm, n):
        if s.spp == 32:  # the fixture's job
            raise ValueError("unknown integrator 'auto'")
        return real(scene, s, total, norm, n)

    monkeypatch.setattr(fk, "assemble", assemble)
    _run(b, st, scene, s, job, list(range(job.n_units)))
    s2, good = _rendering_job(b, scene, spp=8)
    _run(b, st, scene, s2, good, list(range(good.n_units)))
    _pump(m, b)  # previews: the broken job's fails and is logged, the good one's is written
    assert b.get_job(good.id).preview_png
    for j in (job, good):
        assert b.transition(j.id, (JobState.RENDERING,), JobState.MERGING)
    _pump(m, b)
    m.tick()
    bad_j, good_j = b.get_job(job.id), b.get_job(good.id)
    assert bad_j.state == JobState.FAILED
    assert "merge failed: ValueError: unknown integrator 'auto'" in bad_j.error
    assert good_j.state == JobState.DONE
    img, _ = _read_exr(st, good_j.result_exr)
    assert img.tobytes() == _reference(scene, s2, good.n_units).tobytes()

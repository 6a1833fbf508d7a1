"""Farm benchmarks (loopback only, bounded): overhead, scaling, merge load, API load.

    python -m mltfarm.bench_farm all          # everything, prints JSON at the end
    python -m mltfarm.bench_farm merge --results 2000 [--store redis] [--films pt]
    python -m mltfarm.bench_farm api --clients 100 --seconds 30
    python -m mltfarm.bench_farm overhead --spp 96 --width 400 --height 250
    python -m mltfarm.bench_farm scaling --spp 48 --width 400 --height 250
    python -m mltfarm.bench_farm budget --scene door --seconds 20 [--integrators pt mlt]
    python -m mltfarm.bench_farm budget --scene pool --width 96 --height 60 --seconds 60 \
        --integrators pt bdpt pssmlt mmlt mlt auto --references references/quick --local-only
                                              # equal time by the deadline, scored

Each benchmark starts its own private redis-server on a free loopback port and its own
processes, and removes its temporary files at the end.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import random
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path
from typing import Any

TOKEN = "bench-token"
MITSUBA = "mitsuba"  # budget: Mitsuba 3 PT at the same budget, beside our integrators


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Procs:
    """A private redis-server plus farm components as subprocesses."""

    def __init__(self, tmp: Path, **env: str) -> None:
        import redis

        self.tmp = tmp
        self.port = _free_port()
        exe = shutil.which("redis-server")
        if exe is None:
            raise SystemExit("redis-server is not installed")
        self.redis = subprocess.Popen(
            [exe, "--port", str(self.port), "--bind", "127.0.0.1", "--save", "",
             "--dir", str(tmp)],
            stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT,
        )  # fmt: skip
        self.url = f"redis://127.0.0.1:{self.port}/0"
        r = redis.Redis.from_url(self.url)
        for _ in range(200):
            try:
                r.ping()
                break
            except redis.RedisError:
                time.sleep(0.05)
        self.env = {**os.environ, "MLTFARM_REDIS_URL": self.url,
                    "MLTFARM_STORAGE_DIR": str(tmp / "results"), "MLTFARM_API_TOKEN": TOKEN,
                    "MLTFARM_LOG_LEVEL": "WARNING", **env}  # fmt: skip
        self.procs: list[subprocess.Popen] = []
        self.api_port = 0

    def start(self, *args: str) -> subprocess.Popen:
        p = subprocess.Popen([sys.executable, "-m", "mltfarm.cli", *args], env=self.env,
                             start_new_session=True)  # fmt: skip
        self.procs.append(p)
        return p

    def api(self) -> str:
        import httpx

        self.api_port = _free_port()
        self.start("api", "--port", str(self.api_port), "--log-level", "warning")
        base = f"http://127.0.0.1:{self.api_port}"
        for _ in range(600):
            try:
                if httpx.get(base + "/healthz", timeout=1).status_code == 200:
                    return base
            except httpx.HTTPError:
                time.sleep(0.1)
        raise RuntimeError("the API did not start")

    def close(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in self.procs:
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
        self.redis.kill()
        self.redis.wait()


@contextmanager
def farm(**env: str):
    tmp = Path(tempfile.mkdtemp(prefix="mltfarm-bench-"))
    p = Procs(tmp, **env)
    try:
        yield p
    finally:
        p.close()
        shutil.rmtree(tmp, ignore_errors=True)


def _render_settings(a) -> dict:
    return {"integrator": a.integrator, "spp": a.spp, "mpp": a.mpp, "width": a.width,
            "height": a.height, "seed": 1}  # fmt: skip


def _farm_render(a, workers: list[int]) -> float:
    """Seconds from submit to done on a farm with workers of the given --procs."""
    from mltfarm.api.client import FarmClient

    with farm() as f:
        api = f.api()
        f.start("scheduler")
        f.start("merger")
        for n in workers:
            f.start("worker", "--procs", str(n))
        c = FarmClient(api, TOKEN)
        time.sleep(3.0)  # let workers spawn their executor processes
        t0 = time.perf_counter()
        job = c.submit(a.scene, _render_settings(a))
        done = c.wait(job["id"], poll=0.1)
        dt = time.perf_counter() - t0
        if done["state"] != "done":
            raise RuntimeError(done)
        return dt


def bench_overhead(a) -> dict:
    from mltfarm.local import render_local
    from mltfarm.services.jobs import RenderParams

    tmp = Path(tempfile.mkdtemp(prefix="mltfarm-bench-"))
    try:
        r = render_local(a.scene, RenderParams(**_render_settings(a)), tmp / "local.exr",
                         workers=2)  # fmt: skip
        local = r.wall_seconds
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    farm_s = _farm_render(a, [2])
    return {"local_seconds": local, "farm_seconds": farm_s,
            "overhead": farm_s / local - 1.0, "target": "<= 0.05"}  # fmt: skip


def bench_scaling(a) -> dict:
    t1 = _farm_render(a, [1])
    t2 = _farm_render(a, [1, 1])
    return {"one_worker_seconds": t1, "two_workers_seconds": t2,
            "efficiency": t1 / (2 * t2), "target": ">= 0.90"}  # fmt: skip


def bench_budget(a) -> dict:
    """``--time T`` without spp/mpp, per integrator: wall seconds on the local farm (from
    the call to the written EXR) and on a farm of processes (from submit to done), and
    the work done; the goal is every wall within 5 % of T."""
    from mltfarm.local import render_local
    from mltfarm.services.bench import overrides
    from mltfarm.services.jobs import RenderParams

    T = a.seconds
    size = {"width": a.width, "height": a.height}
    sets = overrides(a.set)  # the local farm only: a farm job takes what users may give
    if sets and not a.local_only:
        raise SystemExit("budget --set needs --local-only (the API takes user settings only)")
    rows: dict[str, dict] = {}
    score = _scorer(a) if a.references else None
    tmp = Path(tempfile.mkdtemp(prefix="mltfarm-bench-"))
    try:
        for integ in a.integrators:
            if integ == MITSUBA:
                rows[integ] = _mitsuba_budget(a, T, tmp, score)
                continue
            p = RenderParams(integrator=integ, time_budget=T, seed=a.seed, **size)
            r = render_local(a.scene, p, tmp / f"{integ}.exr", workers=2, overrides=sets)
            work = r.counts.get("mutations") or r.counts.get("samples")
            auto = (r.job.settings.get("options") or {}).get("auto") or {}
            rows[integ] = {"local_seconds": r.wall_seconds, "local_ratio": r.wall_seconds / T,
                           "local_units": [r.job.units_done, r.job.n_units],
                           "local_work": work, "chosen": auto.get("chosen", integ)}  # fmt: skip
            if score is not None:
                rows[integ].update(score(r.exr))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    if score is not None:
        _print_equal_time(rows, a, T)
    if not a.local_only:
        _farm_budget(a, rows, T, size)
    return {"seconds": T, "rows": rows, "target": "every ratio within 0.95 .. 1.05"}


def _mitsuba_budget(a, T: float, tmp: Path, score: Any) -> dict:
    """Mitsuba 3 PT (llvm_ad_rgb) on the exported scene for the same budget, in this
    run: its spp is fit to T from a timed 16-spp render, so its wall is near T, not at."""
    from mltfarm.services.bench.speed import mitsuba_for_budget
    from mltfarm.services.render import imageio

    if a.width is None or a.height is None:
        raise SystemExit("budget --integrators mitsuba needs --width and --height")
    img, wall, work = mitsuba_for_budget((a.width, a.height), T, a.scene)
    row = {"local_seconds": wall, "local_ratio": wall / T, "local_units": [1, 1],
           "local_work": work, "chosen": MITSUBA}  # fmt: skip
    if score is not None:
        exr = tmp / "mitsuba.exr"
        imageio.write_exr(str(exr), img)
        row.update(score(exr))
    return row


def _farm_budget(a, rows: dict[str, dict], T: float, size: dict) -> None:
    """The same jobs on a farm of processes, from submit to done, into rows."""
    from mltfarm.api.client import FarmClient

    with farm() as f:
        api = f.api()
        f.start("scheduler")
        f.start("merger")
        f.start("worker", "--procs", "2")
        c = FarmClient(api, TOKEN)
        warm = c.submit(a.scene, {"spp": 1, "width": 16, "height": 16})  # workers compile/load
        c.wait(warm["id"], poll=0.2)
        for integ in [i for i in a.integrators if i != MITSUBA]:
            t0 = time.perf_counter()
            job = c.submit(a.scene, {"integrator": integ, "time_budget": T, "seed": a.seed,
                                     **size})  # fmt: skip
            done = c.wait(job["id"], poll=0.05)
            dt = time.perf_counter() - t0
            rows[integ].update(farm_seconds=dt, farm_ratio=dt / T, farm_state=done["state"])
    print(f"\n--time {T:g} s on {a.scene} ({a.width}x{a.height}), 2 worker processes")
    print(f"{'integrator':10s} {'local s':>8s} {'ratio':>6s} {'units':>10s} "
          f"{'farm s':>8s} {'ratio':>6s}")  # fmt: skip
    for integ, row in rows.items():
        if integ == MITSUBA:
            continue
        units = f"{row['local_units'][0]}/{row['local_units'][1]}"
        print(f"{integ:10s} {row['local_seconds']:8.2f} {row['local_ratio']:6.3f} {units:>10s} "
              f"{row['farm_seconds']:8.2f} {row['farm_ratio']:6.3f}")  # fmt: skip


def _scorer(a) -> Any:
    """exr -> its relMSE against the bench reference of (scene, resolution), raw and less
    the reference's own floor, as ``mltfarm bench`` scores its renders."""
    from mltfarm.services.bench import metrics
    from mltfarm.services.bench.references import label_of, load_reference
    from mltfarm.services.render import imageio, kernel

    scene = kernel.load_job_scene(a.scene)
    s = kernel.RenderSettings(width=a.width, height=a.height)
    ref = load_reference(Path(a.references), label_of(a.scene), scene, s)

    def score(exr: Path) -> dict[str, float]:
        img, _ = imageio.read_exr(str(exr))
        e = metrics.errors(img[..., :3], ref.image, ref.floor, flip=False)
        return {"relmse": float(e["relmse"] or 0.0),
                "relmse_corrected": float(e["relmse_corrected"] or 0.0)}  # fmt: skip

    return score


def _print_equal_time(rows: dict[str, dict], a, T: float) -> None:
    """Equal time by the deadline: each render's error and its ratio to the best fixed
    integrator's (auto's choice is named; auto is never its own best)."""
    fixed = {k: r["relmse_corrected"] for k, r in rows.items() if k not in ("auto", MITSUBA)}
    best = min(fixed, key=fixed.__getitem__) if fixed else None
    print(f"\nequal time by the deadline: {a.scene} {a.width}x{a.height}, --time {T:g}, "
          f"seed {a.seed}; relMSE less the reference floor")  # fmt: skip
    for integ, r in rows.items():
        ratio = r["relmse_corrected"] / fixed[best] if best else float("nan")
        print(f"{integ:8s} {r['chosen']:8s} wall {r['local_seconds']:7.2f} s  relMSE "
              f"{r['relmse_corrected']:.4g}  / best ({best}) {ratio:.3f}")  # fmt: skip


def _vm_hwm(pid: int) -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


def _cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of a process so far."""
    try:
        f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return float("nan")


def _redis_cpu_seconds(r) -> float:
    info = r.info("cpu")
    return float(info["used_cpu_sys"]) + float(info["used_cpu_user"])


def _films(a, w: int, h: int) -> list:
    """8 unit films: random floats (the worst case for compression), or real ones (``--films
    pt``: units of a cornell pt render at this resolution, 8 spp)."""
    import numpy as np

    from mltfarm.services.render import kernel

    if a.films == "random":
        rng = np.random.default_rng(0)
        return [rng.random((h, w, 3)) for _ in range(8)]
    scene = kernel.load_job_scene("cornell")
    s = kernel.RenderSettings.from_dict({"integrator": "pt", "spp": 8, "width": w,
                                         "height": h, "seed": 1})  # fmt: skip
    return [kernel.run_unit(scene, s, u, None).film for u in range(min(8, a.real_units))]


class _Producer:
    """Puts a unit's result where a worker would, without the worker's traffic: a hard link
    (file store) or a server-side COPY (Redis store) of one of 8 prepared results."""

    def __init__(self, st, job_id: str, src: list[str]) -> None:
        self.st, self.job_id, self.src = st, job_id, src
        self.redis = st.root is None

    @classmethod
    def prepare(cls, st, job_id: str, blobs: list[bytes]) -> _Producer:
        src = [st.write_bytes(f"jobs/{job_id}/bench/blob{k}.bin", d) for k, d in enumerate(blobs)]
        return cls(st, job_id, src)

    def clone(self) -> _Producer:
        """One for another thread: its own store client (its own connections)."""
        from mltfarm.services.storage import Storage

        return _Producer(Storage.from_spec(self.st.spec()), self.job_id, self.src)

    def put(self, k: int, rel: str) -> None:
        src = self.src[k % len(self.src)]
        if self.redis:
            b = self.st.blobs
            p = b.r.pipeline(transaction=False)  # one round trip, as a worker's write
            p.copy(b.key(src), b.key(rel))
            p.sadd(b.index(rel), rel)
            p.execute()
        else:
            dst = self.st.path(rel)
            dst.parent.mkdir(parents=True, exist_ok=True)
            os.link(self.st.path(src), dst)

    def waiting(self) -> int:
        """Unit results written and not yet folded and deleted by the merger."""
        if self.redis:
            b = self.st.blobs
            return int(b.r.scard(b.index(f"jobs/{self.job_id}/units/"))) - len(self.src) - 3
        d = self.st.path(f"jobs/{self.job_id}/units")
        return len(os.listdir(d)) if d.exists() else 0

    def stored_bytes(self) -> int:
        """What one result costs in the store (and so on the network, each way)."""
        if not self.redis:
            return self.st.path(self.src[0]).stat().st_size
        b = self.st.blobs
        h = b.r.hgetall(b.key(self.src[0]))
        return sum(len(v) for k, v in h.items() if k != b"meta")


class _Tickets:
    """Hands the results out in arrival order to the producer threads, each once the
    backlog has room. Checked before a result is taken, never while one is held: a
    thread held with the result the merger needs next would stall the farm (the others
    fill the backlog with results the merger cannot fold yet)."""

    def __init__(self, tasks: list, backlog: int) -> None:
        self.tasks, self.backlog = iter(tasks), backlog
        self.lock = threading.Lock()
        self.held = 0.0  # seconds the next result waited for room in the backlog

    def take(self, prod: _Producer):
        with self.lock:
            if prod.waiting() > self.backlog:
                t0 = time.perf_counter()
                while prod.waiting() > self.backlog:
                    time.sleep(0.002)
                self.held += time.perf_counter() - t0
            return next(self.tasks, None)


def _produce(prod: _Producer, backend, st, tickets: _Tickets) -> None:
    """One producer thread (a share of the farm's workers): put each result it is handed,
    then complete its task."""
    while (t := tickets.take(prod)) is not None:
        rel = st.task_result_rel(t.job_id, t.tid, t.attempt)
        prod.put(t.index, rel)
        backend.complete(t, rel, {"samples": 1.0}, 0.01)


def _job(backend, job_id: str):
    j = backend.get_job(job_id)
    if j is None:
        raise RuntimeError(f"job {job_id} vanished")
    return j


def bench_merge(a) -> dict:
    """Unit results into the result store as fast as the merger takes them, in windows of 32
    out of order (as parallel workers finish), through one merger process."""
    import numpy as np

    from mltfarm.services.jobs import JobState, RenderParams, make_job
    from mltfarm.services.queue.base import ClaimedTask, QueueConfig
    from mltfarm.services.queue.redis_backend import RedisBackend
    from mltfarm.services.render import imageio, kernel
    from mltfarm.services.settings import FarmSettings
    from mltfarm.services.storage import Storage

    n, w, h = a.results, a.width, a.height
    env = {"MLTFARM_CHECKPOINT_INTERVAL_SECONDS": "1", "MLTFARM_PREVIEW_INTERVAL_SECONDS": "2",
           "MLTFARM_RESULT_STORE": a.store}  # fmt: skip
    films = _films(a, w, h)
    with farm(**env) as f:
        st = Storage.from_settings(FarmSettings(redis_url=f.url, result_store=a.store,
                                                storage_dir=f.tmp / "results"))  # fmt: skip
        b = RedisBackend(f.url, config=QueueConfig(lease_ms=600_000))
        scene = kernel.load_job_scene("cornell")
        params = RenderParams(integrator="pt", spp=1, width=w, height=h)
        s = kernel.RenderSettings.from_dict(params.to_settings_dict())
        st.save_scene(scene)
        job, rec = make_job(scene, s, kernel.Plan([], n, [1.0] * n), params, 5, "merge-bench")
        b.create_job(job, rec)
        b.transition(job.id, (JobState.QUEUED,), JobState.RENDERING, {"started_at": time.time()})
        b.enqueue(job.id, "u", list(range(n)), [1.0] * n)
        results = [kernel.UnitResult(film=fl, counts={"samples": 1.0}) for fl in films]
        prod = _Producer.prepare(st, job.id, [r.to_bytes() for r in results])
        merger = f.start("merger")
        time.sleep(2.0)
        claimed: list[ClaimedTask] = []
        while isinstance(t := b.claim("bench", "bench/0", False), ClaimedTask):
            claimed.append(t)
        by_index = {t.index: t for t in claimed}
        order = list(range(n))
        for i in range(0, n, 32):
            win = order[i : i + 32]
            random.Random(i).shuffle(win)
            order[i : i + 32] = win
        # the producers stand for many workers: threads with their own connections, each
        # taking the next result in arrival order
        P = max(1, a.producers)
        tickets = _Tickets([by_index[i] for i in order], a.backlog)
        clients = [(prod.clone(), RedisBackend(f.url, config=QueueConfig(lease_ms=600_000)))
                   for _ in range(P)]  # fmt: skip
        peak = 0
        cpu0 = (_cpu_seconds(merger.pid), _redis_cpu_seconds(b.r), time.process_time())
        t0 = time.perf_counter()
        with ThreadPoolExecutor(P) as pool:
            futs = [pool.submit(_produce, pc, bc, st, tickets) for pc, bc in clients]
            while not all(fu.done() for fu in futs):
                peak = max(peak, _vm_hwm(merger.pid))
                time.sleep(0.05)
            for fu in futs:
                fu.result()
        produced = time.perf_counter() - t0
        b.transition(job.id, (JobState.RENDERING,), JobState.MERGING)
        while (j := _job(b, job.id)).state not in ("done", "failed"):
            peak = max(peak, _vm_hwm(merger.pid))
            time.sleep(0.05)
        wall = time.perf_counter() - t0
        peak = max(peak, _vm_hwm(merger.pid))
        cpu1 = (_cpu_seconds(merger.pid), _redis_cpu_seconds(b.r), time.process_time())
        # CPU per result of each part: what a shared machine's load does not change much
        cpu_ms = {k: 1e3 * (c1 - c0) / n for k, c0, c1 in
                  zip(("merger", "redis", "producers"), cpu0, cpu1, strict=True)}  # fmt: skip
        with st.as_file(j.result_exr) as p:
            img, meta = imageio.read_exr(p)
        total = kernel.merge_films([results[0]])
        for i in range(1, n):
            total.film += results[i % len(results)].film
        total.counts["samples"] = float(n)
        expect, _ = kernel.assemble(scene, s, total, None, n)
        m = b.metrics()["counters"]
        raw = films[0].nbytes
        stored = prod.stored_bytes()
        return {
            "store": a.store, "films": a.films, "results": n, "resolution": f"{w}x{h}",
            "film_bytes_float64": raw, "bytes_per_film_stored": stored,
            "network_bytes_per_film": stored if a.store == "redis" else raw,
            "ratio": stored / raw, "wall_seconds": wall, "producer_seconds": produced,
            # the producers' rate while the backlog had room: if it is not well above the
            # wall rate, the bench measured its producers rather than the merger
            "producers": P, "producer_held_fraction": tickets.held / produced,
            "producer_results_per_second_unheld": n / max(produced - tickets.held, 1e-9),
            "results_per_second_wall": n / wall,
            "results_per_second_busy": m.get("merged_results", 0) / max(m.get("merge_seconds",
                                                                              0), 1e-9),
            "merger_peak_rss_mb": peak / 2**20, "backlog": a.backlog,
            "cpu_ms_per_result": cpu_ms, "load_average_1min": os.getloadavg()[0],
            "bitwise_equal_to_canonical_sum": bool(np.array_equal(img.view(np.uint32),
                                                                  expect.view(np.uint32))),
            "merge_units": j.merge_units, "merge_twice": j.merge_twice,
            "merge_lost": j.merge_lost, "target": ">= 150 results/s, constant merger memory",
        }  # fmt: skip


async def _api_load(base: str, ids: list[str], clients: int, seconds: float) -> dict:
    import httpx

    lat: list[float] = []
    codes: dict[int, int] = {}
    errors = 0
    stop = time.perf_counter() + seconds
    limits = httpx.Limits(max_connections=clients, max_keepalive_connections=clients)
    async with httpx.AsyncClient(base_url=base, headers={"Authorization": f"Bearer {TOKEN}"},
                                 limits=limits, timeout=30) as http:  # fmt: skip

        async def client(k: int) -> None:
            nonlocal errors
            rnd = random.Random(k)
            while time.perf_counter() < stop:
                t = time.perf_counter()
                try:
                    r = await http.get(f"/v1/jobs/{rnd.choice(ids)}")
                    codes[r.status_code] = codes.get(r.status_code, 0) + 1
                    lat.append(time.perf_counter() - t)
                except httpx.HTTPError:
                    errors += 1

        await asyncio.gather(*(client(k) for k in range(clients)))
    lat.sort()
    q = statistics.quantiles(lat, n=100) if len(lat) > 100 else [float("nan")] * 99
    return {"requests": len(lat), "requests_per_second": len(lat) / seconds,
            "p50_ms": 1e3 * q[49], "p99_ms": 1e3 * q[98], "status_codes": codes,
            "http_5xx": sum(v for c, v in codes.items() if c >= 500),
            "transport_errors": errors}  # fmt: skip


def bench_api(a) -> dict:
    from mltfarm.api.client import FarmClient

    with farm() as f:
        base = f.api()
        c = FarmClient(base, TOKEN)
        ids = [c.submit("cornell", {"spp": 1, "width": 32, "height": 24})["id"]
               for _ in range(20)]  # fmt: skip
        out = asyncio.run(_api_load(base, ids, a.clients, a.seconds))
        out.update(clients=a.clients, seconds=a.seconds, target="p99 bounded, no 5xx")
        return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="bench_farm", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    ap.add_argument("which", choices=["overhead", "scaling", "merge", "api", "budget", "all"])
    ap.add_argument(
        "--integrators",
        nargs="+",
        default=["pt", "bdpt", "pssmlt", "mmlt", "mlt"],
        help="budget: also auto, and mitsuba (Mitsuba 3 PT at the same budget)",
    )
    ap.add_argument("--scene", default="cornell")
    ap.add_argument("--integrator", default="pt")
    ap.add_argument("--spp", type=int, default=96)
    ap.add_argument("--mpp", type=float, default=16.0)
    ap.add_argument("--width", type=int, default=None)
    ap.add_argument("--height", type=int, default=None)
    ap.add_argument("--results", type=int, default=2000)
    ap.add_argument("--backlog", type=int, default=64, help="max unit results waiting (merge)")
    ap.add_argument("--producers", type=int, default=4,
                    help="merge: threads putting results (standing for the workers)")  # fmt: skip
    ap.add_argument("--store", choices=["file", "redis"], default="file", help="result store")
    ap.add_argument(
        "--films",
        choices=["random", "pt"],
        default="random",
        help="merge: random floats, or real pt unit films of cornell",
    )
    ap.add_argument("--real-units", type=int, default=2, help="--films pt: units to render")
    ap.add_argument("--clients", type=int, default=100)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--json", help="also write the results here")
    ap.add_argument("--seed", type=int, default=1, help="budget: the jobs' seed")
    ap.add_argument("--references", help="budget: score each local EXR against the bench "
                    "reference in this folder (mltfarm bench --build-references)")  # fmt: skip
    ap.add_argument("--local-only", action="store_true", help="budget: skip the process farm")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="budget: a kernel setting for every local render, as mltfarm bench's "
                         "--set (options.chains_per_unit=4096)")  # fmt: skip
    a = ap.parse_args(argv)
    # SIGTERM (timeout(1), CI) unwinds through the farms' cleanup: the processes they start
    # are in sessions of their own and would outlive an abrupt exit, holding its pipes.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(128 + signal.SIGTERM))
    out: dict[str, dict] = {}
    for name, fn in (("merge", bench_merge), ("api", bench_api), ("overhead", bench_overhead),
                     ("scaling", bench_scaling), ("budget", bench_budget)):  # fmt: skip
        if a.which in (name, "all"):
            if name == "merge":
                a.width, a.height = a.width or 800, a.height or 500
            elif name == "budget":
                a.width, a.height = a.width or 160, a.height or 90
            elif a.width is None:
                a.width, a.height = 400, 250
            out[name] = fn(a)
            print(name, json.dumps(out[name], indent=2), flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

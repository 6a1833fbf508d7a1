"""Does a room full of open dashboards slow a render? Render time with 0 and N pages polling.

    python -m tests.browser.poll_load [--pages 50] [--rounds 3] [--interval 2]

Starts a real ``mltfarm farm up`` (2 worker slots), then renders the same small mmlt job
``rounds`` times without pollers and ``rounds`` times with ``pages`` simulated job pages,
interleaved (0, N, 0, N, ...) so that drifts in the machine's load hit both alike. A
simulated page polls what the job view polls, at its interval, with If-None-Match: the job,
its tasks, its history and its preview. The pollers run on this machine, so their own CPU
time (reported) competes with the render too; real browsers would sit elsewhere.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import os
import re
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx

from .farm import TOKEN, FarmUp

JOB = {"scene": "cornell", "integrator": "mmlt", "width": 128, "height": 96, "mpp": 32,
       "chains": 8192, "bootstrap": 20000}  # fmt: skip


async def page(api: str, job_id: str, interval: float, stop: asyncio.Event, stats: dict) -> None:
    """What the job view asks for each tick: the job; its tasks and history when the job
    changed; the preview when units_done moved past the preview it holds."""
    base = f"/v1/jobs/{job_id}"
    etags: dict[str, str] = {}
    auth = {"Authorization": f"Bearer {TOKEN}"}
    preview_units = -1
    async with httpx.AsyncClient(base_url=api, timeout=30) as c:

        async def get(p: str) -> httpx.Response | None:
            h = {**auth, **({"If-None-Match": etags[p]} if p in etags else {})}
            try:
                r = await c.get(p, headers=h)
            except httpx.HTTPError as e:  # counted: a page would show it as an error
                stats["failed"] = stats.get("failed", 0) + 1
                print(f"poll failed: {type(e).__name__}: {e}", file=sys.stderr)
                return None
            stats[r.status_code] = stats.get(r.status_code, 0) + 1
            if "etag" in r.headers:
                etags[p] = r.headers["etag"]
            return r

        await asyncio.sleep(interval * (hash(id(etags)) % 1000) / 1000)  # spread the phases
        job: dict = {}
        while not stop.is_set():
            t0 = time.perf_counter()
            r = await get(base)
            if r is not None and r.status_code == 200:
                job = r.json()
                await get(f"{base}/tasks")
                await get(f"{base}/history")
            if job and job["progress"]["units_done"] > preview_units:
                units = job["progress"]["units_done"]
                r = await get(f"{base}/preview.png")
                if r is not None and r.status_code == 200:
                    preview_units = units
            stats["latency"].append(time.perf_counter() - t0)
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), interval)


def pollers(api: str, job_id: str, n: int, interval: float, stats: dict):
    stop = asyncio.Event()
    loop = asyncio.new_event_loop()

    async def main():
        await asyncio.gather(*(page(api, job_id, interval, stop, stats) for _ in range(n)))

    th = threading.Thread(target=lambda: loop.run_until_complete(main()), daemon=True)
    th.start()
    return lambda: (loop.call_soon_threadsafe(stop.set), th.join(60))


def farm_cpu(root: int) -> dict[str, float]:
    """CPU seconds so far of the farm's processes (descendants of ``root``), by component:
    api, scheduler, merger, worker (the agents and their slot processes), redis."""
    tick = os.sysconf("SC_CLK_TCK")
    procs: dict[int, tuple[int, float, str]] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        f = stat[stat.rindex(")") + 2 :].split()
        procs[int(d.name)] = (int(f[1]), (int(f[11]) + int(f[12])) / tick, cmd)
    out: dict[str, float] = {}

    def walk(pid: int, comp: str) -> None:
        for child, (ppid, cpu, cmd) in procs.items():
            if ppid != pid:
                continue
            name = comp
            if not name:
                m = re.search(r"mltfarm\.cli (api|scheduler|merger|worker)\b", cmd)
                name = m.group(1) if m else ("redis" if "redis-server" in cmd else "other")
            out[name] = out.get(name, 0.0) + cpu
            walk(child, name)

    walk(root, "")
    return out


def render(farm: FarmUp, pages: int, interval: float) -> dict:
    assert farm.proc is not None
    job = farm.submit(**JOB)
    stats: dict = {"latency": []}
    cpu0 = time.process_time()
    farm0 = farm_cpu(farm.proc.pid)
    stop = pollers(farm.api, job["id"], pages, interval, stats) if pages else None
    j = farm.wait_job(job["id"], {"done", "failed", "canceled"}, timeout=900)
    if stop:
        stop()
    farm1 = farm_cpu(farm.proc.pid)
    assert j["state"] == "done", j
    return {
        "pages": pages,
        "render_s": j["finished_at"] - j["started_at"],
        "wall_s": j["finished_at"] - j["created_at"],
        "requests": sum(v for k, v in stats.items() if isinstance(k, int)),
        "not_modified": stats.get(304, 0),
        "errors": stats.get("failed", 0)
        + sum(v for k, v in stats.items() if isinstance(k, int) and k >= 500),
        "poll_latency_ms": 1e3 * statistics.median(stats["latency"]) if stats["latency"] else 0,
        "client_cpu_s": time.process_time() - cpu0,
        "api_cpu_s": farm1.get("api", 0.0) - farm0.get("api", 0.0),
        "worker_cpu_s": farm1.get("worker", 0.0) - farm0.get("worker", 0.0),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pages", type=int, default=50)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--interval", type=float, default=2.0, help="the page's poll interval (s)")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="mltfarm-load-") as tmp:
        farm = FarmUp(Path(tmp), MLTFARM_PREVIEW_INTERVAL_SECONDS="2").start()
        try:
            render(farm, 0, args.interval)  # warm-up: numba caches, scene pickles
            rows = []
            for _ in range(args.rounds):
                for n in (0, args.pages):
                    r = render(farm, n, args.interval)
                    rows.append(r)
                    print(" ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}"
                                   for k, v in r.items()), flush=True)  # fmt: skip
        finally:
            farm.stop()
    t0 = [r["render_s"] for r in rows if r["pages"] == 0]
    tn = [r["render_s"] for r in rows if r["pages"] == args.pages]
    for n, ts in ((0, t0), (args.pages, tn)):
        runs = ", ".join(f"{t:.2f}" for t in ts)
        print(f"render time, {n} pages: {statistics.mean(ts):.2f} s (runs {runs})")
    for n in (0, args.pages):
        api = [r["api_cpu_s"] / r["render_s"] for r in rows if r["pages"] == n]
        print(f"API CPU with {n} pages: {statistics.mean(api):.3f} cores during the render")
    ratio = statistics.mean(tn) / statistics.mean(t0)
    print(f"ratio {args.pages}/0: {ratio:.3f}; cores {os.cpu_count()}; "
          f"load {os.getloadavg()[0]:.1f}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The REST endpoints the dashboard reads (in-process: TestClient, in-memory state store),
the page's static files and headers, and the standard error of b behind "b ± se"."""

from __future__ import annotations

import re
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
from mltfarm.api import ui
from mltfarm.api.main import create_app
from mltfarm.services.queue.memory import MemoryBackend
from mltfarm.services.settings import FarmSettings

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    from fastapi.testclient import TestClient

TOKEN = "t0ken"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
REPO = Path(__file__).resolve().parents[2]


@pytest.fixture
def farm(tmp_path):
    backend = MemoryBackend()
    app = create_app(FarmSettings(api_token=TOKEN, storage_dir=tmp_path / "store"), backend)
    with TestClient(app) as c:
        yield c, backend, app.state.storage


def submit(c, **kw) -> dict:
    body = {"scene": "cornell", "integrator": "pt", "spp": 16, "width": 32, "height": 24, **kw}
    r = c.post("/v1/jobs", json=body, headers=AUTH)
    assert r.status_code == 201, r.text
    return r.json()


def run_task(backend, job_id, kind, index, worker="w1", seconds=1.0, counts=None, extra=None):
    backend.enqueue(job_id, kind, [index], [1.0])
    t = backend.claim(worker, worker + "-c")
    assert not isinstance(t, str) and t.tid == f"{kind}{index}", t
    assert backend.complete(t, f"r/{t.tid}", counts or {}, seconds, extra) == "OK"
    return t


def test_conditional_gets_answer_304_until_the_state_changes(farm):
    c, backend, _ = farm
    j = submit(c)
    for path in ("/v1/jobs", f"/v1/jobs/{j['id']}", "/v1/workers"):
        r = c.get(path, headers=AUTH)
        etag = r.headers["etag"]
        assert r.status_code == 200 and etag.startswith('W/"')
        assert r.headers["cache-control"] == "no-cache"
        again = c.get(path, headers={**AUTH, "If-None-Match": etag})
        assert again.status_code == 304 and again.content == b""
        assert again.headers["etag"] == etag
        assert c.get(path, headers={**AUTH, "If-None-Match": '"other"'}).status_code == 200
        assert c.get(path, headers={"If-None-Match": etag}).status_code == 401  # auth first
    etag = c.get(f"/v1/jobs/{j['id']}", headers=AUTH).headers["etag"]
    c.post(f"/v1/jobs/{j['id']}/cancel", headers=AUTH)
    r = c.get(f"/v1/jobs/{j['id']}", headers={**AUTH, "If-None-Match": etag})
    assert r.status_code == 200 and r.json()["state"] == "canceled"


def test_the_etag_ignores_the_clock_driven_eta(farm):
    c, backend, _ = farm
    j = submit(c)
    backend.transition(j["id"], ("queued",), "rendering", {"started_at": time.time() - 100})
    backend.update_job(j["id"], {"cost_done": 0.5 * j["progress"]["tasks_total"]})
    a = c.get(f"/v1/jobs/{j['id']}", headers=AUTH)
    time.sleep(0.25)
    b = c.get(f"/v1/jobs/{j['id']}", headers=AUTH)
    assert a.json()["progress"]["eta_seconds"] != b.json()["progress"]["eta_seconds"]
    assert a.headers["etag"] == b.headers["etag"]
    assert (
        c.get(
            f"/v1/jobs/{j['id']}", headers={**AUTH, "If-None-Match": a.headers["etag"]}
        ).status_code
        == 304
    )


def test_tasks_and_history_follow_the_state_store(farm):
    c, backend, _ = farm
    j = submit(c, spp=512)
    n = j["progress"]["units_total"]
    assert n >= 2
    t0 = time.time() - 50
    backend.transition(j["id"], ("queued",), "rendering", {"started_at": t0})
    backend.enqueue(j["id"], "u", list(range(n)), [1.0] * n)
    t = backend.claim("w1", "w1-c")
    backend.complete(t, "r/u0", {"samples": 10.0}, 2.5)
    t1 = backend.claim("w2", "w2-c")
    backend.fail(t1, "boom <b>")

    r = c.get(f"/v1/jobs/{j['id']}/tasks", headers=AUTH)
    assert r.status_code == 200
    body = r.json()
    assert body["total"] == n and body["count"] == n
    by_id = {x["id"]: x for x in body["tasks"]}
    u0, u1 = by_id["u0"], by_id["u1"]
    assert (u0["kind"], u0["state"], u0["worker"], u0["attempts"], u0["seconds"]) == (
        "unit", "done", "w1", 1, 2.5)  # fmt: skip
    assert u0["finished_at"] == pytest.approx(u0["claimed_at"] + 2.5)
    assert (u1["state"], u1["failures"], u1["error"], u1["seconds"]) == (
        "queued",
        1,
        "boom <b>",
        None,
    )
    assert body["by_state"] == {"done": 1, "queued": n - 1}
    done = c.get(f"/v1/jobs/{j['id']}/tasks?state=done", headers=AUTH).json()
    assert [x["id"] for x in done["tasks"]] == ["u0"] and done["total"] == n
    page = c.get(f"/v1/jobs/{j['id']}/tasks?offset=1&limit=1", headers=AUTH).json()
    assert [x["id"] for x in page["tasks"]] == ["u1"]

    h = c.get(f"/v1/jobs/{j['id']}/history", headers=AUTH).json()
    assert h["started_at"] == t0
    assert [(p["units_done"], p["fraction"]) for p in h["points"]] == [(0, 0.0), (1, 1 / n)]
    assert h["points"][1]["t"] == pytest.approx(u0["finished_at"])

    etag = c.get(f"/v1/jobs/{j['id']}/tasks", headers=AUTH).headers["etag"]
    assert (
        c.get(f"/v1/jobs/{j['id']}/tasks", headers={**AUTH, "If-None-Match": etag}).status_code
        == 304
    )
    for bad in ("?state=DONE", "?limit=0", "?offset=-1"):
        assert c.get(f"/v1/jobs/{j['id']}/tasks{bad}", headers=AUTH).status_code == 422
    for path in ("tasks", "history", "metadata"):
        assert c.get(f"/v1/jobs/nope/{path}", headers=AUTH).status_code == 404
        assert c.get(f"/v1/jobs/{j['id']}/{path}").status_code == 401


def test_mlt_statistics_b_se_and_acceptance_per_mutation_kind(farm):
    c, backend, _ = farm
    j = submit(c, integrator="mlt", mpp=1, chains=8192, bootstrap=1000)
    backend.transition(j["id"], ("queued",), "bootstrapping", {"started_at": time.time() - 10})
    run_task(backend, j["id"], "n", 0, extra={"b": "0.25", "b_se": "0.0125"})
    counts = {"mutations": 1000.0, "accepted": 400.0, "seconds": 4.0, "rays": 2400.0,
              "bidir_proposed": 600.0, "bidir_accepted": 150.0, "bidir_failed": 60.0,
              "lens_proposed": 400.0, "lens_accepted": 250.0, "lens_failed": 0.0}  # fmt: skip
    run_task(backend, j["id"], "u", 0, counts=counts)
    st = c.get(f"/v1/jobs/{j['id']}", headers=AUTH).json()["stats"]
    assert (st["b"], st["b_se"]) == (0.25, 0.0125)
    assert st["acceptance"] == 0.4 and st["work_per_cpu_second"] == 250.0
    assert st["mutations"]["bidir"] == {"proposed": 600.0, "accepted": 150.0, "failed": 60.0,
                                        "acceptance": 0.25}  # fmt: skip
    assert st["mutations"]["lens"]["acceptance"] == 0.625
    assert set(st["mutations"]) == {"bidir", "lens"}
    assert st["work_per_second"] == pytest.approx(100.0, rel=0.1)
    assert st["large_step_acceptance"] is None and st["rays"] == 2400.0


def test_preview_answers_304_until_the_merger_writes_a_new_one(farm):
    c, backend, storage = farm
    j = submit(c)
    path = f"/v1/jobs/{j['id']}/preview.png"
    assert c.get(path, headers=AUTH).status_code == 404
    rel = storage.preview_rel(j["id"])
    storage.write_bytes(rel, b"\x89PNG first")
    backend.update_job(j["id"], {"preview_png": rel})
    r = c.get(path, headers=AUTH)
    assert r.status_code == 200 and r.content == b"\x89PNG first"
    assert c.get(path, headers={**AUTH, "If-None-Match": r.headers["etag"]}).status_code == 304
    time.sleep(0.01)
    storage.write_bytes(rel, b"\x89PNG second!")
    r2 = c.get(path, headers={**AUTH, "If-None-Match": r.headers["etag"]})
    assert r2.status_code == 200 and r2.content == b"\x89PNG second!"
    assert r2.headers["etag"] != r.headers["etag"]


def test_metadata_reads_the_final_exr_header(farm):
    from mltfarm.services.render.imageio import write_exr

    c, backend, storage = farm
    j = submit(c)
    assert c.get(f"/v1/jobs/{j['id']}/metadata", headers=AUTH).status_code == 409
    rel = storage.result_rel(j["id"], "exr")
    write_exr(storage.path(rel), np.ones((24, 32, 3), np.float32),
              {"integrator": "pt", "units": 8, "b": 0.5, "settings": {"spp": 16}})  # fmt: skip
    backend.update_job(j["id"], {"state": "done", "result_exr": rel, "finished_at": time.time()})
    r = c.get(f"/v1/jobs/{j['id']}/metadata", headers=AUTH)
    assert r.status_code == 200, r.text
    m = r.json()
    assert (m["width"], m["height"], m["channels"]) == (32, 24, ["R", "G", "B"])
    a = m["attributes"]
    assert a["mltfarm:integrator"] == "pt" and a["mltfarm:units"] == 8 and a["mltfarm:b"] == 0.5
    assert a["mltfarm:settings"] == {"spp": 16}


def test_scenes_lists_the_builtin_scenes(farm):
    c, _, _ = farm
    r = c.get("/v1/scenes", headers=AUTH)
    assert r.status_code == 200 and {"cornell", "door"} <= set(r.json()["scenes"])
    assert c.get("/v1/scenes").status_code == 401


def test_the_page_is_served_with_a_strict_csp_and_without_a_token(farm):
    c, _, _ = farm
    r = c.get("/", follow_redirects=False)
    assert r.status_code == 307 and r.headers["location"] == "/ui/"
    for path in ("/ui/", "/ui/app.css", "/ui/js/main.js"):
        r = c.get(path)
        assert r.status_code == 200, path
        assert r.headers["content-security-policy"] == ui.CSP
        assert r.headers["x-content-type-options"] == "nosniff"
        assert r.headers["x-frame-options"] == "DENY"
    assert "javascript" in c.get("/ui/js/main.js").headers["content-type"]
    assert c.get("/ui/../main.py").status_code == 404
    assert c.get("/openapi.json").json()["paths"].get("/") is None


def test_the_frontend_never_builds_html_from_strings():
    """No inline script or style (the CSP would block it), no innerHTML-like sinks."""
    html = (ui.STATIC / "index.html").read_text()
    assert re.findall(r"<script(?![^>]*\bsrc=)", html) == []
    assert not re.search(r"<style|\sstyle=|\son[a-z]+=", html)
    sinks = re.compile(
        r"innerHTML|outerHTML|insertAdjacentHTML|document\.write|eval\(|new Function"
    )
    for js in sorted((ui.STATIC / "js").glob("*.js")):
        text = js.read_text()
        assert not sinks.search(text), js.name
        assert 'setAttribute("style"' not in text and "localStorage" not in text, js.name


def test_the_package_build_ships_the_static_files(tmp_path):
    """setuptools' build_py (what a wheel is made of) copies every static file."""
    r = subprocess.run(
        [sys.executable, "-c", "from setuptools import setup; setup()", "-q", "build_py",
         "--build-lib", str(tmp_path)],
        capture_output=True, text=True, timeout=300, cwd=REPO,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr[-2000:]
    built = tmp_path / "mltfarm" / "api" / "ui" / "static"
    want = {p.relative_to(ui.STATIC) for p in ui.STATIC.rglob("*") if p.is_file()}
    assert want and want == {p.relative_to(built) for p in built.rglob("*") if p.is_file()}


@pytest.mark.parametrize("integrator", ["pssmlt", "mmlt"])
def test_b_se_matches_the_spread_of_b_over_seeds(integrator):
    """b_se (bootstrap spread plus the direct-emission grid's collapsed-strata variance)
    against the standard deviation of b over 12 seeds. b_se is an upper estimate (the
    samples are stratified; measured 1.35x for pssmlt, 1.6x for mmlt on 24 seeds), so:
    not below what the seeds show (s / sigma < 1.6 has P > 0.997 for 11 degrees of
    freedom), and not far above it (s / sigma > 0.4: P > 0.999)."""
    from mltfarm.services.render import kernel as k

    scene = k.load_job_scene("cornell")
    b, se = [], []
    for seed in range(12):
        job = {"integrator": integrator, "bootstrap": 4000, "seed": seed, "width": 32,
               "height": 24, "chains": 64, "mpp": 1}  # fmt: skip
        s = k.RenderSettings.from_dict(job)
        parts = [k.run_bootstrap(scene, s, a, z) for a, z in k.plan(scene, s).bootstrap_ranges]
        n = k.finish_bootstrap(scene, s, parts)
        b.append(n.b)
        se.append(n.b_se)
    spread, rms = float(np.std(b, ddof=1)), float(np.sqrt(np.mean(np.square(se))))
    assert max(se) / min(se) < 1.5  # the same job: about the same error each time
    assert 0.4 * rms / 1.6 <= spread <= 1.6 * rms, (spread, rms)


def test_preview_reads_are_whole_while_the_merger_replaces_the_file(farm):
    """The merger os.replace()s the preview while pages read it: each answer must be one
    whole version, its ETag that version's (found by the load test: a length mismatch)."""
    import threading

    c, backend, storage = farm
    j = submit(c)
    rel = storage.preview_rel(j["id"])
    versions = [bytes([i]) * (20_000 + 997 * i) for i in range(8)]
    storage.write_bytes(rel, versions[0])
    backend.update_job(j["id"], {"preview_png": rel})
    stop = threading.Event()

    def merger():
        i = 0
        while not stop.is_set():
            i += 1
            storage.write_bytes(rel, versions[i % len(versions)])

    th = threading.Thread(target=merger)
    th.start()
    try:
        seen: dict[str, bytes] = {}
        for _ in range(300):
            r = c.get(f"/v1/jobs/{j['id']}/preview.png", headers=AUTH)
            assert r.status_code == 200 and r.content in versions
            assert seen.setdefault(r.headers["etag"], r.content) == r.content
    finally:
        stop.set()
        th.join()
    assert len(set(seen.values())) > 1

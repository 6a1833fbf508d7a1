"""The dashboard in a real headless Chromium against a real ``mltfarm farm up``.

Each test drives the page as a user would and checks what it shows against the REST API.
Screenshots of the jobs, job and workers views go to $MLTFARM_SCREENSHOT_DIR (the README's
come from ``MLTFARM_SCREENSHOT_DIR=docs/dashboard pytest tests/browser``).
"""

from __future__ import annotations

import os
import re
import signal
import time

import numpy as np
import pytest

from .conftest import screenshot
from .farm import TOKEN

pytestmark = pytest.mark.browser
POLL = "?poll=500"  # the page's default is a calm 2 s; the tests watch closer
# 16 units of 1024 chains, 384 mutations per chain, so that the preview (merged at most
# every 0.5 s) changes several times while the page watches: the numpy chains took ~15 s
# for 64 mpp; the lane kernels finished that before the first preview (CI: "the preview
# changed 0 times"); 256 mpp took them 7 s on 2 quiet cores, 512 about 15 s.
SMALL = {"integrator": "mmlt", "width": 128, "height": 96, "mpp": 512, "chains": 16384,
         "bootstrap": 20000}  # fmt: skip
XSS = "<img src=x onerror=window.__xss=1>"


def wait_until(cond, timeout: float, what: str, poll: float = 0.2):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = cond()
        if v:
            return v
        time.sleep(poll)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def test_token_is_asked_once_kept_per_tab_and_a_wrong_one_is_explained(new_page, farm):
    page = new_page(signed_in=False)
    sent: list[tuple[str, str | None]] = []
    page.on("request", lambda r: sent.append((r.url, r.headers.get("authorization"))))
    page.goto(farm.api + "/")
    assert page.url.endswith("/ui/")
    dialog = page.locator("#token-dialog")
    dialog.wait_for(state="visible")
    page.fill("#token-input", "not-the-token")
    page.click("#token-form button[type=submit]")
    err = page.locator("#token-error")
    err.filter(has_text="rejected the token").wait_for()
    assert "401" in err.inner_text() and "wrong bearer token" in err.inner_text()
    assert dialog.is_visible()

    page.fill("#token-input", TOKEN)
    page.click("#token-form button[type=submit]")
    dialog.wait_for(state="hidden")
    page.locator("#view h1", has_text="Jobs").wait_for()
    assert page.evaluate("sessionStorage.getItem('mltfarm.token')") == TOKEN
    assert page.evaluate("localStorage.length") == 0 and page.context.cookies() == []

    page.reload()  # the same tab: no second prompt
    page.locator("#view h1", has_text="Jobs").wait_for()
    assert not dialog.is_visible()
    api_calls = [(u, a) for u, a in sent if "/v1/" in u]
    assert api_calls and all(TOKEN not in u and "not-the-token" not in u for u, _ in sent)
    assert {a for _, a in api_calls} <= {f"Bearer {TOKEN}", "Bearer not-the-token"}
    assert sum(a == f"Bearer {TOKEN}" for _, a in api_calls) >= 2

    csp = farm.get("/ui/").headers["content-security-policy"]
    assert "script-src 'self'" in csp and "unsafe-inline" not in csp


def test_submit_watch_the_preview_and_download_the_exr(new_page, farm, tmp_path):
    import OpenImageIO as oiio

    page = new_page()
    page.goto(farm.api + "/ui/" + POLL + "#/submit")
    page.locator("#f-scene option[value=cornell]").wait_for(state="attached")
    page.select_option("#f-scene", "cornell")
    page.select_option("#f-integrator", SMALL["integrator"])
    for k in ("width", "height", "mpp", "chains", "bootstrap"):
        page.fill(f"#f-{k}", str(SMALL[k]))
    page.click("#submit-job")
    page.wait_for_url(re.compile(r"#/job/"))
    job_id = page.url.rsplit("/", 1)[1]
    job = farm.get(f"/v1/jobs/{job_id}").json()
    assert job["settings"]["integrator"] == "mmlt" and (job["width"], job["height"]) == (128, 96)

    etags: list[str] = []
    bar = page.locator("#job-summary [role=progressbar]")

    def finished() -> bool:
        e = page.get_attribute("#preview", "data-etag")
        if e and e not in etags:
            etags.append(e)
        return bar.count() == 1 and bar.get_attribute("aria-valuenow") == "100"

    wait_until(finished, 240, "the progress bar to reach 100 %", poll=0.1)
    assert farm.get(f"/v1/jobs/{job_id}").json()["state"] == "done"
    assert bar.inner_text().strip() == "100 %"
    page.locator("#job-metadata").wait_for()
    final = farm.get(f"/v1/jobs/{job_id}/preview.png").headers["etag"]  # the result PNG's
    wait_until(lambda: finished() and etags[-1] == final, 10, "the final image as preview")
    assert len(etags) >= 3, f"the preview changed {len(etags) - 1} times: {etags}"

    # what the page shows is what the API says
    job = farm.get(f"/v1/jobs/{job_id}").json()
    st = job["stats"]
    assert st["b"] > 0 and st["b_se"] > 0 and 0 < st["acceptance"] < 1
    assert "±" in page.inner_text("#stat-b")
    assert page.inner_text("#stat-acceptance") == f"{100 * st['acceptance']:.1f} %"
    tasks = farm.get(f"/v1/jobs/{job_id}/tasks").json()
    rows = page.locator("#tasks-table tbody tr")
    wait_until(lambda: rows.count() == tasks["total"], 10, "every task in the table")
    assert set(
        page.eval_on_selector_all("#tasks-table tbody tr", "r => r.map(x => x.dataset.state)")
    ) == {"done"}
    assert all(
        page.eval_on_selector_all("#tasks-table .worker", "c => c.map(x => x.textContent !== '–')")
    )
    assert int(page.get_attribute("#progress-chart", "data-points")) >= tasks["total"]
    m = job["merge"]  # the merger's own counts (issue 15), shown as they are
    want = f"{m['units_folded']} units, {m['folded_twice']} twice, {m['lost']} lost"
    assert page.inner_text("#merge-counts") == want and m["folded_twice"] == m["lost"] == 0
    meta = page.inner_text("#metadata-table")
    assert "mltfarm:integrator" in meta and "mmlt" in meta

    # the canvas holds the final PNG's pixels at EV 0, and the exposure is applied here
    png = tmp_path / "final.png"
    png.write_bytes(farm.get(f"/v1/jobs/{job_id}/result.png").content)
    want = oiio.ImageInput.open(str(png)).read_image("uint8")[:, :, :3]
    shown = canvas_rgb(page)
    assert shown.shape == want.shape and np.array_equal(shown, want)
    page.fill("#exposure", "1")
    page.dispatch_event("#exposure", "input")
    assert np.array_equal(canvas_rgb(page), expose(want, 1.0))
    page.select_option("#transfer", "gamma")
    page.fill("#gamma", "1")
    page.dispatch_event("#gamma", "input")
    assert np.array_equal(canvas_rgb(page), expose(want, 1.0, gamma=1.0))
    page.click(".preview-panel button:has-text('Reset')")
    assert np.array_equal(canvas_rgb(page), want)

    with page.expect_download() as dl:
        page.click("#download-exr")
    exr = tmp_path / "download.exr"
    dl.value.save_as(exr)
    assert dl.value.suggested_filename == f"{job_id}.exr"
    assert exr.read_bytes() == farm.get(f"/v1/jobs/{job_id}/result.exr").content
    inp = oiio.ImageInput.open(str(exr))
    spec = inp.spec()
    img = inp.read_image("float")
    inp.close()
    assert (spec.width, spec.height, spec.nchannels) == (128, 96, 3)
    assert np.isfinite(img).all() and img.mean() > 0
    assert spec.getattribute("mltfarm:integrator") == "mmlt"
    screenshot(page, "job", tmp_path)


def canvas_rgb(page) -> np.ndarray:
    w, h, data = page.evaluate(
        """() => { const c = document.getElementById('preview');
                   const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
                   return [c.width, c.height, Array.from(d)]; }"""
    )
    return np.asarray(data, dtype=np.uint8).reshape(h, w, 4)[:, :, :3]


def expose(srgb8: np.ndarray, ev: float, gamma: float | None = None) -> np.ndarray:
    """The page's display transform, written independently in numpy."""
    c = srgb8.astype(np.float64) / 255
    lin = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    x = np.minimum(lin * 2.0**ev, 1.0)
    if gamma is None:
        enc = np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)
    else:
        enc = x ** (1 / gamma)
    return np.floor(enc * 255 + 0.5).astype(np.uint8)


def test_cancel_a_job_from_its_row_after_confirming(new_page, farm, tmp_path):
    # 8 units of ~10 s on two slots: long enough to cancel, short enough to show progress
    long = farm.submit(scene="cornell", integrator="pt", spp=512, width=128, height=96)
    page = new_page()
    page.goto(farm.api + "/ui/" + POLL + "#/jobs")
    row = page.locator(f"#jobs-table tr[data-id='{long['id']}']")
    row.wait_for()
    wait_until(
        lambda: farm.get(f"/v1/jobs/{long['id']}").json()["progress"]["units_done"] >= 1,
        120, "a unit of the long job",
    )  # fmt: skip
    wait_until(lambda: row.get_attribute("data-state") == "rendering", 10, "the row to render")
    row.locator("button.cancel").click()
    page.locator("#confirm-dialog").wait_for(state="visible")
    assert long["id"] in page.inner_text("#confirm-text")
    page.click("#confirm-no")  # keep it running
    page.locator("#confirm-dialog").wait_for(state="hidden")
    time.sleep(1.0)
    assert farm.get(f"/v1/jobs/{long['id']}").json()["state"] == "rendering"
    screenshot(page, "jobs", tmp_path)

    row.locator("button.cancel").click()
    page.click("#confirm-yes")
    wait_until(lambda: row.get_attribute("data-state") == "canceled", 20, "the row to cancel")
    assert row.locator(".badge").inner_text() == "canceled"
    assert row.locator("button.cancel").count() == 0
    assert farm.get(f"/v1/jobs/{long['id']}").json()["state"] == "canceled"
    page.select_option("#state-filter", "canceled")
    page.wait_for_url(re.compile(r"state=canceled"))
    page.locator(f"#jobs-table tr[data-id='{long['id']}']").wait_for()
    assert set(
        page.eval_on_selector_all("#jobs-table tbody tr", "r => r.map(x => x.dataset.state)")
    ) == {"canceled"}


def test_an_invalid_upload_shows_the_apis_message_escaped(new_page, farm, tmp_path):
    bad = tmp_path / "bad.xml"
    bad.write_text(
        '<scene version="3.0.0"><shape type="&lt;img src=x onerror=window.__xss=1&gt;"/></scene>'
    )
    r = farm.post("/v1/jobs", files={"scene": ("bad.xml", bad.read_bytes())}, data={"job": "{}"})
    assert r.status_code == 422
    detail = r.json()["detail"]
    assert XSS in detail  # the API echoes the markup; the page must show it as text

    page = new_page()
    page.goto(farm.api + "/ui/#/submit")
    page.check("#src-upload")
    page.set_input_files("#f-upload", str(bad))
    page.click("#submit-job")
    err = page.locator("#err-upload")
    err.filter(has_text="invalid scene").wait_for()
    assert err.inner_text() == detail
    assert err.evaluate("e => e.children.length") == 0
    assert page.evaluate("window.__xss") is None
    assert "#/submit" in page.url  # no navigation, no blank page

    # a scene whose name is markup: listed as text, nothing injected
    scene = {"name": XSS, "materials": {"w": {"type": "diffuse"}},
             "shapes": [{"type": "rectangle", "material": "w"},
                        {"type": "rectangle", "material": "w", "emission": [1, 1, 1]}]}  # fmt: skip
    j = farm.submit(scene=scene, spp=1, width=8, height=6)
    page.goto(farm.api + "/ui/#/jobs")
    cell = page.locator(f"#jobs-table tr[data-id='{j['id']}'] td.scene")
    cell.wait_for()
    assert cell.inner_text() == XSS and cell.evaluate("e => e.children.length") == 0
    page.goto(farm.api + f"/ui/#/job/{j['id']}")
    page.locator("#view h1 .scene", has_text="img").wait_for()
    assert page.evaluate("window.__xss") is None
    assert page.locator("#view img").count() == 0


def test_a_sigkilled_worker_shows_as_lost(new_page, farm, tmp_path):
    p = farm.start_worker("doomed")

    def mine():
        ws = [w for w in farm.get("/v1/workers").json() if f"-{p.pid}-" in w["id"]]
        return ws[0] if ws else None

    w = wait_until(mine, 60, "the new worker to heartbeat")
    page = new_page()
    page.goto(farm.api + "/ui/" + POLL + "#/workers")
    row = page.locator(f"#workers-table tr[data-id='{w['id']}']")
    row.wait_for()
    assert row.get_attribute("data-state") in ("idle", "busy")
    os.killpg(p.pid, signal.SIGKILL)  # the agent and its slots, as the OOM killer would
    p.wait(10)
    wait_until(lambda: row.get_attribute("data-state") == "lost", 40, "the worker to be lost")
    assert row.locator(".badge").inner_text() == "lost"
    assert "lost" in (row.get_attribute("class") or "")
    assert "1 lost" in page.inner_text("#worker-count")
    assert mine()["state"] == "lost"
    screenshot(page, "workers", tmp_path)


def test_farm_components_show_where_the_api_reports_them(new_page, farm):
    """GET /v1/components (supervised processes, issue 15) is shown when the API has it;
    here the page gets an answer in that shape from the test, and a degraded /healthz."""
    comps = [
        {"name": "worker", "supervisor": "farm-up-1", "instance": None, "host": "h1",
         "state": "crash-looping", "pid": 4242, "restarts": 7, "restarts_last_window": 5,
         "window_seconds": 60, "last_exit": "killed by SIGKILL", "last_exit_at": time.time() - 3,
         "updated_at": time.time()},
        {"name": "merger", "supervisor": "farm-up-1", "instance": None, "host": "h1",
         "state": "running", "pid": 4243, "restarts": 0, "restarts_last_window": 0,
         "window_seconds": 60, "last_exit": None, "last_exit_at": None,
         "updated_at": time.time()},
    ]  # fmt: skip
    page = new_page()
    page.route("**/v1/components", lambda r: r.fulfill(json=comps))
    health = {"status": "degraded", "redis": True, "crash_looping": ["farm-up-1/worker"]}
    page.route("**/healthz", lambda r: r.fulfill(json=health))
    page.goto(farm.api + "/ui/#/workers")
    row = page.locator("#components-table tr[data-id='farm-up-1 / worker']")
    row.wait_for()
    assert row.get_attribute("data-state") == "crash-looping"
    assert "7 (5 recently)" in row.inner_text() and "killed by SIGKILL" in row.inner_text()
    page.locator("#health", has_text="crash-looping").wait_for()
    assert "farm-up-1/worker crash-looping" in page.inner_text("#health")


def test_an_auto_job_shows_what_it_chose_and_why(new_page, farm):
    """The job view's Auto panel: the chosen integrator first, the candidates ranked by
    their estimated relMSE as the API reports them, and what the analysis pruned."""
    job = farm.submit(scene="cornell", integrator="auto", spp=2, width=32, height=24)
    done = farm.wait_job(job["id"], {"done", "failed"}, timeout=180)
    assert done["state"] == "done", done
    auto = done["auto"]
    page = new_page()
    page.goto(farm.api + "/ui/" + POLL + f"#/job/{job['id']}")
    panel = page.locator("#job-auto")
    panel.wait_for(state="visible")
    assert page.inner_text("#auto-chosen") == f"Chose {auto['chosen']}"
    names = page.eval_on_selector_all("#auto-table tbody tr td:first-child",
                                      "r => r.map(x => x.textContent)")  # fmt: skip
    ranked = sorted(auto["candidates"], key=lambda n: auto["candidates"][n]["rel_mse"])
    assert names == ranked and names[0] == auto["chosen"] == done["settings"]["integrator"]
    pruned = page.inner_text("#auto-pruned")
    assert all(k in pruned for k in auto["pruned"])  # cornell: no mirror or glass
    assert "mlt:caustic" in auto["pruned"] and "auto" not in page.inner_text("#settings-table")

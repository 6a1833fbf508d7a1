"""The mltfarm command line: render, bad input, convert, bench hook, farm up."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import httpx
import pytest

from .conftest import free_port


def mltfarm(*args, timeout=180, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "mltfarm.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        **kw,
    )


def test_render_writes_exr_png_and_a_summary(tmp_path):
    out = tmp_path / "c.exr"
    r = mltfarm(
        "render",
        "cornell",
        "--spp",
        "2",
        "--width",
        "24",
        "--height",
        "16",
        "--workers",
        "1",
        "-o",
        str(out),
    )
    assert r.returncode == 0, r.stderr
    assert out.exists() and out.with_suffix(".png").exists()
    line = r.stdout.strip().splitlines()[-1]
    assert "samples/s" in line and "rays/s" in line and "Embree" in line


def test_default_output_is_out_scene_exr(tmp_path):
    r = mltfarm(
        "render",
        "cornell",
        "--spp",
        "1",
        "--width",
        "8",
        "--height",
        "6",
        "--workers",
        "1",
        cwd=tmp_path,
    )
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "out" / "cornell.exr").exists()


@pytest.mark.parametrize(
    "args,word",
    [
        (["render", "nosuchscene"], "nosuchscene"),
        (["render", "cornell", "--integrator", "magic"], "invalid choice"),
        (["render", "cornell", "--spp", "0"], "spp"),
        (["render", "cornell", "--width", "99999", "--height", "10"], "width"),
        (["render", "cornell", "--width", "5000", "--height", "5000"], "resolution"),
        (["render", "cornell", "-o", "x.png"], ".exr"),
        (["render", "missing.json"], "missing.json"),
        (["render", "cornell", "--spp", "two"], "invalid int"),
        (["convert", "cornell", "x.txt"], ".xml"),
        (["submit", "cornell"], "--api"),
        (["frobnicate"], "invalid choice"),
    ],
)
def test_bad_input_is_one_line_and_nonzero(tmp_path, args, word):
    r = mltfarm(*args, cwd=tmp_path, timeout=60)
    assert r.returncode != 0
    lines = [x for x in r.stderr.strip().splitlines() if x.strip()]
    assert len(lines) == 1, r.stderr
    assert word in lines[0] and "Traceback" not in r.stderr


def test_convert(tmp_path):
    out = tmp_path / "cornell.xml"
    r = mltfarm("convert", "cornell", str(out), timeout=60)
    assert r.returncode == 0, r.stderr
    assert out.read_text().lstrip().startswith("<")


def test_bench_hook_is_lazy(tmp_path):
    r = mltfarm("bench", "--help", timeout=60)
    if r.returncode != 0:
        assert "benchmarks" in r.stderr or "bench" in r.stderr


@pytest.mark.redis
def test_farm_up_serves_the_api_and_stops_cleanly(tmp_path):
    port = free_port()
    env = {**os.environ, "MLTFARM_API_TOKEN": "up-token"}
    p = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "mltfarm.cli",
            "farm",
            "up",
            "--workers",
            "1",
            "--port",
            str(port),
            "--data",
            str(tmp_path / "data"),
        ],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    try:
        first = p.stdout.readline()
        assert f"http://127.0.0.1:{port}" in first
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            try:
                if httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.2)
        h = {"Authorization": "Bearer up-token"}
        r = httpx.post(
            f"http://127.0.0.1:{port}/v1/jobs",
            headers=h,
            timeout=60,
            json={"scene": "cornell", "spp": 1, "width": 8, "height": 6},
        )
        assert r.status_code == 201, r.text
        jid = r.json()["id"]
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            st = httpx.get(f"http://127.0.0.1:{port}/v1/jobs/{jid}", headers=h).json()["state"]
            if st == "done":
                break
            time.sleep(0.3)
        assert st == "done"
    finally:
        os.killpg(p.pid, signal.SIGTERM)
        p.wait(60)
    assert p.returncode == 0

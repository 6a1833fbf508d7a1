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


# What a command that renders nothing must not load: numba (seconds of import and JIT),
# the renderer and Embree. Laziness is what keeps `mltfarm --help`, the API and the
# scheduler quick to start and free of the render stack's native libraries.
HEAVY = ("numba", "llvmlite", "embreex", "mltfarm.services.render")

_LOADED = """
import json, sys
from mltfarm.cli import main
try:
    main(json.loads(sys.argv[1]))
except SystemExit:
    pass
if len(sys.argv) > 3:  # the API process: build the app and answer a health probe
    from fastapi.testclient import TestClient
    from mltfarm.api.main import create_app
    from mltfarm.services.queue.memory import MemoryBackend
    from mltfarm.services.settings import FarmSettings
    fs = FarmSettings(storage_dir=sys.argv[2], api_token="t")
    with TestClient(create_app(fs, MemoryBackend())) as c:
        print("health", c.get("/healthz").status_code, file=sys.stderr)
heavy = tuple(json.loads(sys.argv[-1]))
print(json.dumps(sorted(m for m in sys.modules if m.split(".")[0] in heavy
                        or m.startswith(heavy[-1]))))
"""


def _heavy_modules(argv: list[str], api_dir=None) -> tuple[list[str], str]:
    """The HEAVY modules a fresh interpreter holds after `mltfarm <argv>` (and, with
    api_dir, after building the API app and answering /healthz)."""
    import json

    api = [str(api_dir)] if api_dir else []
    args = [sys.executable, "-c", _LOADED, json.dumps(argv), *api, json.dumps(HEAVY)]
    r = subprocess.run(args, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1]), r.stdout + r.stderr


@pytest.mark.parametrize(
    "argv",
    [
        ["--help"],
        ["render", "--help"],
        ["submit", "--help"],
        ["farm", "up", "--help"],
        ["bench", "--help"],
        ["worker", "--help"],
    ],
)
def test_commands_that_render_nothing_do_not_load_the_renderer(argv):
    loaded, err = _heavy_modules(argv)
    assert "usage" in err.lower(), err  # the command ran and printed its help
    assert loaded == [], f"mltfarm {' '.join(argv)} imported {loaded}"


def test_the_api_process_does_not_load_the_renderer(tmp_path):
    loaded, err = _heavy_modules(["--help"], api_dir=tmp_path)
    assert "health 200" in err, err
    assert loaded == [], f"the API app imported {loaded}"


def test_the_laziness_probe_sees_the_renderer_when_it_is_loaded(tmp_path):
    """The probe above can fail: `mltfarm convert` loads the scene compiler (the
    renderer package), and the probe must report it."""
    loaded, _ = _heavy_modules(["convert", "cornell", str(tmp_path / "c.xml")])
    assert any(m.startswith("mltfarm.services.render") for m in loaded), loaded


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

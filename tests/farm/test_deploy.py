"""deploy/compose.yaml is valid, and docs/openapi.json is the spec the API serves."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import warnings
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
COMPOSE = REPO / "deploy" / "compose.yaml"
ENV = REPO / "deploy" / ".env.example"


def test_compose_config_validates(tmp_path):
    exe = shutil.which("docker-compose")
    if exe is None:
        pytest.skip("docker-compose (Debian's v1) is not installed; test_compose_structure ran")
    r = subprocess.run(
        [exe, "-f", str(COMPOSE), "--env-file", str(ENV), "config"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
    assert "appendonly" in r.stdout and "requirepass" in r.stdout
    empty = tmp_path / "empty.env"
    empty.write_text("")
    env = {k: v for k, v in os.environ.items() if k not in ("REDIS_PASSWORD", "MLTFARM_API_TOKEN")}
    bad = subprocess.run(
        [exe, "-f", str(COMPOSE), "--env-file", str(empty), "config"],
        capture_output=True,
        text=True,
        timeout=60,
        env=env,
    )
    assert bad.returncode != 0 and "REDIS_PASSWORD" in bad.stderr


def test_compose_structure():
    yaml = pytest.importorskip("yaml")
    doc = yaml.safe_load(COMPOSE.read_text())
    svc = doc["services"]
    assert {"redis", "api", "scheduler", "merger", "worker"} <= set(svc)
    redis_cmd = " ".join(svc["redis"]["command"])
    assert "--appendonly yes" in redis_cmd and "--requirepass" in redis_cmd
    assert "replicas" in svc["worker"]["deploy"]
    for name in ("redis", "api", "scheduler", "merger", "worker"):
        assert svc[name]["restart"] == "unless-stopped", name
    for name in ("api", "scheduler", "merger", "worker"):
        s = svc[name]
        assert any(str(v).startswith("results:/data") for v in s["volumes"]), name
        assert "MLTFARM_REDIS_URL" in s["environment"]
        assert s["depends_on"]["redis"]["condition"] == "service_healthy"
    assert "MLTFARM_API_TOKEN" in svc["api"]["environment"]
    assert set(doc["volumes"]) == {"results", "redis-data"}
    env = dict(
        line.split("=", 1)
        for line in ENV.read_text().splitlines()
        if line and not line.startswith("#")
    )
    assert {"REDIS_PASSWORD", "MLTFARM_API_TOKEN"} <= set(env)
    assert (REPO / "deploy" / "Dockerfile").read_text().count("ENTRYPOINT") == 1


def served_spec() -> dict:
    from mltfarm.api.main import create_app
    from mltfarm.services.queue.memory import MemoryBackend
    from mltfarm.services.settings import FarmSettings

    app = create_app(
        FarmSettings(api_token="x", storage_dir="/tmp/mltfarm-openapi"), MemoryBackend()
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from fastapi.testclient import TestClient
    with TestClient(app) as c:
        return c.get("/openapi.json").json()


def test_checked_in_openapi_matches_the_served_spec():
    checked_in = json.loads((REPO / "docs" / "openapi.json").read_text())
    assert checked_in == served_spec(), (
        "docs/openapi.json is stale: regenerate it with "
        "python -m tests.farm.test_deploy > docs/openapi.json"
    )


if __name__ == "__main__":
    print(json.dumps(served_spec(), indent=2, sort_keys=True))

"""The REST API in-process (TestClient, in-memory state store, the real scene loader)."""

from __future__ import annotations

import io
import json
import tarfile
import warnings
import zipfile

import pytest
from mltfarm.api.main import create_app
from mltfarm.services.queue.memory import MemoryBackend
from mltfarm.services.settings import FarmSettings

with warnings.catch_warnings():  # starlette's note about httpx2
    warnings.simplefilter("ignore")
    from fastapi.testclient import TestClient

TOKEN = "test-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
TRI_OBJ = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"


def scene(shapes=None, **kw):
    return {
        "materials": {"w": {"type": "diffuse"}},
        "shapes": shapes
        or [
            {"type": "rectangle", "material": "w"},
            {"type": "rectangle", "material": "w", "emission": [1, 1, 1]},
        ],
        **kw,
    }


@pytest.fixture
def client(tmp_path):
    fs = FarmSettings(
        api_token=TOKEN,
        storage_dir=tmp_path / "store",
        max_upload_bytes=2 << 20,
        max_bundle_uncompressed=1 << 20,
        max_bundle_members=20,
        max_width=1024,
        max_height=1024,
        max_mutations=1e9,
    )
    app = create_app(fs, MemoryBackend())
    with TestClient(app) as c:
        yield c


def zip_bytes(members: dict[str, bytes], symlinks: dict[str, str] | None = None) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in members.items():
            zf.writestr(name, data)
        for name, target in (symlinks or {}).items():
            info = zipfile.ZipInfo(name)
            info.external_attr = 0o120777 << 16
            zf.writestr(info, target)
    return buf.getvalue()


def tar_bytes(members: dict[str, bytes], links: dict[str, tuple[bytes, str]] | None = None):
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tf:
        for name, data in members.items():
            ti = tarfile.TarInfo(name)
            ti.size = len(data)
            tf.addfile(ti, io.BytesIO(data))
        for name, (kind, target) in (links or {}).items():
            ti = tarfile.TarInfo(name)
            ti.type, ti.linkname = kind, target
            tf.addfile(ti)
    return buf.getvalue()


def post_bundle(client, data: bytes, job=None, scene_file=None, name="b.zip"):
    form = {"job": json.dumps(job or {"spp": 1, "width": 8, "height": 6})}
    if scene_file:
        form["scene_file"] = scene_file
    return client.post("/v1/jobs", data=form, files={"bundle": (name, data)}, headers=AUTH)


# -- auth --------------------------------------------------------------------------------------
def test_auth(client):
    assert client.get("/healthz").status_code == 200
    for path in ("/v1/jobs", "/v1/workers", "/metrics"):
        assert client.get(path).status_code == 401
        assert client.get(path, headers={"Authorization": "Bearer nope"}).status_code == 401
        assert client.get(path, headers=AUTH).status_code == 200
    r = client.post("/v1/jobs", json={"scene": "cornell"})
    assert r.status_code == 401 and r.json()["detail"]


def test_api_refuses_to_start_without_a_token(tmp_path):
    with pytest.raises(RuntimeError, match="MLTFARM_API_TOKEN"):
        create_app(FarmSettings(api_token=None, storage_dir=tmp_path), MemoryBackend())


# -- good submissions ---------------------------------------------------------------------------
def test_submit_builtin_and_lifecycle(client):
    r = client.post(
        "/v1/jobs",
        json={"scene": "cornell", "spp": 2, "width": 16, "height": 12, "priority": 7},
        headers=AUTH,
    )
    assert r.status_code == 201, r.text
    job = r.json()
    assert job["state"] == "queued" and job["priority"] == 7 and job["width"] == 16
    jid = job["id"]
    assert client.get(f"/v1/jobs/{jid}", headers=AUTH).json()["id"] == jid
    assert [j["id"] for j in client.get("/v1/jobs", headers=AUTH).json()["jobs"]] == [jid]
    assert client.get(f"/v1/jobs/{jid}/result.exr", headers=AUTH).status_code == 409
    assert client.get(f"/v1/jobs/{jid}/preview.png", headers=AUTH).status_code == 404
    r = client.post(f"/v1/jobs/{jid}/cancel", headers=AUTH)
    assert r.status_code == 200 and r.json()["state"] == "canceled"
    assert client.delete(f"/v1/jobs/{jid}", headers=AUTH).status_code == 204
    assert client.get(f"/v1/jobs/{jid}", headers=AUTH).status_code == 404
    assert client.delete(f"/v1/jobs/{jid}", headers=AUTH).status_code == 404


def test_submit_inline_scene_file_and_bundles(client, tmp_path):
    r = client.post("/v1/jobs", json={"scene": scene(), "spp": 1}, headers=AUTH)
    assert r.status_code == 201, r.text
    r = client.post(
        "/v1/jobs",
        data={"job": json.dumps({"spp": 1})},
        files={"scene": ("s.json", json.dumps(scene()).encode())},
        headers=AUTH,
    )
    assert r.status_code == 201, r.text
    meshy = scene(
        [
            {"type": "file", "material": "w", "filename": "meshes/tri.obj"},
            {"type": "rectangle", "material": "w", "emission": [1, 1, 1]},
        ]
    )
    z = zip_bytes({"scene.json": json.dumps(meshy).encode(), "meshes/tri.obj": TRI_OBJ})
    assert post_bundle(client, z).status_code == 201
    t = tar_bytes({"scene.json": json.dumps(meshy).encode(), "meshes/tri.obj": TRI_OBJ})
    assert post_bundle(client, t, name="b.tar.gz").status_code == 201
    # a Mitsuba XML bundle (exported from a built-in scene)
    from mltfarm.services.render.scene.loader import load_scene
    from mltfarm.services.render.scene.mitsuba_export import export_mitsuba_xml

    desc, base = load_scene("cornell")
    out = tmp_path / "x" / "cornell.xml"
    out.parent.mkdir()
    export_mitsuba_xml(desc, out, base)
    members = {
        p.relative_to(out.parent).as_posix(): p.read_bytes()
        for p in out.parent.rglob("*")
        if p.is_file()
    }
    r = post_bundle(client, zip_bytes(members), scene_file="cornell.xml")
    assert r.status_code == 201, r.text


# -- bad input: every case gets a 4xx and a message ------------------------------------------------
BAD_JSON = [
    ({"scene": "cornell", "integrator": "metropolis"}, 422, "integrator"),
    ({"scene": "cornell", "width": 5000, "height": 10}, 422, "resolution"),
    ({"scene": "cornell", "width": 100000, "height": 100000}, 422, "width"),
    ({"scene": "cornell", "width": 64}, 422, "both width and height"),
    ({"scene": "cornell", "integrator": "pssmlt", "mpp": 1e6}, 422, "mutations"),
    ({"scene": "cornell", "integrator": "pssmlt", "mpp": -1}, 422, "mpp"),
    ({"scene": "cornell", "spp": 0}, 422, "spp"),
    ({"scene": "cornell", "priority": 12}, 422, "priority"),
    ({"scene": "cornell", "bogus": 1}, 422, "bogus"),
    ({"scene": "nosuchscene"}, 422, "unknown built-in"),
    ({"scene": "../../etc/passwd"}, 422, "unknown built-in"),
    ({"scene": scene(film={"width": 100000, "height": 2})}, 422, "invalid scene"),
    (
        {"scene": scene([{"type": "file", "material": "w", "filename": "nope.obj"}])},
        422,
        "nope.obj",
    ),
    ({"scene": {"materials": {}}}, 422, "invalid scene"),
    ({}, 422, "scene"),
    ([1, 2], 422, "object"),
]


@pytest.mark.parametrize("body,status,word", BAD_JSON)
def test_bad_json_submissions(client, body, status, word):
    r = client.post(
        "/v1/jobs", content=json.dumps(body), headers={**AUTH, "content-type": "application/json"}
    )
    assert r.status_code == status, r.text
    assert word.lower() in r.json()["detail"].lower()


def test_malformed_json_and_content_types(client):
    h = {**AUTH, "content-type": "application/json"}
    r = client.post("/v1/jobs", content=b'{"scene": "cornell",', headers=h)
    assert r.status_code == 400 and "malformed JSON" in r.json()["detail"]
    r = client.post("/v1/jobs", content=b"\xff\xfe", headers=h)
    assert r.status_code == 400
    r = client.post(
        "/v1/jobs", content=b"scene=cornell", headers={**AUTH, "content-type": "text/plain"}
    )
    assert r.status_code == 415
    r = client.post(
        "/v1/jobs", data={"job": "{nope"}, files={"scene": ("s.json", b"{}")}, headers=AUTH
    )
    assert r.status_code == 400 and "job" in r.json()["detail"]
    r = client.post(
        "/v1/jobs", data={"job": "{}"}, files={"scene": ("s.json", b"{not json")}, headers=AUTH
    )
    assert r.status_code == 422
    r = client.post(
        "/v1/jobs", data={"job": "{}"}, files={"scene": ("s.obj", TRI_OBJ)}, headers=AUTH
    )
    assert r.status_code == 415


def test_deeply_nested_json(client):
    h = {**AUTH, "content-type": "application/json"}
    r = client.post("/v1/jobs", content=b"[" * 100_000, headers=h)
    assert r.status_code == 400
    deep = '{"scene": ' + '{"a": ' * 3000 + "1" + "}" * 3000 + "}"
    r = client.post("/v1/jobs", content=deep.encode(), headers=h)
    assert 400 <= r.status_code < 500


def test_nan_in_vertices(client):
    body = (
        '{"scene": {"materials": {"w": {"type": "diffuse"}}, "shapes": [{"type": "mesh",'
        ' "material": "w", "vertices": [[0,0,0],[1,0,0],[0,NaN,0]], "indices": [[0,1,2]]}]}}'
    )
    r = client.post("/v1/jobs", content=body, headers={**AUTH, "content-type": "application/json"})
    assert r.status_code == 422 and "finite" in r.json()["detail"]
    meshy = scene([{"type": "file", "material": "w", "filename": "tri.obj"}])
    z = zip_bytes(
        {
            "scene.json": json.dumps(meshy).encode(),
            "tri.obj": b"v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n",
        }
    )
    r = post_bundle(client, z)
    assert r.status_code == 422 and "nan" in r.json()["detail"].lower()


def test_missing_mesh_in_bundle(client):
    meshy = scene([{"type": "file", "material": "w", "filename": "meshes/gone.obj"}])
    r = post_bundle(client, zip_bytes({"scene.json": json.dumps(meshy).encode()}))
    assert r.status_code == 422 and "gone.obj" in r.json()["detail"]


def test_oversized_upload(client):
    r = post_bundle(client, b"\0" * (3 << 20))
    assert r.status_code == 413 and "larger than" in r.json()["detail"]


def test_zip_bomb_and_member_count(client):
    bomb = zip_bytes({"scene.json": json.dumps(scene()).encode(), "zeros.bin": b"\0" * (4 << 20)})
    assert len(bomb) < 100_000
    r = post_bundle(client, bomb)
    assert r.status_code == 413 and "uncompressed" in r.json()["detail"]
    many = zip_bytes(
        {"scene.json": json.dumps(scene()).encode(), **{f"f{i}.txt": b"x" for i in range(30)}}
    )
    r = post_bundle(client, many)
    assert r.status_code == 413 and "members" in r.json()["detail"]
    tbomb = tar_bytes({"scene.json": json.dumps(scene()).encode(), "z.bin": b"\0" * (4 << 20)})
    assert post_bundle(client, tbomb, name="b.tgz").status_code == 413


@pytest.mark.parametrize(
    "name", ["../../etc/passwd", "/etc/passwd", "a/../../x.obj", "C:/windows/x.obj", "a\\..\\x.obj"]
)
def test_path_traversal_in_bundles(client, name):
    z = zip_bytes({"scene.json": json.dumps(scene()).encode(), name: b"evil"})
    r = post_bundle(client, z)
    assert r.status_code == 400, r.text
    assert "path" in r.json()["detail"] or "backslash" in r.json()["detail"]
    t = tar_bytes({"scene.json": json.dumps(scene()).encode(), name: b"evil"})
    assert post_bundle(client, t, name="b.tar.gz").status_code == 400


@pytest.mark.parametrize("ref", ["../../etc/passwd", "/etc/hostname", "a/../../../x.obj"])
def test_scene_references_outside_the_bundle(client, ref):
    meshy = json.dumps(scene([{"type": "file", "material": "w", "filename": ref}])).encode()
    r = post_bundle(client, zip_bytes({"scene.json": meshy, "ok.obj": TRI_OBJ}))
    assert r.status_code == 400 and "outside" in r.json()["detail"]
    r = client.post("/v1/jobs", json={"scene": json.loads(meshy)}, headers=AUTH)
    assert r.status_code == 400
    xml = f'<scene version="3.0.0"><shape type="obj"><string name="filename" value="{ref}"/>'
    r = post_bundle(client, zip_bytes({"s.xml": (xml + "</shape></scene>").encode()}))
    assert r.status_code == 400 and "outside" in r.json()["detail"]


def test_links_in_bundles(client):
    z = zip_bytes({"scene.json": json.dumps(scene()).encode()}, symlinks={"m.obj": "/etc/passwd"})
    r = post_bundle(client, z)
    assert r.status_code == 400 and "link" in r.json()["detail"]
    for kind in (tarfile.SYMTYPE, tarfile.LNKTYPE):
        t = tar_bytes(
            {"scene.json": json.dumps(scene()).encode()}, links={"m.obj": (kind, "/etc/passwd")}
        )
        r = post_bundle(client, t, name="b.tar.gz")
        assert r.status_code == 400 and "link" in r.json()["detail"]


def test_garbage_bundle_and_ambiguous_scene(client):
    assert post_bundle(client, b"this is not an archive at all").status_code == 400
    two = zip_bytes({"a.json": json.dumps(scene()).encode(), "b.json": b"{}"})
    r = post_bundle(client, two)
    assert r.status_code == 400 and "scene_file" in r.json()["detail"]
    assert post_bundle(client, two, scene_file="c.json").status_code == 400


def test_bad_input_leaves_nothing_behind(client):
    store = client.app.state.storage
    post_bundle(client, zip_bytes({"../x": b"1"}))
    client.post("/v1/jobs", json={"scene": "cornell", "width": 5000, "height": 5}, headers=AUTH)
    assert not list((store.root / "jobs").glob("*")) if (store.root / "jobs").exists() else True
    assert client.get("/v1/jobs", headers=AUTH).json()["count"] == 0


def test_workers_metrics_and_bad_ids(client):
    b = client.app.state.backend
    b.worker_heartbeat(
        {"id": "w1", "host": "h", "pid": 1, "procs": 2, "state": "busy", "current": ["j/u0#1"]}
    )
    ws = client.get("/v1/workers", headers=AUTH).json()
    assert ws[0]["id"] == "w1" and ws[0]["current_task"] == "j/u0#1" and ws[0]["state"] == "busy"
    text = client.get("/metrics", headers=AUTH).text
    for name in (
        "mltfarm_jobs",
        "mltfarm_queue_depth",
        "mltfarm_workers",
        "mltfarm_task_seconds_bucket",
        "mltfarm_merged_results_total",
    ):
        assert name in text
    assert client.get("/v1/jobs/a%20b", headers=AUTH).status_code == 422
    assert client.get("/v1/jobs?limit=0", headers=AUTH).status_code == 422


def test_state_store_down_is_503_not_500(tmp_path):
    from mltfarm.services.queue.redis_backend import RedisBackend

    from .conftest import free_port

    fs = FarmSettings(api_token=TOKEN, storage_dir=tmp_path)
    app = create_app(fs, RedisBackend(f"redis://127.0.0.1:{free_port()}/0"))
    with TestClient(app) as c:
        assert c.get("/healthz").status_code == 503
        r = c.get("/v1/jobs", headers=AUTH)
        assert r.status_code == 503 and "unavailable" in r.json()["detail"]


def test_client_bundles_a_scene_with_its_meshes(client, tmp_path):
    from mltfarm.api.client import FarmClient

    d = tmp_path / "proj"
    (d / "meshes").mkdir(parents=True)
    (d / "meshes" / "tri.obj").write_bytes(TRI_OBJ)
    meshy = scene([{"type": "file", "material": "w", "filename": "meshes/tri.obj"},
                   {"type": "rectangle", "material": "w", "emission": [1, 1, 1]}])  # fmt: skip
    (d / "s.json").write_text(json.dumps(meshy))
    fc = FarmClient("http://testserver", TOKEN)
    fc.http = client
    client.headers.update(AUTH)
    job = fc.submit(str(d / "s.json"), {"integrator": "pt", "spp": 1})
    assert job["state"] == "queued"
    assert fc.job(job["id"])["id"] == job["id"]
    assert (
        fc.submit("cornell", {"integrator": "pt", "spp": 1, "width": 8, "height": 8})["scene"]
        == "cornell"
    )


def test_a_time_budget_plans_one_chain_unit_per_live_slot(tmp_path):
    # chains that run to the deadline are planned for the farm the API sees: 3 + 4 live
    # slots, not the stopped worker's
    b = MemoryBackend()
    for wid, procs in (("a", 3), ("b", 4), ("gone", 16)):
        b.worker_heartbeat({"id": wid, "host": wid, "procs": procs, "state": "idle"})
    b.worker_stopped("gone")
    app = create_app(FarmSettings(api_token=TOKEN, storage_dir=tmp_path / "store"), b)
    with TestClient(app) as c:
        job = {"scene": "cornell", "integrator": "mmlt", "width": 8, "height": 6}
        budget = c.post("/v1/jobs", json=job | {"time_budget": 30}, headers=AUTH)
        fixed = c.post("/v1/jobs", json=job | {"mpp": 4}, headers=AUTH)
    assert budget.status_code == fixed.status_code == 201, budget.text
    assert b.get_job(budget.json()["id"]).n_units == 7
    assert b.get_job(fixed.json()["id"]).n_units == 2  # mmlt's 2048 chains, 1024 a unit

"""The result store through Redis: chunked, compressed, bitwise exact, and a farm whose
processes share no folder (each has its own MLTFARM_STORAGE_DIR, left empty)."""

from __future__ import annotations

import json
import signal
import uuid

import numpy as np
import pytest
import redis
from mltfarm.services import blobs as blobs_mod
from mltfarm.services.blobs import CHUNK, BlobMissingError, RedisBlobs
from mltfarm.services.storage import Storage

from tests.farm import fake_kernel as fk

from .conftest import FAKE, SHARED_REDIS, redis_available
from .farmproc import Farm, assert_merged_once, reference, result_exr

pytestmark = pytest.mark.redis
SLOW = {"integrator": "pt", "spp": 40, "seed": 5}  # 10 fake units of 0.5 s
MLT = {"integrator": "pssmlt", "mpp": 16, "seed": 2}


@pytest.fixture
def blobs():
    if not redis_available():
        pytest.skip("no Redis at " + SHARED_REDIS)
    b = RedisBlobs(SHARED_REDIS, f"mltfarm-test-{uuid.uuid4().hex[:8]}")
    yield b
    keys = list(b.r.scan_iter(f"{b.ns}:*", count=1000))
    if keys:
        b.r.delete(*keys)


def _film(shape, seed=0) -> np.ndarray:
    """float64 with the awkward values: signed zeros, denormals, inf, nan, huge, tiny."""
    f = np.random.default_rng(seed).random(shape) * 3.0
    flat = f.reshape(-1)
    specials = [0.0, -0.0, 5e-324, -5e-324, np.inf, -np.inf, np.nan, 1e308, 2.2e-308]
    flat[: len(specials)] = specials
    return f


@pytest.mark.parametrize("size", [0, 1, 7, CHUNK - 1, CHUNK, CHUNK + 1, 3 * CHUNK + 12345])
def test_round_trip_is_exact_at_every_chunk_boundary(blobs, size):
    data = np.random.default_rng(size).integers(0, 256, size, dtype=np.uint8).tobytes()
    blobs.put(f"jobs/j{size}/units/u0.a1.bin", data)
    assert blobs.get(f"jobs/j{size}/units/u0.a1.bin") == data


def test_a_film_comes_back_bitwise_and_smaller(blobs):
    st = Storage(blobs=blobs)
    r = fk.UnitResult(film=_film((500, 800, 3)), counts={"samples": 4.0})
    raw = r.to_bytes()
    st.write_bytes("jobs/j/units/u3.a1.bin", raw)
    back = fk.UnitResult.from_bytes(st.read_bytes("jobs/j/units/u3.a1.bin"))
    assert back.film.tobytes() == r.film.tobytes() and back.counts == r.counts
    stored = sum(len(v) for k, v in blobs.r.hgetall(blobs.key("jobs/j/units/u3.a1.bin")).items()
                 if k != b"meta")  # fmt: skip
    assert stored < 0.95 * len(raw)  # the byte shuffle finds the exponents


def test_a_value_stored_uncompressed_is_its_raw_chunks(blobs):
    data = _film((300, 700, 3)).tobytes()  # 5 MB: 5 chunks, the last one short
    blobs.put("jobs/j/merge/prefix.bin", data, compress=False)
    h = blobs.r.hgetall(blobs.key("jobs/j/merge/prefix.bin"))
    meta = json.loads(h.pop(b"meta"))
    assert (meta["codec"], meta["size"], meta["chunks"]) == ("raw", len(data), 5)
    assert b"".join(h[str(i).encode()] for i in range(5)) == data
    assert blobs.get("jobs/j/merge/prefix.bin") == data


def test_values_are_read_straight_from_the_socket(blobs):
    """The read path that skips redis-py's parser gives what HGETALL gives, for a value
    larger than a thread's first receive buffer, and a missing value is empty."""
    data = np.random.default_rng(1).integers(0, 256, 3 * CHUNK + 5, dtype=np.uint8).tobytes()
    blobs.put("jobs/r/units/u0.a1.bin", data)
    key = blobs.key("jobs/r/units/u0.a1.bin")
    got = blobs._hgetall_raw(key)
    assert got is not None
    assert {k: bytes(v) for k, v in got.items()} == blobs.r.hgetall(key)
    assert blobs._hgetall_raw(blobs.key("jobs/r/units/nothing.bin")) == {}


class _Trickle:
    """A socket that hands out a reply a few bytes per recv."""

    def __init__(self, data: bytes, step: int) -> None:
        self.data, self.step, self.pos = memoryview(data), step, 0

    def recv_into(self, mv) -> int:
        n = min(self.step, len(mv), len(self.data) - self.pos)
        mv[:n] = self.data[self.pos : self.pos + n]
        self.pos += n
        return n


@pytest.mark.parametrize("step", [1, 3, 1 << 16])
def test_the_reply_reader_reassembles_any_split(step):
    vals = [b"meta", b"{}", b"0", bytes(range(256)) * 300, b"", b"\r\n$3\r\n"]
    reply = f"*{len(vals)}\r\n".encode() + b"".join(b"$%d\r\n%s\r\n" % (len(v), v) for v in vals)
    rx = blobs_mod._Rx(64)  # grows to fit the 77 kB value
    got = blobs_mod._read_bulk_strings(_Trickle(reply, step), rx)
    assert [bytes(v) for v in got] == vals
    assert len(rx.buf) >= len(reply)


@pytest.mark.parametrize(
    ("reply", "err"),
    [
        (b"-WRONGTYPE Operation against a key\r\n", redis.ResponseError),
        (b"*2\r\n$1\r\na\r\n", redis.ConnectionError),  # cut off: the server went away
        (b"*1\r\n$1\r\nab\r\n", redis.InvalidResponse),
        (b"*1\r\n:1\r\n", redis.InvalidResponse),
        (b"*0\r\n+OK\r\n", redis.InvalidResponse),  # another reply behind it: out of step
    ],
)
def test_the_reply_reader_refuses_what_it_cannot_vouch_for(reply, err):
    with pytest.raises(err):
        blobs_mod._read_bulk_strings(_Trickle(reply, 1 << 20), blobs_mod._Rx(64))


def test_a_read_broken_mid_reply_falls_back_and_drops_the_connection(blobs, monkeypatch):
    data = np.random.default_rng(2).integers(0, 256, 2 * CHUNK, dtype=np.uint8).tobytes()
    blobs.put("jobs/f/units/u0.a1.bin", data)
    real = blobs_mod._read_bulk_strings

    def broken(sock, rx):
        sock.recv_into(memoryview(bytearray(100)))  # part of the reply, then it fails
        raise OSError("connection reset")

    monkeypatch.setattr(blobs_mod, "_read_bulk_strings", broken)
    assert blobs.get("jobs/f/units/u0.a1.bin") == data  # through redis-py's parser
    monkeypatch.setattr(blobs_mod, "_read_bulk_strings", real)
    # the half-read connection was dropped: the next reads are whole, by either path
    assert blobs._hgetall_raw(blobs.key("jobs/f/units/u0.a1.bin")) is not None
    for _ in range(3):
        assert blobs.get("jobs/f/units/u0.a1.bin") == data
        assert blobs.r.ping()


def test_decoding_refuses_chunks_that_do_not_fill_the_value():
    data = np.random.default_rng(3).integers(0, 256, 2 * CHUNK + 7, dtype=np.uint8).tobytes()
    chunks = blobs_mod.compress_chunks(data)
    assert blobs_mod.decompress(chunks, len(data)) == data
    with pytest.raises(ValueError):
        blobs_mod.decompress(chunks[:-1], len(data))  # a chunk short
    with pytest.raises(ValueError):
        blobs_mod.decompress(chunks[:2] + chunks[:1], len(data))  # the last one too long


def test_replace_delete_and_missing(blobs):
    st = Storage(blobs=blobs)
    st.write_bytes("jobs/a/preview.png", b"one")
    s1 = st.stamp("jobs/a/preview.png")
    st.write_bytes("jobs/a/preview.png", b"two")
    data, s2 = st.read_stamped("jobs/a/preview.png")
    assert data == b"two" and s2 != s1 and st.stamp("jobs/a/preview.png") == s2
    st.write_bytes("jobs/a/units/u0.a1.bin", b"x" * 10)
    st.write_bytes("jobs/a/result.exr", b"exr")
    st.cleanup_intermediates("a")
    assert not st.exists("jobs/a/units/u0.a1.bin") and st.exists("jobs/a/result.exr")
    st.delete_job("a")
    assert not st.exists("jobs/a/result.exr")
    with pytest.raises(BlobMissingError):
        st.read_bytes("jobs/a/result.exr")
    with pytest.raises(FileNotFoundError):  # what the merger catches: the result is redone
        st.read_bytes("jobs/zzz/units/u1.a1.bin")


def test_scenes_and_files_for_readers_that_want_a_path(blobs):
    st = Storage(blobs=blobs)
    scene = fk.load_job_scene("tiny")
    st.save_scene(scene)
    assert st.load_scene(scene.content_hash).content_hash == scene.content_hash
    st.write_bytes("jobs/b/result.exr", b"abc")
    assert st.local_path("jobs/b/result.exr") is None
    with st.as_file("jobs/b/result.exr") as p:
        assert p.read_bytes() == b"abc"
    assert not p.exists()


def _farm_without_shared_disk(tmp_path, url: str) -> Farm:
    return Farm(tmp_path / "farm", url, FAKE, lease=2.0, MLTFARM_RESULT_STORE="redis")


def _assert_no_disk_used(farm: Farm) -> None:
    for d in farm.tmp.glob("disk-*"):
        assert not any(p.is_file() for p in d.rglob("*")), list(d.rglob("*"))


@pytest.mark.timeout(300)
def test_a_farm_sharing_no_folder_renders_bitwise_through_a_killed_worker(
    tmp_path, tmp_path_factory, redis_server
):
    rs = redis_server()
    farm = _farm_without_shared_disk(tmp_path, rs.url)
    try:
        farm.up(workers=2)
        c = farm.client()
        job = c.submit("slow", SLOW)
        mlt = c.submit("tiny", MLT)
        farm.wait_for(lambda: c.job(job["id"])["progress"]["units_done"] >= 2, 60, "2 units")
        farm.signal("worker1", signal.SIGKILL)
        for j, scene, settings in ((job, "slow", SLOW), (mlt, "tiny", MLT)):
            done = c.wait(j["id"], poll=0.2, timeout=120)
            assert done["state"] == "done", done
            assert_merged_once(done)
            assert result_exr(farm, j["id"]) == reference(tmp_path_factory, FAKE, scene, settings)
        c.download(job["id"], "preview.png", tmp_path / "p.png")
        _assert_no_disk_used(farm)
    finally:
        farm.down()


@pytest.mark.timeout(300)
def test_the_redis_result_store_on_a_cluster(tmp_path, tmp_path_factory, redis_cluster):
    farm = _farm_without_shared_disk(tmp_path, redis_cluster.url)
    try:
        farm.up(workers=1)
        c = farm.client()
        j = c.submit("tiny", {"integrator": "pt", "spp": 24, "seed": 9})
        done = c.wait(j["id"], poll=0.2, timeout=120)
        assert done["state"] == "done", done
        assert_merged_once(done)
        job = {"integrator": "pt", "spp": 24, "seed": 9}
        assert result_exr(farm, j["id"]) == reference(tmp_path_factory, FAKE, "tiny", job)
        _assert_no_disk_used(farm)
    finally:
        farm.down()

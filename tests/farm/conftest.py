"""Fixtures for the farm tests: backends (in-memory and Redis), private redis-servers."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))
os.environ["PYTHONPATH"] = os.pathsep.join(
    [str(REPO), *[p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]]
)
FAKE = "tests.farm.fake_kernel"
SHARED_REDIS = os.environ.get("MLTFARM_TEST_REDIS", "redis://127.0.0.1:6379/0")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_port_pair(offset: int = 10000) -> int:
    """A free port whose ``port + offset`` is free too (a cluster node's bus port)."""
    import random

    for _ in range(200):
        port = random.randint(20000, 65535 - offset - 1)
        socks = []
        try:
            for p in (port, port + offset):
                s = socket.socket()
                socks.append(s)
                s.bind(("127.0.0.1", p))
            return port
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError("no free port pair")


def redis_available(url: str = SHARED_REDIS) -> bool:
    try:
        import redis

        return bool(redis.Redis.from_url(url, socket_connect_timeout=1).ping())
    except Exception:
        return False


class RedisServer:
    """A private redis-server on a free loopback port (restartable, optional AOF)."""

    def __init__(self, workdir: Path, aof: bool = False, fsync: str = "everysec") -> None:
        self.exe = shutil.which("redis-server")
        if self.exe is None:
            pytest.skip("redis-server is not installed")
        self.dir = workdir
        self.dir.mkdir(parents=True, exist_ok=True)
        self.port = free_port()
        self.aof, self.fsync = aof, fsync
        self.extra: list[str] = []
        self.proc: subprocess.Popen | None = None

    @property
    def url(self) -> str:
        return f"redis://127.0.0.1:{self.port}/0"

    def start(self) -> RedisServer:
        args = [
            self.exe,
            "--port",
            str(self.port),
            "--bind",
            "127.0.0.1",
            "--dir",
            str(self.dir),
            "--save",
            "",
            "--daemonize",
            "no",
        ]
        if self.aof:
            args += ["--appendonly", "yes", "--appendfsync", self.fsync]
        args += self.extra
        log = open(self.dir / "redis.log", "ab")  # noqa: SIM115 (the server owns it)
        self.proc = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT)
        import redis

        r = redis.Redis(port=self.port, socket_connect_timeout=1, retry_on_error=[], retry=None)
        for _ in range(200):
            if self.proc.poll() is not None:
                tail = (self.dir / "redis.log").read_text(errors="replace")[-2000:]
                raise RuntimeError(f"redis-server exited: {tail}")
            try:
                if r.ping():
                    return self
            except redis.RedisError:
                time.sleep(0.05)
        raise RuntimeError("private redis-server did not start")

    def kill(self) -> None:
        if self.proc and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)

    def stop(self) -> None:
        if self.proc and self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(10)


class RedisCluster3:
    """A real 3-master Redis Cluster on free loopback ports (no replicas), for the tests."""

    def __init__(self, workdir: Path) -> None:
        self.servers = [RedisServer(workdir / f"node{i}") for i in range(3)]
        for s in self.servers:
            s.port = free_port_pair()
        self.cli = shutil.which("redis-cli")
        if self.cli is None:
            pytest.skip("redis-cli is not installed")

    @property
    def url(self) -> str:
        return self.servers[0].url

    def start(self) -> RedisCluster3:
        import redis

        for s in self.servers:
            s.extra = ["--cluster-enabled", "yes", "--cluster-config-file", "nodes.conf",
                       "--cluster-node-timeout", "5000", "--appendonly", "no"]  # fmt: skip
            s.start()
        nodes = [f"127.0.0.1:{s.port}" for s in self.servers]
        r = subprocess.run(
            [self.cli, "--cluster", "create", *nodes, "--cluster-replicas", "0", "--cluster-yes"],
            capture_output=True, text=True, timeout=60,
        )  # fmt: skip
        if r.returncode != 0:
            raise RuntimeError("redis-cli --cluster create failed: " + r.stdout + r.stderr)
        for s in self.servers:
            c = redis.Redis(port=s.port, decode_responses=True)
            for _ in range(200):
                if c.cluster("info").get("cluster_state") == "ok":
                    break
                time.sleep(0.05)
            else:
                raise RuntimeError("the test cluster did not become ready")
        return self

    def stop(self) -> None:
        for s in self.servers:
            s.kill()


@pytest.fixture(scope="session")
def redis_cluster(tmp_path_factory):
    c = RedisCluster3(tmp_path_factory.mktemp("cluster")).start()
    yield c
    c.stop()


@pytest.fixture
def redis_server(tmp_path):
    servers: list[RedisServer] = []

    def make(aof: bool = False, fsync: str = "everysec") -> RedisServer:
        s = RedisServer(tmp_path / f"redis{len(servers)}", aof, fsync).start()
        servers.append(s)
        return s

    yield make
    for s in servers:
        s.kill()


@pytest.fixture
def redis_ns():
    """A unique namespace on the shared Redis; its keys are deleted afterwards."""
    if not redis_available():
        pytest.skip("no Redis at " + SHARED_REDIS)
    import redis

    ns = f"mltfarm-test-{uuid.uuid4().hex[:8]}"
    yield ns
    r = redis.Redis.from_url(SHARED_REDIS)
    keys = list(r.scan_iter(f"{ns}:*", count=1000))
    keys += list(r.scan_iter("{" + ns + "}:*", count=1000))
    for i in range(0, len(keys), 500):
        r.delete(*keys[i : i + 500])


@pytest.fixture(
    params=[
        "memory",
        pytest.param("redis", marks=pytest.mark.redis),
        pytest.param("cluster", marks=pytest.mark.redis),
    ]
)
def make_backend(request):
    """A factory of backends sharing one store (several handles, as several processes)."""
    from mltfarm.services.queue.base import QueueConfig

    if request.param == "memory":
        from mltfarm.services.queue.memory import MemoryBackend

        shared: dict = {}

        def make(config: QueueConfig | None = None):
            if "b" not in shared:
                shared["b"] = MemoryBackend(config or QueueConfig())
            return shared["b"]

        return make
    from mltfarm.services.queue.redis_backend import RedisBackend

    if request.param == "cluster":
        cluster = request.getfixturevalue("redis_cluster")
        ns_c = f"mltfarm-test-{uuid.uuid4().hex[:8]}"

        def make_c(config: QueueConfig | None = None):
            b = RedisBackend(cluster.url, namespace=ns_c, config=config or QueueConfig())
            assert b.is_cluster
            return b

        return make_c
    ns = request.getfixturevalue("redis_ns")

    def make_r(config: QueueConfig | None = None):
        return RedisBackend(SHARED_REDIS, namespace=ns, config=config or QueueConfig())

    return make_r

"""Network namespaces for the multi-host tests: one "server" host (Redis, API, scheduler,
merger) and worker hosts, each joined to the server by its own veth pair. Everything the
test creates is named with one random prefix and removed at the end, even on failure;
no link reaches the namespace the test runs in, so the farm's traffic stays inside.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import secrets
import shutil
import signal
import subprocess
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

PREFIX = "mltfarm-t-"
CLONE_NEWNET = 0x40000000


def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check, timeout=30)


def netns_usable() -> str | None:
    """None if this machine can run the tests, else why not."""
    if shutil.which("ip") is None:
        return "iproute2 (ip) is not installed"
    if os.geteuid() != 0:
        return "network namespaces need root"
    name = PREFIX + "probe-" + secrets.token_hex(3)
    r = ip("netns", "add", name, check=False)
    if r.returncode != 0:
        return f"ip netns add failed: {r.stderr.strip()}"
    ip("netns", "del", name, check=False)
    return None


def remove_leftovers() -> None:
    """Namespaces of an earlier run that was killed before it could clean up."""
    out = ip("netns", "list", check=False).stdout
    for line in out.splitlines():
        name = line.split()[0] if line.strip() else ""
        if name.startswith(PREFIX):
            kill_all_in(name)
            ip("netns", "del", name, check=False)


def kill_all_in(ns: str) -> None:
    pids = ip("netns", "pids", ns, check=False).stdout.split()
    for p in pids:
        with contextlib.suppress(ProcessLookupError, ValueError):
            os.kill(int(p), signal.SIGKILL)


class Topology:
    """``server`` plus ``workers`` hosts; worker i reaches the server at 10.77.<i>.1."""

    def __init__(self, workers: int = 2) -> None:
        self.tag = secrets.token_hex(3)
        self.server = f"{PREFIX}{self.tag}-srv"
        self.hosts = [f"{PREFIX}{self.tag}-w{i + 1}" for i in range(workers)]
        self.links: dict[str, tuple[str, str]] = {}  # host -> (server-side dev, host dev)
        self.procs: list[subprocess.Popen] = []
        self._pools: dict[str, ThreadPoolExecutor] = {}

    def server_ip(self, host: str) -> str:
        return f"10.77.{self.hosts.index(host) + 1}.1"

    def create(self) -> Topology:
        ip("netns", "add", self.server)
        ip("-n", self.server, "link", "set", "lo", "up")
        for i, h in enumerate(self.hosts, start=1):
            ip("netns", "add", h)
            ip("-n", h, "link", "set", "lo", "up")
            a, b = f"mf{self.tag}s{i}", f"mf{self.tag}h{i}"
            ip("link", "add", a, "netns", self.server, "type", "veth", "peer", "name", b,
               "netns", h)  # fmt: skip
            ip("-n", self.server, "addr", "add", f"10.77.{i}.1/24", "dev", a)
            ip("-n", h, "addr", "add", f"10.77.{i}.2/24", "dev", b)
            ip("-n", self.server, "link", "set", a, "up")
            ip("-n", h, "link", "set", b, "up")
            self.links[h] = (a, b)
        return self

    def cut(self, host: str) -> None:
        ip("-n", self.server, "link", "set", self.links[host][0], "down")

    def heal(self, host: str) -> None:
        ip("-n", self.server, "link", "set", self.links[host][0], "up")

    def run(self, ns: str, argv: list[str], env: dict[str, str], log: Path) -> subprocess.Popen:
        f = open(log, "ab")  # noqa: SIM115 (the child owns it)
        p = subprocess.Popen(["ip", "netns", "exec", ns, *argv], env=env, stdout=f,
                             stderr=subprocess.STDOUT, start_new_session=True)  # fmt: skip
        self.procs.append(p)
        return p

    def inside(self, fn, *args, ns: str | None = None):
        """Call ``fn`` on a thread that lives in namespace ``ns`` (the server's by default):
        the sockets it opens are that host's (the test talks to the farm from there)."""
        ns = ns or self.server
        if ns not in self._pools:
            self._pools[ns] = ThreadPoolExecutor(1, initializer=_enter, initargs=(ns,))
        return self._pools[ns].submit(fn, *args).result()

    def destroy(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGTERM)
        deadline = time.monotonic() + 15
        for p in self.procs:
            try:
                p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGKILL)
                p.wait(5)
        for pool in self._pools.values():
            pool.shutdown(wait=False)
        for ns in [*self.hosts, self.server]:
            kill_all_in(ns)
            ip("netns", "del", ns, check=False)


def _enter(ns: str) -> None:
    libc = ctypes.CDLL(None, use_errno=True)
    fd = os.open(f"/run/netns/{ns}", os.O_RDONLY)
    try:
        if libc.setns(fd, CLONE_NEWNET) != 0:
            raise OSError(ctypes.get_errno(), f"setns({ns}) failed")
    finally:
        os.close(fd)

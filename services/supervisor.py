"""A process supervisor for ``mltfarm farm up``: one child process per farm component.

A component that exits when nobody asked it to is restarted after a backoff that doubles
with each quick failure (``backoff_initial`` .. ``backoff_max``) and resets once the process
has stayed up for ``stable_seconds``. Every exit is logged with its status. A component that
needed ``crash_loop_restarts`` restarts within ``crash_loop_window`` seconds is marked
``crash-looping``: it keeps being restarted (at the longest backoff), the rest of the farm
keeps serving, and the state is published (``publish``) for ``/healthz`` and
``/v1/components``. Only :meth:`Supervisor.stop` (Ctrl-C or SIGTERM in the CLI) ends it.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import socket
import subprocess
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

log = logging.getLogger("mltfarm.supervisor")


@dataclass
class ComponentSpec:
    name: str
    argv: list[str]
    env: dict[str, str] | None = None
    stop_timeout: float = 30.0


@dataclass
class SupervisorConfig:
    backoff_initial: float = 0.5
    backoff_max: float = 30.0
    stable_seconds: float = 30.0
    crash_loop_restarts: int = 5
    crash_loop_window: float = 60.0
    publish_every: float = 2.0


def describe_exit(code: int | None) -> str:
    """``exited with code 3`` or ``killed by SIGKILL`` (Popen gives -N for signal N)."""
    if code is None:
        return "still running"
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exited with code {code}"


@dataclass
class _Child:
    spec: ComponentSpec
    proc: subprocess.Popen | None = None
    started_at: float = 0.0
    restarts: int = 0
    recent: deque = field(default_factory=deque)  # monotonic times of recent restarts
    quick_failures: int = 0
    next_start: float = 0.0
    backoff: float = 0.0
    last_exit: int | None = None
    last_exit_at: float | None = None
    state: str = "starting"  # starting, running, restarting, crash-looping, stopped


class Supervisor:
    def __init__(
        self,
        specs: list[ComponentSpec],
        config: SupervisorConfig | None = None,
        publish: Callable[[list[dict[str, Any]], bool], None] | None = None,
        supervisor_id: str | None = None,
    ) -> None:
        self.config = config or SupervisorConfig()
        self.children = [_Child(s) for s in specs]
        self.publish = publish
        self.id = supervisor_id or f"{socket.gethostname()}-{os.getpid()}"
        self._stop = threading.Event()
        self._last_publish = 0.0

    # -- lifecycle -----------------------------------------------------------------------------
    def start(self) -> None:
        for c in self.children:
            self._spawn(c)
        self._publish(force=True)

    def stop(self) -> None:
        """Ask :meth:`run` to return (safe from a signal handler)."""
        self._stop.set()

    def run(self) -> None:
        """Supervise until :meth:`stop`; then stop every child (in reverse start order)."""
        try:
            while not self._stop.wait(0.2):
                self.poll()
        finally:
            self.shutdown()

    def poll(self, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        if self._stop.is_set():  # children exiting on the same Ctrl-C are not crashes
            return
        for c in self.children:
            if c.proc is not None:
                if c.proc.poll() is not None:
                    self._exited(c, now)
                    continue
                if now - c.started_at >= self.config.stable_seconds:
                    c.quick_failures = 0
            elif now >= c.next_start:
                self._spawn(c)
            looping = self._recent(c, now) >= self.config.crash_loop_restarts
            if c.state == "crash-looping" and not looping and c.proc is not None:
                c.state = "running"
                log.info("farm component '%s' is stable again", c.spec.name)
        self._publish()

    def shutdown(self) -> None:
        self._publish(force=True, final=True)  # while the state store is still up
        for c in reversed(self.children):
            if c.proc is not None and c.proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    c.proc.terminate()
        for c in reversed(self.children):
            if c.proc is None:
                continue
            try:
                c.proc.wait(c.spec.stop_timeout)
            except subprocess.TimeoutExpired:
                log.warning("farm component '%s' did not stop; killing it", c.spec.name)
                c.proc.kill()
                c.proc.wait(10)
            c.state = "stopped"

    # -- restarts --------------------------------------------------------------------------------
    def _spawn(self, c: _Child) -> None:
        try:
            c.proc = subprocess.Popen(c.spec.argv, env=c.spec.env)
        except OSError as e:
            log.error("farm component '%s' cannot start: %s", c.spec.name, e)
            c.proc = None
            self._schedule(c, time.monotonic(), None)
            return
        c.started_at = time.monotonic()
        if c.state not in ("crash-looping",):
            c.state = "running"

    def _recent(self, c: _Child, now: float) -> int:
        while c.recent and now - c.recent[0] > self.config.crash_loop_window:
            c.recent.popleft()
        return len(c.recent)

    def _exited(self, c: _Child, now: float) -> None:
        assert c.proc is not None
        code = c.proc.returncode
        c.proc = None
        c.last_exit, c.last_exit_at = code, time.time()
        if now - c.started_at >= self.config.stable_seconds:
            c.quick_failures = 0
        self._schedule(c, now, code)

    def _schedule(self, c: _Child, now: float, code: int | None) -> None:
        cfg = self.config
        c.quick_failures += 1
        delay = min(cfg.backoff_max, cfg.backoff_initial * 2 ** (c.quick_failures - 1))
        c.recent.append(now)
        c.restarts += 1
        c.next_start = now + delay
        c.backoff = delay
        looping = self._recent(c, now) >= cfg.crash_loop_restarts
        if looping:
            if c.state != "crash-looping":
                log.error(
                    "farm component '%s' is crash-looping (%d restarts in %.0f s)",
                    c.spec.name,
                    len(c.recent),
                    cfg.crash_loop_window,
                )
            c.state = "crash-looping"
        else:
            c.state = "restarting"
        log.warning(
            "farm component '%s' %s; restarting it in %.1f s (restart %d)",
            c.spec.name,
            describe_exit(code) if code is not None else "did not start",
            delay,
            c.restarts,
        )

    # -- status ----------------------------------------------------------------------------------
    def status(self, now: float | None = None) -> list[dict[str, Any]]:
        now = time.monotonic() if now is None else now
        out = []
        for c in self.children:
            out.append(
                {
                    "name": c.spec.name,
                    "supervisor": self.id,
                    "host": socket.gethostname(),
                    "state": c.state,
                    "pid": c.proc.pid if c.proc is not None else None,
                    "restarts": c.restarts,
                    "backoff_seconds": c.backoff,
                    "restarts_last_window": self._recent(c, now),
                    "window_seconds": self.config.crash_loop_window,
                    "last_exit": describe_exit(c.last_exit) if c.last_exit is not None else None,
                    "last_exit_at": c.last_exit_at,
                    "updated_at": time.time(),
                    "heartbeat_seconds": self.config.publish_every,
                }
            )
        return out

    def _publish(self, force: bool = False, final: bool = False) -> None:
        if self.publish is None:
            return
        now = time.monotonic()
        if not force and now - self._last_publish < self.config.publish_every:
            return
        self._last_publish = now
        try:
            self.publish(self.status(now), final)
        except Exception as e:  # the state store may be the component that is down
            log.debug("component status not published: %s", e)


class ServiceHeartbeat:
    """A service's own record in the component list (the scheduler's and the merger's), so
    the API can tell whether one is running, and which merger is active."""

    def __init__(self, backend: Any, name: str, every: float = 2.0) -> None:
        self.backend, self.name, self.every = backend, name, every
        self.instance = f"{socket.gethostname()}-{os.getpid()}"
        self.started_at = time.time()
        self._last = 0.0

    def beat(self, state: str = "running", force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self._last < self.every:
            return
        self._last = now
        rec = {"name": self.name, "instance": self.instance, "host": socket.gethostname(),
               "pid": os.getpid(), "state": state, "started_at": self.started_at,
               "updated_at": time.time(), "heartbeat_seconds": self.every}  # fmt: skip
        try:
            self.backend.report_components([rec])
        except Exception as e:  # a heartbeat never stops the service
            log.debug("%s heartbeat not written: %s", self.name, e)

    def stop(self) -> None:
        with contextlib.suppress(Exception):
            self.backend.remove_components(self.instance)

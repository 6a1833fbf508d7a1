"""The kernel side of a worker slot: a child process that runs tasks through the kernel.

The parent (:mod:`.agent`) talks to it over a pipe; killing the child is how a canceled or
lost task stops at once. Scenes are cached by content hash, so a chain of units on one scene
loads it (and lets the kernel build its BVH) once per process.
"""

from __future__ import annotations

import contextlib
import json
import multiprocessing as mp
import os
import signal
import time
import traceback
from collections import OrderedDict
from multiprocessing import resource_tracker
from typing import Any

SCENE_CACHE = 4
_STOP_SIGNALS = {signal.SIGTERM, signal.SIGINT}  # the worker decides when an executor stops


def _fatal_types(kernel) -> tuple[type[BaseException], ...]:
    out: list[type[BaseException]] = []
    for name in ("NoLightError", "SceneError"):
        t = getattr(kernel, name, None)
        if isinstance(t, type) and issubclass(t, BaseException):
            out.append(t)
    try:
        from mltfarm.services.render.scene.compile import SceneError

        out.append(SceneError)
    except Exception:  # the renderer may not be importable in tests with a fake kernel
        pass
    return tuple(out)


class TaskRunner:
    """Runs one request dict; used in the child process (and directly in tests)."""

    def __init__(self, storage: dict[str, Any], kernel_module: str) -> None:
        from mltfarm.services.settings import load_kernel
        from mltfarm.services.storage import Storage

        self.kernel = load_kernel(kernel_module)
        self.storage = Storage.from_spec(storage)
        self.scenes: OrderedDict[str, Any] = OrderedDict()
        self.fatal = _fatal_types(self.kernel)

    def scene(self, content_hash: str):
        sc = self.scenes.get(content_hash)
        if sc is None:
            sc = self.storage.load_scene(content_hash)
            self.scenes[content_hash] = sc
            while len(self.scenes) > SCENE_CACHE:
                self.scenes.popitem(last=False)
        else:
            self.scenes.move_to_end(content_hash)
        return sc

    def run(self, req: dict[str, Any]) -> dict[str, Any]:
        k = self.kernel
        t0 = time.perf_counter()
        try:
            scene = self.scene(req["scene_hash"])
            s = k.RenderSettings.from_dict(req["settings"])
            op = req["op"]
            counts: dict[str, float] = {}
            extra: dict[str, str] = {}
            plan_rec: dict[str, Any] | None = None
            if op == "pilot":
                data = k.run_pilot(scene, s, int(req["piece"])).to_bytes()
            elif op == "choose":
                # here, not at the top: the child must reach _child_main's SIG_IGN fast
                from mltfarm.services.jobs import plan_fields

                parts = [k.PilotPart.from_bytes(self.storage.read_bytes(p)) for p in req["parts"]]
                chosen, plan = k.choose(scene, s, parts)
                extra, plan_rec = plan_fields(chosen, plan)
                data = json.dumps(chosen.options.get("auto", {})).encode()
            elif op == "bootstrap":
                data = k.run_bootstrap(scene, s, int(req["start"]), int(req["stop"])).to_bytes()
            elif op == "normalize":
                parts = [
                    k.BootstrapPart.from_bytes(self.storage.read_bytes(p)) for p in req["parts"]
                ]
                norm = k.finish_bootstrap(scene, s, parts)
                data = norm.to_bytes() if norm is not None else b""
                if norm is not None:
                    extra["b"] = repr(float(norm.b))
                    extra["b_se"] = repr(float(getattr(norm, "b_se", 0.0)))
            elif op == "unit":
                norm = None
                if req.get("norm"):
                    norm = k.Normalization.from_bytes(self.storage.read_bytes(req["norm"]))
                budget = k.Budget(*req["budget"]) if req.get("budget") else None
                r = k.run_unit(scene, s, int(req["unit"]), norm, budget)
                data = r.to_bytes()
                counts = {str(n): float(v) for n, v in dict(r.counts).items()}
            else:
                raise ValueError(f"unknown op {op!r}")
            self.storage.write_bytes(req["out"], data)
            return {
                "ok": True,
                "counts": counts,
                "extra": extra,
                "plan": plan_rec,
                "seconds": time.perf_counter() - t0,
            }
        except self.fatal as e:
            return {"ok": False, "fatal": True, "error": f"{type(e).__name__}: {e}"}
        except Exception as e:
            tb = traceback.format_exc(limit=6)
            return {
                "ok": False,
                "fatal": False,
                "error": f"{type(e).__name__}: {e}",
                "traceback": tb,
            }


def _child_main(conn, storage: dict[str, Any], kernel_module: str) -> None:
    # The parent decides when we stop (a process-group SIGTERM must not kill a running task
    # before the worker could hand it back); if the parent dies, we go too.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    # the parent started us with both blocked (see Executor.start): what arrived while we
    # started is pending, and is now discarded as ignored
    signal.pthread_sigmask(signal.SIG_UNBLOCK, _STOP_SIGNALS)
    parent = os.getppid()

    def watchdog() -> None:
        while True:
            time.sleep(1.0)
            if os.getppid() != parent:
                os._exit(1)

    import threading

    threading.Thread(target=watchdog, daemon=True).start()
    runner = TaskRunner(storage, kernel_module)
    # Compile or load the render kernels before the first task, so no task (and no lease)
    # pays for it; a kernel without warm_up (the farm tests' fake) is ready at once.
    warm = getattr(runner.kernel, "warm_up", None)
    report = warm().describe() if callable(warm) else "no kernels to prepare"
    conn.send({"ready": True, "pid": os.getpid(), "warm": report})
    while True:
        try:
            req = conn.recv()
        except EOFError:
            return
        if req is None:
            return
        conn.send(runner.run(req))


class Executor:
    """A child process plus its pipe; restartable."""

    def __init__(self, storage: dict[str, Any], kernel_module: str) -> None:
        self.storage = storage
        self.kernel_module = kernel_module
        self.ctx = mp.get_context("spawn")
        self.proc: Any = None
        self.conn: Any = None

    def start(self) -> None:
        parent, child = self.ctx.Pipe()
        self.proc = self.ctx.Process(
            target=_child_main, args=(child, self.storage, self.kernel_module), daemon=True
        )
        # The child ignores SIGTERM and SIGINT only once its interpreter has started and
        # imported us: a process-group SIGTERM to the worker (a graceful stop) in that
        # window killed an executor started for the next task, and the task failed instead
        # of finishing. A blocked signal stays blocked across the spawn's exec, so the
        # child starts with them blocked (this thread's mask only: the worker's main
        # thread still takes its SIGTERM). The spawn starts multiprocessing's resource
        # tracker the first time, which unblocks both afterwards: start it first.
        resource_tracker.ensure_running()
        old = signal.pthread_sigmask(signal.SIG_BLOCK, _STOP_SIGNALS)
        try:
            self.proc.start()
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, old)
        child.close()
        self.conn = parent

    def ensure(self) -> None:
        if self.proc is None or not self.proc.is_alive():
            self.close()
            self.start()

    def submit(self, req: dict[str, Any]) -> None:
        self.ensure()
        self.conn.send(req)

    def wait_ready(self, timeout: float) -> dict[str, Any]:
        """The child's ready message (sent once its kernels are compiled or loaded).

        Raises ``EOFError`` if the child died, ``TimeoutError`` after ``timeout`` s."""
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"the kernel process was not ready after {timeout:g} s")
            if not self.conn.poll(min(left, 1.0)):
                if not self.proc.is_alive():
                    raise EOFError(self._exit_message())
                continue
            try:
                msg = self.conn.recv()
            except (EOFError, OSError) as e:
                raise EOFError(self._exit_message()) from e
            if "ready" in msg:
                return msg

    def poll(self, timeout: float) -> dict[str, Any] | None:
        """The next reply within timeout (skipping the ready message), else None.

        Raises ``EOFError`` if the child died."""
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if not self.conn.poll(max(0.0, left)):
                if not self.proc.is_alive():
                    raise EOFError(self._exit_message())
                return None
            try:
                msg = self.conn.recv()
            except (EOFError, OSError) as e:
                raise EOFError(self._exit_message()) from e
            if "ready" not in msg:
                return msg

    def _exit_message(self) -> str:
        self.proc.join(2)
        code = self.proc.exitcode
        if code is not None and code < 0:
            return f"executor killed by signal {-code}"
        return f"executor exited with code {code}"

    def kill(self) -> None:
        if self.proc is not None and self.proc.is_alive():
            self.proc.kill()
            self.proc.join(5)
        self.close()

    def close(self) -> None:
        if self.conn is not None:
            with contextlib.suppress(OSError):
                self.conn.close()
        self.conn = None
        if self.proc is not None and not self.proc.is_alive():
            self.proc.join(0)
        self.proc = None

    def stop(self) -> None:
        if self.proc is not None and self.proc.is_alive():
            try:
                self.conn.send(None)
                self.proc.join(3)
            except (OSError, BrokenPipeError):
                pass
        self.kill()

"""The ``mltfarm`` command line: render locally, run farm components, submit jobs."""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

RENDER_FLAGS = (
    "integrator",
    "spp",
    "mpp",
    "chains",
    "bootstrap",
    "p_large",
    "seed",
    "time_budget",
    "width",
    "height",
    "max_depth",
)


class CliError(Exception):
    """A user error: printed as one line, exit status 2."""


# -- argument parsing -----------------------------------------------------------------------------
class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line, no usage dump
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def _render_flags(p: argparse.ArgumentParser) -> None:
    from mltfarm.services.jobs import AUTO, INTEGRATORS

    g = p.add_argument_group("render settings")
    g.add_argument("--integrator", choices=(AUTO, *INTEGRATORS),
                   help="auto: a short pilot picks the estimator the scene needs")  # fmt: skip
    g.add_argument("--spp", type=int, help="samples per pixel (pt, bdpt)")
    g.add_argument("--mpp", type=float, help="mutations per pixel (MLT)")
    g.add_argument("--chains", type=int, help="MLT chains")
    g.add_argument("--bootstrap", type=int, help="MLT bootstrap samples")
    g.add_argument("--p-large", dest="p_large", type=float, help="large-step probability")
    g.add_argument("--seed", type=int)
    g.add_argument(
        "--time",
        dest="time_budget",
        type=float,
        metavar="SECONDS",
        help="time budget; stop dispatching work after it",
    )
    g.add_argument("--width", type=int)
    g.add_argument("--height", type=int)
    g.add_argument("--max-depth", dest="max_depth", type=int)
    for m in ("lens-perturbation", "caustic-perturbation", "multichain-perturbation",
              "lens-subpath-mutation"):  # fmt: skip
        g.add_argument(f"--no-{m}", action="store_true", help=f"mlt: switch the {m} off")
    g.add_argument("--kelemen-weights", action="store_true",
                   help="pssmlt/mmlt: Kelemen's large-step weighting")  # fmt: skip
    g.add_argument("--sigma", type=float, help="Gaussian small steps of this size (pbrt-v4)")
    g.add_argument(
        "--separate-direct",
        action=argparse.BooleanOptionalAction,
        help="mmlt/mlt: paths of 1-2 edges from a path tracer, not the chains (default: "
        "mlt when every light is a point or spot light)",
    )
    g.add_argument("--direct-spp", type=int, help="samples per pixel for --separate-direct")
    g.add_argument(
        "--chain-starts",
        choices=["stratified", "pbrt"],
        help="MLT chain starts: stratified (default) or pbrt-v4's i.i.d. draws",
    )


def _farm_flags(p: argparse.ArgumentParser, redis_required: bool = False) -> None:
    p.add_argument(
        "--redis",
        help="Redis URL (default: $MLTFARM_REDIS_URL)",
        required=redis_required and not os.environ.get("MLTFARM_REDIS_URL"),
    )
    p.add_argument("--storage", help="result store folder (default: $MLTFARM_STORAGE_DIR)")
    p.add_argument("--log-level", default=os.environ.get("MLTFARM_LOG_LEVEL", "INFO"))


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="mltfarm", description=__doc__)
    sub = ap.add_subparsers(dest="cmd", required=True, metavar="COMMAND", parser_class=_Parser)

    p = sub.add_parser("render", help="render on this machine (embedded local farm)")
    p.add_argument("scene", help="built-in name, .json or .xml")
    p.add_argument("-o", "--output", help="output .exr (default out/<scene>.exr)")
    _render_flags(p)
    p.add_argument("--workers", type=int, help="worker processes (default: one per core)")
    p.add_argument("-q", "--quiet", action="store_true")

    p = sub.add_parser("convert", help="write a scene as Mitsuba 3 XML")
    p.add_argument("scene")
    p.add_argument("out")

    p = sub.add_parser("farm", help="a whole farm on this machine")
    fsub = p.add_subparsers(dest="farm_cmd", required=True, metavar="ACTION", parser_class=_Parser)
    up = fsub.add_parser("up", help="start redis (unless --redis), api, scheduler, merger, workers")
    up.add_argument("--workers", type=int, default=None, help="worker processes (default: cores)")
    up.add_argument("--redis", help="use this Redis instead of starting a private one")
    up.add_argument("--host", default="127.0.0.1")
    up.add_argument("--port", type=int, default=8000)
    up.add_argument("--data", default="farm-data", help="folder for results (and redis data)")

    p = sub.add_parser("submit", help="submit a job to a farm's API")
    p.add_argument("scene")
    p.add_argument("--api", required=True, help="API base URL, e.g. http://127.0.0.1:8000")
    p.add_argument("--token", help="bearer token (default: $MLTFARM_API_TOKEN)")
    _render_flags(p)
    p.add_argument("--priority", type=int, default=5, help="0..9, 9 = most urgent")
    p.add_argument("--wait", action="store_true", help="wait, show progress, download the EXR")
    p.add_argument("-o", "--output", help="where --wait saves the EXR (default out/<scene>.exr)")

    p = sub.add_parser("worker", help="run a worker (one process per core)")
    _farm_flags(p, redis_required=True)
    p.add_argument("--procs", type=int, help="worker processes (default: cores)")
    p.add_argument(
        "--id",
        dest="worker_id",
        help="a stable worker id (unique per live process): a restarted worker under it "
        "takes over the dead one's tasks at once",
    )

    p = sub.add_parser("api", help="run the REST API")
    _farm_flags(p)
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)

    for name, helptext in (("merger", "run the merger"), ("scheduler", "run the scheduler")):
        p = sub.add_parser(name, help=helptext)
        _farm_flags(p)

    p = sub.add_parser("bench", help="benchmarks (mltfarm.services.bench)", add_help=False)
    p.add_argument("rest", nargs=argparse.REMAINDER)
    return ap


# -- helpers -----------------------------------------------------------------------------------
def _params(args: argparse.Namespace):
    from mltfarm.services.jobs import RenderParams

    given: dict[str, Any] = {
        k: getattr(args, k) for k in RENDER_FLAGS if getattr(args, k, None) is not None
    }
    off = {name: 0.0 for flag, name in _MUTATION_FLAGS if getattr(args, flag, False)}
    options: dict[str, Any] = {}
    if off:
        options["mutations"] = off
    if getattr(args, "kelemen_weights", False):
        options["kelemen_weights"] = True
    if getattr(args, "sigma", None) is not None:
        options["sigma"] = args.sigma
    if getattr(args, "separate_direct", None) is not None:
        options["separate_direct"] = args.separate_direct
    for key in ("direct_spp", "chain_starts"):
        if getattr(args, key, None) is not None:
            options[key] = getattr(args, key)
    if options:
        given["options"] = options
    return RenderParams.model_validate(given)


_MUTATION_FLAGS = (
    ("no_lens_perturbation", "lens"),
    ("no_caustic_perturbation", "caustic"),
    ("no_multichain_perturbation", "multichain"),
    ("no_lens_subpath_mutation", "lens_subpath"),
)


def _settings(args: argparse.Namespace, **extra: Any):
    from mltfarm.services.settings import FarmSettings, export_numba_cache_dir

    kw: dict[str, Any] = dict(extra)
    if getattr(args, "redis", None):
        kw["redis_url"] = args.redis
    if getattr(args, "storage", None):
        kw["storage_dir"] = args.storage
    fs = FarmSettings(**kw)
    export_numba_cache_dir(fs)  # before any kernel process is spawned
    return fs


def _logging(level: str) -> None:
    import faulthandler

    # `kill -USR1 <pid>` prints every thread's stack to the log: how to see where a stuck
    # component is stuck, without stopping it
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    logging.basicConfig(
        level=level.upper(),
        stream=sys.stderr,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )


def _default_out(scene: str) -> Path:
    from mltfarm.local import scene_label

    return Path("out") / f"{scene_label(scene)}.exr"


def _stop_on_signals(on_first, on_second=None) -> None:
    count = {"n": 0}

    def handler(signum, frame):
        count["n"] += 1
        if count["n"] == 1:
            on_first()
        elif on_second is not None:
            on_second()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)


class _Bar:
    """tqdm on a TTY, nothing otherwise."""

    def __init__(self, desc: str) -> None:
        self.bar = None
        if sys.stderr.isatty():
            from tqdm import tqdm

            self.bar = tqdm(total=1, desc=desc, unit="task", file=sys.stderr, leave=False)

    def update(self, done: int, total: int, state: str) -> None:
        if self.bar is not None:
            self.bar.total = max(total, 1)
            self.bar.n = done
            self.bar.set_postfix_str(state, refresh=False)
            self.bar.refresh()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


# -- commands ----------------------------------------------------------------------------------
def cmd_render(args: argparse.Namespace) -> int:
    from mltfarm.local import render_local, summary_line

    params = _params(args)
    if args.workers is not None and args.workers < 1:
        raise CliError("--workers must be at least 1")
    out = Path(args.output) if args.output else _default_out(args.scene)
    if out.suffix.lower() != ".exr":
        raise CliError(f"output must be an .exr file: {out}")
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    bar = _Bar(f"render {args.scene}")

    def progress(job) -> None:
        p = job.progress()
        bar.update(p["tasks_done"], p["tasks_total"], job.state)

    try:
        r = render_local(
            args.scene,
            params,
            out,
            workers=args.workers,
            settings=_settings(args),
            on_progress=None if args.quiet else progress,
            on_status=None if args.quiet else (lambda m: print(m, file=sys.stderr, flush=True)),
        )
    finally:
        bar.close()
    print(summary_line(r))
    return 0


def cmd_convert(args: argparse.Namespace) -> int:
    from mltfarm.services.render.scene.loader import load_scene
    from mltfarm.services.render.scene.mitsuba_export import export_mitsuba_xml

    out = Path(args.out)
    if out.suffix.lower() != ".xml":
        raise CliError(f"output must be an .xml file: {out}")
    desc, base_dir = load_scene(args.scene)
    export_mitsuba_xml(desc, out, base_dir)
    print(f"wrote {out}")
    return 0


def cmd_worker(args: argparse.Namespace) -> int:
    from mltfarm.services.queue import backend_for
    from mltfarm.worker.agent import WorkerAgent

    _logging(args.log_level)
    fs = _settings(args)
    agent = WorkerAgent(backend_for(fs), fs, procs=args.procs, worker_id=args.worker_id)
    _stop_on_signals(agent.drain, agent.hard_stop)
    logging.getLogger("mltfarm.worker").info(
        "worker %s: %d procs on %s", agent.id, agent.procs, fs.redis_url
    )
    agent.start()
    while agent.alive():
        time.sleep(0.5)
    agent.join()
    return 0


def _loop_component(args: argparse.Namespace, make) -> int:
    from mltfarm.services.queue import backend_for

    _logging(args.log_level)
    fs = _settings(args)
    comp = make(backend_for(fs), fs)
    stop = threading.Event()
    _stop_on_signals(stop.set, stop.set)
    th = threading.Thread(target=comp.run, args=(stop,), daemon=True)
    th.start()
    while th.is_alive():
        th.join(0.5)
    return 0


def cmd_merger(args: argparse.Namespace) -> int:
    from mltfarm.services.merger import Merger

    return _loop_component(args, Merger)


def cmd_scheduler(args: argparse.Namespace) -> int:
    from mltfarm.services.scheduler import Scheduler

    return _loop_component(args, Scheduler)


def cmd_api(args: argparse.Namespace) -> int:
    import uvicorn

    from mltfarm.api.main import create_app

    _logging(args.log_level)
    try:
        app = create_app(_settings(args))
    except RuntimeError as e:
        raise CliError(str(e)) from e
    uvicorn.run(
        app, host=args.host, port=args.port, log_level=args.log_level.lower(), access_log=False
    )
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    import importlib

    try:
        bench = importlib.import_module("mltfarm.services.bench")
    except ModuleNotFoundError as e:
        raise CliError(f"benchmarks are not installed ({e})") from e
    return int(bench.main(args.rest) or 0)


def cmd_submit(args: argparse.Namespace) -> int:
    from mltfarm.api.client import FarmClient

    params = _params(args).model_dump(exclude_none=True)
    params["priority"] = args.priority
    token = args.token or os.environ.get("MLTFARM_API_TOKEN")
    client = FarmClient(args.api, token)
    job = client.submit(args.scene, params)
    print(f"submitted job {job['id']} ({job['scene']}, {job['width']}x{job['height']})")
    if not args.wait:
        return 0
    bar = _Bar(f"job {job['id']}")

    def update(j: dict) -> None:
        p = j["progress"]
        bar.update(p["tasks_done"], p["tasks_total"], j["state"])

    try:
        j = client.wait(job["id"], update)
    finally:
        bar.close()
    if j["state"] != "done":
        raise CliError(f"job {j['id']} {j['state']}: {j.get('error') or 'no error given'}")
    out = Path(args.output) if args.output else _default_out(args.scene)
    client.download(j["id"], "result.exr", out)
    client.download(j["id"], "result.png", out.with_suffix(".png"))
    print(f"job {j['id']} done -> {out}")
    return 0


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _redis_component(exe: str, port: int, data: Path):
    from mltfarm.services.supervisor import ComponentSpec

    (data / "redis").mkdir(exist_ok=True)
    argv = [exe, "--port", str(port), "--bind", "127.0.0.1", "--dir", str(data / "redis"),
            "--appendonly", "yes", "--save", "", "--daemonize", "no"]  # fmt: skip
    return ComponentSpec("redis", argv)


def _component_publisher(url: str, namespace: str):
    """Publishes the supervisor's component states to the state store (for the API)."""
    state: dict[str, Any] = {}

    def publish(records: list[dict[str, Any]], final: bool) -> None:
        if "b" not in state:
            from mltfarm.services.queue import open_backend

            state["b"] = open_backend(url, namespace)
        if final:  # the farm is going away: drop its records rather than leave them stale
            state["b"].remove_components(records[0]["supervisor"] if records else "")
        else:
            state["b"].report_components(records)

    return publish


def cmd_farm(args: argparse.Namespace) -> int:
    """Start a farm on this machine and keep it running; Ctrl-C (or SIGTERM) stops it."""
    import secrets
    import shutil
    import socket

    from mltfarm.services.settings import FarmSettings
    from mltfarm.services.supervisor import ComponentSpec, Supervisor

    _logging(os.environ.get("MLTFARM_LOG_LEVEL", "INFO"))
    data = Path(args.data).resolve()
    data.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    token = env.get("MLTFARM_API_TOKEN") or secrets.token_urlsafe(24)
    env.update(MLTFARM_API_TOKEN=token, MLTFARM_STORAGE_DIR=str(data / "results"))
    specs: list[ComponentSpec] = []
    url = args.redis
    if not url:
        exe = shutil.which("redis-server")
        if exe is None:
            raise CliError(
                "redis-server is not installed: install it (Debian: apt-get "
                "install redis-server) or pass --redis URL"
            )
        port = _free_port()
        specs.append(_redis_component(exe, port, data))
        url = f"redis://127.0.0.1:{port}/0"
    env["MLTFARM_REDIS_URL"] = url
    fs = FarmSettings(redis_url=url)
    py = [sys.executable, "-m", "mltfarm.cli"]
    workers = ["--procs", str(args.workers)] if args.workers else []
    for name, cmd in (
        ("api", [*py, "api", "--host", args.host, "--port", str(args.port)]),
        ("scheduler", [*py, "scheduler"]),
        ("merger", [*py, "merger"]),
        ("worker", [*py, "worker", *workers, "--id", f"{socket.gethostname()}:{args.port}"]),
    ):
        specs.append(ComponentSpec(name, cmd, env, stop_timeout=fs.shutdown_grace_seconds + 15))
    sup = Supervisor(specs, fs.supervisor_config(), _component_publisher(url, fs.namespace))
    _stop_on_signals(sup.stop, sup.stop)
    print(f"mltfarm farm up: API http://{args.host}:{args.port}  redis {url}", flush=True)
    print(f"export MLTFARM_API_TOKEN={token}", flush=True)
    sup.start()
    sup.run()
    return 0


COMMANDS = {
    "render": cmd_render,
    "convert": cmd_convert,
    "worker": cmd_worker,
    "api": cmd_api,
    "merger": cmd_merger,
    "scheduler": cmd_scheduler,
    "bench": cmd_bench,
    "farm": cmd_farm,
    "submit": cmd_submit,
}


def _one_line(e: BaseException) -> str:
    from pydantic import ValidationError

    if isinstance(e, ValidationError):
        parts = []
        for err in e.errors()[:3]:
            loc = ".".join(str(x) for x in err.get("loc", ()))
            parts.append(f"{loc.replace('_', '-')}: {err.get('msg')}" if loc else err["msg"])
        return "; ".join(parts)
    msg = " ".join(str(e).split())
    return msg or type(e).__name__


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["bench"]:
        return cmd_bench(argparse.Namespace(rest=argv[1:]))
    args = build_parser().parse_args(argv)
    try:
        return COMMANDS[args.cmd](args)
    except KeyboardInterrupt:
        print("mltfarm: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # one line, no traceback: bad input is not a crash
        if os.environ.get("MLTFARM_DEBUG"):
            raise
        name = (
            ""
            if isinstance(e, CliError | ValueError | OSError | RuntimeError)
            else (f"{type(e).__name__}: ")
        )
        print(f"mltfarm: error: {name}{_one_line(e)}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

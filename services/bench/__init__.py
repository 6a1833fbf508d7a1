"""``mltfarm bench``: run time against error, references and the convergence-rate check.

    mltfarm bench [--quick] [--out DIR] [--scenes ...] [--integrators ...] [--budgets ...]
                  [--workers N] [--seeds ...] [--width W --height H | --scale F]
                  [--references DIR]
    mltfarm bench --build-references [--quick] [--scenes ...] [--ref-seconds S] ...

For every scene x integrator x seed x budget it renders with a time budget
(:func:`runner.render_for_budget`), compares with the stored reference and writes
``results.csv``, ``slopes.csv``, ``README.md`` (tables), ``error_vs_time_<scene>.png``
and ``contact_sheet.png`` to DIR. Exit status 1 when a slope check fails (SHALLOW).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..jobs import MLT_INTEGRATORS

QUICK_SCENES = {"cornell": (64, 64), "door": (72, 40)}
# the resolutions of docs/benchmarks/budget.md's tables (their quick references' sizes)
BUDGET_SCENES = {"door": (72, 40), "pool": (96, 60), "egg": (64, 64), "cornell": (64, 64),
                 "tests/reference/glass_mirror.xml": (64, 48)}  # fmt: skip
QUICK_BUDGETS = [3.0, 6.0, 12.0]
FULL_SCENES = ["cornell", "door", "egg", "pool"]
FULL_BUDGETS = [15.0, 30.0, 60.0, 120.0, 240.0]
INTEGRATORS = ["pt", "bdpt", "pssmlt", "mmlt"]
DOCS = Path(__file__).resolve().parents[2] / "docs" / "benchmarks"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mltfarm bench", description=__doc__.split("\n")[0])
    p.add_argument(
        "--quick",
        action="store_true",
        help="2 scenes at ~64x64, budgets 3 6 12 s (about 4 minutes)",
    )
    p.add_argument("--out", type=Path, help="output folder (default docs/benchmarks/{quick,full})")
    p.add_argument("--scenes", nargs="+", help="built-in names or .json/.xml paths")
    p.add_argument("--integrators", nargs="+", choices=[*INTEGRATORS, "mlt", "auto"])
    p.add_argument("--budgets", nargs="+", type=float, help="seconds per render")
    p.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    p.add_argument(
        "--seeds",
        nargs="+",
        type=int,
        default=[1],
        help="two or more seeds also calibrate the slope margin",
    )
    p.add_argument("--width", type=int)
    p.add_argument("--height", type=int)
    p.add_argument("--scale", type=float,
                   help="render every scene at this fraction of its own film size")  # fmt: skip
    p.add_argument("--references", type=Path, help="reference folder")
    p.add_argument("--calibration", type=Path, help="calibration.json with the slope margin")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="a render setting for every run (chains=4096, options.separate_direct="
                        "true, options.mlt_mutations={\"bidir\": 1}); VALUE is JSON or a "
                        "string; for ablations and tuning")  # fmt: skip
    p.add_argument("--no-flip", action="store_true", help="skip HDR-FLIP")
    p.add_argument("--no-check", action="store_true", help="exit 0 even if a slope is SHALLOW")
    p.add_argument(
        "--from-csv",
        nargs="+",
        type=Path,
        help="rebuild tables, slopes, calibration and plots from results.csv files",
    )
    p.add_argument("--ref-info", type=Path, help=argparse.SUPPRESS)
    g = p.add_argument_group("references")
    g.add_argument("--build-references", action="store_true")
    g.add_argument(
        "--ref-seconds", type=float, help="seconds per reference (default 240 quick, 3600 full)"
    )
    g.add_argument(
        "--ref-integrator",
        choices=["pt", "bdpt", "mitsuba"],
        default="pt",
        help="mitsuba: Mitsuba 3 path (llvm_ad_rgb), cross-checked with our PT",
    )
    g.add_argument("--ref-parts", type=int, default=8)
    g.add_argument("--no-mitsuba", action="store_true", help="skip the Mitsuba 3 cross-check")
    return p  # fmt: skip


def _resolve(args: argparse.Namespace) -> dict[str, Any]:
    from .references import DEFAULT_DIR, QUICK_DIR

    scenes = args.scenes or (list(QUICK_SCENES) if args.quick else FULL_SCENES)
    res = {}
    for sc in scenes:
        if args.width or args.height:
            res[sc] = (args.width, args.height)
        elif args.scale:
            res[sc] = _scaled(sc, args.scale)
        else:
            res[sc] = QUICK_SCENES.get(sc, (None, None)) if args.quick else (None, None)
    return {
        "scenes": scenes, "res": res,
        "integrators": args.integrators or INTEGRATORS,
        "budgets": args.budgets or (QUICK_BUDGETS if args.quick else FULL_BUDGETS),
        "out": args.out or DOCS / ("quick" if args.quick else "full"),
        "refs": args.references or (QUICK_DIR if args.quick else DEFAULT_DIR),
        "ref_seconds": args.ref_seconds or (240.0 if args.quick else 3600.0),
    }  # fmt: skip


def overrides(items: list[str]) -> dict[str, Any]:
    """``--set`` items as RenderSettings keyword arguments (``options.K`` into options)."""
    from mltfarm.services.render import kernel

    names = {f.name for f in dataclasses.fields(kernel.RenderSettings)} - {"integrator", "seed"}
    out: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep:
            raise SystemExit(f"--set {item!r}: expected KEY=VALUE")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        if key.startswith("options."):
            out.setdefault("options", {})[key.removeprefix("options.")] = value
        elif key in names:
            out[key] = value
        else:
            raise SystemExit(f"--set {key}: not a render setting (known: {sorted(names)})")
    return out


def _scaled(scene: str, scale: float) -> tuple[int, int]:
    from mltfarm.services.render import kernel

    w, h, _ = kernel.RenderSettings().resolved(kernel.load_job_scene(scene))
    return max(8, round(w * scale)), max(8, round(h * scale))


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = build_parser().parse_args(argv)
    args.argv = argv
    cfg = _resolve(args)
    from .references import ReferenceError, build_reference

    try:
        if args.build_references:
            for sc in cfg["scenes"]:
                w, h = cfg["res"][sc]
                print(f"reference {sc}: {args.ref_integrator}, {cfg['ref_seconds']:g} s")
                build_reference(sc, cfg["refs"], width=w, height=h, seconds=cfg["ref_seconds"],
                                parts=args.ref_parts, integrator=args.ref_integrator,
                                workers=args.workers, mitsuba=not args.no_mitsuba)  # fmt: skip
            return 0
        if args.from_csv:
            from . import report

            rows = [r for p in args.from_csv for r in report.read_csv(p)]
            info = json.loads(args.ref_info.read_text()) if args.ref_info else {}
            failed = write_outputs(rows, [], info, cfg["out"], args, cfg, 0.0, not args.no_flip)
        else:
            failed = run(cfg, args)
    except ReferenceError as e:
        print(f"mltfarm bench: error: {e}", file=sys.stderr)
        return 2
    return 1 if failed and not args.no_check else 0


def run(cfg: dict[str, Any], args: argparse.Namespace) -> bool:
    """Run the grid, write every output; True if a slope check failed."""
    from mltfarm.services.render import kernel

    from . import metrics
    from .references import load_reference
    from .runner import Pool, render, render_for_budget, scale_work, settings_for_budget

    out: Path = cfg["out"]
    out.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    sheet: list[dict[str, Any]] = []
    ref_info: dict[str, str] = {}
    t_start = time.perf_counter()
    flip = not args.no_flip and metrics.flip_available()
    with Pool(args.workers) as pool:
        for sc in cfg["scenes"]:
            scene = kernel.load_job_scene(sc)
            w, h = cfg["res"][sc]
            from .references import label_of

            label = label_of(sc)
            base = kernel.RenderSettings(width=w, height=h)
            ref = load_reference(cfg["refs"], label, scene, base)  # refuses a mismatch
            m = ref.meta
            ref_info[label] = (f"{m.get('integrator')} {m.get('spp')} spp ({m.get('parts')} parts,"
                               f" {float(str(m.get('seconds', 0))):.0f} s), floor relMSE "
                               f"{float(str(m.get('floor_relmse', 0))):.2g}, Mitsuba 3: "
                               f"{m.get('mitsuba', 'not checked')}"
                               + (f" (mean ratio {float(str(m['mitsuba_mean_ratio'])):.4f} ± "
                                  f"{float(str(m['mitsuba_mean_ratio_se'])):.4f})"
                                  if "mitsuba_mean_ratio" in m else ""))  # fmt: skip
            pool.warm(scene, base)
            for integ in cfg["integrators"]:
                # One throughput probe per scene and integrator, for the smallest budget;
                # larger budgets get proportionally more work (spp, or mpp and bootstrap),
                # so work is exactly proportional to the budget even on a busy machine,
                # and every seed does the same work.
                b0 = min(cfg["budgets"])
                s0 = kernel.RenderSettings(integrator=integ, seed=args.seeds[0], width=w, height=h,
                                           **overrides(args.set))  # fmt: skip
                auto = integ == kernel.AUTO  # its pilot decides per budget, and is timed
                fitted = s0 if auto else settings_for_budget(scene, s0, b0, pool.workers)
                for seed in args.seeds:
                    for budget in cfg["budgets"]:
                        if auto:
                            s = dataclasses.replace(s0, seed=seed)
                            r = render_for_budget(pool, scene, s, budget)
                        else:
                            s = dataclasses.replace(scale_work(fitted, budget / b0), seed=seed)
                            r = render(pool, scene, s)
                        row = _row(label, integ, seed, budget, r, ref, flip)
                        rows.append(row)
                        print(f"{label:8s} {integ:6s} seed {seed} {budget:6g}s: wall "
                              f"{r.wall_seconds:6.2f}s work {r.work:.3g} relMSE "
                              f"{row['relmse']:.4g} (corr {row['relmse_corrected']:.4g})",
                              flush=True)  # fmt: skip
                        if seed == args.seeds[0] and budget == max(cfg["budgets"]):
                            sheet.append({"scene": label, "integrator": integ,
                                          "seconds": r.wall_seconds, "image": r.image,
                                          "reference": ref.image,
                                          "relmse": row["relmse"]})  # fmt: skip
    return write_outputs(rows, sheet, ref_info, out, args, cfg, time.perf_counter() - t_start,
                         flip)  # fmt: skip


def write_outputs(rows: list[dict[str, Any]], sheet: list[dict[str, Any]],
                  ref_info: dict[str, str], out: Path, args: argparse.Namespace,
                  cfg: dict[str, Any], seconds: float, flip: bool) -> bool:  # fmt: skip
    """results.csv, slopes.csv, calibration.json, plots and README.md; True if SHALLOW."""
    from . import plots, report

    out.mkdir(parents=True, exist_ok=True)
    slope_rows, cal, margin, how = _check(rows, args, out, report)
    report.write_csv(rows, out / "results.csv")
    report.write_csv(slope_rows, out / "slopes.csv", list(slope_rows[0]) if slope_rows else None)
    for label in dict.fromkeys(r["scene"] for r in rows):
        plots.error_vs_time(rows, label, out / f"error_vs_time_{label}.png")
    if sheet:
        plots.contact_sheet(sheet, out / "contact_sheet.png")
    header = _header(args, cfg, seconds, margin, how, flip)
    header.update({f"reference {k}": v for k, v in ref_info.items()})
    (out / "README.md").write_text(report.markdown(rows, slope_rows, header))
    (out / "references.json").write_text(json.dumps(ref_info, indent=2) + "\n")
    failed = [s for s in slope_rows if s["flag"] == "SHALLOW"]
    for s in failed:
        print(f"SLOPE CHECK FAILED: {s['scene']} {s['integrator']} seed {s['seed']}: slope "
              f"{s['slope_work']:+.2f} > {-1 + margin:+.2f}", file=sys.stderr)  # fmt: skip
    print(f"wrote {out}/ (results.csv, slopes.csv, README.md, plots)")
    return bool(failed)


def _check(rows: list[dict[str, Any]], args: argparse.Namespace, out: Path,
           report: Any) -> tuple[list[dict[str, Any]], Any, float, str]:  # fmt: skip
    """Slopes with the margin from this run's seeds, else from a calibration file."""
    cal = report.calibrate(report.slopes(rows, report.DEFAULT_MARGIN))
    if cal is not None:
        cal["created"] = dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
        cal["seeds"] = args.seeds
        (out / "calibration.json").write_text(json.dumps(cal, indent=2) + "\n")
        margin, how = cal["margin"], f"calibrated in this run (3 x sigma {cal['sigma']:.3f})"
    else:
        path = args.calibration or (out / "calibration.json")
        if not Path(path).is_file():
            path = DOCS / "quick" / "calibration.json"
        margin, how = report.load_margin(path)
    return report.slopes(rows, margin), cal, margin, how


def _row(label: str, integ: str, seed: int, budget: float, r: Any, ref: Any,
         flip: bool) -> dict[str, Any]:  # fmt: skip
    from . import metrics

    c, t = r.counts, r.timing
    err = metrics.errors(r.image, ref.image, ref.floor, flip=flip)
    large, muts = c.get("large_steps", 0.0), c.get("mutations", 0.0)
    la = c.get("large_accepted", 0.0)
    mlt = r.settings.integrator in MLT_INTEGRATORS
    return {
        "scene": label, "integrator": integ, "seed": seed, "budget": budget,
        "chosen": (r.meta.get("auto") or {}).get("chosen", r.settings.integrator),
        "seconds": r.wall_seconds, "mutations_or_samples": r.work, **err,
        "width": r.image.shape[1], "height": r.image.shape[0],
        "spp": "" if mlt else r.settings.spp,
        "mpp": r.settings.mpp if mlt else "",
        "bootstrap": r.settings.bootstrap if mlt else "",
        "chains": r.settings.chains if mlt else "",
        "bootstrap_seconds": r.bootstrap_seconds, "probe_seconds": r.probe_seconds,
        "rays": c.get("rays", 0.0), "rays_per_second": t["rays_per_second"],
        "vertices_per_second": t["vertices_per_second"],
        "work_per_second": t["work_per_second"], "embree_share": t["embree_share"],
        "acceptance": t["acceptance"] if muts else "",
        "large_acceptance": la / large if large else "",
        "small_acceptance": (c.get("accepted", 0.0) - la) / (muts - large) if muts > large else "",
        "nonfinite": c.get("nonfinite", 0.0),
        "image_mean": float(np.mean(r.image)), "reference_mean": float(np.mean(ref.image)),
    }  # fmt: skip


def machine() -> str:
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return (
        f"{model}, {os.cpu_count()} cores, {platform.system()} {platform.release()}, "
        f"Python {platform.python_version()}"
    )


def _header(args: argparse.Namespace, cfg: dict[str, Any], seconds: float, margin: float,
            how: str, flip: bool) -> dict[str, str]:  # fmt: skip
    from mltfarm import __version__

    try:
        commit = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            cwd=DOCS.parent.parent,
            check=False,
        ).stdout.strip()
    except OSError:
        commit = ""
    argv = " ".join(getattr(args, "argv", []))
    return {
        "date": dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "machine": machine(), "workers": str(args.workers),
        "mltfarm": f"{__version__} (git {commit or '?'}, uncommitted changes possible)",
        "command": f"mltfarm bench {argv}".strip(),
        "budgets": " ".join(f"{b:g}" for b in cfg["budgets"]) + " s",
        "seeds": " ".join(map(str, args.seeds)),
        "slope margin": f"{margin:.2f}, {how}",
        "HDR-FLIP": "flip-evaluator" if flip else "not installed",
        "total time": f"{seconds:.0f} s",
    }  # fmt: skip

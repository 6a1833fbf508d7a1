"""results.csv, slopes.csv, the markdown report and the slope check."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

from . import metrics

COLUMNS = [
    "scene", "integrator", "chosen", "seed", "budget", "seconds", "mutations_or_samples", "relmse",
    "rmse", "chains", "relmse_corrected", "rmse_corrected", "mean_abs_rel", "flip", "floor_share",
    "width", "height", "spp", "mpp", "bootstrap", "bootstrap_seconds", "probe_seconds",
    "rays", "rays_per_second", "vertices_per_second", "work_per_second", "embree_share",
    "acceptance", "large_acceptance", "small_acceptance", "nonfinite", "nonfinite_pixels",
    "image_mean", "reference_mean",
]  # fmt: skip

# A Metropolis chain needs many mutations before its error falls as 1/work: with fewer
# mutations per chain than this at the smallest budget, the estimate is still dominated
# by the chain starts (the bootstrap resampling), and the slope is reported, not judged.
MIN_MUTATIONS_PER_CHAIN = 16

# Used when no calibration (slopes from >= 2 seeds) exists: see docs/benchmarks/README.md.
DEFAULT_MARGIN = 0.35
EXPECTED_SLOPE = -1.0


def write_csv(rows: list[dict[str, Any]], path: Path, columns: list[str] | None = None) -> Path:
    cols = columns or COLUMNS
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: _fmt(r.get(k)) for k in cols})
    return path


def read_csv(path: Path) -> list[dict[str, Any]]:
    with Path(path).open() as f:
        rows = list(csv.DictReader(f))
    out = []
    for r in rows:
        d: dict[str, Any] = {}
        for k, v in r.items():
            try:
                d[k] = float(v) if k not in ("scene", "integrator") and v != "" else v
            except ValueError:
                d[k] = v
        out.append(d)
    return out


def _fmt(v: Any) -> Any:
    if isinstance(v, float):
        return f"{v:.6g}"
    return "" if v is None else v


def slopes(rows: list[dict[str, Any]], margin: float) -> list[dict[str, Any]]:
    """Fitted log-log slopes per (scene, integrator, seed), against wall seconds and
    against work (samples or mutations, which is what the check judges: it does not
    depend on how busy the machine was), with a flag."""
    out = []
    keys = dict.fromkeys((r["scene"], r["integrator"], r["seed"]) for r in rows)
    for scene, integ, seed in keys:
        sel = [r for r in rows if (r["scene"], r["integrator"], r["seed"]) == (scene, integ, seed)]
        e = [r["relmse_corrected"] for r in sel]
        ft = metrics.fit_slope([r["seconds"] for r in sel], e)
        fw = metrics.fit_slope([r["mutations_or_samples"] for r in sel], e)
        per_chain = min(
            (r["mutations_or_samples"] / float(r["chains"]) for r in sel if r.get("chains")),
            default=float("inf"),
        )
        if not math.isfinite(fw.slope):
            flag = "n/a"
        elif per_chain < MIN_MUTATIONS_PER_CHAIN:
            flag = "start-up"  # not judged: too few mutations per chain
        elif fw.slope > EXPECTED_SLOPE + margin:
            flag = "SHALLOW"  # bias, start-up bias or stuck chains
        elif fw.slope < EXPECTED_SLOPE - margin:
            flag = "steep"  # informational (e.g. fixed overheads, floor over-subtracted)
        else:
            flag = "ok"
        out.append({"scene": scene, "integrator": integ, "seed": seed, "points": fw.n,
                    "slope_time": ft.slope, "slope_work": fw.slope, "r2_work": fw.r2,
                    "min_mutations_per_chain": per_chain if math.isfinite(per_chain) else "",
                    "margin": margin, "flag": flag})  # fmt: skip
    return out


def calibrate(slope_rows: list[dict[str, Any]]) -> dict[str, Any] | None:
    """The margin from the spread of slopes across seeds (None with a single seed)."""
    groups: dict[str, list[float]] = {}
    for r in slope_rows:
        if r["flag"] == "start-up":
            continue
        groups.setdefault(f"{r['scene']}/{r['integrator']}", []).append(r["slope_work"])
    if not any(len(v) >= 2 for v in groups.values()):
        return None
    margin, sigma = metrics.slope_margin(groups)
    return {"margin": margin, "sigma": sigma, "k": 3.0, "slopes": groups}


def load_margin(path: Path) -> tuple[float, str]:
    if Path(path).is_file():
        cal = json.loads(Path(path).read_text())
        return float(cal["margin"]), f"calibrated ({path.name}: 3 x sigma {cal['sigma']:.3f})"
    return DEFAULT_MARGIN, "default (no calibration)"


def _g(v: Any, spec: str = ".3g") -> str:
    if v is None or v == "" or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    return format(float(v), spec)


def markdown(rows: list[dict[str, Any]], slope_rows: list[dict[str, Any]],
             header: dict[str, str]) -> str:  # fmt: skip
    lines = ["# mltfarm benchmark", ""]
    lines += [f"- **{k}:** {v}" for k, v in header.items()]
    lines += ["", "relMSE is pbrt's MRSE (ε = 0.01); *corr.* subtracts the reference's own "
              "expected relMSE (from the spread of its independent parts). Work is samples "
              "(pt, bdpt) or mutations (pssmlt, mmlt); rays/s and work/s are per wall second "
              "of the render on all workers; Embree share = time inside embreex / worker CPU "
              "time.", ""]  # fmt: skip
    for scene in dict.fromkeys(r["scene"] for r in rows):
        sel = [r for r in rows if r["scene"] == scene]
        lines += [f"## {scene} ({int(sel[0]['width'])}×{int(sel[0]['height'])})", "",
                  "| integrator | seed | budget s | wall s | work | relMSE | relMSE corr. | RMSE "
                  "| mean abs rel | FLIP | rays/s | Embree | work/s | accept (large/small) "
                  "| non-finite |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
        for r in sel:
            acc = "–"
            if r["integrator"] in ("pssmlt", "mmlt", "mlt"):
                acc = (f"{_g(r['acceptance'], '.1%')} ({_g(r['large_acceptance'], '.1%')}/"
                       f"{_g(r['small_acceptance'], '.1%')})")  # fmt: skip
            lines.append(
                f"| {r['integrator']} | {int(r['seed'])} | {_g(r['budget'], 'g')} "
                f"| {_g(r['seconds'], '.2f')} | {_g(r['mutations_or_samples'], '.3g')} "
                f"| {_g(r['relmse'])} | {_g(r['relmse_corrected'])} | {_g(r['rmse'])} "
                f"| {_g(r['mean_abs_rel'])} | {_g(r['flip'])} | {_g(r['rays_per_second'], '.3g')} "
                f"| {_g(r['embree_share'], '.1%')} | {_g(r['work_per_second'], '.3g')} | {acc} "
                f"| {int(r['nonfinite'])} |"
            )
        lines.append("")
        lines += _ratios(sel)
    lines += ["## Convergence-rate check", "",
              "Slope of log(relMSE corr.) against log(work) and log(wall time); expected −1 "
              "for an unbiased estimator. SHALLOW fails the check; *start-up* (fewer than "
              f"{MIN_MUTATIONS_PER_CHAIN} mutations per chain at the smallest budget) is "
              "reported, not judged.", "",
              "| scene | integrator | seed | points | slope (work) | slope (time) | R² | margin "
              "| flag |", "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for s in slope_rows:
        lines.append(f"| {s['scene']} | {s['integrator']} | {int(s['seed'])} | {s['points']} "
                     f"| {_g(s['slope_work'], '+.2f')} | {_g(s['slope_time'], '+.2f')} "
                     f"| {_g(s['r2_work'], '.2f')} | {_g(s['margin'], '.2f')} "
                     f"| {s['flag']} |")  # fmt: skip
    return "\n".join(lines) + "\n"


def _ratios(sel: list[dict[str, Any]]) -> list[str]:
    """Equal-budget relMSE ratios to bdpt (and pt), averaged over seeds."""
    integs = list(dict.fromkeys(r["integrator"] for r in sel))
    budgets = sorted({float(r["budget"]) for r in sel})
    base = [b for b in ("bdpt", "pt") if b in integs]
    if not base or len(integs) < 2:
        return []

    def mean_err(integ: str, b: float) -> float:  # noqa: E306
        v = [r["relmse_corrected"] for r in sel if r["integrator"] == integ and r["budget"] == b]
        return sum(v) / len(v) if v else float("nan")

    out = ["Equal-budget relMSE ratios (corr., mean over seeds; equal budget, not measured "
           "wall time):", "",
           "| integrator | " + " | ".join(f"{b:g} s vs {x}" for b in budgets for x in base) + " |",
           "|---|" + "---|" * (len(budgets) * len(base))]  # fmt: skip
    for integ in integs:
        cells = [_g(mean_err(integ, b) / mean_err(x, b), ".2f") for b in budgets for x in base]
        out.append(f"| {integ} | " + " | ".join(cells) + " |")
    return out + [""]

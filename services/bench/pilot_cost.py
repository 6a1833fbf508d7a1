"""Refit auto's cost weights (:data:`~mltfarm.services.render.pilot.COST_WEIGHTS` and
:data:`~mltfarm.services.render.pilot.SETUP_WEIGHTS`).

The pilot prices a candidate's main run by what its pieces counted (rays, shaded
vertices, mutations, samples, bootstrap samples), so the weights must say what those
items cost in a *main run*: full-width chain units and full batches, not the pilot's
small passes. This bench runs, in this process, per scene and integrator, what a job's
main run is made of: pt and bdpt units, and for the Metropolis family its bootstrap
parts (the setup weights) and one chain unit of the integrator's default width, its
chains a few hundred mutations long (the chain weights). It fits core-seconds per item
by non-negative least squares on their wall times, and prints wall seconds over counted
cost with the current and the fitted weights (1.0 is right) and the fitted tables.

    python -m mltfarm.services.bench.pilot_cost --scenes cornell door egg pool

(Fitted on the pilot's own pieces instead, the chain weights came out 1.4x (pt) to
2.4x (mlt) under a farm's main run, unevenly, because an MLT piece is mostly bootstrap:
auto then took mlt for 1.7x cheaper against pt than it ran.)

Timings are this machine's: run it on a quiet one. The choice stays deterministic
whatever the weights say; wrong weights only make auto choose less well.
"""

from __future__ import annotations

import argparse
import time
from collections import defaultdict
from typing import Any

import numpy as np
from mltfarm.services.bench import BUDGET_SCENES
from mltfarm.services.render import integrators, kernel, pilot

CHAIN_ITEMS = ("rays", "vertices", "mutations", "samples")
SETUP_ITEMS = ("rays", "bootstrap")
RES = BUDGET_SCENES
MUTATIONS_PER_CHAIN = 300  # about a 60 s open render's at these resolutions, on 2 cores
UNIT_SECONDS = 2.0  # roughly, per timed pt or bdpt unit


def _nnls(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Non-negative least squares by active-set elimination (few columns)."""
    keep = list(range(a.shape[1]))
    while True:
        x, *_ = np.linalg.lstsq(a[:, keep], b, rcond=None)
        if np.all(x >= 0) or not keep:
            out = np.zeros(a.shape[1])
            out[keep] = x
            return out
        keep.pop(int(np.argmin(x)))


def _timed(fn: Any, ctx: Any) -> tuple[Any, float, float]:
    r0, t0 = ctx.accel.rays, time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0, float(ctx.accel.rays - r0)


def _chain_row(counts: dict[str, float], rays: float) -> list[float]:
    c = {**counts, "rays": rays,
         "samples": counts.get("samples", 0.0) + counts.get("direct_samples", 0.0)}  # fmt: skip
    return [float(c.get(k, 0.0)) for k in CHAIN_ITEMS]


def measure(scene_name: str, name: str, seed: int) -> tuple[list, list]:
    """([(chain row, seconds)], [(setup row, seconds)]) of one main-run-like render."""
    scene = kernel.load_job_scene(scene_name)
    w, h = RES.get(scene_name, (64, 64))
    base = kernel.RenderSettings(integrator=name, seed=seed + 1, width=w, height=h)
    ctx = kernel.context(scene, base)
    if not integrators.get(name).traits.metropolis:
        # time one unit of the default spp, then render one scaled to about UNIT_SECONDS
        _, secs, _ = _timed(lambda: kernel.run_unit(scene, base, 0, None), ctx)
        spp = max(1, round(base.spp * UNIT_SECONDS / max(secs, 1e-3)))
        s = kernel.RenderSettings(integrator=name, seed=seed + 1, width=w, height=h, spp=spp)
        res, secs, rays = _timed(lambda: kernel.run_unit(scene, s, 0, None), ctx)
        return [(_chain_row(res.counts, rays), secs)], []
    cpu = integrators.get(name).traits.chains_per_unit
    s = kernel.RenderSettings(integrator=name, seed=seed + 1, width=w, height=h,
                              bootstrap=1 << 17, chains=cpu,
                              mpp=MUTATIONS_PER_CHAIN * cpu / (w * h))  # fmt: skip
    setup = []
    parts = []
    for a, b in kernel.plan(scene, s).bootstrap_ranges:
        part, secs, rays = _timed(lambda a=a, b=b: kernel.run_bootstrap(scene, s, a, b), ctx)
        parts.append(part)
        setup.append(([rays, float(b - a)], secs))
    norm = kernel.finish_bootstrap(scene, s, parts)
    res, secs, rays = _timed(lambda: kernel.run_unit(scene, s, 0, norm), ctx)
    return [(_chain_row(res.counts, rays), secs)], setup


def _fit(rows: dict[str, list], items: tuple[str, ...], current: dict[str, dict[str, float]],
         title: str) -> dict[str, dict[str, float]]:  # fmt: skip
    print(f"\n{title}\n")
    print("| integrator | runs | seconds / cost (current) | seconds / cost (fitted) | fit |")
    print("|---|---|---|---|---|")
    fitted = {}
    for n, rs in rows.items():
        A = np.array([r for r, _ in rs])
        t = np.array([secs for _, secs in rs])
        w = _nnls(A, t)
        fitted[n] = {k: float(f"{v:.3g}") for k, v in zip(items, w, strict=True) if v > 0}
        cur = A @ np.array([current.get(n, {}).get(k, 0.0) for k in items])
        print(f"| {n} | {len(rs)} | {t.sum() / max(cur.sum(), 1e-300):.2f} | "
              f"{t.sum() / max((A @ w).sum(), 1e-300):.2f} | {fitted[n]} |")  # fmt: skip
    return fitted


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m mltfarm.services.bench.pilot_cost")
    ap.add_argument("--scenes", nargs="+", default=["cornell", "door", "egg", "pool"])
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--integrators", nargs="+", default=integrators.names())
    a = ap.parse_args(argv)
    kernel.warm_up()
    chain: dict[str, list] = defaultdict(list)
    setup: dict[str, list] = defaultdict(list)
    for scene_name in a.scenes:
        for name in a.integrators:
            for seed in range(a.seeds):
                c, su = measure(scene_name, name, seed)
                chain[name] += c
                setup[name] += su
                print(f"{scene_name} {name} seed {seed}: chain {c[0][1]:.2f} s {c[0][0]}",
                      flush=True)  # fmt: skip
    fc = _fit(chain, CHAIN_ITEMS, pilot.COST_WEIGHTS, "chain weights (main-run units)")
    fs = _fit({n: r for n, r in setup.items() if r}, SETUP_ITEMS, pilot.SETUP_WEIGHTS,
              "setup weights (bootstrap parts)")  # fmt: skip
    pt = [secs / r[CHAIN_ITEMS.index("samples")] for r, secs in chain.get("pt", [])]
    print("\nCOST_WEIGHTS =", fc)
    print("SETUP_WEIGHTS =", fs)
    if pt:
        print(f"PT_SAMPLE_COST = {float(np.median(pt)):.3g}  # pt's median over {len(pt)} runs")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Refit auto's cost weights (:data:`~mltfarm.services.render.pilot.COST_WEIGHTS`).

Runs every pilot piece of ``auto`` on a few scenes, in this process, and fits core-seconds
per counted item (rays, shaded vertices, mutations, samples, bootstrap samples) by
non-negative least squares on the pieces' wall times. Prints the fit and, per integrator,
wall seconds over counted cost with the current and the fitted weights (1.0 is right).

    python -m mltfarm.services.bench.pilot_cost --scenes cornell door egg pool

Timings are this machine's: run it on a quiet one. The choice stays deterministic
whatever the weights say; wrong weights only make auto choose less well.
"""

from __future__ import annotations

import argparse
from collections import defaultdict

import numpy as np
from mltfarm.services.render import kernel, pilot

ITEMS = ("rays", "vertices", "mutations", "samples", "bootstrap")


def _rows(part: kernel.PilotPart) -> list[float]:
    c = part.counts
    return [c.get("rays", 0.0) + c.get("setup_rays", 0.0), c.get("vertices", 0.0),
            c.get("mutations", 0.0), c.get("samples", 0.0),
            c.get("setup_bootstrap", 0.0)]  # fmt: skip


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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m mltfarm.services.bench.pilot_cost")
    ap.add_argument("--scenes", nargs="+", default=["cornell", "door", "egg", "pool"])
    ap.add_argument("--seeds", type=int, default=2)
    a = ap.parse_args(argv)
    kernel.warm_up()
    rows, secs, names = [], [], []
    for name in a.scenes:
        scene = kernel.load_job_scene(name)
        for seed in range(a.seeds):
            s = kernel.RenderSettings(integrator=kernel.AUTO, seed=seed)
            cands, _ = pilot.candidates(kernel.analysis.of(kernel.context(scene, s)))
            for j in range(kernel.plan(scene, s).pilot):
                p = kernel.run_pilot(scene, s, j)
                if p.passes:
                    rows.append(_rows(p))
                    secs.append(p.seconds)
                    names.append(cands[j // pilot.PIECES])
    A, t = np.array(rows), np.array(secs)
    w = _nnls(A, t)
    print("| item | current weight | fitted weight |\n|---|---|---|")
    for k, v in zip(ITEMS, w, strict=True):
        print(f"| {k} | {pilot.COST_WEIGHTS[k]:.3g} | {v:.3g} |")
    cur = A @ np.array([pilot.COST_WEIGHTS[k] for k in ITEMS])
    fit = A @ w
    by: dict[str, list[int]] = defaultdict(list)
    for i, n in enumerate(names):
        by[n].append(i)
    print("\n| integrator | pieces | seconds / cost (current) | seconds / cost (fitted) |")
    print("|---|---|---|---|")
    for n, idx in by.items():
        print(f"| {n} | {len(idx)} | {t[idx].sum() / cur[idx].sum():.2f} | "
              f"{t[idx].sum() / fit[idx].sum():.2f} |")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

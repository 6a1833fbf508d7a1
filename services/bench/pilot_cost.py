"""Refit auto's cost weights (:data:`~mltfarm.services.render.pilot.COST_WEIGHTS`).

Runs every pilot piece of ``auto`` on a few scenes, in this process, and fits, per
integrator, core-seconds per counted item (rays, shaded vertices, mutations, samples,
bootstrap samples) by non-negative least squares on the pieces' wall times. Prints wall
seconds over counted cost with the current and the fitted weights (1.0 is right) and the
fitted ``COST_WEIGHTS``.

    python -m mltfarm.services.bench.pilot_cost --scenes cornell door egg pool

Timings are this machine's: run it on a quiet one. The choice stays deterministic
whatever the weights say; wrong weights only make auto choose less well.
"""

from __future__ import annotations

import argparse
from collections import defaultdict

import numpy as np
from mltfarm.services.render import integrators, kernel, pilot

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
            for j in range(kernel.plan(scene, s).pilot):
                p = kernel.run_pilot(scene, s, j)
                if p.passes:  # not pruned
                    rows.append(_rows(p))
                    secs.append(p.seconds)
                    names.append(integrators.names()[j // pilot.PIECES])
    A, t = np.array(rows), np.array(secs)
    by: dict[str, list[int]] = defaultdict(list)
    for i, n in enumerate(names):
        by[n].append(i)
    print("| integrator | pieces | seconds / cost (current) | seconds / cost (fitted) | fit |")
    print("|---|---|---|---|---|")
    fitted = {}
    for n, idx in by.items():
        w = _nnls(A[idx], t[idx])
        fitted[n] = {k: float(f"{v:.3g}") for k, v in zip(ITEMS, w, strict=True)}
        cur = A[idx] @ np.array([pilot.COST_WEIGHTS[n].get(k, 0.0) for k in ITEMS])
        print(f"| {n} | {len(idx)} | {t[idx].sum() / cur.sum():.2f} | "
              f"{t[idx].sum() / (A[idx] @ w).sum():.2f} | {fitted[n]} |")  # fmt: skip
    print("\nCOST_WEIGHTS =", fitted)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

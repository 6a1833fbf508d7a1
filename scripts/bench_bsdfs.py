"""Time bsdfs.sample + eval + pdf on 1M lanes of mixed materials (issue 12).

Run from a checkout's root (the ``mltfarm`` found from the current directory is timed),
so the same script measures main and a branch back to back::

    cd /work/main && python /path/to/scripts/bench_bsdfs.py
    cd <worktree> && python scripts/bench_bsdfs.py

Prints one JSON line: the first call (compile or cache load for numba code) and the
best of ``--repeat`` warm calls of each function.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.getcwd())

import numpy as np  # noqa: E402
from mltfarm.services.render import bsdfs  # noqa: E402
from mltfarm.services.render.scene.compiled import (  # noqa: E402
    BECKMANN,
    CONDUCTOR,
    DIELECTRIC,
    DIFFUSE,
    GGX,
    ROUGHCONDUCTOR,
    MaterialTable,
)

ROWS = [
    dict(kind=DIFFUSE),
    dict(kind=DIFFUSE, twosided=True),
    dict(kind=CONDUCTOR),
    dict(kind=CONDUCTOR, mirror=True),
    dict(kind=DIELECTRIC, eta=(1.5, 1.5, 1.5)),
    dict(kind=ROUGHCONDUCTOR, alpha=0.3, dist=GGX),
    dict(kind=ROUGHCONDUCTOR, alpha=0.2, dist=BECKMANN, twosided=True),
]


def table() -> MaterialTable:
    def col(key, default, dtype=np.float64):
        return np.array([r.get(key, default) for r in ROWS], dtype=dtype)

    return MaterialTable(
        names=[f"m{i}" for i in range(len(ROWS))],
        kind=col("kind", DIFFUSE, np.int32),
        twosided=col("twosided", False, bool),
        reflectance=col("R", (0.9, 0.6, 0.3)),
        transmittance=col("T", (1.0, 1.0, 1.0)),
        eta=col("eta", (0.143, 0.374, 1.442)),
        k=col("k", (3.983, 2.385, 1.603)),
        perfect_mirror=col("mirror", False, bool),
        alpha=col("alpha", 0.0),
        distribution=col("dist", GGX, np.int32),
    )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    n = args.n
    mt = table()
    mid = rng.integers(0, len(ROWS), n).astype(np.int32)
    wo = rng.normal(size=(n, 3))
    wo /= np.linalg.norm(wo, axis=1)[:, None]
    u1, u2 = rng.random(n), rng.random((n, 2))

    def run() -> tuple[float, float, float]:
        t0 = time.perf_counter()
        s = bsdfs.sample(mt, mid, wo, u1, u2)
        t1 = time.perf_counter()
        bsdfs.eval(mt, mid, wo, s.wi)
        t2 = time.perf_counter()
        bsdfs.pdf(mt, mid, wo, s.wi)
        t3 = time.perf_counter()
        return t1 - t0, t2 - t1, t3 - t2

    t0 = time.perf_counter()
    run_small = [mt, mid[:8], wo[:8]]
    s = bsdfs.sample(*run_small, u1[:8], u2[:8])
    bsdfs.eval(*run_small, s.wi)
    bsdfs.pdf(*run_small, s.wi)
    first = time.perf_counter() - t0
    best = [min(x) for x in zip(*(run() for _ in range(args.repeat)), strict=True)]
    print(json.dumps({
        "root": os.getcwd(), "n": n, "first_call_s": round(first, 3),
        "sample_s": round(best[0], 4), "eval_s": round(best[1], 4), "pdf_s": round(best[2], 4),
        "total_s": round(sum(best), 4),
    }))  # fmt: skip


if __name__ == "__main__":
    main()

"""Chain width (issue 13, item 6): a unit's mutations/s against the number of chains it
advances in lockstep, per Metropolis integrator.

    python -m mltfarm.services.bench.width --scene door --widths 256 1024 4096 16384

For each integrator and width w, one process runs one chain unit of w chains
(``options["chains_per_unit"] = w``) for ``--steps`` lockstep mutations, after a
warm-up unit, and the table gives mutations/s, the share of the time inside Embree and
the seconds per lockstep step (how finely a deadline can cut the unit). One bootstrap
per integrator serves every width (it does not depend on the chains). Wider units
amortize the per-step Python and Embree call overhead; past the point where that is
paid off, they only make a unit's state (and a deadline's granularity) larger, so the
integrators' ``Traits.chains_per_unit`` is the narrowest width within 5 % of the best.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from typing import Any

from mltfarm.services.render import integrators, kernel


def _bootstrap_parts(scene: Any, s: kernel.RenderSettings) -> list[Any]:
    pl = kernel.plan(scene, s)
    return [kernel.run_bootstrap(scene, s, a, b) for a, b in pl.bootstrap_ranges]


def measure(scene: Any, integrator: str, widths: list[int], steps: int,
            res: tuple[int, int], bootstrap: int) -> list[dict[str, Any]]:  # fmt: skip
    w, h = res
    base = kernel.RenderSettings(integrator=integrator, seed=1, width=w, height=h,
                                 bootstrap=bootstrap, chains=max(widths))  # fmt: skip
    parts = _bootstrap_parts(scene, base)
    rows = []
    for i, width in enumerate([widths[0], *widths]):  # the first run is the warm-up
        s = dataclasses.replace(base, chains=width, mpp=steps * width / (w * h),
                                options={**base.options, "chains_per_unit": width})  # fmt: skip
        norm = kernel.finish_bootstrap(scene, s, parts)
        t0 = time.perf_counter()
        r = kernel.run_unit(scene, s, 0, norm)
        dt = time.perf_counter() - t0
        if i == 0:
            continue
        c = r.counts
        rows.append({"integrator": integrator, "chains": width,
                     "mutations_per_s": c["mutations"] / dt,
                     "embree_share": c.get("embree_seconds", 0.0) / max(c["seconds"], 1e-12),
                     "seconds_per_step": dt / steps, "acceptance": c.get("accepted", 0.0)
                     / max(c["mutations"], 1.0)})  # fmt: skip
        print(f"  {integrator} x{width}: {rows[-1]}", file=sys.stderr, flush=True)
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m mltfarm.services.bench.width",
                                 description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    ap.add_argument("--scene", default="door")
    ap.add_argument("--integrators", nargs="+", default=["pssmlt", "mmlt", "mlt"])
    ap.add_argument("--widths", nargs="+", type=int, default=[256, 1024, 4096, 8192, 16384])
    ap.add_argument("--steps", type=int, default=32)
    ap.add_argument("--res", nargs=2, type=int, default=[160, 90])
    ap.add_argument("--bootstrap", type=int, default=65536)
    ap.add_argument("--json", help="also write the rows here")
    a = ap.parse_args(argv)
    scene = kernel.load_job_scene(a.scene)
    kernel.warm_up()
    rows: list[dict[str, Any]] = []
    for integ in a.integrators:
        rows += measure(scene, integ, a.widths, a.steps, tuple(a.res), a.bootstrap)
    print(f"\nchain width on {a.scene} {a.res[0]}x{a.res[1]}, one process, {a.steps} steps")
    print("| integrator | chains | mutations/s | in Embree | s/step | acceptance | default |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        default = integrators.get(r["integrator"]).traits.chains_per_unit == r["chains"]
        print(f"| {r['integrator']} | {r['chains']} | {r['mutations_per_s']:,.0f} | "
              f"{100 * r['embree_share']:.0f}% | {r['seconds_per_step']:.3f} | "
              f"{r['acceptance']:.3f} | {'yes' if default else ''} |")  # fmt: skip
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rows, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())

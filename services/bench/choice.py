"""auto's choice (issue 18), the pilot alone: for each scene and seed, what the pilot of an
open-ended farm render of ``--seconds`` on ``--slots`` slots chooses, and each
candidate's estimated relMSE over the chosen one's. Compare with the measured table of
``python -m mltfarm.bench_farm budget`` (docs/benchmarks/budget.md).

    python -m mltfarm.services.bench.choice --seconds 60 --seeds 1 2 3

The pilot's work, and so its choice, is the same for every budget at or past the cap
(pilot.PILOT_MAX_CORE_SECONDS, 60 s on 2 slots); a shorter budget gets a smaller pilot.
"""

from __future__ import annotations

import argparse
import time

from mltfarm.services.bench import BUDGET_SCENES
from mltfarm.services.render import kernel


def choice(scene_name: str, res: tuple[int, int], seed: int, seconds: float, slots: int
           ) -> tuple[str, dict[str, float], float]:  # fmt: skip
    """(chosen, {candidate: estimated relMSE}, the pilot's seconds in this process)."""
    scene = kernel.load_job_scene(scene_name)
    t0 = time.perf_counter()
    s = kernel.RenderSettings(integrator=kernel.AUTO, width=res[0], height=res[1], seed=seed,
                              time_budget=seconds)  # fmt: skip
    s = kernel.for_time_budget(scene, s, slots=slots)
    parts = [kernel.run_pilot(scene, s, j) for j in range(kernel.plan(scene, s).pilot)]
    report = kernel.choose(scene, s, parts)[0].options["auto"]
    est = {n: float(c["rel_mse"]) for n, c in report["candidates"].items()}
    return str(report["chosen"]), est, time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m mltfarm.services.bench.choice")
    ap.add_argument("--scenes", nargs="+", default=list(BUDGET_SCENES))
    ap.add_argument("--seeds", nargs="+", type=int, default=[1, 2, 3])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--slots", type=int, default=2)
    a = ap.parse_args(argv)
    kernel.warm_up()
    print(f"auto's choice at --time {a.seconds:g} on {a.slots} slots (estimate / chosen's)\n")
    print("| scene | seed | chose | estimates | pilot (s, one process) |")
    print("|---|---|---|---|---|")
    for name in a.scenes:
        for seed in a.seeds:
            chosen, est, secs = choice(name, BUDGET_SCENES.get(name, (64, 64)), seed, a.seconds,
                                       a.slots)  # fmt: skip
            ratios = ", ".join(f"{n} {v / est[chosen]:.2f}" for n, v in est.items())
            print(f"| {name} | {seed} | {chosen} | {ratios} | {secs:.1f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Speed numbers for issue 2 and issue 3 (``python -m mltfarm.services.bench.speed``).

Tables (markdown on stdout, and ``--out DIR/speed.md`` + ``speed.json``):

1. pt on cornell and door, 1 and 2 workers: path vertices/s, samples/s, rays/s and the
   share of worker time inside embreex (counts['embree_seconds'] / counts['seconds']);
   1b. the same for bdpt on door and a Mitsuba XML scene with glass (``--bdpt-scenes``).
2. pssmlt, mmlt and mlt on cornell and door, 1 and 2 workers: mutations/s (chain phase only,
   bootstrap excluded), acceptance, Embree share.
3. samples/s of our pt against Mitsuba 3's llvm_ad_rgb ``path`` on the same exported XML
   scene, same resolution and max_depth, same machine, alternated ``--repeat`` times in
   this run (medians, with each pair's ratio and the load average).
4. a 1M-triangle heightfield (PLY, loaded via a native scene file): load time, BVH build,
   a small render, and peak RSS (in a fresh subprocess).
5. equal-time relMSE on door for pt, bdpt, pssmlt, mmlt and Mitsuba 3's path
   (``--eq-integrators``) at ``--budgets`` (default 60 240) against a stored reference at
   the same resolution (see ``--eq-res``), with ratios to bdpt, pt and Mitsuba.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from mltfarm.services.render import kernel

from .runner import Pool, render_for_budget

# A Mitsuba XML scene with a glass sphere and a mirror (the repository's reference scene).
GLASS_XML = Path(__file__).resolve().parents[2] / "tests" / "reference" / "glass_mirror.xml"


def _scene(name: str) -> Any:
    return kernel.load_job_scene(name)


def pt_table(
    scenes: list[str], workers: list[int], seconds: float, res: tuple[int, int] | None,
    integrator: str = "pt",
) -> list[dict]:  # fmt: skip
    """Throughput of a sampled integrator (pt or bdpt) for a time budget."""
    rows = []
    for name in scenes:
        scene = _scene(name)
        for nw in workers:
            s = kernel.RenderSettings(integrator=integrator, seed=1,
                                      width=res[0] if res else None,
                                      height=res[1] if res else None)  # fmt: skip
            with Pool(nw, inline=False) as pool:
                pool.warm(scene, s)
                r = render_for_budget(pool, scene, s, seconds)
            c, t = r.counts, r.timing
            h, w = r.image.shape[:2]
            rows.append({"scene": Path(name).stem, "integrator": integrator, "workers": nw,
                         "res": f"{w}x{h}",
                         "wall_s": r.wall_seconds, "samples_per_s": c["samples"] / r.wall_seconds,
                         "vertices_per_s": t["vertices_per_second"],
                         "rays_per_s": t["rays_per_second"], "embree_share": t["embree_share"],
                         "nonfinite": c.get("nonfinite", 0.0)})  # fmt: skip
            print(f"  {integrator} {name} x{nw}: {rows[-1]}", file=sys.stderr, flush=True)
    return rows


def mlt_table(
    scenes: list[str], workers: list[int], seconds: float, res: tuple[int, int] | None
) -> list[dict]:
    rows = []
    for name in scenes:
        scene = _scene(name)
        for integ in ("pssmlt", "mmlt", "mlt"):
            for nw in workers:
                s = kernel.RenderSettings(integrator=integ, seed=1, width=res[0] if res else None,
                                          height=res[1] if res else None)  # fmt: skip
                with Pool(nw, inline=False) as pool:
                    pool.warm(scene, s)
                    r = render_for_budget(pool, scene, s, seconds)
                c, t = r.counts, r.timing
                chain_wall = max(r.wall_seconds - r.bootstrap_seconds, 1e-9)
                rows.append({"scene": name, "integrator": integ, "workers": nw,
                             "wall_s": r.wall_seconds, "bootstrap_s": r.bootstrap_seconds,
                             "bootstrap": r.settings.bootstrap,
                             "mutations": c.get("mutations", 0.0),
                             "mutations_per_s": c.get("mutations", 0.0) / chain_wall,
                             "acceptance": t["acceptance"],
                             "large_acceptance": c.get("large_accepted", 0.0)
                             / max(c.get("large_steps", 0.0), 1.0),
                             "rays_per_s": t["rays_per_second"], "embree_share": t["embree_share"],
                             "nonfinite": c.get("nonfinite", 0.0)})  # fmt: skip
                print(f"  {integ} {name} x{nw}: {rows[-1]}", file=sys.stderr, flush=True)
    return rows


def mitsuba_table(scenes: list[str], workers: int, seconds: float, res: tuple[int, int] | None,
                  repeat: int = 1) -> list[dict]:  # fmt: skip
    """Our pt and Mitsuba 3's path on the same exported XML, alternated ``repeat`` times
    in this run (the machine's load drifts: a ratio is only fair between neighbours),
    reported as medians; ``ratios`` lists each pair's ratio, ``load`` the 1-min load
    average before each pair. ``cpu_ratio`` compares samples per CPU-second (our
    workers' CPU time against Mitsuba's process CPU time over the same renders): on a
    shared machine it does not depend on the share of the cores each side was given."""
    from .references import export_for_mitsuba, mitsuba_variant

    if mitsuba_variant() is None:
        return [{"scene": s, "note": "Mitsuba 3 llvm_ad_rgb unavailable"} for s in scenes]
    rows = []
    for name in scenes:
        scene = _scene(name)
        s = kernel.RenderSettings(integrator="pt", seed=1, width=res[0] if res else None,
                                  height=res[1] if res else None)  # fmt: skip
        w, h, depth = s.resolved(scene)
        ours, theirs, ours_cpu, theirs_cpu, loads, shares = [], [], [], [], [], []
        with Pool(workers, inline=False) as pool, tempfile.TemporaryDirectory() as tmp:
            pool.warm(scene, s)
            mi = _Mitsuba(export_for_mitsuba(name, Path(tmp), w, h))
            spp = max(16, int(16 / max(mi.render(16, seed=0)[1], 1e-6) * seconds))
            for _ in range(max(1, repeat)):
                loads.append(os.getloadavg()[0])
                c0 = _pool_cpu(pool)
                r = render_for_budget(pool, scene, s, seconds)
                c1 = _pool_cpu(pool)
                ours.append(r.counts["samples"] / r.wall_seconds)
                ours_cpu.append(r.counts["samples"] / max(c1 - c0, 1e-9))
                shares.append(r.timing["embree_share"])
                img, wall, cpu = mi.render(spp)
                theirs.append(spp * w * h / wall)
                theirs_cpu.append(spp * w * h / cpu)
        ratios = [a / b for a, b in zip(ours, theirs, strict=True)]
        cpu_ratios = [a / b for a, b in zip(ours_cpu, theirs_cpu, strict=True)]
        med = lambda x: float(np.median(x))  # noqa: E731
        rows.append({"scene": name, "res": f"{w}x{h}", "max_depth": depth, "workers": workers,
                     "ours_samples_per_s": med(ours), "ours_spp": r.settings.spp,
                     "ours_embree_share": med(shares),
                     "mitsuba_samples_per_s": med(theirs), "mitsuba_spp": spp,
                     "ratio": med(ratios), "ratios": " ".join(f"{x:.3f}" for x in ratios),
                     "ours_samples_per_cpu_s": med(ours_cpu),
                     "mitsuba_samples_per_cpu_s": med(theirs_cpu),
                     "cpu_ratio": med(cpu_ratios),
                     "cpu_ratios": " ".join(f"{x:.3f}" for x in cpu_ratios),
                     "load": " ".join(f"{x:.1f}" for x in loads),
                     "mean_ratio": float(np.mean(r.image) / np.mean(img))})  # fmt: skip
        print(f"  mitsuba {name}: {rows[-1]}", file=sys.stderr, flush=True)
    return rows


class _Mitsuba:
    """Mitsuba 3's llvm_ad_rgb ``path`` on one XML scene, loaded and JIT-warmed once."""

    def __init__(self, xml: Path) -> None:
        import mitsuba

        mitsuba.set_variant("llvm_ad_rgb")
        self.mi: Any = mitsuba
        self.scene = self.mi.load_file(str(xml))
        np.array(self.mi.render(self.scene, spp=1, seed=0))  # JIT warm-up, not timed

    def render(self, spp: int, seed: int = 1) -> tuple[np.ndarray, float, float]:
        """(H, W, 3) float64 image, wall seconds, CPU seconds of this process (Mitsuba's
        threads run in it; our pool's workers are other processes)."""
        c0, t0 = _self_cpu(), time.perf_counter()
        img = np.array(self.mi.render(self.scene, spp=spp, seed=seed), dtype=np.float64)
        return img[..., :3], time.perf_counter() - t0, _self_cpu() - c0


def _self_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _pool_cpu(pool: Pool) -> float:
    """CPU seconds the pool's worker processes have used so far (from /proc)."""
    procs = getattr(pool._ex, "_processes", None) or {}
    tick = os.sysconf("SC_CLK_TCK")
    total = 0.0
    for pid in list(procs):
        try:
            with open(f"/proc/{pid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        total += (int(fields[11]) + int(fields[12])) / tick  # utime, stime
    return total


_BIG_CHILD = r"""
import json, resource, sys, time
t0 = time.perf_counter()
from mltfarm.services.render import kernel
t_import = time.perf_counter() - t0
t0 = time.perf_counter()
kernel.warm_up()  # once per process, before a worker's first task (trimesh, the kernels)
t_warm = time.perf_counter() - t0
t0 = time.perf_counter()
scene = kernel.load_job_scene(sys.argv[1])
t_load = time.perf_counter() - t0
s = kernel.RenderSettings(integrator="pt", spp=4, seed=1, width=64, height=64)
t0 = time.perf_counter()
kernel.context(scene, s)
t_ctx = time.perf_counter() - t0
t0 = time.perf_counter()
pl = kernel.plan(scene, s)
res = [kernel.run_unit(scene, s, u, None) for u in range(pl.n_units)]
t_render = time.perf_counter() - t0
tot = kernel.merge_films(res)
img, _ = kernel.assemble(scene, s, tot, None, pl.n_units)
print(json.dumps({"import_s": t_import, "warm_up_s": t_warm, "load_s": t_load,
                  "context_bvh_s": t_ctx, "load_and_bvh_s": t_load + t_ctx,
                  "render_64x64x4spp_s": t_render, "finite": bool((img == img).all()),
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def big_mesh_table(n_side: int = 708) -> dict:
    """A (n_side-1)^2 * 2 triangle heightfield (708 -> 999,698 triangles) under a light."""
    from mltfarm.services.render.scene.mitsuba_export import write_ply

    with tempfile.TemporaryDirectory() as tmp:
        x = np.linspace(-1, 1, n_side)
        X, Z = np.meshgrid(x, x)
        Y = 0.05 * np.sin(12 * X) * np.cos(9 * Z)
        V = np.stack([X, Y, Z], -1).reshape(-1, 3)
        i = np.arange(n_side - 1)
        a = (i[:, None] * n_side + i[None, :]).ravel()
        F = np.concatenate([np.stack([a, a + n_side, a + 1], -1),
                            np.stack([a + 1, a + n_side, a + n_side + 1], -1)])  # fmt: skip
        t0 = time.perf_counter()
        _write_ply(write_ply, Path(tmp) / "field.ply", V, F)
        t_write = time.perf_counter() - t0
        scene = {
            "name": "heightfield", "film": {"width": 64, "height": 64}, "max_depth": 4,
            "camera": {"to_world": [[-1, 0, 0, 0], [0, 0.8, -0.6, 1.8], [0, -0.6, -0.8, 2.4],
                                    [0, 0, 0, 1]], "fov": 45},
            "materials": {"w": {"type": "diffuse", "reflectance": [0.6, 0.6, 0.6],
                                "twosided": True}},
            "shapes": [{"type": "file", "material": "w", "filename": "field.ply"},
                       {"type": "rectangle", "material": "w", "emission": [5, 5, 5],
                        "to_world": [[0.3, 0, 0, 0], [0, 0, 0.3, 1.5], [0, -0.3, 0, 0],
                                     [0, 0, 0, 1]]}],
        }  # fmt: skip
        path = Path(tmp) / "field.json"
        path.write_text(json.dumps(scene))
        out = subprocess.run([sys.executable, "-c", _BIG_CHILD, str(path)], capture_output=True,
                             text=True, check=False)  # fmt: skip
        if out.returncode != 0:
            return {"error": out.stderr.strip().splitlines()[-1] if out.stderr else "failed"}
        d = json.loads(out.stdout.strip().splitlines()[-1])
        d.update({"triangles": int(F.shape[0]), "ply_write_s": t_write})
        return d


def _write_ply(write_ply: Any, path: Path, V: np.ndarray, F: np.ndarray) -> None:
    try:
        write_ply(path, V, F)
    except TypeError:
        import trimesh

        trimesh.Trimesh(V, F, process=False).export(path)


def equal_time_table(budgets: list[float], workers: int, res: tuple[int, int], refs: Path,
                     integrators: list[str]) -> list[dict]:  # fmt: skip
    """relMSE on door at equal wall time; ``mitsuba`` is Mitsuba 3's llvm_ad_rgb ``path``
    on the exported XML, its spp fit to the budget from a timed 16-spp render (its JIT
    warm-up is not timed, as our pool's kernel warm-up is not)."""
    from . import metrics
    from .references import load_reference

    scene = _scene("door")
    base = kernel.RenderSettings(width=res[0], height=res[1])
    ref = load_reference(refs, "door", scene, base)
    rows: list[dict[str, Any]] = []
    with Pool(workers, inline=False) as pool:
        pool.warm(scene, base)
        for b in budgets:
            for integ in integrators:
                if integ == "mitsuba":
                    img, wall, work = mitsuba_for_budget(res, b)
                else:
                    s = kernel.RenderSettings(integrator=integ, seed=1, width=res[0],
                                              height=res[1])  # fmt: skip
                    r = render_for_budget(pool, scene, s, b)
                    img, wall, work = r.image, r.wall_seconds, r.work
                e = metrics.errors(img, ref.image, ref.floor, flip=False)
                rows.append({"budget": b, "integrator": integ, "wall_s": wall, "work": work,
                             "relmse": e["relmse"], "relmse_corrected": e["relmse_corrected"],
                             "floor_share": e["floor_share"], "rmse": e["rmse"]})  # fmt: skip
                print(f"  door {integ} {b:g}s: {rows[-1]}", file=sys.stderr, flush=True)
    by = {(r["budget"], r["integrator"]): r["relmse_corrected"] for r in rows}
    for row in rows:
        for other in ("bdpt", "pt", "mitsuba"):
            if (row["budget"], other) in by:
                row[f"vs_{other}"] = row["relmse_corrected"] / by[(row["budget"], other)]
    return rows


def mitsuba_for_budget(res: tuple[int, int], seconds: float, scene: str = "door"
                        ) -> tuple[np.ndarray, float, float]:  # fmt: skip
    """Mitsuba 3 PT of ``scene`` at ``res`` with its spp fit to ``seconds`` from a timed
    16-spp render: (image, wall seconds, samples)."""
    from .references import export_for_mitsuba, mitsuba_renders, mitsuba_variant

    if mitsuba_variant() is None:
        raise RuntimeError("Mitsuba 3 llvm_ad_rgb unavailable")
    with tempfile.TemporaryDirectory() as tmp:
        xml = export_for_mitsuba(scene, Path(tmp), *res)
        _, t16 = mitsuba_renders(xml, 16, [0])
        spp = max(16, int(16 / max(t16, 1e-6) * seconds))
        imgs, wall = mitsuba_renders(xml, spp, [1])
    return imgs[0].astype(np.float32), wall, float(spp * res[0] * res[1])


def md_table(rows: list[dict], title: str) -> str:
    if not rows:
        return ""
    cols = list(dict.fromkeys(k for r in rows for k in r))

    def f(v: Any) -> str:  # noqa: E306
        return f"{v:.4g}" if isinstance(v, float) else str(v)

    out = [f"### {title}", "", "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    out += ["| " + " | ".join(f(r.get(c, "")) for c in cols) + " |" for r in rows]
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    from .references import DEFAULT_DIR

    p = argparse.ArgumentParser(prog="python -m mltfarm.services.bench.speed")
    p.add_argument("--seconds", type=float, default=20.0, help="budget per throughput run")
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    p.add_argument("--scenes", nargs="+", default=["cornell", "door"])
    p.add_argument("--width", type=int)
    p.add_argument("--height", type=int)
    p.add_argument(
        "--repeat",
        type=int,
        default=1,
        help="alternate our pt and Mitsuba this many times (table 3; medians)",
    )
    p.add_argument("--budgets", type=float, nargs="+", default=[60.0, 240.0])
    p.add_argument("--eq-res", type=int, nargs=2, default=[144, 80], metavar=("W", "H"))
    eq = ["pt", "bdpt", "pssmlt", "mmlt", "mlt", "mitsuba"]
    p.add_argument("--eq-integrators", nargs="+", default=eq[:4] + ["mitsuba"], choices=eq)
    p.add_argument("--references", type=Path, default=DEFAULT_DIR)
    p.add_argument(
        "--only",
        nargs="+",
        choices=["pt", "bdpt", "mlt", "mitsuba", "mesh", "equal"],
        default=["pt", "bdpt", "mlt", "mitsuba", "mesh", "equal"],
    )
    p.add_argument(
        "--bdpt-scenes",
        nargs="+",
        default=["door", str(GLASS_XML)],
        help="bdpt throughput scenes (default: door and a Mitsuba XML with glass)",
    )
    p.add_argument("--out", type=Path)
    a = p.parse_args(argv)
    res = (a.width, a.height) if a.width and a.height else None
    result: dict[str, Any] = {"machine": _machine(), "date": time.strftime("%Y-%m-%d %H:%M UTC",
                              time.gmtime()), "cpu_count": os.cpu_count()}  # fmt: skip
    md = [f"# mltfarm speed ({result['date']}, {result['machine']})", ""]
    nw_max = max(a.workers)
    steps = [("pt", "1. pt throughput and Embree share (issue 2)",
              lambda: pt_table(a.scenes, a.workers, a.seconds, res)),
             ("bdpt", "1b. bdpt throughput and Embree share (issue 13)",
              lambda: pt_table(a.bdpt_scenes, a.workers, a.seconds, res, "bdpt")),
             ("mlt", "2. MLT mutations/s (issue 3)",
              lambda: mlt_table(a.scenes, a.workers, a.seconds, res)),
             ("mitsuba", f"3. pt vs Mitsuba 3 llvm_ad_rgb path, {nw_max} workers (issue 2)",
              lambda: mitsuba_table(a.scenes, nw_max, a.seconds, res, a.repeat)),
             ("mesh", "4. 1M-triangle scene (issue 2)", lambda: [big_mesh_table()]),
             ("equal", f"5. equal-time relMSE on door {a.eq_res[0]}x{a.eq_res[1]}, "
                       f"{nw_max} workers (issue 3)",
              lambda: equal_time_table(a.budgets, nw_max, tuple(a.eq_res),
                                       a.references, a.eq_integrators))]  # fmt: skip
    for key, title, fn in steps:
        if key not in a.only:
            continue
        try:
            rows = fn()
        except Exception as e:  # report and go on with the other tables
            rows = [{"error": f"{type(e).__name__}: {e}"}]
        result[key] = rows
        md.append(md_table(rows, title))
        print(md[-1], flush=True)
    if a.out:
        a.out.mkdir(parents=True, exist_ok=True)
        (a.out / "speed.md").write_text("\n".join(md))
        (a.out / "speed.json").write_text(json.dumps(result, indent=2, default=str) + "\n")
    return 0


def _machine() -> str:
    from . import machine

    return machine()


if __name__ == "__main__":
    raise SystemExit(main())

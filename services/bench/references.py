"""Reference images: long PT/BDPT renders of our own, cross-checked against Mitsuba 3.

A reference is the mean of K independent renders (different seeds) of the same scene at
the same resolution and max depth. The spread of the K parts gives the reference's own
expected error (its *floor*, see :func:`metrics.reference_floor`), which the benchmark
subtracts from measured relMSE. Where the scene exports to Mitsuba 3 XML, the same scene
is rendered by Mitsuba 3's ``path`` integrator (``llvm_ad_rgb``) with K seeds and compared
by image mean and 8x8 block means against the combined standard errors.

Files: ``<dir>/<label>-<W>x<H>-d<D>.exr`` (float32 RGB), with provenance metadata
(integrator, spp, parts, samples, seconds, seeds, scene_hash, resolution, max_depth,
floors, Mitsuba cross-check). :func:`load_reference` refuses a reference whose scene hash,
resolution or max depth does not match the scene being benchmarked.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import platform
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from mltfarm.services.render import kernel
from mltfarm.services.render.imageio import read_exr, write_exr

from . import metrics
from .runner import Pool, render

REPO = Path(__file__).resolve().parents[2]
DEFAULT_DIR = REPO / "references"
QUICK_DIR = DEFAULT_DIR / "quick"


class ReferenceError(RuntimeError):
    """A reference is missing or does not belong to the scene being benchmarked."""


class ReferenceMismatch(ReferenceError):  # noqa: N818 (the name says what it is)
    pass


@dataclass
class Reference:
    image: np.ndarray  # (H, W, 3) float32
    meta: dict[str, object]
    path: Path

    @property
    def floor(self) -> dict[str, float]:
        return {k: float(self.meta.get(k, 0.0)) for k in ("floor_relmse", "floor_mse")}  # type: ignore[arg-type]


def label_of(source: str | Path) -> str:
    p = Path(str(source))
    return p.stem if p.suffix else str(source)


def reference_path(directory: Path, label: str, w: int, h: int, depth: int) -> Path:
    return Path(directory) / f"{label}-{w}x{h}-d{depth}.exr"


def load_reference(directory: Path, label: str, scene: Any, s: kernel.RenderSettings) -> Reference:
    """The stored reference for (scene, resolution, depth); refuses one that doesn't match."""
    w, h, depth = s.resolved(scene)
    path = reference_path(directory, label, w, h, depth)
    if not path.is_file():
        raise ReferenceError(
            f"no reference {path}; build it with: mltfarm bench --build-references "
            f"--scenes {label} --width {w} --height {h} --out {directory}"
        )
    img, meta = read_exr(path)
    want = {"scene_hash": scene.content_hash, "width": w, "height": h, "max_depth": depth}
    for key, value in want.items():
        if str(meta.get(key)) != str(value):
            raise ReferenceMismatch(
                f"reference {path.name} has {key}={meta.get(key)!r} but the scene has "
                f"{value!r}: the scene changed since the reference was built; rebuild it "
                f"with mltfarm bench --build-references --scenes {label}"
            )
    return Reference(img[..., :3], meta, path)


# -- Mitsuba 3 --------------------------------------------------------------------------
def mitsuba_variant() -> str | None:
    """'llvm_ad_rgb' if Mitsuba 3 and its LLVM backend work here, else None."""
    try:
        import mitsuba as mi

        mi.set_variant("llvm_ad_rgb")
    except Exception:  # ImportError, or no usable libLLVM
        return None
    return "llvm_ad_rgb"


def export_for_mitsuba(source: str | Path, out_dir: Path, w: int, h: int) -> Path:
    """Export the scene as Mitsuba 3 XML with the film set to w x h."""
    from mltfarm.services.render.scene.loader import read_scene
    from mltfarm.services.render.scene.mitsuba_export import export_mitsuba_xml

    loaded = read_scene(source)
    d = loaded.description
    d = d.model_copy(update={"film": d.film.model_copy(update={"width": w, "height": h})})
    xml = Path(out_dir) / f"{label_of(source)}.xml"
    export_mitsuba_xml(d, xml, loaded.base_dir)
    return xml


def mitsuba_renders(xml: Path, spp: int, seeds: list[int]) -> tuple[np.ndarray, float]:
    """(K, H, W, 3) float64 Mitsuba renders (one per seed) and the seconds they took."""
    import mitsuba as mi

    mi.set_variant("llvm_ad_rgb")
    scene = mi.load_file(str(xml))
    mi.render(scene, spp=1, seed=0)  # type: ignore[arg-type]  # JIT warm-up, not timed
    t0 = time.perf_counter()
    imgs = [np.array(mi.render(scene, spp=spp, seed=sd), dtype=np.float64)[..., :3]  # type: ignore[arg-type]
            for sd in seeds]  # fmt: skip
    return np.stack(imgs), time.perf_counter() - t0


def block_means(parts: np.ndarray, block: int = 8) -> np.ndarray:
    """(K, H//b, W//b) luminance-free channel-mean block means of (K, H, W, 3)."""
    k, h, w, _ = parts.shape
    hb, wb = h // block, w // block
    x = parts[:, : hb * block, : wb * block].mean(axis=-1)
    return x.reshape(k, hb, block, wb, block).mean(axis=(2, 4))


def compare_parts(ours: np.ndarray, theirs: np.ndarray, block: int = 8) -> dict[str, float]:
    """Image-mean ratio and 8x8 block Welch t-tests of two sets of independent renders.

    With K parts per side the block variances are estimates, so a block's statistic is
    Student-t with Welch's degrees of freedom (about 2K - 2), not normal: |t| > 3 is ~1%
    likely per block at K = 8. ``block_p_bonferroni`` = min p-value x number of blocks.
    """
    mo, mt = ours.mean(axis=(1, 2, 3)), theirs.mean(axis=(1, 2, 3))
    ratio = float(mo.mean() / mt.mean())
    se = ratio * float(np.sqrt((mo.var(ddof=1) / mo.size) / mo.mean() ** 2
                               + (mt.var(ddof=1) / mt.size) / mt.mean() ** 2))  # fmt: skip
    bo, bt = block_means(ours, block), block_means(theirs, block)
    vo, vt = bo.var(axis=0, ddof=1) / bo.shape[0], bt.var(axis=0, ddof=1) / bt.shape[0]
    var = vo + vt
    ok = var > 0
    z = np.zeros_like(var)
    z[ok] = (bo.mean(axis=0) - bt.mean(axis=0))[ok] / np.sqrt(var[ok])
    dof = np.full_like(var, 1e9)
    den = vo**2 / max(bo.shape[0] - 1, 1) + vt**2 / max(bt.shape[0] - 1, 1)
    dof[ok & (den > 0)] = (var**2 / np.where(den > 0, den, 1.0))[ok & (den > 0)]
    try:
        from scipy.stats import t as student_t

        p = 2 * student_t.sf(np.abs(z), dof)
    except ImportError:  # normal approximation
        from math import erfc, sqrt

        p = np.vectorize(lambda x: erfc(abs(x) / sqrt(2)))(z)
    n_blocks = int(ok.sum())
    return {
        "mean_ratio": ratio,
        "mean_ratio_se": se,
        "block_max_abs_z": float(np.abs(z).max()),
        "block_frac_abs_z_gt_3": float(np.mean(np.abs(z[ok]) > 3)) if ok.any() else 0.0,
        "block_p_bonferroni": float(min(1.0, p[ok].min() * n_blocks)) if ok.any() else 1.0,
        "blocks": float(n_blocks),
    }


def agrees(c: dict[str, float]) -> bool:
    """Image means within max(3 se, 1%), and no block off at Bonferroni p < 0.01."""
    return abs(c["mean_ratio"] - 1) <= max(3 * c["mean_ratio_se"], 0.01) and (
        c["block_p_bonferroni"] >= 0.01
    )


# -- building ---------------------------------------------------------------------------
def build_reference(source: str | Path, out_dir: Path, *, width: int | None = None,
                    height: int | None = None, seconds: float = 600.0, parts: int = 8,
                    integrator: str = "pt", workers: int = 2, seed: int = 1000,
                    mitsuba: bool = True, mitsuba_share: float = 0.25,
                    log: Any = print) -> Reference:  # fmt: skip
    """Render ``parts`` independent ``integrator`` renders taking ``seconds`` in all and
    store their mean with provenance; cross-check against Mitsuba 3 when possible."""
    from mltfarm import __version__

    label = label_of(source)
    scene = kernel.load_job_scene(source)
    base = kernel.RenderSettings(integrator="pt" if integrator == "mitsuba" else integrator,
                                 seed=seed, width=width, height=height)  # fmt: skip
    w, h, depth = base.resolved(scene)
    seeds = [seed + k for k in range(parts)]
    if integrator == "mitsuba":
        return _build_mitsuba_reference(source, label, scene, out_dir, w, h, depth, seconds,
                                        seeds, workers, log)  # fmt: skip
    imgs, t_total, samples, rays, nonfinite, fitted = _our_parts(scene, base, seconds, seeds,
                                                                 workers, log, label)  # fmt: skip
    stack = np.stack(imgs)
    ref = stack.mean(axis=0)
    meta: dict[str, object] = {
        "reference": 1, "scene": label, "integrator": integrator, "spp": fitted.spp * parts,
        "spp_per_part": fitted.spp, "parts": parts, "samples": int(samples),
        "seconds": round(t_total, 3), "seeds": ",".join(map(str, seeds)), "seed": seed,
        "scene_hash": scene.content_hash, "width": w, "height": h, "max_depth": depth,
        "rays": int(rays), "nonfinite_rejected": int(nonfinite), "version": __version__,
        "workers": workers, "created": dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
        "command": f"mltfarm bench --build-references --scenes {label} --width {w} "
                   f"--height {h} --ref-seconds {seconds:g} --ref-integrator {integrator}",
    }  # fmt: skip
    meta.update(metrics.reference_floor(stack))
    if mitsuba and mitsuba_variant() is not None:
        meta.update(_mitsuba_check(source, stack, w, h, t_total * mitsuba_share, parts, log))
    out = reference_path(out_dir, label, w, h, depth)
    write_exr(out, ref.astype(np.float32), meta)
    log(f"  wrote {out} (floor relMSE {meta['floor_relmse']:.3g})")
    return Reference(ref.astype(np.float32), meta, out)


def _our_parts(scene: Any, base: kernel.RenderSettings, seconds: float, seeds: list[int],
               workers: int, log: Any, label: str) -> tuple[Any, ...]:  # fmt: skip
    w, h, _ = base.resolved(scene)
    fitted = kernel.fit_to_time(scene, base, seconds / len(seeds), workers=workers)
    imgs, t_total, samples, rays, nonfinite = [], 0.0, 0.0, 0.0, 0.0
    with Pool(workers) as pool:
        pool.warm(scene, fitted)
        for sd in seeds:
            r = render(pool, scene, dataclasses.replace(fitted, seed=sd))
            imgs.append(r.image.astype(np.float64))
            t_total += r.wall_seconds
            samples += r.counts.get("samples", 0.0)
            rays += r.counts.get("rays", 0.0)
            nonfinite += r.counts.get("nonfinite", 0.0)
            log(f"  {label} {w}x{h} part seed={sd}: {fitted.spp} spp in {r.wall_seconds:.1f}s")
    return imgs, t_total, samples, rays, nonfinite, fitted


def _build_mitsuba_reference(source: str | Path, label: str, scene: Any, out_dir: Path, w: int,
                             h: int, depth: int, seconds: float, seeds: list[int], workers: int,
                             log: Any) -> Reference:  # fmt: skip
    """A reference from Mitsuba 3's path tracer (much faster here), cross-checked against
    a shorter run of our PT. For equal-time comparisons that need a reference far better
    than the renders; the quick benchmark's references are our own."""
    import mitsuba as mi

    from mltfarm import __version__

    if mitsuba_variant() is None:
        raise ReferenceError("Mitsuba 3 llvm_ad_rgb is not available")
    with tempfile.TemporaryDirectory(prefix="mltfarm-mi-") as tmp:
        xml = export_for_mitsuba(source, Path(tmp), w, h)
        _, t = mitsuba_renders(xml, 16, [0])
        spp = max(16, int(16 / max(t, 1e-6) * seconds / len(seeds)))
        theirs, t_mi = mitsuba_renders(xml, spp, [9000 + k for k in seeds])
    log(f"  {label} {w}x{h}: Mitsuba 3 {spp} spp x {len(seeds)} in {t_mi:.1f}s")
    ours = _our_parts(scene, kernel.RenderSettings(seed=seeds[0], width=w, height=h),
                      max(seconds * 0.25, 8.0), seeds[:4], workers, log, label)[0]  # fmt: skip
    c = compare_parts(np.stack(ours), theirs)
    agree = agrees(c)
    log(
        f"  our PT / Mitsuba mean ratio {c['mean_ratio']:.4f} +- {c['mean_ratio_se']:.4f}, "
        f"max |t| {c['block_max_abs_z']:.2f} (Bonferroni p {c['block_p_bonferroni']:.3g}) -> "
        f"{'agrees' if agree else 'DISAGREES'}"
    )
    meta: dict[str, object] = {
        "reference": 1, "scene": label, "integrator": f"mitsuba3-path-{mi.__version__}",
        "spp": spp * len(seeds), "spp_per_part": spp, "parts": len(seeds),
        "samples": int(spp * len(seeds) * w * h), "seconds": round(t_mi, 3),
        "seeds": ",".join(str(9000 + k) for k in seeds), "seed": 9000 + seeds[0],
        "scene_hash": scene.content_hash, "width": w, "height": h, "max_depth": depth,
        "version": __version__, "mitsuba": "agrees" if agree else "disagrees",
        **{f"mitsuba_{k}": v for k, v in c.items()},
        "created": dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "command": f"mltfarm bench --build-references --scenes {label} --width {w} --height "
                   f"{h} --ref-seconds {seconds:g} --ref-integrator mitsuba",
    }  # fmt: skip
    meta.update(metrics.reference_floor(theirs))
    out = reference_path(out_dir, label, w, h, depth)
    ref = theirs.mean(axis=0).astype(np.float32)
    write_exr(out, ref, meta)
    log(f"  wrote {out} (floor relMSE {meta['floor_relmse']:.3g})")
    return Reference(ref, meta, out)


def _mitsuba_check(source: str | Path, ours: np.ndarray, w: int, h: int, seconds: float,
                   parts: int, log: Any) -> dict[str, object]:  # fmt: skip
    import mitsuba as mi

    with tempfile.TemporaryDirectory(prefix="mltfarm-mi-") as tmp:
        try:
            xml = export_for_mitsuba(source, Path(tmp), w, h)
        except Exception as e:  # the scene is outside the exporter's subset
            log(f"  Mitsuba cross-check skipped: {e}")
            return {"mitsuba": f"skipped: {e}"[:200]}
        probe, t = mitsuba_renders(xml, 16, [0])
        rate = 16 / max(t, 1e-6)  # spp/s
        spp = max(16, int(rate * seconds / parts))
        theirs, t_mi = mitsuba_renders(xml, spp, [7000 + k for k in range(parts)])
    c = compare_parts(ours, theirs)
    agree = agrees(c)
    log(f"  Mitsuba 3 {mi.__version__} path, {spp} spp x {parts}: mean ratio "
        f"{c['mean_ratio']:.4f} +- {c['mean_ratio_se']:.4f}, max |t| {c['block_max_abs_z']:.2f}"
        f" (Bonferroni p {c['block_p_bonferroni']:.3g}) -> "
        f"{'agrees' if agree else 'DISAGREES'}")  # fmt: skip
    out: dict[str, object] = {f"mitsuba_{k}": v for k, v in c.items()}
    out.update({"mitsuba": "agrees" if agree else "disagrees", "mitsuba_version": mi.__version__,
                "mitsuba_spp": spp * parts, "mitsuba_seconds": round(t_mi, 3)})  # fmt: skip
    return out

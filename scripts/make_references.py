#!/usr/bin/env python
"""Render the Mitsuba 3 references of tests/test_reference_mitsuba.py (and others).

For every scene ``tests/reference/<name>.xml`` this renders ``--passes`` independent
passes (seeds 0..passes-1, ``--spp`` samples per pixel each) with Mitsuba 3's
``llvm_ad_rgb`` variant and the scene's own ``path`` integrator and box filter, and
writes

* ``<name>.exr``: the mean of all passes, (H, W, 3) float32 RGB;
* ``<name>_blocks.npz``: ``pass_blocks`` (passes, H/8, W/8, 3) float32, the 8x8-pixel
  block means of every pass, and ``pass_means`` (passes, 3) float64, the image mean of
  every pass, so that the tests can measure the reference's own standard errors; plus
  the Mitsuba version, variant, spp, passes and block size as scalars.

``--meshes`` (re)writes ``tests/reference/meshes/sphere.ply``, the UV sphere the XML
scenes share (so both renderers see the same triangles). Usage::

    .venv/bin/python scripts/make_references.py              # all scenes
    .venv/bin/python scripts/make_references.py rough_area   # one scene
    .venv/bin/python scripts/make_references.py specular --passes 32 --spp 1024
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
REF = ROOT / "tests" / "reference"
SCENES = ("box_diffuse", "specular", "rough", "glass_mirror", "rough_area")
BLOCK = 8
# Samples per pixel per pass: 1.5-2.5 minutes per scene on a shared 2-core machine;
# glass_mirror (a closed box, depth 8, a small lamp's caustic) needs more, about 10;
# rough_area (64x48, no environment: issue 17) about 2 minutes.
DEFAULT_SPP = {
    "box_diffuse": 1024,
    "specular": 1024,
    "rough": 768,
    "glass_mirror": 2048,
    "rough_area": 2048,
}
DEFAULT_PASSES = 32


def write_sphere(path: Path, segments: int = 32) -> None:
    sys.path.insert(0, str(ROOT))
    from mltfarm.services.render.scene import shapes
    from mltfarm.services.render.scene.mitsuba_export import write_ply

    v, f, n, _ = shapes.sphere(segments)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_ply(path, v, f, n, None)
    print(f"wrote {path} ({len(v)} vertices, {len(f)} triangles)")


def block_means(img: np.ndarray) -> np.ndarray:
    h, w, c = img.shape
    return img.reshape(h // BLOCK, BLOCK, w // BLOCK, BLOCK, c).mean(axis=(1, 3))


def render(name: str, passes: int, spp: int) -> None:
    import mitsuba as mi
    from mltfarm.services.render.imageio import write_exr

    mi.set_variant("llvm_ad_rgb")
    scene = mi.load_file(str(REF / f"{name}.xml"), spp=spp)
    t0 = time.perf_counter()
    total = None
    blocks, means = [], []
    for seed in range(passes):
        img = np.array(mi.render(scene, seed=seed, spp=spp), dtype=np.float64)[..., :3]
        total = img if total is None else total + img
        blocks.append(block_means(img))
        means.append(img.mean(axis=(0, 1)))
    mean = (total / passes).astype(np.float32)
    seconds = time.perf_counter() - t0
    meta = {"mitsuba_version": mi.__version__, "variant": mi.variant(), "spp_per_pass": spp,
            "passes": passes, "block": BLOCK, "seeds": f"0..{passes - 1}",
            "integrator": "path (the scene's)", "rfilter": "box"}  # fmt: skip
    write_exr(REF / f"{name}.exr", mean, meta)
    np.savez_compressed(
        REF / f"{name}_blocks.npz",
        pass_blocks=np.array(blocks, dtype=np.float32),
        pass_means=np.array(means, dtype=np.float64),
        **{k: np.array(v) for k, v in meta.items()},
    )
    m = np.array(means)
    se = m.std(axis=0, ddof=1) / np.sqrt(passes)
    print(f"{name}: {passes} x {spp} spp in {seconds:.1f} s; mean {m.mean(axis=0)} +- {se}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("names", nargs="*", default=list(SCENES))
    ap.add_argument("--passes", type=int, default=DEFAULT_PASSES)
    ap.add_argument("--spp", type=int, default=None, help="spp per pass (default per scene)")
    ap.add_argument("--meshes", action="store_true", help="rewrite meshes/sphere.ply")
    args = ap.parse_args()
    sphere = REF / "meshes" / "sphere.ply"
    if args.meshes or not sphere.exists():
        write_sphere(sphere)
    for name in args.names:
        render(name, args.passes, args.spp or DEFAULT_SPP[name])


if __name__ == "__main__":
    main()

"""The Metropolis integrators (pssmlt, mmlt, mlt) against closed-form answers, with the
real path contributions (issue 17, item 2). test_analytic.py does the same for PT/BDPT;
every other MLT test compares with our own PT or BDPT.

* Furnace, emissive interior: inside a closed cube whose one-sided diffuse walls
  (albedo a) emit Le, every vertex sees Le, so paths of at most D edges give
  L = Le * sum_{k<D} a^k in every pixel, and b (the image's mean luminance, which the
  bootstrap estimates) is the luminance of that.
* A one-sided diffuse rectangle under a point light: L = albedo / pi * I cos / r^2,
  its pixel means by quadrature (test_analytic.analytic_image); b is their mean
  luminance. mlt is run with separate_direct off, so its chains carry these paths.

Each integrator is run with K = 8 seeds (the plane: 16). Checked, against the exact value, at the
Student-t quantile with the tail of a 4-sigma normal deviation (K - 1 dof, sigma
measured over the seeds): b; the image mean per channel; the 8 x 8 block means per
channel (furnace: 192 cells; plane: the blocks wholly on the lit rectangle). Run with
``-s`` for the numbers.
"""

from __future__ import annotations

import mlt_helpers as mh
import numpy as np
import pytest
from mltfarm.services.render import kernel
from test_analytic import ALBEDO, CAM_INSIDE, LE, H, W, analytic_image, plane_scene, scene_of

K = 8
SEEDS = range(1701, 1701 + K)
PLANE_SEEDS = range(1801, 1801 + 2 * K)
FURNACE_DEPTH = 3
# pssmlt evaluates every strategy per mutation (about 4x mmlt's cost): fewer mutations
FURNACE_MLT = {
    "pssmlt": dict(mpp=16, chains=256, bootstrap=20_000),
    "mmlt": dict(mpp=32, chains=256, bootstrap=20_000),
    "mlt": dict(mpp=32, chains=256, bootstrap=20_000),
}
PLANE_MLT = {
    "pssmlt": dict(mpp=4, chains=512, bootstrap=20_000),
    "mmlt": dict(mpp=8, chains=512, bootstrap=20_000),
    "mlt": dict(mpp=8, chains=512, bootstrap=20_000, options={"separate_direct": False}),
}


def furnace_expected(albedo=ALBEDO, depth: int = FURNACE_DEPTH) -> np.ndarray:
    return LE * sum(albedo**k for k in range(depth))


def t4(df: float) -> float:
    return float(mh.t_limit(mh.P_4SIGMA, np.asarray(df)))


def mlt_runs(scene, integrator: str, seeds=SEEDS, **kw) -> tuple[np.ndarray, np.ndarray]:
    """(K, H, W, 3) images and (K,) b of independent runs, one per seed."""
    imgs, bs = [], []
    for sd in seeds:
        r = mh.run_pipeline(scene, kernel.RenderSettings(integrator=integrator, seed=sd, **kw))
        assert np.isfinite(r.img).all() and r.counts["nonfinite"] == 0
        imgs.append(r.img.astype(np.float64))
        bs.append(r.norm.b)
    return np.stack(imgs), np.array(bs)


def z_exact(samples: np.ndarray, exact) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(z, mean, se) of samples (K, ...) against an exact value, se from the K samples."""
    m = samples.mean(axis=0)
    se = samples.std(axis=0, ddof=1) / np.sqrt(samples.shape[0])
    return (m - exact) / se, m, se


def check_against_exact(imgs, bs, exact_img, b_exact, label, blocks_mask=None) -> dict:
    """b, the image mean per channel and the block means against their exact values;
    returns the statistics (the power companions read them)."""
    lim = t4(imgs.shape[0] - 1)
    zb, mb, sb = z_exact(bs, b_exact)
    zm, mm, sm = z_exact(imgs.mean(axis=(1, 2)), exact_img.mean(axis=(0, 1)))
    blk, exact_blk = mh.block_means(imgs), mh.block_means(exact_img)
    if blocks_mask is not None:
        blk, exact_blk = blk[:, blocks_mask], exact_blk[blocks_mask]
    zk, _, _ = z_exact(blk, exact_blk)
    print(f"\n{label}: b {mb:.5g} +- {sb:.2g} (exact {b_exact:.5g}, z {float(zb):+.2f}); "
          f"mean {mm} +- {sm} (exact {exact_img.mean(axis=(0, 1))}, z {zm}); "
          f"{zk.size} blocks max|z| {np.abs(zk).max():.2f}; limit {lim:.2f}")  # fmt: skip
    return {"z_b": float(zb), "z_mean": zm, "z_blocks": zk, "limit": lim,
            "rel_b": float(mb / b_exact - 1)}  # fmt: skip


def assert_passes(st: dict) -> None:
    lim = st["limit"]
    assert abs(st["z_b"]) < lim, f"b: z = {st['z_b']:+.2f} (rel {st['rel_b']:+.4f})"
    assert np.all(np.abs(st["z_mean"]) < lim), f"image mean: z = {st['z_mean']}"
    assert np.all(np.abs(st["z_blocks"]) < lim), f"blocks: max|z| {np.abs(st['z_blocks']).max()}"


# -- furnace ----------------------------------------------------------------------------------
def furnace_scene(albedo: np.ndarray = ALBEDO):
    """test_analytic's emissive cube, with any wall albedo."""
    return scene_of(
        camera={"to_world": CAM_INSIDE, "fov": 70.0},
        film={"width": 16, "height": 16},
        materials={"wall": {"type": "diffuse", "reflectance": np.asarray(albedo).tolist()}},
        shapes=[{"type": "cube", "material": "wall", "flip_normals": True,
                 "emission": LE.tolist(), "subdivisions": 24, "face_normals": True}],
    )  # fmt: skip


def furnace(integrator: str, albedo: np.ndarray = ALBEDO) -> dict:
    """Render with walls of ``albedo``; judge against the answer for ALBEDO."""
    imgs, bs = mlt_runs(furnace_scene(albedo), integrator, max_depth=FURNACE_DEPTH,
                        **FURNACE_MLT[integrator])  # fmt: skip
    L = furnace_expected()
    exact = np.broadcast_to(L, imgs.shape[1:])
    return check_against_exact(imgs, bs, exact, float(L @ mh.LUMINANCE), f"{integrator} furnace")


@pytest.mark.parametrize("integrator", ["pssmlt", "mmlt", "mlt"])
def test_furnace_b_and_image_are_analytic(integrator):
    assert_passes(furnace(integrator))


# -- a diffuse plane under a point light -----------------------------------------------------
def plane(integrator: str) -> dict:
    ref, full, _ = analytic_image("point", 32)
    # 16 seeds: at 8 (dof 7, |t| < 8.47, image mean se 0.3 %) a 2 % film scale gave z = 6.1
    # and passed (tests/test_power.py); at 16 the limit is 5.4 and the se 0.2 %
    imgs, bs = mlt_runs(plane_scene("point"), integrator, seeds=PLANE_SEEDS,
                        **PLANE_MLT[integrator])  # fmt: skip
    # blocks wholly on the lit rectangle (edge blocks hold a covered fraction whose
    # quadrature error, not the renderer, would dominate)
    gh, gw = H // mh.GRID, W // mh.GRID
    on = full.reshape(mh.GRID, gh, mh.GRID, gw).all(axis=(1, 3))
    b_exact = float((ref @ mh.LUMINANCE).mean())
    return check_against_exact(imgs, bs, ref, b_exact, f"{integrator} point plane", on)


@pytest.mark.parametrize("integrator", ["pssmlt", "mmlt", "mlt"])
def test_point_light_plane_b_and_image_are_analytic(integrator):
    assert_passes(plane(integrator))

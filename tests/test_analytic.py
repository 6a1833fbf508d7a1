"""Renders against closed-form answers (issue 2), with PT and BDPT.

* White furnace, emissive interior: the inside of a closed box (or sphere) whose
  one-sided diffuse walls (albedo a) emit Le toward the inside. Every path vertex sees
  Le, so with max_depth D edges L = Le * sum_{k<D} a^k, everywhere.
* White furnace, constant environment: a convex diffuse cube (albedo a) under constant
  radiance Le, seen from outside; its whole upper hemisphere is unoccluded, so L = a Le
  for D >= 2 (0 for D = 1: nothing emissive is directly visible).
* A one-sided diffuse rectangle under a point (or spot) light: E = I f(angle) cos / r^2,
  L = albedo / pi * E. The analytic image is the mean of L over each pixel (box filter),
  integrated by Gauss-Legendre quadrature over the pixel with camera rays built here from
  Mitsuba's perspective conventions and intersected with the plane in numpy.

Tolerances are measured, never tuned: several independent seeds give a mean and a
standard error; a test fails beyond 5 standard errors (furnace means) or beyond a
Sidak-corrected two-sided level of 1 % over all pixels (t distribution, seeds - 1 dof).
"""

from __future__ import annotations

import math
from functools import cache

import numpy as np
import pytest
from mltfarm.services.render.kernel import UnsupportedError
from mltfarm.services.render.scene.compile import compile_scene
from mltfarm.services.render.scene.model import SceneDescription
from reference_tools import MeanSE, compare, luminance, replicas


def look_at(origin, target, up) -> np.ndarray:
    """Mitsuba 3's Transform4f.look_at (columns: left, new_up, dir, origin)."""
    o = np.asarray(origin, float)
    d = np.asarray(target, float) - o
    d /= np.linalg.norm(d)
    left = np.cross(np.asarray(up, float), d)
    left /= np.linalg.norm(left)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = left, np.cross(d, left), d, o
    return m


def scene_of(**fields) -> object:
    return compile_scene(SceneDescription.model_validate(fields))


def affine(scale=(1.0, 1.0, 1.0), t=(0.0, 0.0, 0.0), rot: np.ndarray | None = None) -> list:
    m = np.eye(4)
    m[:3, :3] = (np.eye(3) if rot is None else rot) @ np.diag(scale)
    m[:3, 3] = t
    return m.tolist()


def furnace_check(reps: np.ndarray, expected: np.ndarray, label: str) -> None:
    """Every pixel has the same expectation: compare the per-seed image means."""
    means = reps.mean(axis=(1, 2))  # (K, 3)
    ms = MeanSE.of(means)
    z = (ms.mean - expected) / np.where(ms.se > 0, ms.se, np.inf)
    print(f"{label}: mean {ms.mean} expected {expected} se {ms.se} z {z}")
    if np.all(ms.se == 0):  # no randomness reaches the estimate (e.g. max_depth 1)
        np.testing.assert_allclose(ms.mean, expected, rtol=1e-6)
    else:
        assert np.all(ms.se > 0), "a channel has no spread but the others do"
        assert np.all(np.abs(z) < 5), f"{label}: z = {z}"
        assert np.all(np.abs(ms.mean / expected - 1) < 0.01)  # and within 1 %


# -- furnace: emissive interior ---------------------------------------------------------------
LE = np.array([1.0, 2.0, 0.5])
ALBEDO = np.array([0.5, 0.8, 0.3])
CAM_INSIDE = look_at((0.1, -0.2, 0.05), (1.0, 0.6, 0.7), (0, 0, 1)).tolist()


def emissive_room(shape: str) -> object:
    return scene_of(
        camera={"to_world": CAM_INSIDE, "fov": 70.0},
        film={"width": 24, "height": 16},
        materials={"wall": {"type": "diffuse", "reflectance": ALBEDO.tolist()}},
        shapes=[{"type": shape, "material": "wall", "flip_normals": True,
                 "emission": LE.tolist(), "subdivisions": 24, "face_normals": True}],
    )  # fmt: skip


@pytest.mark.parametrize("depth", [1, 2, 3, 6])
@pytest.mark.parametrize("shape", ["cube", "sphere"])
def test_furnace_emissive_interior_pt(shape, depth):
    scene = emissive_room(shape)
    reps = replicas(scene, "pt", 16, range(12), max_depth=depth)
    furnace_check(reps, LE * sum(ALBEDO**k for k in range(depth)), f"pt {shape} D={depth}")


@pytest.mark.parametrize("depth", [1, 2, 4])
def test_furnace_emissive_interior_bdpt(depth):
    scene = emissive_room("cube")
    reps = replicas(scene, "bdpt", 16, range(10), width=16, height=8, max_depth=depth)
    furnace_check(reps, LE * sum(ALBEDO**k for k in range(depth)), f"bdpt cube D={depth}")


# -- furnace: constant environment ------------------------------------------------------------
ENV = np.array([0.6, 0.9, 1.2])


def env_cube() -> object:
    # camera 0.5 above the top face of [-1,1]^3, looking down: the face fills the view
    return scene_of(
        camera={"to_world": look_at((0.1, 0.05, 1.5), (0.2, 0.1, 0.0), (0, 1, 0)).tolist(),
                "fov": 50.0},
        film={"width": 24, "height": 16},
        materials={"m": {"type": "diffuse", "reflectance": ALBEDO.tolist()}},
        shapes=[{"type": "cube", "material": "m"}],
        lights=[{"type": "constant", "radiance": ENV.tolist()}],
    )  # fmt: skip


@pytest.mark.parametrize("depth", [1, 2, 5])
def test_furnace_constant_environment_pt(depth):
    reps = replicas(env_cube(), "pt", 16, range(12), max_depth=depth)
    furnace_check(reps, ENV * ALBEDO * (depth >= 2), f"pt env D={depth}")


def test_bdpt_refuses_environment_lights():
    """BDPT does not support constant environments (kernel.check_supported). Before that
    guard it rendered this furnace 12.8 % too dark (0.2616 vs a Le = 0.3, z = -23): escaped
    camera rays never collect the environment (no s = 0 strategy for it) while the MIS
    weights of the other strategies still leave room for one."""
    with pytest.raises(UnsupportedError, match="environment"):
        replicas(env_cube(), "bdpt", 4, range(2), width=12, height=8, max_depth=3)


@pytest.mark.xfail(raises=UnsupportedError, strict=True,
                   reason="BDPT has no environment-light support yet")  # fmt: skip
def test_furnace_constant_environment_bdpt():
    """Becomes a real check when BDPT learns environment lights: then a bias fails it,
    and a pass fails it too (strict) until the xfail marker is removed."""
    reps = replicas(env_cube(), "bdpt", 32, range(12), width=12, height=8, max_depth=3)
    furnace_check(reps, ENV * ALBEDO, "bdpt env D=3")


# -- a diffuse plane under a point or spot light ------------------------------------------------
W, H = 48, 32
FOV = 55.0  # along x
CAM = look_at((0.4, -2.6, 2.0), (0.1, 0.2, 0.0), (0, 0, 1))
PLANE_HALF = (1.6, 1.1)  # the rectangle [-1.6, 1.6] x [-1.1, 1.1] in z = 0, normal +z
PLANE_ALBEDO = np.array([0.8, 0.6, 0.4])
LIGHT_POS = np.array([0.5, -0.3, 1.1])
INTENSITY = np.array([3.0, 2.0, 4.0])
SPOT = {"cutoff": 50.0, "beam": 30.0, "target": (0.1, 0.2, 0.0)}


def plane_scene(kind: str) -> object:
    if kind == "point":
        light = {"type": "point", "position": LIGHT_POS.tolist(), "intensity": INTENSITY.tolist()}
    else:
        light = {"type": "spot", "intensity": INTENSITY.tolist(), "cutoff_angle": SPOT["cutoff"],
                 "beam_width": SPOT["beam"],
                 "to_world": look_at(LIGHT_POS, SPOT["target"], (0, 1, 0)).tolist()}  # fmt: skip
    return scene_of(
        camera={"to_world": CAM.tolist(), "fov": FOV, "fov_axis": "x"},
        film={"width": W, "height": H},
        max_depth=3,
        materials={"m": {"type": "diffuse", "reflectance": PLANE_ALBEDO.tolist()}},
        shapes=[{"type": "rectangle", "material": "m",
                 "to_world": affine((*PLANE_HALF, 1.0))}],
        lights=[light],
    )  # fmt: skip


def camera_rays(px: np.ndarray, py: np.ndarray) -> np.ndarray:
    """Mitsuba's perspective sensor: raster (0,0) is the top-left corner; raster x grows
    toward camera -x ("left" = up x dir), y downward toward camera -y."""
    tx = math.tan(math.radians(FOV) / 2)
    ty = tx * H / W
    d = np.stack([-(2 * px / W - 1) * tx, -(2 * py / H - 1) * ty, np.ones_like(px)], -1)
    d = d @ CAM[:3, :3].T
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def plane_radiance(kind: str, px: np.ndarray, py: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(..., 3) radiance seen along raster positions, and (...) bool inside the rectangle."""
    d = camera_rays(px, py)
    o = CAM[:3, 3]
    t = -o[2] / d[..., 2]
    x = o + t[..., None] * d
    inside = (t > 0) & (np.abs(x[..., 0]) <= PLANE_HALF[0]) & (np.abs(x[..., 1]) <= PLANE_HALF[1])
    w = LIGHT_POS - x
    r2 = np.sum(w * w, axis=-1)
    cos = w[..., 2] / np.sqrt(r2)  # plane normal +z; the light is above the plane
    I = np.broadcast_to(INTENSITY, x.shape).copy()
    if kind == "spot":
        axis = np.asarray(SPOT["target"]) - LIGHT_POS
        axis /= np.linalg.norm(axis)
        cos_s = np.einsum("...i,i->...", -w / np.sqrt(r2)[..., None], axis)
        theta = np.arccos(np.clip(cos_s, -1, 1))
        c, b = math.radians(SPOT["cutoff"]), math.radians(SPOT["beam"])
        fall = np.where(cos_s >= math.cos(b), 1.0, (c - theta) / (c - b))  # Mitsuba 3 spot.cpp
        I *= np.where(cos_s > math.cos(c), fall, 0.0)[..., None]
    L = PLANE_ALBEDO / np.pi * I * (cos / r2)[..., None]
    return np.where(inside[..., None], L, 0.0), inside


@cache
def analytic_image(kind: str, nodes: int = 16) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixel means of L (Gauss-Legendre, nodes^2 per pixel); masks of pixels entirely
    on the lit part of the rectangle and entirely off the rectangle (the rest straddle
    its edge or the spot's cutoff cone)."""
    x, wts = np.polynomial.legendre.leggauss(nodes)
    x, wts = 0.5 * (x + 1), 0.5 * wts
    img = np.zeros((H, W, 3))
    inside = np.zeros((H, W), bool)
    jx = np.arange(W)[:, None, None] + x[None, None, :]  # (W, 1, n): x varies on the last axis
    for row in range(H):  # one row at a time keeps memory small for many nodes
        py = np.broadcast_to(row + x[None, :, None], (W, nodes, nodes))
        px = np.broadcast_to(jx, (W, nodes, nodes))
        L, ins = plane_radiance(kind, px, py)
        img[row] = np.einsum("wabc,a,b->wc", L, wts, wts)
        inside[row] = (ins & (L.max(axis=-1) > 0)).all(axis=(1, 2))  # lit at every node
    # corners decide: the rectangle's image is a convex quad
    cx, cy = np.meshgrid(np.arange(W + 1.0), np.arange(H + 1.0))
    _, cin = plane_radiance(kind, cx, cy)
    corners = np.stack([cin[:-1, :-1], cin[1:, :-1], cin[:-1, 1:], cin[1:, 1:]])
    full, empty = corners.all(axis=0) & inside, ~corners.any(axis=0)
    # pixels near a projected rectangle corner can be clipped without any pixel corner in
    for sx in (-1, 1):
        for sy in (-1, 1):
            p = np.array([sx * PLANE_HALF[0], sy * PLANE_HALF[1], 0.0]) - CAM[:3, 3]
            loc = p @ CAM[:3, :3]
            tx = math.tan(math.radians(FOV) / 2)
            rx = (1 - loc[0] / loc[2] / tx) * W / 2
            ry = (1 - loc[1] / loc[2] / (tx * H / W)) * H / 2
            ix, iy = int(math.floor(rx)), int(math.floor(ry))
            empty[max(iy - 1, 0) : iy + 2, max(ix - 1, 0) : ix + 2] = False
            full[max(iy - 1, 0) : iy + 2, max(ix - 1, 0) : ix + 2] = False
    return img, full, empty


@pytest.mark.parametrize("kind", ["point", "spot"])
@pytest.mark.parametrize("integrator", ["pt", "bdpt"])
def test_plane_under_delta_light_matches_analytic_image(kind, integrator):
    ref, full, empty = analytic_image(kind, 32)
    coarse, _, _ = analytic_image(kind, 16)
    assert full.sum() > 0.25 * W * H and empty.sum() > 0.1 * W * H  # edges are in view
    spp, seeds = (8, range(16)) if integrator == "pt" else (8, range(12))
    reps = replicas(plane_scene(kind), integrator, spp, seeds)
    ours = MeanSE.of(reps)
    # off the rectangle nothing is visible (no environment, the light is a point)
    assert np.all(reps[:, empty] == 0), "light where the camera sees no surface"
    # on it: every pixel z-scored against the exact pixel mean, whose error bar is the
    # quadrature error estimate |I_32 - I_16| (tiny except at the spot's kinks)
    exact = MeanSE(ref[full], np.abs(ref - coarse)[full], 1e9)
    mine = MeanSE(ours.mean[full], ours.se[full], ours.dof)
    cmp = compare(mine, exact)
    lum = compare(MeanSE(luminance(ours.mean[full]), luminance(ours.se[full]), ours.dof),
                  MeanSE(luminance(ref[full]), luminance(exact.se), 1e9))  # fmt: skip
    rel = ours.mean[full].mean(axis=0) / ref[full].mean(axis=0) - 1
    print(
        f"{integrator} {kind}: {full.sum()} pixels, mean rel. diff {rel}; all channels: "
        f"{cmp.summary()}; luminance: {lum.summary()}"
    )
    assert cmp.min_p > cmp.level, cmp.summary()
    assert lum.chi2_p > 1e-3, lum.summary()
    assert np.all(np.abs(rel) < 0.01)
    # not mirrored or shifted: the luminance centroids agree to a twentieth of a pixel
    yy, xx = np.mgrid[0:H, 0:W]
    c_ours, c_ref = (np.array([np.sum(luminance(a) * g) / np.sum(luminance(a)) for g in (xx, yy)])
                     for a in (ours.mean, ref))  # fmt: skip
    print("centroid (x, y): ours", c_ours, "analytic", c_ref)
    assert np.all(np.abs(c_ours - c_ref) < 0.05)
    # edge pixels hold the covered fraction: compare their sum (32^2 vs 64^2 nodes
    # bounds the quadrature error of the discontinuous integrand)
    edge = ~full & ~empty
    fine, _, _ = analytic_image(kind, nodes=64)
    tot, tot_ref, tot_fine = (a[edge].sum(axis=0) for a in (ours.mean, ref, fine))
    se = np.sqrt(np.sum(ours.se[edge] ** 2, axis=0))
    tol = 5 * se + 2 * np.abs(tot_fine - tot_ref)
    print(f"edge pixels: ours {tot} analytic {tot_fine} (5 se + quadrature: {tol})")
    assert np.all(np.abs(tot - tot_fine) < tol)


def test_analytic_image_quadrature_converged():
    """The reference itself: on interior pixels 16^2 nodes agree with 32^2 to 1e-9 for
    the smooth point-light image; at the spot's beam-edge kink they stay below 1e-4 of
    the peak (the tests use |I_32 - I_16| as the reference's error bar)."""
    a, full, _ = analytic_image("point", 16)
    b, _, _ = analytic_image("point", 32)
    assert np.max(np.abs(a[full] - b[full]) / b[full]) < 1e-9
    a, full, _ = analytic_image("spot", 16)
    b, _, _ = analytic_image("spot", 32)
    assert np.max(np.abs(a[full] - b[full])) < 1e-4 * b.max()

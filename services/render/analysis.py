"""What a scene needs (issue 18, item 1): its surface kinds, its lights, what the camera
sees, how much of what it sees is lit directly, and which light paths can exist at all.

From the compiled scene and a few thousand seeded rays (a fixed 32 x 32 grid of camera
rays and 16 light samples at each point they find), so the result is a pure function of
the scene and cheap next to any render. :func:`prune` turns it into what a scene cannot
use, each with its reason; the EXR metadata of every render carry both.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from .accel import offset_ray_origin
from .integrators.common import SceneContext
from .job import unit_rng
from .scene.compiled import (
    CONDUCTOR,
    DIELECTRIC,
    DIFFUSE,
    LIGHT_AREA,
    LIGHT_CONSTANT,
    LIGHT_POINT,
    LIGHT_SPOT,
    ROUGHCONDUCTOR,
)

GRID = 32  # camera rays per image side
LIGHT_SAMPLES = 16  # light samples per visible surface point
RNG_ANALYSIS = 11  # unit_rng kind of the analysis' light samples
_KINDS = {DIFFUSE: "diffuse", ROUGHCONDUCTOR: "glossy", CONDUCTOR: "mirror", DIELECTRIC: "glass"}
_LIGHTS = {LIGHT_AREA: "area", LIGHT_POINT: "point", LIGHT_SPOT: "spot",
           LIGHT_CONSTANT: "environment"}  # fmt: skip


@dataclass(frozen=True)
class SceneAnalysis:
    surfaces: tuple[str, ...]  # BSDF kinds on the scene's triangles (diffuse .. glass)
    lights: dict[str, int]  # light count per type (area counts emissive shapes)
    emitters_seen: float  # share of camera rays that end on an emitter (or the sky)
    specular_seen: float  # share of camera rays whose first hit is a mirror or glass
    lit: float  # share of camera-visible non-specular points a light sample reaches
    light_solid_angle: float  # mean solid angle (sr) of unblocked area lights at them
    caustics: bool  # L S+ D paths exist: a light, a mirror or glass, a rough surface
    delta_caustics: bool  # ... from a point or spot light, which no path tracer samples

    @property
    def specular(self) -> bool:
        return "mirror" in self.surfaces or "glass" in self.surfaces

    @property
    def only_delta_lights(self) -> bool:
        return bool(self.lights) and set(self.lights) <= {"point", "spot"}

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["surfaces"] = list(self.surfaces)
        return d


def analyze(ctx: SceneContext) -> SceneAnalysis:
    scene, accel, cam = ctx.scene, ctx.accel, ctx.camera
    used = np.unique(scene.tri_material) if scene.n_triangles else np.zeros(0, np.int64)
    kinds = sorted({int(k) for k in scene.materials.kind[used]})
    surfaces = tuple(_KINDS[k] for k in kinds)
    lk = scene.lights.kind
    lights = {_LIGHTS[int(k)]: int(np.count_nonzero(lk == k)) for k in np.unique(lk)}
    # camera rays through the centres of a GRID x GRID grid of the image
    g = (np.arange(GRID) + 0.5) / GRID
    px, py = np.meshgrid(g * cam.width, g * cam.height)
    o, d = cam.rays_from_raster(px.ravel(), py.ravel())
    hit = accel.intersect(o, d)
    delta_mat = scene.materials.is_delta[hit.material] & hit.valid
    on_light = hit.valid & (hit.light >= 0)
    sky = ~hit.valid & ("environment" in lights)
    rough = hit.valid & ~delta_mat & ~on_light
    lit, omega = _direct(ctx, hit.p[rough], hit.ng[rough], -d[rough])
    specular = bool({"mirror", "glass"} & set(surfaces))
    non_specular = bool({"diffuse", "glossy"} & set(surfaces))
    caustics = specular and non_specular and bool(lights)
    return SceneAnalysis(
        surfaces=surfaces,
        lights=lights,
        emitters_seen=float(np.mean(on_light | sky)),
        specular_seen=float(np.mean(delta_mat)),
        lit=lit,
        light_solid_angle=omega,
        caustics=caustics,
        delta_caustics=caustics and bool({"point", "spot"} & set(lights)),
    )


def _direct(ctx: SceneContext, p: np.ndarray, ng: np.ndarray, wo: np.ndarray
            ) -> tuple[float, float]:  # fmt: skip
    """(share of the points p (k, 3) that some light sample reaches, mean solid angle
    of the unblocked area lights there). ng (k, 3) faces wo (k, 3), toward the camera."""
    k = p.shape[0]
    if k == 0 or ctx.lights.empty:
        return 0.0, 0.0
    ng = np.where((np.einsum("ij,ij->i", ng, wo) < 0)[:, None], -ng, ng)
    rng = unit_rng(0, RNG_ANALYSIS, 0)
    P = np.repeat(p, LIGHT_SAMPLES, axis=0)
    N = np.repeat(ng, LIGHT_SAMPLES, axis=0)
    n = int(P.shape[0])
    ls = ctx.lights.sample_li(P, rng.random((n,)), rng.random((n, 2)))
    front = (np.einsum("ij,ij->i", ls.wi, N) > 0) & (ls.pdf > 0)
    env = ~np.isfinite(ls.dist)
    seen = np.zeros(P.shape[0], bool)
    shape, point, sky = front & ~ls.delta & ~env, front & ls.delta, front & env
    if np.any(shape):
        seen[shape] = ctx.accel.visible(P[shape], N[shape], ls.p[shape], ls.n[shape])
    if np.any(point):
        seen[point] = ctx.accel.visible(P[point], N[point], ls.p[point], None)
    if np.any(sky):
        o = offset_ray_origin(P[sky], N[sky], ls.wi[sky])
        seen[sky] = ~ctx.accel.occluded(o, ls.wi[sky], np.full(o.shape[0], np.inf))
    area = seen & ~ls.delta & ~env
    omega = np.where(area, 1.0 / np.where(area, ls.pdf, 1.0), 0.0)
    lit = seen.reshape(k, LIGHT_SAMPLES).any(axis=1)
    return float(lit.mean()), float(omega.mean())


def prune(a: SceneAnalysis) -> dict[str, str]:
    """What this scene cannot use, each with the reason: integrators (by name) and the
    mlt mutations (``mlt:<mutation>``) and options that cannot pay."""
    out: dict[str, str] = {}
    if "environment" in a.lights:
        for name in ("bdpt", "pssmlt", "mmlt", "mlt"):
            out[name] = "a constant environment light: the bidirectional integrators lack it"
    if a.delta_caustics:
        out["pt"] = ("a point or spot light reaches rough surfaces through a mirror or "
                     "glass (L S+ D): a path tracer never samples such paths")  # fmt: skip
    if not a.specular:
        why = "no mirror or glass: no specular chain to perturb"
        out["mlt:caustic"] = out["mlt:multichain"] = why
    if a.only_delta_lights:
        out["separate_direct=off"] = ("every light is a point or spot light: direct "
                                      "light comes from a path tracer")  # fmt: skip
    if not a.lights:
        out["*"] = "the scene has no lights: the image is black"
    return out


_ANALYSES: dict[tuple[str, int, int], SceneAnalysis] = {}


def of(ctx: SceneContext) -> SceneAnalysis:
    """:func:`analyze`, once per scene and resolution (previews assemble the image again
    and again, and auto's pilot pieces all consult it)."""
    key = (ctx.scene.content_hash, ctx.camera.width, ctx.camera.height)
    if key not in _ANALYSES:
        if len(_ANALYSES) > 16:
            _ANALYSES.clear()
        _ANALYSES[key] = analyze(ctx)
    return _ANALYSES[key]


def report(ctx: SceneContext) -> dict[str, Any]:
    """The analysis and what it prunes, for the EXR metadata (deterministic)."""
    a = of(ctx)
    return {"analysis": a.to_dict(), "pruned": prune(a)}

"""Veach's MLT measure against BDPT, path by path (issue 16).

For a path x and a BDPT strategy (s, t) that can make it, BDPT's unweighted
contribution is C*_{s,t}(x) = f(x) / p_{s,t}(x). :func:`mlt_path.measure` gives the
reduced contribution f~ and, per vertex, the reduced densities of sampling it from its
light-side (``p_light``) and eye-side (``p_eye``) neighbour; the reductions (division by
the Jacobian of every specular chain) cancel in the quotient, so

    f~(x) / (prod_{i < s} p_light[i] * prod_{i >= s} p_eye[i]) == C*_{s,t}(x).

This checks f~ and both densities, which are all that the mutations' acceptance
ratios are made of (the bidirectional mutation sums these very products over s; the
caustic perturbation's Jacobian is p_light's chain factor). The paths are BDPT's own
(camera and light subpaths from fixed uniforms, every strategy up to 6 vertices), on
the glass_mirror and specular reference scenes: an area light, a spot light (a delta
light, whose chains mlt reduces differently), a smooth-shaded glass sphere (OBJ-style
vertex normals), a flat mirror. Each path is filed by where its specular vertices are:
on the light subpath (traced in importance mode: the side that needs the shading-normal
adjoint factor of Veach 5.3) or on the camera subpath.
"""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest
from mltfarm.services.render import kernel
from mltfarm.services.render.frame import unit
from mltfarm.services.render.integrators import connect as cn
from mltfarm.services.render.integrators.layout import Layout
from mltfarm.services.render.integrators.mlt_path import LUMINANCE, Paths, dot, measure
from mltfarm.services.render.integrators.subpath import (
    camera_dims,
    camera_subpaths,
    light_dims,
    light_subpaths,
)
from mltfarm.services.render.scene.compiled import DIELECTRIC, LIGHT_POINT, LIGHT_SPOT
from reference_tools import REFERENCE_DIR

M = 5  # paths of up to 6 vertices
N_LANES = 24_000
# Tolerances (see test_measure_equals_bdpt_contribution): every path within RTOL_ALL,
# 99 % of them within RTOL_99; paths with short edges or grazing directions are left out.
RTOL_ALL, RTOL_99 = 1e-2, 1e-3
MIN_EDGE = 0.05  # scene units (the boxes are 2 wide)
MIN_COS = 0.05


@cache
def _context(name: str):
    cs = kernel.load_job_scene(REFERENCE_DIR / f"{name}.xml")
    return kernel.context(cs, kernel.RenderSettings(integrator="bdpt", spp=1))


def unweighted_connect(ctx, cam, lp, s, t, u):
    """BDPT's contribution of strategy (s, t) without its MIS weight: C* = f / p_{s,t};
    u: (n, 3) the light sample of s == 1. Returns L (n, 3) and the light-tracing pixel."""
    n = s.shape[0]
    lay = Layout(0, 0, 0, 0, -1, 3)
    con = cn.connect(ctx, cam, lp, s[:, None], t[:, None], np.ascontiguousarray(u), lay,
                     np.zeros(n, np.int64), mis=False)  # fmt: skip
    return con.L[:, 0], con.pixel[:, 0]


def paths_of(ctx, cam, lp, rows, s: int, t: int, u) -> Paths:
    """The full paths of strategy (s, t) on lanes ``rows``, in light order (as
    mlt.start_paths_of builds them); s == 1 resamples the light vertex as connect does."""
    P = Paths.empty(rows.size, M + 1)
    for i in range(s):
        P.p[:, i], P.ng[:, i], P.ns[:, i] = lp.p[rows, i], lp.ng[rows, i], lp.ns[rows, i]
        P.mid[:, i], P.light[:, i] = lp.mid[rows, i], lp.light[rows, i]
    if s == 1:
        ls = ctx.lights.sample_li(cam.p[rows, t - 1], u[rows, 0], u[rows, 1:3])
        P.p[:, 0], P.ng[:, 0], P.ns[:, 0], P.light[:, 0] = ls.p, ls.n, ls.n, ls.light
    for j in range(t):
        i = s + t - 1 - j
        P.p[:, i], P.ng[:, i], P.ns[:, i] = cam.p[rows, j], cam.ng[rows, j], cam.ns[rows, j]
        P.mid[:, i], P.light[:, i] = cam.mid[rows, j], cam.light[rows, j]
    P.ng[:, s + t - 1] = 0.0  # the pinhole
    P.L[:] = s + t
    return P


def well_posed(P: Paths, L: int) -> np.ndarray:
    """Lanes whose every interior vertex sees both neighbours away from grazing, on the
    same side of its shading and geometric normals. measure() rebuilds every lobe from
    positions; where a sampled direction grazes a shading normal that disagrees with
    the geometric one, the offset ray origin can flip the side it reads (glass_mirror:
    1 lane in 10^4, BDPT reflected at wo.ns = 0.004 into the sphere, which the positions
    read as a transmission). That is a different question from the measure's."""
    ok = np.ones(P.L.size, bool)
    for i in range(L - 1):
        ok &= np.linalg.norm(P.p[:, i + 1] - P.p[:, i], axis=1) > MIN_EDGE
    for i in range(1, L - 1):
        for w in (unit(P.p[:, i + 1] - P.p[:, i]), unit(P.p[:, i - 1] - P.p[:, i])):
            a, b = dot(w, P.ns[:, i]), dot(w, P.ng[:, i])
            ok &= (np.abs(a) > MIN_COS) & (np.abs(b) > MIN_COS) & (a * b > 0)
    return ok


@cache
def comparisons(name: str) -> list[dict]:
    """Every (strategy, lane) of N_LANES fixed subpath pairs that BDPT gives a nonzero
    contribution: the path's class and mlt's and BDPT's values."""
    ctx = _context(name)
    rng = np.random.default_rng(16)
    n = N_LANES
    Uc, Ul, Un = rng.random((n, camera_dims(M))), rng.random((n, light_dims(M))), rng.random((n, 3))
    raster = np.column_stack([Uc[:, 0] * ctx.camera.width, Uc[:, 1] * ctx.camera.height])
    cam = camera_subpaths(ctx, raster, Uc, np.full(n, M + 1))
    lp = light_subpaths(ctx, Ul, np.full(n, M + 1))
    mt = ctx.scene.materials
    kind = ctx.scene.lights.kind
    out = []
    for L in range(3, M + 2):
        for s in range(0, L):
            t = L - s
            con_L, con_pixel = unweighted_connect(ctx, cam, lp, np.full(n, s), np.full(n, t), Un)
            rows = np.nonzero(con_L.max(axis=1) > 0)[0]
            if rows.size == 0:
                continue
            P = paths_of(ctx, cam, lp, rows, s, t, Un)
            m = measure(ctx, P)
            dens = np.prod(m.p_light[:, :s], axis=1) * np.prod(m.p_eye[:, s:L], axis=1)
            ours = m.F / np.where(dens > 0, dens, np.inf)[:, None]
            spec = m.spec[:, :L]
            glass = spec & (mt.kind[P.mid[:, :L]] == DIELECTRIC)
            mirror = spec & ~glass  # conductors
            li = np.maximum(P.light[:, 0], 0)
            light_k = kind[li]
            delta = (light_k == LIGHT_POINT) | (light_k == LIGHT_SPOT)
            good = well_posed(P, L)
            # a spot light's falloff -> 0 at its cutoff: a path there has ill-conditioned
            # relative error (specular: 6e-4 for a direction 3e-8 off, cos 2e-5 inside)
            z = dot(unit(P.p[:, 1] - P.p[:, 0]), ctx.scene.lights.to_world[li][:, :, 2])
            good &= (light_k != LIGHT_SPOT) | (z > ctx.scene.lights.cos_cutoff[li] + 1e-3)
            for k in np.nonzero(good)[0]:
                out.append(dict(s=s, t=t, glass_l=bool(glass[k, :s].any()),
                                glass_c=bool(glass[k, s:].any()),
                                mirror_l=bool(mirror[k, :s].any()),
                                mirror_c=bool(mirror[k, s:].any()), delta=bool(delta[k]),
                                ours=ours[k], bdpt=con_L[rows[k]], pixel=int(m.pixel[k]),
                                bdpt_pixel=int(con_pixel[rows[k]]),
                                mids=tuple(int(x) for x in P.mid[k, :L])))  # fmt: skip
    return out


CASES = {  # (vertex kind, on the light / camera subpath)
    "glass, light side": lambda c: c["glass_l"] and not c["mirror_l"],
    "glass, camera side": lambda c: c["glass_c"] and not (c["glass_l"] or c["mirror_l"]),
    "mirror, light side": lambda c: c["mirror_l"] and not c["glass_l"],
    "mirror, camera side": lambda c: c["mirror_c"] and not (c["glass_l"] or c["mirror_l"]),
    "no specular vertex": lambda c: (
        not (c["glass_l"] or c["glass_c"] or c["mirror_l"] or c["mirror_c"])
    ),  # fmt: skip
}


@pytest.mark.parametrize("name", ["glass_mirror", "specular"])
@pytest.mark.parametrize("case", list(CASES))
def test_measure_equals_bdpt_contribution(name: str, case: str) -> None:
    """Per path and channel, f~ / p~_{s,t} = C*_{s,t}, up to the positions: measure()
    reads directions from the vertices, which sit on offset ray origins' hits, so they
    differ from the sampled ones by ~offset / edge ~ 1e-4, and light-side densities
    through glass (two refractions, two shading factors) amplify that. Measured after
    the fix, relative to the path's luminance: glass on the light side p99 4.8e-4,
    max 4.4e-3 (specular), 1.6e-3 (glass_mirror), mean log ratio 7e-6; every other
    class max 5.6e-4 (the gold block's Fresnel), 1e-15 without a spot light. Before
    it, glass on the light side: median 4e-2, p90 0.35, ratios 0.25..7.8 (the missing
    shading factor R of every refraction, see mlt_path)."""
    sel = [c for c in comparisons(name) if CASES[case](c)]
    lights = {c["delta"] for c in sel}
    # every class must be populated, else the test could pass by having nothing to check
    assert len(sel) >= 300, f"{name}, {case}: only {len(sel)} paths"
    if name == "specular" and "glass" in case:
        assert lights == {False, True}, "both the area light and the spot light"
    ours = np.array([c["ours"] for c in sel])
    bdpt = np.array([c["bdpt"] for c in sel])
    err = np.abs(ours - bdpt).max(axis=1) / np.maximum(bdpt @ LUMINANCE, 1e-300)
    ratio = (ours @ LUMINANCE) / (bdpt @ LUMINANCE)
    w = sel[int(np.argmax(err))]
    summary = (f"{name}, {case}: {len(sel)} paths, {int(np.sum(err > RTOL_99))} beyond "
               f"{RTOL_99:g}, {int(np.sum(err > RTOL_ALL))} beyond {RTOL_ALL:g}; mlt/BDPT "
               f"luminance ratio in [{ratio.min():.4f}, {ratio.max():.4f}], worst at "
               f"(s, t) = ({w['s']}, {w['t']}), materials {w['mids']}, delta light "
               f"{w['delta']}, ratio {ratio[int(np.argmax(err))]:.6f}")  # fmt: skip
    assert np.all(err <= RTOL_ALL), summary
    assert np.quantile(err, 0.99) <= RTOL_99, summary
    pix = np.array([(c["pixel"], c["bdpt_pixel"]) for c in sel if c["t"] == 1])
    if pix.size:  # light tracing splats where the measure's raster position says
        assert np.all(pix[:, 0] == pix[:, 1])

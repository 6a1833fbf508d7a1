"""Chi-square tests of every light sampler against the pdf it claims (issue 2).

* ``sample_li`` on area lights: directions from a reference point vs ``pdf_li``
  (solid angle, light selection included), for a tilted rectangle, a closed cube (half
  its triangles face away) and a mix of lights with unequal triangle areas.
* ``sample_li`` on the constant environment: uniform directions, pdf sel / (4 pi).
* ``sample_le``: spot directions vs the uniform cone, point lights vs the uniform
  sphere, the environment vs the uniform sphere, area lights vs cos / pi about the
  normal; emitted values (spot falloff as Mitsuba 3's ``falloff_curve``).
* Light selection: a multinomial chi-square of the selected ids against the power pmf.

All chi-square tests share one Sidak-corrected overall level of 1 %.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from chi2 import chi2_test, sidak
from mltfarm.services.render.frame import coordinate_system
from mltfarm.services.render.lights import LightSampler
from mltfarm.services.render.scene.compile import compile_scene
from mltfarm.services.render.scene.compiled import (
    LIGHT_AREA,
    LIGHT_CONSTANT,
    LIGHT_POINT,
    LIGHT_SPOT,
    CompiledScene,
)
from mltfarm.services.render.scene.model import SceneDescription
from scipy import stats

N_CHI2 = 12  # chi-square tests in this module (keep in sync)
LEVEL = sidak(0.01, N_CHI2)
LUM = np.array([0.2126, 0.7152, 0.0722])


# -- scenes ---------------------------------------------------------------------------------
def rot_x(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def affine(a: np.ndarray, t=(0.0, 0.0, 0.0)) -> list:
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = a, t
    return m.tolist()


FLOOR = {"type": "rectangle", "material": "m", "to_world": affine(np.eye(3) * 5, (0, 0, -3))}
# Four coplanar triangles of very unequal area in z = 1.2, facing down (-z).
FAN = {
    "type": "mesh", "material": "m", "emission": [2.0, 1.0, 0.5],
    "vertices": [[0.1, 0.0, 1.2], [1.5, 0.2, 1.2], [0.2, 0.4, 1.2], [-0.6, 0.9, 1.2],
                 [-0.8, -0.5, 1.2], [0.3, -0.2, 1.2]],
    "indices": [[0, 2, 1], [0, 3, 2], [0, 4, 3], [0, 5, 4]],
}  # fmt: skip


def make_scene(shapes: list, lights: list | None = None) -> CompiledScene:
    desc = SceneDescription.model_validate(
        {
            "materials": {"m": {"type": "diffuse"}},
            "shapes": [FLOOR, *shapes],
            "lights": lights or [],
        }
    )
    return compile_scene(desc)


def sampler(scene: CompiledScene) -> LightSampler:
    p = scene.vertices[scene.indices]
    ng = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    length = np.linalg.norm(ng, axis=1)
    return LightSampler(scene, 0.5 * length, ng / length[:, None])


SCENES = {
    # a 1.2 x 0.8 rectangle tilted 35 degrees, facing the reference point at the origin
    "rectangle": lambda: make_scene(
        [
            {
                "type": "rectangle",
                "material": "m",
                "emission": [1.0, 2.0, 3.0],
                "to_world": affine(rot_x(180 + 35) @ np.diag([0.6, 0.4, 1.0]), (0.3, -0.2, 0.9)),
            }
        ]
    ),
    # a closed cube: rays enter through front faces, samples on back faces are invalid
    "cube": lambda: make_scene(
        [
            {
                "type": "cube",
                "material": "m",
                "emission": [1.0, 1.0, 1.0],
                "to_world": affine(
                    rot_y(30) @ rot_x(20) @ np.diag([0.3, 0.5, 0.4]), (0.2, 0.1, 1.1)
                ),
            }
        ]
    ),
    # unequal triangles, a second area light, and delta lights (invalid for this test)
    "mixed": lambda: make_scene(
        [
            FAN,
            {
                "type": "rectangle",
                "material": "m",
                "emission": [0.2, 0.2, 0.2],
                "to_world": affine(rot_y(-90) @ np.diag([0.5, 0.5, 1.0]), (1.0, 0.0, 0.2)),
            },
        ],
        [
            {"type": "point", "position": [0.0, 0.0, 1.0], "intensity": [1.0, 1.0, 1.0]},
            {
                "type": "spot",
                "intensity": [3.0, 3.0, 3.0],
                "cutoff_angle": 30.0,
                "to_world": affine(rot_x(180), (0.0, 0.0, 2.0)),
            },
        ],
    ),
}


# -- geometry in numpy: rays against the scene's emissive triangles ---------------------------
def hit_lights(scene: CompiledScene, o: np.ndarray, d: np.ndarray):
    """Nearest *front-facing* emissive triangle along each ray (Moeller-Trumbore).

    Returns (hit (m,) bool, light id, point (m, 3), unit normal (m, 3)). Back faces are
    skipped: sample_li never returns a point whose emitting side faces away.
    """
    tris = np.nonzero(scene.tri_light >= 0)[0]
    v = scene.vertices[scene.indices[tris]]  # (T, 3, 3)
    e1, e2 = v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]
    ng = np.cross(e1, e2)
    ng /= np.linalg.norm(ng, axis=1)[:, None]
    m = d.shape[0]
    best_t = np.full(m, np.inf)
    best = np.full(m, -1)
    for j in range(len(tris)):
        pv = np.cross(d, e2[j])
        det = pv @ e1[j]
        front = d @ ng[j] < 0
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / det
            s = o - v[j, 0]
            uu = np.einsum("ij,ij->i", s, pv) * inv
            q = np.cross(s, e1[j])
            vv = np.einsum("ij,ij->i", q, d) * inv
            t = (q @ e2[j]) * inv
            ok = front & (np.abs(det) > 1e-14) & (uu >= 0) & (vv >= 0) & (uu + vv <= 1) & (t > 0)
        closer = ok & (t < best_t)
        best_t[closer], best[closer] = t[closer], j
    hit = best >= 0
    j = np.maximum(best, 0)
    p = o + d * np.where(hit, best_t, 0.0)[:, None]
    return hit, scene.tri_light[tris[j]].astype(np.int64), p, ng[j]


# -- next-event estimation: area lights ---------------------------------------------------
@pytest.mark.parametrize("name", list(SCENES))
def test_chi2_area_sample_li_matches_pdf_li(name):
    scene = SCENES[name]()
    ls = sampler(scene)
    p_ref = np.zeros(3)
    area_mass = float(ls.pmf[scene.lights.kind == LIGHT_AREA].sum())

    def sample_fn(u):
        n = len(u)
        s = ls.sample_li(np.tile(p_ref, (n, 1)), u[:, 0], u[:, 1:3])
        valid = (~s.delta) & (s.pdf > 0)
        # the reported pdf is pdf_li of the sampled point, and Li the light's radiance
        v = valid
        np.testing.assert_allclose(
            s.pdf[v],
            ls.pdf_li(s.light[v], np.tile(p_ref, (v.sum(), 1)), s.p[v], s.n[v]),
            rtol=1e-9,
        )
        np.testing.assert_array_equal(s.Li[v], scene.lights.radiance[s.light[v]])
        np.testing.assert_allclose(np.linalg.norm(s.p[v] - p_ref, axis=1), s.dist[v], rtol=1e-12)
        return s.wi, valid

    def pdf_fn(d):
        o = np.tile(p_ref, (len(d), 1))
        hit, light, p, nrm = hit_lights(scene, o, d)
        out = np.zeros(len(d))
        out[hit] = ls.pdf_li(light[hit], o[hit], p[hit], nrm[hit])
        return out

    # coarse cells with many quadrature nodes: the pdf is discontinuous at the silhouette
    p, det = chi2_test(sample_fn, pdf_fn, 200_000, 32, 64, seed=11, ires=24)
    print(name, det["messages"])
    assert p > LEVEL, det["messages"]
    assert 0 < det["pdf_integral"] <= area_mass + 1e-3


def test_area_light_triangles_sampled_by_area():
    """Multinomial chi-square: the triangle of each sampled point vs area / total area."""
    scene = make_scene([FAN])
    ls = sampler(scene)
    n = 400_000
    rng = np.random.default_rng(3)
    s = ls.sample_li(np.zeros((n, 3)), rng.random(n), rng.random((n, 2)))
    tris = np.nonzero(scene.tri_light >= 0)[0]
    v = scene.vertices[scene.indices[tris]]
    area = 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)
    assert area.max() / area.min() > 3  # genuinely unequal
    # which triangle holds each point: barycentric test in the common plane z = 1.2
    owner = np.full(n, -1)
    for j in range(len(tris)):
        a, b, c = v[j, :, :2]
        m = np.column_stack([b - a, c - a])
        bc = np.linalg.solve(m, (s.p[:, :2] - a).T).T
        inside = (bc >= -1e-12).all(axis=1) & (bc.sum(axis=1) <= 1 + 1e-12)
        owner[inside & (owner < 0)] = j
    assert np.all(owner >= 0)
    counts = np.bincount(owner, minlength=len(tris))
    res = stats.chisquare(counts, n * area / area.sum())
    print("triangle counts", counts, "p =", res.pvalue)
    assert res.pvalue > LEVEL


# -- the environment ------------------------------------------------------------------------
ENV_SCENE = lambda: make_scene(  # noqa: E731
    [FAN], [{"type": "constant", "radiance": [0.3, 0.4, 0.5]},
            {"type": "point", "position": [0.0, 0.0, 1.0], "intensity": [1.0, 1.0, 1.0]}],
)  # fmt: skip


def test_chi2_environment_sample_li():
    scene = ENV_SCENE()
    ls = sampler(scene)
    env = int(ls.env_ids[0])
    p_ref = np.array([0.2, -0.3, 0.5])

    def sample_fn(u):
        n = len(u)
        s = ls.sample_li(np.tile(p_ref, (n, 1)), u[:, 0], u[:, 1:3])
        valid = s.light == env
        assert np.all(np.isinf(s.dist[valid]))
        np.testing.assert_array_equal(s.Li[valid], np.tile([0.3, 0.4, 0.5], (valid.sum(), 1)))
        Le, pdf = ls.le_env(s.wi[valid])
        np.testing.assert_allclose(s.pdf[valid], pdf, rtol=1e-12)  # le_env's pdf is sample_li's
        np.testing.assert_array_equal(Le, s.Li[valid])
        return s.wi, valid

    def pdf_fn(d):
        return ls.le_env(d)[1]

    p, det = chi2_test(sample_fn, pdf_fn, 300_000, 32, 64, seed=12, ires=4,
                       expected_total=float(ls.pmf[env]))  # fmt: skip
    print(det["messages"])
    assert p > LEVEL, det["messages"]


def test_chi2_environment_sample_le():
    """Directions uniform on the sphere; origins uniform on a disk of the bounding radius
    perpendicular to the direction, one radius behind the scene's center."""
    scene = ENV_SCENE()
    ls = sampler(scene)
    env = int(ls.env_ids[0])
    kept = {}

    def sample_fn(u):
        e = ls.sample_le(u[:, 0], u[:, 1:3], u[:, 3:5])
        valid = e.light == env
        kept["e"], kept["v"] = e, valid
        np.testing.assert_allclose(e.pdf_dir[valid], 0.25 / np.pi, rtol=1e-12)
        np.testing.assert_allclose(e.pdf_pos[valid], ls.pmf[env] / (np.pi * ls.radius**2))
        return e.d, valid

    sel = float(ls.pmf[env])
    p, det = chi2_test(sample_fn, lambda d: np.full(len(d), sel / (4 * np.pi)), 300_000, 32, 64,
                       seed=13, sample_dim=5, ires=4, expected_total=sel)  # fmt: skip
    print(det["messages"])
    assert p > LEVEL, det["messages"]
    e, v = kept["e"], kept["v"]
    rel = e.p[v] - ls.center
    along = np.einsum("ij,ij->i", rel, e.d[v])
    np.testing.assert_allclose(along, -ls.radius, rtol=1e-9)
    r2 = (np.einsum("ij,ij->i", rel, rel) - along**2) / ls.radius**2
    ks = stats.kstest(r2, "uniform")  # uniform on the disk: r^2 uniform on [0, 1]
    assert ks.pvalue > 1e-4, ks


# -- emission: spot, point, area ---------------------------------------------------------------
def mitsuba_spot_falloff(cos_t: np.ndarray, cutoff: float, beam: float) -> np.ndarray:
    """Mitsuba 3 ``spot.cpp`` falloff_curve, angles in radians (written independently)."""
    theta = np.arccos(np.clip(cos_t, -1, 1))
    ramp = (cutoff - theta) / (cutoff - beam)
    res = np.where(cos_t >= math.cos(beam), 1.0, ramp)
    return np.where(cos_t > math.cos(cutoff), res, 0.0)


SPOT_FRAME = rot_y(40) @ rot_x(-25)


@pytest.mark.parametrize("beam", [None, 10.0])
def test_chi2_spot_sample_le(beam):
    cutoff = 35.0
    spot = {"type": "spot", "intensity": [2.0, 1.0, 4.0], "cutoff_angle": cutoff,
            "to_world": affine(SPOT_FRAME, (0.5, 0.2, 0.3))}  # fmt: skip
    if beam is not None:
        spot["beam_width"] = beam
    scene = make_scene([], [spot])
    ls = sampler(scene)
    axis = SPOT_FRAME[:, 2]
    cc = math.cos(math.radians(cutoff))
    beam_r = math.radians(beam if beam is not None else 0.75 * cutoff)  # Mitsuba's default
    kept = {}

    def sample_fn(u):
        e = ls.sample_le(u[:, 0], u[:, 1:3], u[:, 3:5])
        kept["e"] = e
        return e.d, np.ones(len(u), bool)

    def pdf_fn(d):
        return np.where(d @ axis > cc, 1.0 / (2 * np.pi * (1 - cc)), 0.0)

    p, det = chi2_test(sample_fn, pdf_fn, 200_000, 32, 64, seed=14 + int(beam or 0),
                       sample_dim=5, ires=24, expected_total=1.0)  # fmt: skip
    print(det["messages"])
    assert p > LEVEL, det["messages"]
    e = kept["e"]
    assert e.delta_pos.all() and np.all(e.light == 0)
    np.testing.assert_array_equal(e.p, np.tile([0.5, 0.2, 0.3], (len(e.p), 1)))
    np.testing.assert_allclose(e.pdf_dir, 1.0 / (2 * np.pi * (1 - cc)), rtol=1e-12)
    fall = mitsuba_spot_falloff(e.d @ axis, math.radians(cutoff), beam_r)
    np.testing.assert_allclose(e.Le, fall[:, None] * [2.0, 1.0, 4.0], rtol=1e-9, atol=1e-12)
    # the emitted power (MC over the cone) equals the integral of the falloff profile
    th = np.linspace(0, math.radians(cutoff), 20001)
    prof = mitsuba_spot_falloff(np.cos(th), math.radians(cutoff), beam_r) * np.sin(th)
    exact = 2 * np.pi * np.trapezoid(prof, th)
    est = e.Le[:, 0] / 2.0 / e.pdf_dir
    assert abs(est.mean() - exact) < 5 * est.std() / math.sqrt(len(est)), (est.mean(), exact)
    # next-event estimation to the spot: Li = I falloff / r^2, delta, pdf = selection
    ref = np.array([[0.5, 0.2, 0.3]]) + 2.0 * np.array([axis, rot_x(10) @ axis, -axis])
    s = ls.sample_li(ref, np.full(3, 0.5), np.full((3, 2), 0.5))
    assert s.delta.all()
    np.testing.assert_allclose(s.pdf, 1.0)
    f = mitsuba_spot_falloff(-s.wi @ axis, math.radians(cutoff), beam_r)
    np.testing.assert_allclose(s.Li, f[:, None] * [2.0, 1.0, 4.0] / 4.0, rtol=1e-9)
    assert s.Li[2].max() == 0.0 and s.Li[0].min() > 0


def test_chi2_point_sample_le():
    scene = make_scene([], [{"type": "point", "position": [0.1, 0.2, 0.3],
                             "intensity": [1.0, 2.0, 3.0]}])  # fmt: skip
    ls = sampler(scene)
    kept = {}

    def sample_fn(u):
        e = ls.sample_le(u[:, 0], u[:, 1:3], u[:, 3:5])
        kept["e"] = e
        return e.d

    p, det = chi2_test(sample_fn, lambda d: np.full(len(d), 0.25 / np.pi), 300_000, 32, 64,
                       seed=15, sample_dim=5, ires=4, expected_total=1.0)  # fmt: skip
    print(det["messages"])
    assert p > LEVEL, det["messages"]
    e = kept["e"]
    np.testing.assert_array_equal(e.Le, np.tile([1.0, 2.0, 3.0], (len(e.d), 1)))
    np.testing.assert_allclose(e.pdf_dir, 0.25 / np.pi)
    assert e.delta_pos.all() and np.all(e.pdf_pos == 1.0)
    # NEE: Li = I / r^2 toward the light
    ref = np.array([[0.1, 0.2, 2.3], [1.1, 0.2, 0.3]])
    s = ls.sample_li(ref, np.full(2, 0.3), np.full((2, 2), 0.3))
    np.testing.assert_allclose(s.Li, np.tile([1.0, 2.0, 3.0], (2, 1)) / [[4.0], [1.0]])
    np.testing.assert_allclose(s.wi, [[0, 0, -1], [-1, 0, 0]], atol=1e-15)


def test_chi2_area_sample_le_cosine():
    """Emitted directions are cos(theta)/pi about the sampled point's normal (in that
    point's own frame); positions land on the front of the emitter with pdf sel / area."""
    scene = SCENES["mixed"]()
    ls = sampler(scene)
    kept = {}

    def sample_fn(u):
        e = ls.sample_le(u[:, 0], u[:, 1:3], u[:, 3:5])
        area = scene.lights.kind[e.light] == LIGHT_AREA
        s, t = coordinate_system(np.where(area[:, None], e.n, [0.0, 0.0, 1.0]))
        local = np.column_stack([np.einsum("ij,ij->i", e.d, s), np.einsum("ij,ij->i", e.d, t),
                                 np.einsum("ij,ij->i", e.d, e.n)])  # fmt: skip
        kept["e"], kept["a"] = e, area
        return local, area

    L = scene.lights
    sel = float(ls.pmf[L.kind == LIGHT_AREA].sum())  # the pdf of the area-light samples

    def pdf_fn(d):
        return sel * np.maximum(d[:, 2], 0.0) / np.pi

    p, det = chi2_test(sample_fn, pdf_fn, 300_000, 32, 64, seed=16, sample_dim=5, ires=6,
                       expected_total=sel)  # fmt: skip
    print(det["messages"])
    assert p > LEVEL, det["messages"]
    e, a = kept["e"], kept["a"]
    np.testing.assert_allclose(e.pdf_dir[a], np.einsum("ij,ij->i", e.d[a], e.n[a]) / np.pi,
                               rtol=1e-9)  # fmt: skip
    np.testing.assert_allclose(e.pdf_pos[a], ls.pmf[e.light[a]] / L.area[e.light[a]], rtol=1e-12)
    np.testing.assert_array_equal(e.Le[a], L.radiance[e.light[a]])
    assert not e.delta_pos[a].any()
    # the sampled point lies on a triangle of its light, and n is that triangle's normal
    hit, light, p_hit, n_hit = hit_lights(scene, e.p[a] + 1e-6 * e.n[a], -e.n[a])
    assert hit.all()
    np.testing.assert_array_equal(light, e.light[a])
    np.testing.assert_allclose(p_hit, e.p[a], atol=1e-9)
    np.testing.assert_allclose(n_hit, e.n[a], atol=1e-12)


# -- light selection ------------------------------------------------------------------------
def analytic_power(scene: CompiledScene) -> np.ndarray:
    """Luminance power of each light: pi A L (area), 4 pi I (point), the integral of
    Mitsuba's spot profile (spot), pi (pi R^2)... for the environment the sampler uses
    pi * 4 pi R^2 L (the flux through the bounding sphere); here the same definition."""
    L = scene.lights
    out = np.zeros(L.count)
    lo, hi = scene.bounds
    R = 0.5 * np.linalg.norm(hi - lo)
    for i in range(L.count):
        lum = float(LUM @ L.radiance[i])
        if L.kind[i] == LIGHT_AREA:
            out[i] = math.pi * L.area[i] * lum
        elif L.kind[i] == LIGHT_POINT:
            out[i] = 4 * math.pi * lum
        elif L.kind[i] == LIGHT_SPOT:
            th = np.linspace(0, L.cutoff[i], 20001)
            prof = mitsuba_spot_falloff(np.cos(th), L.cutoff[i], L.beam_width[i]) * np.sin(th)
            out[i] = 2 * math.pi * np.trapezoid(prof, th) * lum
        elif L.kind[i] == LIGHT_CONSTANT:
            out[i] = math.pi * 4 * math.pi * R**2 * lum
    return out


def test_light_selection_proportional_to_power():
    scene = make_scene(
        [FAN, {"type": "rectangle", "material": "m", "emission": [5.0, 5.0, 5.0],
               "to_world": affine(np.diag([0.1, 0.2, 1.0]), (0.0, 0.0, 1.5))}],
        [{"type": "point", "position": [0.0, 0.0, 1.0], "intensity": [0.3, 0.2, 0.1]},
         {"type": "spot", "intensity": [4.0, 4.0, 4.0], "cutoff_angle": 40.0,
          "to_world": affine(rot_x(180), (0.0, 0.0, 2.0))},
         {"type": "spot", "intensity": [9.0, 9.0, 9.0], "cutoff_angle": 20.0, "beam_width": 5.0,
          "to_world": affine(rot_x(180), (0.5, 0.0, 2.0))},
         {"type": "constant", "radiance": [0.001, 0.001, 0.001]}],
    )  # fmt: skip
    ls = sampler(scene)
    power = analytic_power(scene)
    exact_pmf = power / power.sum()
    print("pmf", ls.pmf, "\nexact", exact_pmf)
    kinds = scene.lights.kind
    # Area, point and environment powers are exact. The spot's is the solid angle of the
    # cone at the mean of beam and cutoff times I: a sampling choice (any pmf is
    # unbiased), 0.6 % low for 40/30 degrees and 10.5 % low for 20/5 degrees against the
    # exact 2 pi I (1 - (sin c - sin b) / (c - b)) of the linear profile.
    exact_kinds = kinds != LIGHT_SPOT
    np.testing.assert_allclose(scene.lights.power[exact_kinds], power[exact_kinds], rtol=1e-9)
    np.testing.assert_allclose(scene.lights.power[~exact_kinds], power[~exact_kinds], rtol=0.15)
    np.testing.assert_allclose(ls.pmf, scene.lights.power / scene.lights.power.sum(), rtol=1e-12)
    n = 500_000
    rng = np.random.default_rng(17)
    for name, ids in (
        ("sample_li", ls.sample_li(np.zeros((n, 3)), rng.random(n), rng.random((n, 2))).light),
        ("sample_le", ls.sample_le(rng.random(n), rng.random((n, 2)), rng.random((n, 2))).light),
    ):
        counts = np.bincount(ids, minlength=scene.lights.count)
        res = stats.chisquare(counts, n * ls.pmf)
        print(name, counts, "p =", res.pvalue)
        assert res.pvalue > LEVEL, (name, counts, n * ls.pmf)

"""The lane entry points of the lights (issue 12) against the array API and degenerate input.

* Every lane entry point that a kernel calls (``sample_li``, ``pdf_li``, ``le_area``,
  ``le_env``, ``sample_le``, ``emitted_intensity``), called one lane at a time from Python,
  gives bitwise the array API's result on random inputs, for every light kind.
* The lane forms that only part 2 uses (``pdf_emit_dir``, ``pdf_emit_pos``, ``emitted``,
  ``sample_emit_dir``) agree with the numpy code of the bidirectional integrators that
  they will replace, and with what ``sample_le`` reports.
* Degenerate input (a reference point on the light, NaN or infinite points, zero-area
  triangles inside an emitter) gives pdf 0 and zeros, never NaN or inf.

The chi-square tests of the distributions themselves are in test_lights.py.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from mltfarm.services.render import light_lanes as ll
from mltfarm.services.render.integrators import connect
from mltfarm.services.render.lights import LightSampler
from mltfarm.services.render.scene.compiled import (
    LIGHT_AREA,
    LIGHT_CONSTANT,
    LIGHT_POINT,
    LIGHT_SPOT,
)
from test_lights import FAN, affine, make_scene, rot_x, rot_y, sampler

KINDS = (LIGHT_AREA, LIGHT_POINT, LIGHT_SPOT, LIGHT_CONSTANT)


def all_kinds_scene():
    """Two area lights (unequal triangles), a point, two spots and a dim environment, with
    powers of the same order so that every kind is drawn often."""
    return make_scene(
        [FAN, {"type": "rectangle", "material": "m", "emission": [0.2, 0.3, 0.4],
               "to_world": affine(rot_y(-90) @ np.diag([0.5, 0.5, 1.0]), (1.0, 0.0, 0.2))}],
        [{"type": "point", "position": [0.0, 0.1, 1.0], "intensity": [0.3, 0.2, 0.1]},
         {"type": "spot", "intensity": [1.0, 2.0, 3.0], "cutoff_angle": 30.0,
          "to_world": affine(rot_x(170), (0.0, 0.0, 2.0))},
         {"type": "spot", "intensity": [4.0, 4.0, 4.0], "cutoff_angle": 20.0, "beam_width": 5.0,
          "to_world": affine(rot_y(20) @ rot_x(180), (0.5, 0.0, 2.0))},
         {"type": "constant", "radiance": [0.002, 0.003, 0.001]}],
    )  # fmt: skip


@pytest.fixture(scope="module")
def ls():
    return sampler(all_kinds_scene())


def t3(a):
    return (float(a[0]), float(a[1]), float(a[2]))


def unit(rng, n):
    d = rng.normal(size=(n, 3))
    return d / np.linalg.norm(d, axis=1)[:, None]


N = 300


def test_every_kind_is_drawn(ls):
    kinds = ls.L.kind[ls.sample_li(np.zeros((N, 3)), np.random.default_rng(0).random(N),
                                   np.full((N, 2), 0.5)).light]  # fmt: skip
    assert all(np.count_nonzero(kinds == k) >= 10 for k in KINDS), np.bincount(kinds)


def test_sample_li_and_pdf_li_lanes_equal_the_array_api(ls):
    rng = np.random.default_rng(1)
    lo, hi = ls.scene.bounds
    p = lo + rng.random((N, 3)) * (hi - lo)
    u_sel, u = rng.random(N), rng.random((N, 2))
    s = ls.sample_li(p, u_sel, u)
    ld = ls.kernel_data
    pdf_arr = ls.pdf_li(s.light, p, s.p, s.n)
    for i in range(N):
        wi, dist, Li, pdf, p_l, n_l, delta, light = ll.sample_li(ld, t3(p[i]), u_sel[i], *u[i])
        got = (wi, dist, Li, pdf, p_l, n_l, delta, light)
        want = (s.wi[i], s.dist[i], s.Li[i], s.pdf[i], s.p[i], s.n[i], s.delta[i], s.light[i])
        for g, w in zip(got, want, strict=True):
            np.testing.assert_array_equal(np.asarray(g), w)
        assert ll.pdf_li(ld, light, t3(p[i]), p_l, n_l) == pdf_arr[i]
        if ls.L.kind[light] == LIGHT_AREA and pdf > 0:
            assert pdf_arr[i] == pytest.approx(pdf, rel=1e-12)  # sample_li reports pdf_li
        elif ls.L.kind[light] != LIGHT_AREA:
            assert pdf_arr[i] == 0.0  # pdf_li is the density of area-light points only
    assert np.count_nonzero(s.pdf > 0) > N // 2


def test_emission_lanes_equal_the_array_api(ls):
    rng = np.random.default_rng(2)
    u_sel, u_pos, u_dir = rng.random(N), rng.random((N, 2)), rng.random((N, 2))
    e = ls.sample_le(u_sel, u_pos, u_dir)
    ld = ls.kernel_data
    d = unit(rng, N)
    light = rng.integers(0, ls.L.count, N)
    n_l = unit(rng, N)
    I = ls.emitted_intensity(light, d)
    Le_area = ls.le_area(light, n_l, d)
    Le_env, pdf_env = ls.le_env(d)
    for i in range(N):
        got = ll.sample_le(ld, u_sel[i], *u_pos[i], *u_dir[i])
        want = (e.p[i], e.n[i], e.d[i], e.Le[i], e.pdf_pos[i], e.pdf_dir[i], e.delta_pos[i],
                e.light[i])  # fmt: skip
        for g, w in zip(got, want, strict=True):
            np.testing.assert_array_equal(np.asarray(g), w)
        # what sample_le reports is what the pdf lanes say about its sample
        assert ll.pdf_emit_pos(ld, e.light[i]) == e.pdf_pos[i]
        assert ll.pdf_emit_dir(ld, e.light[i], t3(e.n[i]), t3(e.d[i])) == pytest.approx(
            e.pdf_dir[i], rel=1e-12)  # fmt: skip
        np.testing.assert_array_equal(ll.emitted_intensity(ld, light[i], t3(d[i])), I[i])
        np.testing.assert_array_equal(ll.le_area(ld, light[i], t3(n_l[i]), t3(d[i])),
                                      Le_area[i])  # fmt: skip
        Le, pdf = ll.le_env(ld, t3(d[i]))
        np.testing.assert_array_equal(Le, Le_env[i])
        assert pdf == pdf_env[i] == pytest.approx(ls.pmf[ls.env_ids].sum() / (4 * np.pi), 1e-15)
    assert set(ls.L.kind[e.light]) == set(KINDS)


def test_part2_lanes_agree_with_the_numpy_integrator_code(ls):
    """pdf_emit_dir against connect.py; pdf_emit_pos and emitted against the light table
    and the array API (mlt's measure calls these lanes itself since issue 13, so its numpy
    twins are gone); sample_emit_dir against its own pdf (area, point and spot)."""
    rng = np.random.default_rng(3)
    ctx = SimpleNamespace(scene=ls.scene, lights=ls)
    ld = ls.kernel_data
    delta_or_area = np.nonzero(ls.L.kind != LIGHT_CONSTANT)[0]
    light = rng.choice(delta_or_area, N)
    area = ls.L.kind[light] == LIGHT_AREA
    n_l = np.where(area[:, None], unit(rng, N), 0.0)
    # directions near the spot axes so that both sides of the cutoffs are exercised
    w = unit(rng, N) + 2.0 * ls.L.to_world[light][:, :, 2]
    w /= np.linalg.norm(w, axis=1)[:, None]
    u = rng.random((N, 2))
    pdf_dir = connect._emission_pdf_dir(ctx, light, n_l, w)
    pdf_pos = np.where(area, ls.pmf[light] / np.where(area, ls.L.area[light], 1.0), ls.pmf[light])
    em = np.where(area[:, None], ls.le_area(light, n_l, w), 0.0)
    em[~area] = ls.emitted_intensity(light[~area], w[~area])
    assert np.count_nonzero(pdf_dir == 0) > 10 and np.count_nonzero(pdf_dir > 0) > N // 2
    for i in range(N):
        li, n, wi = int(light[i]), t3(n_l[i]), t3(w[i])
        assert ll.pdf_emit_dir(ld, li, n, wi) == pytest.approx(pdf_dir[i], rel=1e-12, abs=0)
        assert ll.pdf_emit_pos(ld, li) == pytest.approx(pdf_pos[i], rel=1e-15, abs=0)
        np.testing.assert_allclose(ll.emitted(ld, li, n, wi), em[i], rtol=1e-12, atol=0)
        d, pd = ll.sample_emit_dir(ld, li, n, *u[i])
        assert abs(np.linalg.norm(d) - 1.0) < 1e-12
        if pd > 0:
            assert ll.pdf_emit_dir(ld, li, n, d) == pytest.approx(pd, rel=1e-9)
    assert ll.pdf_emit_pos(ld, -1) == 0.0 and ll.emitted(ld, -1, (0.0, 0.0, 1.0), wi) == (0, 0, 0)


# -- degenerate input ------------------------------------------------------------------------
def assert_clean(s, rows, kind):
    """Samples `rows` of LightSample s are invalid (pdf 0, Li 0) and no sample holds a
    non-finite value (but the environment's dist = inf)."""
    assert np.all(s.pdf[rows] == 0) and np.all(s.Li[rows] == 0)
    for f in (s.wi, s.Li, s.pdf, s.p, s.n):
        assert np.isfinite(f).all()
    assert np.all(np.isfinite(s.dist) | (kind == LIGHT_CONSTANT))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_reference_points_give_zero_pdf(ls, bad):
    rng = np.random.default_rng(4)
    p = rng.random((N, 3))
    p[:, rng.integers(0, 3)] = bad
    s = ls.sample_li(p, rng.random(N), rng.random((N, 2)))
    kind = ls.L.kind[s.light]
    assert_clean(s, slice(None), kind)
    assert set(kind) == set(KINDS)
    pdf = ls.pdf_li(s.light, p, rng.random((N, 3)), unit(rng, N))
    assert np.all(pdf == 0)
    n_l = unit(rng, N)
    n_l[::2] = np.nan
    assert np.all(ls.pdf_li(s.light, rng.random((N, 3)), rng.random((N, 3)), n_l)[::2] == 0)


def test_reference_point_on_the_light():
    """The point light's position, and points in the plane of the FAN (z = 1.2 exactly,
    normal exactly -z): no radiance arrives, pdf 0, nothing non-finite."""
    scene = make_scene([FAN], [{"type": "point", "position": [0.0, 0.0, 1.0],
                                "intensity": [1.0, 1.0, 1.0]}])  # fmt: skip
    ls = sampler(scene)
    n = 2000
    rng = np.random.default_rng(5)
    on_plane = np.column_stack([rng.uniform(-1, 1, (n, 2)), np.full(n, 1.2)])
    p = np.where((np.arange(n) % 2 == 0)[:, None], on_plane, [0.0, 0.0, 1.0])
    s = ls.sample_li(p, rng.random(n), rng.random((n, 2)))
    kind = scene.lights.kind[s.light]
    bad = ((kind == LIGHT_AREA) & (p[:, 2] == 1.2)) | ((kind == LIGHT_POINT) & (p[:, 2] == 1.0))
    assert np.count_nonzero(bad) > n // 4
    assert_clean(s, bad, kind)
    assert np.all(s.pdf[~bad] > 0)  # the other half is fine: the test can tell them apart
    area = np.nonzero(kind == LIGHT_AREA)[0]
    # pdf_li at the light point itself (p_ref == p_l) is 0, not 0/0
    assert np.all(ls.pdf_li(s.light[area], s.p[area], s.p[area], s.n[area]) == 0)


def test_zero_area_triangles_in_an_emitter_are_never_sampled():
    """A mesh light whose first and last triangles are degenerate (collinear, repeated
    vertex): every sample lands on the good triangle with its normal, and pdf_li with a
    degenerate triangle's (zero) normal is 0."""
    mesh = {"type": "mesh", "material": "m", "emission": [1.0, 1.0, 1.0],
            "vertices": [[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [0.0, 1.0, 1.0], [2.0, 0.0, 1.0]],
            "indices": [[0, 1, 3], [0, 2, 1], [2, 2, 1]]}  # fmt: skip
    scene = make_scene([mesh])
    p = scene.vertices[scene.indices]
    ng = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    length = np.linalg.norm(ng, axis=1)
    ls = LightSampler(scene, 0.5 * length, ng / np.maximum(length, 1e-300)[:, None])  # as Accel
    ld = ls.kernel_data
    light = int(scene.lights.kind.tolist().index(LIGHT_AREA))
    np.testing.assert_array_equal(ld.tri_ng[[0, 2]], 0.0)  # what the accel gives them
    n = 20000
    rng = np.random.default_rng(6)
    s = ls.sample_li(np.zeros((n, 3)), rng.random(n), rng.random((n, 2)))
    np.testing.assert_array_equal(s.n, np.tile([0.0, 0.0, -1.0], (n, 1)))
    inside = (s.p[:, 0] >= 0) & (s.p[:, 1] >= 0) & (s.p[:, 0] + s.p[:, 1] <= 1 + 1e-12)
    assert inside.all() and np.all(s.pdf > 0)
    for u in (0.0, 0.5, 1.0 - 2.0**-53, 1.0):  # the cdf's ends, where a search could slip
        p, nrm = ll.sample_area_point(ld, light, u, 0.3, 0.6)
        assert nrm == (0.0, 0.0, -1.0), (u, p, nrm)
    pdf = ls.pdf_li(np.full(3, light), np.zeros((3, 3)), np.tile([1.5, 0.0, 1.0], (3, 1)),
                    np.zeros((3, 3)))  # fmt: skip
    np.testing.assert_array_equal(pdf, 0.0)

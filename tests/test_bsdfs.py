"""Tests of the vectorized BSDFs (services/render/bsdfs) and shading frames.

Statistical tests use fixed seeds. Chi-square tests run at an overall 1 % level with a
Sidak correction over all of them; Monte Carlo comparisons use 5 measured standard
errors.
"""

from __future__ import annotations

import numpy as np
import pytest
from chi2 import chi2_test, sidak
from mltfarm.services.render import bsdfs
from mltfarm.services.render.bsdfs import conductor, dielectric
from mltfarm.services.render.bsdfs import microfacet as mf
from mltfarm.services.render.frame import Frame
from mltfarm.services.render.scene.compiled import (
    BECKMANN,
    CONDUCTOR,
    DIELECTRIC,
    DIFFUSE,
    GGX,
    ROUGHCONDUCTOR,
    MaterialTable,
)

GOLD_ETA = (0.143, 0.374, 1.442)  # approximate RGB complex IOR of gold
GOLD_K = (3.983, 2.385, 1.603)
ALPHAS = (0.05, 0.2, 0.6)
ANGLES = (0.0, 30.0, 60.0, 85.0)
N_CHI2_TESTS = 3 + 2 * len(ALPHAS) * len(ANGLES) + 2  # diffuse + rough + twosided
LEVEL = sidak(0.01, N_CHI2_TESTS)


def table(*rows: dict) -> MaterialTable:
    """A MaterialTable from dicts (defaults: one-sided, R = (0.9, 0.6, 0.3), gold IOR)."""

    def col(key, default, dtype=np.float64):
        return np.array([r.get(key, default) for r in rows], dtype=dtype)

    return MaterialTable(
        names=[f"m{i}" for i in range(len(rows))],
        kind=col("kind", DIFFUSE, np.int32),
        twosided=col("twosided", False, bool),
        reflectance=col("R", (0.9, 0.6, 0.3)),
        transmittance=col("T", (1.0, 1.0, 1.0)),
        eta=col("eta", GOLD_ETA),
        k=col("k", GOLD_K),
        perfect_mirror=col("mirror", False, bool),
        alpha=col("alpha", 0.0),
        distribution=col("dist", GGX, np.int32),
    )


def direction(theta_deg: float, n: int, phi: float = 0.3) -> np.ndarray:
    t = np.radians(theta_deg)
    return np.tile([np.sin(t) * np.cos(phi), np.sin(t) * np.sin(phi), np.cos(t)], (n, 1))


def random_dirs(rng: np.random.Generator, n: int) -> np.ndarray:
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1)[:, None]


def flip_z(v: np.ndarray) -> np.ndarray:
    return v * np.array([1.0, 1.0, -1.0])


def zeros(n: int) -> np.ndarray:
    return np.zeros(n, np.int32)


def run_chi2(mt, wo_deg, seed, n=250_000, res=64, ires=10, expected_total=None):
    def sample_fn(u):
        n_ = len(u)
        s = bsdfs.sample(mt, zeros(n_), direction(wo_deg, n_), u[:, 0], u[:, 1:])
        return s.wi, s.valid

    def pdf_fn(d):
        return bsdfs.pdf(mt, zeros(len(d)), direction(wo_deg, len(d)), d)

    return chi2_test(
        sample_fn, pdf_fn, n, res, 2 * res, seed, ires=ires, expected_total=expected_total
    )


# --------------------------------------------------------------------------- frame
def test_frame_orthonormal_right_handed_roundtrip():
    rng = np.random.default_rng(1)
    n = np.vstack([random_dirs(rng, 1000), [[0, 0, 1], [0, 0, -1], [1, 0, 0], [0, 1, -0.0]]])
    f = Frame(n)
    F = np.stack([f.s, f.t, f.n], axis=2)  # columns s, t, n: local -> world
    np.testing.assert_allclose(np.einsum("kji,kjl->kil", F, F), np.tile(np.eye(3), (len(n), 1, 1)),
                               atol=1e-12)  # fmt: skip
    np.testing.assert_allclose(np.linalg.det(F), 1.0, atol=1e-12)
    np.testing.assert_allclose(F[:, :, 2], n)
    v = random_dirs(rng, len(n))
    np.testing.assert_allclose(f.to_world(f.to_local(v)), v, atol=1e-12)
    np.testing.assert_allclose(f.to_local(n), np.tile([0.0, 0.0, 1.0], (len(n), 1)), atol=1e-12)


def test_erf_erfinv_match_scipy():
    sp = pytest.importorskip("scipy.special")
    x = np.linspace(-6.0, 6.0, 20001)
    np.testing.assert_allclose(mf.erf(x), sp.erf(x), rtol=0, atol=2e-16)
    np.testing.assert_allclose(mf.erfc(x), sp.erfc(x), rtol=2e-15, atol=0)
    y = np.concatenate([np.linspace(-0.999999, 0.999999, 20001), 1.0 - np.logspace(-15, -1, 50)])
    np.testing.assert_allclose(mf.erfinv(y), sp.erfinv(y), rtol=2e-15, atol=1e-300)


# ------------------------------------------------------------------------ chi-square
def test_chi2_helper_accepts_uniform_sphere_and_rejects_wrong_pdf():
    def uniform_sphere(u):
        z = 1.0 - 2.0 * u[:, 0]
        r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
        phi = 2.0 * np.pi * u[:, 1]
        return np.column_stack([r * np.cos(phi), r * np.sin(phi), z])

    p, det = chi2_test(uniform_sphere, lambda d: np.full(len(d), 0.25 / np.pi), 100_000, 32, 64,
                       seed=7, expected_total=1.0)  # fmt: skip
    assert p > 0.01 and det["ok"], det["messages"]
    assert abs(det["pdf_integral"] - 1.0) < 1e-9
    # a slightly wrong roughness must be rejected
    mt_s = table(dict(kind=ROUGHCONDUCTOR, alpha=0.2))
    mt_p = table(dict(kind=ROUGHCONDUCTOR, alpha=0.22))

    def sample_fn(u):
        s = bsdfs.sample(mt_s, zeros(len(u)), direction(40, len(u)), u[:, 0], u[:, 1:])
        return s.wi, s.valid

    def pdf_fn(d):
        return bsdfs.pdf(mt_p, zeros(len(d)), direction(40, len(d)), d)

    p, det = chi2_test(sample_fn, pdf_fn, 200_000, 64, 128, seed=3)
    assert p < 1e-6, det["messages"]


@pytest.mark.parametrize("wo_deg", [0.0, 45.0, 85.0])
def test_chi2_diffuse(wo_deg):
    p, det = run_chi2(table(dict(kind=DIFFUSE)), wo_deg, seed=11 + int(wo_deg), expected_total=1.0)
    print(det["messages"])
    assert p > LEVEL, det["messages"]


@pytest.mark.parametrize("dist", [GGX, BECKMANN], ids=["ggx", "beckmann"])
@pytest.mark.parametrize("alpha", ALPHAS)
@pytest.mark.parametrize("wo_deg", ANGLES)
def test_chi2_roughconductor(dist, alpha, wo_deg):
    mt = table(dict(kind=ROUGHCONDUCTOR, alpha=alpha, dist=dist))
    # narrow lobes need finer cells: 96 x 192 cells, 8 x 8 quadrature nodes each
    res, ires = (96, 8) if alpha < 0.1 else (64, 10)
    p, det = run_chi2(mt, wo_deg, seed=1000 + int(wo_deg) + int(100 * alpha), res=res, ires=ires)
    print(det["messages"])
    assert p > LEVEL, det["messages"]


@pytest.mark.parametrize("kind", [DIFFUSE, ROUGHCONDUCTOR])
def test_chi2_twosided_from_behind(kind):
    mt = table(dict(kind=kind, alpha=0.3, dist=BECKMANN, twosided=True))
    p, det = run_chi2(mt, 130.0, seed=5)
    print(det["messages"])
    assert p > LEVEL, det["messages"]


# ------------------------------------------------------------- sample consistency
MATS = [
    dict(kind=DIFFUSE),
    dict(kind=ROUGHCONDUCTOR, alpha=0.3, dist=GGX),
    dict(kind=ROUGHCONDUCTOR, alpha=0.1, dist=BECKMANN),
    dict(kind=ROUGHCONDUCTOR, alpha=0.5, dist=BECKMANN, mirror=True, twosided=True),
    dict(kind=DIFFUSE, twosided=True),
]


def test_sample_matches_eval_and_pdf():
    mt = table(*MATS)
    rng = np.random.default_rng(2)
    n = 20_000
    mid = rng.integers(0, len(MATS), n).astype(np.int32)
    wo = random_dirs(rng, n)
    s = bsdfs.sample(mt, mid, wo, rng.random(n), rng.random((n, 2)))
    v = s.valid
    assert v.sum() > n // 3
    np.testing.assert_allclose(s.pdf[v], bsdfs.pdf(mt, mid, wo, s.wi)[v], rtol=1e-9)
    np.testing.assert_allclose(s.f[v], bsdfs.eval(mt, mid, wo, s.wi)[v], rtol=1e-9, atol=1e-300)
    np.testing.assert_allclose(s.weight[v], s.f[v] * (np.abs(s.wi[v, 2]) / s.pdf[v])[:, None],
                               rtol=1e-9)  # fmt: skip
    np.testing.assert_allclose(np.linalg.norm(s.wi[v], axis=1), 1.0, atol=1e-12)
    assert np.all(np.sign(s.wi[v, 2]) == np.sign(wo[v, 2]))  # reflection only
    assert not s.delta.any() and not s.transmission.any() and np.all(s.eta == 1.0)
    # invalid lanes are zeroed
    assert np.all(s.weight[~v] == 0) and np.all(s.pdf[~v] == 0) and np.all(s.wi[~v] == 0)
    # one-sided materials never succeed from behind
    one_sided = ~mt.twosided[mid]
    assert not np.any(v & one_sided & (wo[:, 2] <= 0))


def test_reverse_pdf_swaps_arguments():
    """pdf(wo, wi) = D(h) G1(wo, h) / (4 cos wo); swapped, the same with wi."""
    rng = np.random.default_rng(3)
    n = 5000
    wo, wi = random_dirs(rng, n), random_dirs(rng, n)
    wo[:, 2], wi[:, 2] = np.abs(wo[:, 2]), np.abs(wi[:, 2])
    h = wo + wi
    h /= np.linalg.norm(h, axis=1)[:, None]
    for dist in (GGX, BECKMANN):
        mt = table(dict(kind=ROUGHCONDUCTOR, alpha=0.4, dist=dist))
        d, a = np.full(n, dist), np.full(n, 0.4)
        D = mf.eval_d(d, a, h)
        fwd = D * mf.smith_g1(d, a, wo, h) / (4 * wo[:, 2])
        rev = D * mf.smith_g1(d, a, wi, h) / (4 * wi[:, 2])
        np.testing.assert_allclose(bsdfs.pdf(mt, zeros(n), wo, wi), fwd, rtol=1e-12)
        np.testing.assert_allclose(bsdfs.pdf(mt, zeros(n), wi, wo), rev, rtol=1e-12)
    mt = table(dict(kind=DIFFUSE))
    np.testing.assert_allclose(bsdfs.pdf(mt, zeros(n), wi, wo), wo[:, 2] / np.pi, rtol=1e-15)


# ------------------------------------------------------------------------- energy
def test_diffuse_white_furnace():
    mt = table(dict(kind=DIFFUSE, R=(1.0, 0.5, 0.25)))
    rng = np.random.default_rng(4)
    n = 200_000
    wo = direction(50, n)
    s = bsdfs.sample(mt, zeros(n), wo, rng.random(n), rng.random((n, 2)))
    assert s.valid.all()
    np.testing.assert_array_equal(s.weight.mean(axis=0), [1.0, 0.5, 0.25])
    # independent estimate: uniform hemisphere integration of f cos
    wi = random_dirs(rng, n)
    wi[:, 2] = np.abs(wi[:, 2])
    est = bsdfs.eval(mt, zeros(n), wo, wi) * (wi[:, 2] * 2 * np.pi)[:, None]
    se = est.std(axis=0) / np.sqrt(n)
    assert np.all(np.abs(est.mean(axis=0) - [1.0, 0.5, 0.25]) < 5 * se)


def test_mirror_weight_is_specular_reflectance():
    R = (0.9, 0.7, 0.5)
    mt = table(dict(kind=CONDUCTOR, mirror=True, R=R), dict(kind=CONDUCTOR, R=R))
    rng = np.random.default_rng(5)
    n = 1000
    wo = random_dirs(rng, n)
    wo[:, 2] = np.abs(wo[:, 2]) + 1e-3
    wo /= np.linalg.norm(wo, axis=1)[:, None]
    s = bsdfs.sample(mt, zeros(n), wo, rng.random(n), rng.random((n, 2)))
    assert s.valid.all() and s.delta.all() and not s.transmission.any()
    np.testing.assert_array_equal(s.weight, np.tile(R, (n, 1)))
    np.testing.assert_array_equal(s.pdf, 1.0)
    np.testing.assert_allclose(s.wi, wo * [-1, -1, 1], rtol=0, atol=0)
    np.testing.assert_allclose(s.f * (s.wi[:, 2] / s.pdf)[:, None], s.weight, rtol=1e-14)
    assert np.all(bsdfs.eval(mt, zeros(n), wo, s.wi) == 0)
    assert np.all(bsdfs.pdf(mt, zeros(n), wo, s.wi) == 0)
    assert bsdfs.is_delta(mt, np.array([0, 1, 1])).all()
    # complex Fresnel: weight = R F(cos); normal incidence closed form
    s = bsdfs.sample(mt, np.ones(n, np.int32), wo, rng.random(n), rng.random((n, 2)))
    F = conductor.fresnel_conductor(wo[:, 2], np.tile(GOLD_ETA, (n, 1)), np.tile(GOLD_K, (n, 1)))
    np.testing.assert_allclose(s.weight, F * R, rtol=1e-14)
    eta, k = np.array(GOLD_ETA), np.array(GOLD_K)
    f0 = ((eta - 1) ** 2 + k**2) / ((eta + 1) ** 2 + k**2)
    np.testing.assert_allclose(conductor.fresnel_conductor(np.ones(1), eta[None], k[None])[0], f0,
                               rtol=1e-12)  # fmt: skip


def test_conductor_fresnel_with_k0_equals_dielectric_fresnel():
    c = np.linspace(0.0, 1.0, 101)
    for eta in (1.2, 1.5, 2.4):
        Fc = conductor.fresnel_conductor(c, np.full((101, 3), eta), np.zeros((101, 3)))
        Fd = dielectric.fresnel(c, np.full(101, eta))[0]
        np.testing.assert_allclose(Fc[:, 0], Fd, rtol=1e-10, atol=1e-14)


def _fresnel_reference(cos_i: float, eta: float) -> float:
    """Textbook unpolarized Fresnel (light from the side of IOR 1 into IOR eta)."""
    sin_t = np.sqrt(1 - cos_i**2) / eta
    if sin_t >= 1:
        return 1.0
    cos_t = np.sqrt(1 - sin_t**2)
    rs = (cos_i - eta * cos_t) / (cos_i + eta * cos_t)
    rp = (eta * cos_i - cos_t) / (eta * cos_i + cos_t)
    return 0.5 * (rs**2 + rp**2)


@pytest.mark.parametrize("theta", [0.0, 45.0, 75.0])
def test_dielectric_reflection_fraction_and_energy(theta):
    eta = 1.5
    mt = table(dict(kind=DIELECTRIC, eta=(eta, eta, eta), R=(1, 1, 1), T=(1, 1, 1)))
    rng = np.random.default_rng(6 + int(theta))
    n = 200_000
    wo = direction(theta, n)
    F = _fresnel_reference(np.cos(np.radians(theta)), eta)
    for mode in (bsdfs.IMPORTANCE, bsdfs.RADIANCE):
        s = bsdfs.sample(mt, zeros(n), wo, rng.random(n), rng.random((n, 2)), mode)
        assert s.valid.all() and s.delta.all()
        refl = ~s.transmission
        frac = refl.mean()
        assert abs(frac - F) < 5 * np.sqrt(F * (1 - F) / n) + 1e-12
        np.testing.assert_allclose(s.pdf, np.where(refl, F, 1 - F), rtol=1e-12)
        np.testing.assert_allclose(s.f * (np.abs(s.wi[:, 2]) / s.pdf)[:, None], s.weight,
                                   rtol=1e-12)  # fmt: skip
        t = s.transmission
        np.testing.assert_allclose(s.eta[t], eta)
        assert np.all(s.eta[~t] == 1.0)
        assert np.all(s.wi[t, 2] < 0) and np.all(s.wi[~t, 2] > 0)
        np.testing.assert_allclose(np.linalg.norm(s.wi, axis=1), 1.0, atol=1e-12)
        # Snell: sin_t = sin_i / eta, azimuth reversed
        sin_i = np.hypot(wo[t, 0], wo[t, 1])
        np.testing.assert_allclose(np.hypot(s.wi[t, 0], s.wi[t, 1]), sin_i / eta, rtol=1e-12)
        if mode == bsdfs.IMPORTANCE:
            # reflect + transmit = 1: importance is conserved sample by sample
            np.testing.assert_allclose(s.weight, 1.0, rtol=1e-12)
        else:
            np.testing.assert_allclose(s.weight[t], 1 / eta**2, rtol=1e-12)
            mean = s.weight[:, 0].mean()
            se = s.weight[:, 0].std() / np.sqrt(n)
            assert abs(mean - (F + (1 - F) / eta**2)) < 5 * se + 1e-12


def test_dielectric_inside_and_tir():
    eta = 1.5
    mt = table(dict(kind=DIELECTRIC, eta=(eta, eta, eta), R=(0.9, 0.8, 0.7), T=(1, 1, 1)))
    rng = np.random.default_rng(8)
    n = 50_000
    crit = np.degrees(np.arcsin(1 / eta))
    # beyond the critical angle from inside: pure reflection
    wo = flip_z(direction(crit + 0.5, n))
    s = bsdfs.sample(mt, zeros(n), wo, rng.random(n), rng.random((n, 2)))
    assert s.valid.all() and not s.transmission.any()
    np.testing.assert_allclose(s.wi, wo * [-1, -1, 1])
    np.testing.assert_array_equal(s.pdf, 1.0)
    np.testing.assert_array_equal(s.weight, np.tile([0.9, 0.8, 0.7], (n, 1)))
    # below the critical angle from inside: F equals F from outside at the refracted angle
    theta_in = 25.0
    wo = flip_z(direction(theta_in, n))
    s = bsdfs.sample(mt, zeros(n), wo, rng.random(n), rng.random((n, 2)), bsdfs.IMPORTANCE)
    cos_out = np.sqrt(1 - (eta * np.sin(np.radians(theta_in))) ** 2)
    F = _fresnel_reference(cos_out, eta)
    t = s.transmission
    assert abs((~t).mean() - F) < 5 * np.sqrt(F * (1 - F) / n)
    np.testing.assert_allclose(s.eta[t], 1 / eta)
    assert np.all(s.wi[t, 2] > 0)
    np.testing.assert_allclose(s.wi[t, 2], cos_out, rtol=1e-12)
    s = bsdfs.sample(mt, zeros(n), wo, rng.random(n), rng.random((n, 2)), bsdfs.RADIANCE)
    np.testing.assert_allclose(s.weight[s.transmission], eta**2, rtol=1e-12)


def test_dielectric_index_matched():
    mt = table(dict(kind=DIELECTRIC, eta=(1.0, 1.0, 1.0), T=(0.5, 0.6, 0.7)))
    rng = np.random.default_rng(9)
    n = 1000
    wo = random_dirs(rng, n)
    u1 = np.concatenate([[0.0], rng.random(n - 1)])
    s = bsdfs.sample(mt, zeros(n), wo, u1, rng.random((n, 2)))
    assert s.valid.all() and s.transmission.all()
    np.testing.assert_allclose(s.wi, -wo, atol=1e-15)
    np.testing.assert_allclose(s.weight, np.tile([0.5, 0.6, 0.7], (n, 1)))
    np.testing.assert_array_equal(s.pdf, 1.0)


# ---------------------------------------------------------- reciprocity, sidedness
def test_reciprocity():
    mt = table(*MATS)
    rng = np.random.default_rng(10)
    n = 20_000
    mid = rng.integers(0, len(MATS), n).astype(np.int32)
    wo, wi = random_dirs(rng, n), random_dirs(rng, n)
    same = np.sign(wo[:, 2]) == np.sign(wi[:, 2])
    wi[~same] = flip_z(wi[~same])
    f1, f2 = bsdfs.eval(mt, mid, wo, wi), bsdfs.eval(mt, mid, wi, wo)
    np.testing.assert_allclose(f1, f2, rtol=1e-12, atol=0)
    assert np.count_nonzero(f1[:, 0]) > n // 3


def test_one_sided_black_from_behind_and_twosided_symmetric():
    rows = [m for m in MATS if not m.get("twosided")] + [dict(kind=CONDUCTOR)]
    one = table(*rows)
    two = table(*[dict(r, twosided=True) for r in rows])
    rng = np.random.default_rng(12)
    n = 10_000
    mid = rng.integers(0, len(rows), n).astype(np.int32)
    wo, wi = random_dirs(rng, n), random_dirs(rng, n)
    wo[:, 2], wi[:, 2] = np.abs(wo[:, 2]), np.abs(wi[:, 2])
    u1, u2 = rng.random(n), rng.random((n, 2))
    back_o, back_i = flip_z(wo), flip_z(wi)
    # one-sided: black whenever wo or wi is behind
    for a, b in [(back_o, back_i), (back_o, wi), (wo, back_i)]:
        assert np.all(bsdfs.eval(one, mid, a, b) == 0)
        assert np.all(bsdfs.pdf(one, mid, a, b) == 0)
    assert not bsdfs.sample(one, mid, back_o, u1, u2).valid.any()
    # twosided: mirrored lanes behave exactly like the front side
    np.testing.assert_array_equal(
        bsdfs.eval(two, mid, back_o, back_i), bsdfs.eval(one, mid, wo, wi)
    )
    np.testing.assert_array_equal(bsdfs.pdf(two, mid, back_o, back_i), bsdfs.pdf(one, mid, wo, wi))
    assert np.all(bsdfs.eval(two, mid, back_o, wi) == 0)
    sf, sb = bsdfs.sample(one, mid, wo, u1, u2), bsdfs.sample(two, mid, back_o, u1, u2)
    np.testing.assert_array_equal(sb.valid, sf.valid)
    np.testing.assert_array_equal(sb.wi, flip_z(sf.wi))
    np.testing.assert_array_equal(sb.weight, sf.weight)
    np.testing.assert_array_equal(sb.pdf, sf.pdf)


# -------------------------------------------------------------- directional albedo
def hemisphere_quadrature(fn, res_theta: int, res_phi: int, ires: int = 8) -> np.ndarray:
    """Gauss-Legendre product rule for the integral of fn (m, 3) -> (m, c) over z > 0."""
    x, w = np.polynomial.legendre.leggauss(ires)
    x, w = 0.5 * (x + 1.0), 0.5 * w
    dt, dp = 0.5 * np.pi / res_theta, 2.0 * np.pi / res_phi
    t = ((np.arange(res_theta)[:, None] + x) * dt).ravel()
    p = ((np.arange(res_phi)[:, None] + x) * dp).ravel()
    T, P = (a.ravel() for a in np.meshgrid(t, p, indexing="ij"))
    d = np.column_stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)])
    W = np.outer(np.tile(w, res_theta) * dt * np.sin(t), np.tile(w, res_phi) * dp).ravel()
    return (fn(d) * W[:, None]).sum(axis=0)


@pytest.mark.parametrize("dist", [GGX, BECKMANN], ids=["ggx", "beckmann"])
@pytest.mark.parametrize("alpha,wo_deg", [(0.2, 30.0), (0.2, 80.0), (0.6, 60.0), (0.6, 85.0)])
def test_roughconductor_albedo_sampled_vs_uniform(dist, alpha, wo_deg):
    """E[weight] under sample() = integral of f cos over the hemisphere, two ways."""
    mt = table(dict(kind=ROUGHCONDUCTOR, alpha=alpha, dist=dist, R=(1, 1, 1)))
    rng = np.random.default_rng(20 + int(wo_deg) + int(10 * alpha) + dist)
    n = 300_000
    wo = direction(wo_deg, n)
    s = bsdfs.sample(mt, zeros(n), wo, rng.random(n), rng.random((n, 2)))
    a1 = s.weight.mean(axis=0)
    se1 = s.weight.std(axis=0) / np.sqrt(n)
    # Monte Carlo with uniform hemisphere directions (pdf 1 / (2 pi))
    wi = random_dirs(rng, n)
    wi[:, 2] = np.abs(wi[:, 2])
    est = bsdfs.eval(mt, zeros(n), wo, wi) * (wi[:, 2] * 2 * np.pi)[:, None]
    a2 = est.mean(axis=0)
    se2 = est.std(axis=0) / np.sqrt(n)
    print(f"albedo sampled {a1} +- {se1}, uniform {a2} +- {se2}")
    assert np.all(np.abs(a1 - a2) < 5 * np.sqrt(se1**2 + se2**2)), (a1, a2)

    # deterministic quadrature (far more precise than the uniform estimate); its error
    # is bounded by the change under refinement
    def f_cos(d):
        return bsdfs.eval(mt, zeros(len(d)), direction(wo_deg, len(d)), d) * d[:, 2:3]

    q_coarse, q = hemisphere_quadrature(f_cos, 32, 64), hemisphere_quadrature(f_cos, 64, 128)
    print(f"quadrature {q} (refinement change {q - q_coarse})")
    assert np.all(np.abs(a1 - q) < 5 * se1 + 10 * np.abs(q - q_coarse) + 1e-12), (a1, q, se1)
    assert np.all(a1 < 1.0)


# ------------------------------------------------------------------------ numerics
def test_no_nan_or_inf_for_degenerate_inputs():
    rows = [
        dict(kind=DIFFUSE),
        dict(kind=DIFFUSE, twosided=True),
        dict(kind=CONDUCTOR, mirror=True),
        dict(kind=CONDUCTOR, twosided=True),
        dict(kind=CONDUCTOR, eta=(0, 0, 0), k=(0, 0, 0)),
        dict(kind=DIELECTRIC, eta=(1.5, 1.5, 1.5)),
        dict(kind=DIELECTRIC, eta=(1.0, 1.0, 1.0)),
        dict(kind=DIELECTRIC, eta=(0.6, 0.6, 0.6)),
        dict(kind=ROUGHCONDUCTOR, alpha=1e-4, dist=GGX),
        dict(kind=ROUGHCONDUCTOR, alpha=1e-4, dist=BECKMANN, twosided=True),
        dict(kind=ROUGHCONDUCTOR, alpha=0.0, dist=BECKMANN),
        dict(kind=ROUGHCONDUCTOR, alpha=1.0, dist=GGX, mirror=True),
        dict(kind=ROUGHCONDUCTOR, alpha=1.0, dist=BECKMANN),
    ]
    mt = table(*rows)
    rng = np.random.default_rng(13)
    special = np.array([[0, 0, 1], [0, 0, -1], [1, 0, 0], [0, 1, 0], [0.6, 0.8, 0],
                        [0, -1, 1e-300], [1, 0, -1e-300], [0.5, 0, 0.5]])  # fmt: skip
    special /= np.linalg.norm(special, axis=1)[:, None]
    base = np.vstack([special, random_dirs(rng, 200)])
    m = len(base)
    wo = np.repeat(base, m, axis=0)  # all pairs
    wi = np.tile(base, (m, 1))
    n = len(wo)
    mids = np.arange(len(rows), dtype=np.int32)
    edge_u = np.array([0.0, 0.5, np.nextafter(1.0, 0.0)])
    for mid_val in mids:
        mid = np.full(n, mid_val, np.int32)
        u1 = rng.choice(np.concatenate([edge_u, rng.random(5)]), n)
        u2 = rng.choice(np.concatenate([edge_u, rng.random(5)]), (n, 2))
        mode = rng.integers(0, 2, n)
        f = bsdfs.eval(mt, mid, wo, wi, mode)
        p = bsdfs.pdf(mt, mid, wo, wi)
        s = bsdfs.sample(mt, mid, wo, u1, u2, mode)
        for arr in (f, p, s.wi, s.f, s.pdf, s.weight, s.eta):
            assert np.all(np.isfinite(arr)), rows[mid_val]
        assert np.all(f >= 0) and np.all(p >= 0) and np.all(s.weight >= 0) and np.all(s.pdf >= 0)
        assert np.all(s.pdf[s.valid] > 0)
        assert np.all(s.weight[~s.valid] == 0) and np.all(s.f[~s.valid] == 0)
        v = s.valid
        np.testing.assert_allclose(np.linalg.norm(s.wi[v], axis=1), 1.0, atol=1e-9)
        assert not np.any(v & (wo[:, 2] == 0)), rows[mid_val]

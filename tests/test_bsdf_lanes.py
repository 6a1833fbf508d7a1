"""The scalar BSDF lanes (bsdfs.bsdf_eval/pdf/sample/is_delta) against the array API,
and non-finite inputs.

Both paths run the same lane code (the array API is one kernel loop over the lanes), so
they must agree bit for bit; a difference means the array wrapper converts, reorders or
masks something the lanes do not (or the compiled code is not deterministic).
"""

from __future__ import annotations

import numpy as np
from mltfarm.services.render import bsdfs
from mltfarm.services.render.scene.compiled import (
    BECKMANN,
    CONDUCTOR,
    DIELECTRIC,
    DIFFUSE,
    GGX,
    ROUGHCONDUCTOR,
)
from test_bsdfs import random_dirs, table

ROWS = [
    dict(kind=DIFFUSE),
    dict(kind=DIFFUSE, twosided=True),
    dict(kind=CONDUCTOR),
    dict(kind=CONDUCTOR, mirror=True, twosided=True),
    dict(kind=DIELECTRIC, eta=(1.5, 1.5, 1.5), R=(0.9, 0.8, 0.7), T=(0.6, 0.7, 0.8)),
    dict(kind=DIELECTRIC, eta=(0.7, 0.7, 0.7), twosided=True),
    dict(kind=ROUGHCONDUCTOR, alpha=0.3, dist=GGX),
    dict(kind=ROUGHCONDUCTOR, alpha=0.05, dist=GGX, mirror=True, twosided=True),
    dict(kind=ROUGHCONDUCTOR, alpha=0.2, dist=BECKMANN),
    dict(kind=ROUGHCONDUCTOR, alpha=0.7, dist=BECKMANN, twosided=True),
]


def bits(a) -> np.ndarray:
    """float64 values as their bit patterns (so -0.0 != 0.0 and NaN == NaN)."""
    return np.asarray(a, dtype=np.float64).view(np.int64)


def scalar_lanes(mt, mid, wo, wi, u1, u2, mode):
    """Every lane through the scalar entry points, called one at a time from Python."""
    mat = mt.kernel_data
    out = {k: [] for k in ("f", "p", "wi", "sf", "spdf", "weight", "delta", "trans", "eta",
                           "valid", "is_delta")}  # fmt: skip
    for i in range(len(mid)):
        m, a, b = int(mid[i]), tuple(wo[i]), tuple(wi[i])
        out["f"].append(bsdfs.bsdf_eval(mat, m, a, b))
        out["p"].append(bsdfs.bsdf_pdf(mat, m, a, b))
        r = bsdfs.bsdf_sample(mat, m, a, float(u1[i]), float(u2[i, 0]), float(u2[i, 1]),
                              int(mode[i]))  # fmt: skip
        for key, v in zip(("wi", "sf", "spdf", "weight", "delta", "trans", "eta", "valid"), r,
                          strict=True):  # fmt: skip
            out[key].append(v)
        out["is_delta"].append(bsdfs.bsdf_is_delta(mat, m))
    return {k: np.array(v) for k, v in out.items()}


def assert_lanes_match_arrays(mt, mid, wo, wi, u1, u2, mode):
    s = scalar_lanes(mt, mid, wo, wi, u1, u2, mode)
    np.testing.assert_array_equal(bits(bsdfs.eval(mt, mid, wo, wi)), bits(s["f"]))
    np.testing.assert_array_equal(bits(bsdfs.pdf(mt, mid, wo, wi)), bits(s["p"]))
    a = bsdfs.sample(mt, mid, wo, u1, u2, mode)
    for name, key in [("wi", "wi"), ("f", "sf"), ("pdf", "spdf"), ("weight", "weight"),
                      ("eta", "eta")]:  # fmt: skip
        np.testing.assert_array_equal(bits(getattr(a, name)), bits(s[key]), err_msg=name)
    np.testing.assert_array_equal(a.delta, s["delta"])
    np.testing.assert_array_equal(a.transmission, s["trans"])
    np.testing.assert_array_equal(a.valid, s["valid"])
    np.testing.assert_array_equal(bsdfs.is_delta(mt, mid), s["is_delta"])
    return a


def test_scalar_lanes_equal_array_api_bitwise_every_kind():
    mt = table(*ROWS)
    rng = np.random.default_rng(31)
    n = 400 * len(ROWS)
    mid = np.repeat(np.arange(len(ROWS), dtype=np.int32), n // len(ROWS))
    wo, wi = random_dirs(rng, n), random_dirs(rng, n)
    # some exact reflections and edge directions/samples too
    wi[::7] = wo[::7] * [-1.0, -1.0, 1.0]
    wo[::11] = [0.0, 0.0, 1.0]
    wo[5::13] = [1.0, 0.0, 0.0]
    u1, u2 = rng.random(n), rng.random((n, 2))
    u1[::17], u2[::19] = 0.0, np.nextafter(1.0, 0.0)
    mode = rng.integers(0, 2, n)
    a = assert_lanes_match_arrays(mt, mid, wo, wi, u1, u2, mode)
    # the comparison is not vacuous: every material produced valid samples and values
    for k in range(len(ROWS)):
        lanes = mid == k
        assert a.valid[lanes].mean() > 0.3, ROWS[k]
        if ROWS[k]["kind"] in (DIFFUSE, ROUGHCONDUCTOR):
            assert np.count_nonzero(bsdfs.eval(mt, mid[lanes], wo[lanes], wi[lanes])) > 50
    assert a.transmission.any() and (~a.transmission & a.delta & a.valid).any()


def test_array_api_accepts_int_or_array_mode_and_any_id_dtype():
    mt = table(*ROWS)
    rng = np.random.default_rng(32)
    n = 2000
    mid = rng.integers(0, len(ROWS), n)
    wo, u1, u2 = random_dirs(rng, n), rng.random(n), rng.random((n, 2))
    for mode in (bsdfs.RADIANCE, bsdfs.IMPORTANCE):
        s_int = bsdfs.sample(mt, mid.astype(np.int32), wo, u1, u2, mode)
        s_arr = bsdfs.sample(mt, mid, wo[::1], u1, u2, np.full(n, mode))
        for name in ("wi", "f", "pdf", "weight", "eta", "valid", "transmission", "delta"):
            np.testing.assert_array_equal(getattr(s_int, name), getattr(s_arr, name))
    # non-contiguous inputs give the same values as contiguous copies
    wo_big = np.repeat(wo, 2, axis=0)[::2]
    np.testing.assert_array_equal(bsdfs.eval(mt, mid, wo_big, wo), bsdfs.eval(mt, mid, wo, wo))


def test_non_finite_inputs_give_zeros_and_invalid_samples():
    mt = table(*ROWS)
    rng = np.random.default_rng(33)
    bad_values = (np.nan, np.inf, -np.inf)
    good = random_dirs(rng, 64)
    good[:, 2] = np.abs(good[:, 2]) + 0.1  # front side: would be valid if finite
    good /= np.linalg.norm(good, axis=1)[:, None]
    cases = []  # (wo, wi, u1, u2) with exactly one non-finite component
    for bad in bad_values:
        for c in range(3):
            w = good.copy()
            w[:, c] = bad
            cases.append((w, good, 0.5, 0.5))  # bad wo
            cases.append((good, w, 0.5, 0.5))  # bad wi (eval/pdf only)
        cases.append((good, good, bad, 0.5))
        cases.append((good, good, 0.5, bad))
    for k in range(len(ROWS)):
        mid = np.full(len(good), k, np.int32)
        # the same finite inputs are valid, so the checks below test the non-finite part
        ok = bsdfs.sample(mt, mid, good, np.full(len(good), 0.5), np.full((len(good), 2), 0.5))
        assert ok.valid.all(), ROWS[k]
        for wo, wi, u1, u2 in cases:
            bad_dir = not (np.isfinite(wo).all() and np.isfinite(wi).all())
            u1a, u2a = np.full(len(good), u1), np.full((len(good), 2), u2)
            f, p = bsdfs.eval(mt, mid, wo, wi), bsdfs.pdf(mt, mid, wo, wi)
            if bad_dir:
                assert np.all(f == 0) and np.all(p == 0), ROWS[k]
            if not np.isfinite(wo).all() or not (np.isfinite(u1) and np.isfinite(u2)):
                s = bsdfs.sample(mt, mid, wo, u1a, u2a, bsdfs.RADIANCE)
                assert not s.valid.any(), ROWS[k]
                for arr in (s.wi, s.f, s.pdf, s.weight):
                    assert np.all(arr == 0), ROWS[k]
                assert np.all(s.eta == 1.0) and not s.transmission.any()
                np.testing.assert_array_equal(s.delta, mt.is_delta[mid])
                # and the scalar entry point says the same
                r = bsdfs.bsdf_sample(mt.kernel_data, k, tuple(wo[0]), float(u1a[0]),
                                      float(u2a[0, 0]), float(u2a[0, 1]), 0)  # fmt: skip
                assert r[7] is False or r[7] == 0
            assert np.all(np.isfinite(f)) and np.all(np.isfinite(p))


def test_kernel_data_layout_and_dtypes():
    mt = table(*ROWS)
    kd = mt.kernel_data
    assert kd is mt.kernel_data  # cached: one conversion per table
    assert kd._fields == ("kind", "twosided", "reflectance", "transmittance", "eta", "k",
                          "perfect_mirror", "alpha", "distribution")  # fmt: skip
    want = dict(kind=np.int32, twosided=np.bool_, perfect_mirror=np.bool_,
                distribution=np.int32)  # fmt: skip
    for name, arr in zip(kd._fields, kd, strict=True):
        assert arr.dtype == want.get(name, np.float64), name
        assert arr.flags.c_contiguous, name
        np.testing.assert_array_equal(arr, getattr(mt, name))

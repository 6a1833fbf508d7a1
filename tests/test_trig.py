"""The lanes' sin and cos (services/render/trig.py) against the C library's, in ulps."""

import math

import numpy as np
from mltfarm.services.render.trig import acos, cos_small, sin_small, sincos_2pi


def ulps(a: float, b: float) -> float:
    """|a - b| in units of b's last place (at least the smallest normal's)."""
    return abs(a - b) / math.ulp(max(abs(b), 2.0**-1022))


def test_the_small_kernels_are_within_an_ulp_on_their_range() -> None:
    x = np.random.default_rng(1).uniform(-math.pi / 4, math.pi / 4, 20_000)
    x = np.concatenate([x, [0.0, -0.0, 1e-300, math.pi / 4, -math.pi / 4, 1e-8]])
    worst_s = max(ulps(sin_small(float(v)), math.sin(v)) for v in x)
    worst_c = max(ulps(cos_small(float(v)), math.cos(v)) for v in x)
    # fdlibm's kernels are under 1 ulp; libm's reference has its own half ulp
    assert worst_s <= 1.5 and worst_c <= 1.5, (worst_s, worst_c)


def test_a_fraction_of_a_turn_gives_sin_and_cos_of_two_pi_u() -> None:
    u = np.random.default_rng(2).random(20_000)
    u = np.concatenate([u, [0.0, 0.125, 0.25, 0.375, 0.5, 0.75, 1.0 - 2.0**-53, 0.9999]])
    for v in u:
        s, c = sincos_2pi(float(v))
        ts, tc = math.sin(2 * math.pi * v), math.cos(2 * math.pi * v)
        # the reference's own argument 2 pi u is rounded (an ulp of 2 pi ~ 9e-16 near
        # u = 1), so compare in absolute terms: both are within a few 1e-16 of the truth
        assert abs(s - ts) <= 2e-15 and abs(c - tc) <= 2e-15, (v, s, ts, c, tc)
        assert abs(s * s + c * c - 1.0) <= 5e-16, (v, s, c)


def test_quarter_turns_are_exact() -> None:
    assert sincos_2pi(0.0) == (0.0, 1.0)
    assert sincos_2pi(0.25) == (1.0, -0.0)
    assert sincos_2pi(0.5) == (-0.0, -1.0)
    assert sincos_2pi(0.75) == (-1.0, 0.0)
    assert sincos_2pi(-0.25) == (-1.0, 0.0)


def test_acos_is_within_two_ulps_on_minus_one_to_one() -> None:
    x = np.random.default_rng(3).uniform(-1.0, 1.0, 40_000)
    edges = [-1.0, 1.0, 0.0, -0.0, 0.5, -0.5, 0.5 - 2**-53, 1 - 2**-53, -1 + 2**-53, 1e-20]
    worst = max(ulps(acos(float(v)), math.acos(v)) for v in np.concatenate([x, edges]))
    assert worst <= 2.0, worst
    assert acos(1.0) == 0.0 and acos(-1.0) == math.pi
    assert math.isnan(acos(1.0 + 2**-52)) and math.isnan(acos(math.nan))

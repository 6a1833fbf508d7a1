"""sin, cos and acos for lanes, as polynomials: the same bits on every machine, and inline.

The warps call ``math.sin``/``math.cos`` once per sampled direction. numba lowers those
to calls into the C library, which cost twice: libm's ``sincos`` was 14% of the path
tracer's shading kernel on ``door`` (perf, AMD EPYC), a call that LLVM cannot inline and
that spills the lane's registers; and glibc picks its implementation per CPU (an FMA
variant where the CPU has FMA, another where not), so two farm machines may round a
direction differently. These are fdlibm's kernels on [-pi/4, pi/4] (Sun's minimax
coefficients, under 1 ulp there), in plain float64 multiplies and adds that the JIT
never contracts, so every machine gets the same bits.

Every caller's angle is either already in [-pi/4, pi/4] (the concentric disk) or a
fraction of a turn, 2 pi u (:func:`sincos_2pi`), whose reduction to that range is exact
in u: no long reduction by pi is ever needed. :func:`acos` (the spot light's profile,
which is linear in angle as Mitsuba's) is fdlibm's rational approximation: libm's
``acos`` was measured to give other bits without FMA (``GLIBC_TUNABLES=glibc.cpu.hwcaps=
-AVX2,-FMA``), which changed the egg's bdpt film.
"""

from __future__ import annotations

import math

from .jit import lane

S1, S2, S3 = -1.66666666666666324348e-01, 8.33333333332248946124e-03, -1.98412698298579493134e-04
S4, S5, S6 = 2.75573137070700676789e-06, -2.50507602534068634195e-08, 1.58969099521155010221e-10
C1, C2, C3 = 4.16666666666666019037e-02, -1.38888888888741095749e-03, 2.48015872894767294178e-05
C4, C5, C6 = -2.75573143513906633035e-07, 2.08757232129817482790e-09, -1.13596475577881948265e-11
HALF_PI = 0.5 * math.pi


@lane
def sin_small(x):
    """sin x for |x| <= pi/4 (fdlibm's __kernel_sin)."""
    z = x * x
    r = S2 + z * (S3 + z * (S4 + z * (S5 + z * S6)))
    return x + (z * x) * (S1 + z * r)


@lane
def cos_small(x):
    """cos x for |x| <= pi/4 (fdlibm's __kernel_cos: 1 - z/2 split off exactly)."""
    z = x * x
    w = z * z
    r = z * (C1 + z * (C2 + z * C3)) + (w * w) * (C4 + z * (C5 + z * C6))
    hz = 0.5 * z
    w = 1.0 - hz
    return w + (((1.0 - w) - hz) + z * r)


@lane
def sincos_2pi(u):
    """(sin 2 pi u, cos 2 pi u) for finite u. 4u minus its nearest integer q is exact, so
    the angle left, (4u - q) pi/2, is in [-pi/4, pi/4] with one rounding; the quarter
    turns q only swap and negate."""
    t = 4.0 * u
    q = math.floor(t + 0.5)
    x = (t - q) * HALF_PI
    s, c = sin_small(x), cos_small(x)
    k = int(q) & 3
    if k == 0:
        return s, c
    if k == 1:
        return c, -s
    if k == 2:
        return -s, -c
    return -c, s


P0, P1, P2 = 1.66666666666666657415e-01, -3.25565818622400915405e-01, 2.01212532134862925881e-01
P3, P4, P5 = -4.00555345006794114027e-02, 7.91534994289814532176e-04, 3.47933107596021167570e-05
Q1, Q2 = -2.40339491173441421878e00, 2.02094576023350569471e00
Q3, Q4 = -6.88283971605453293030e-01, 7.70381505559019352791e-02
PIO2_HI, PIO2_LO = 1.57079632679489655800e00, 6.12323399573676603587e-17
SPLIT = 134217729.0  # 2^27 + 1: Dekker's split of a float64 into 26 + 26 bits


@lane
def _asin_ratio(z):
    """fdlibm's R(z) = (asin(sqrt z) - sqrt z) / (sqrt z)^3 for z in [0, 1/4]."""
    p = z * (P0 + z * (P1 + z * (P2 + z * (P3 + z * (P4 + z * P5)))))
    q = 1.0 + z * (Q1 + z * (Q2 + z * (Q3 + z * Q4)))
    return p / q


@lane
def acos(x):
    """arccos x in [0, pi] for x in [-1, 1] (NaN outside), fdlibm's __ieee754_acos; the
    high part of sqrt z is Dekker's split instead of fdlibm's masking of its bits."""
    if not (abs(x) <= 1.0):
        return math.nan
    if abs(x) < 0.5:
        return PIO2_HI - (x - (PIO2_LO - x * _asin_ratio(x * x)))
    if x < 0.0:
        z = (1.0 + x) * 0.5
        s = math.sqrt(z)
        w = _asin_ratio(z) * s - PIO2_LO
        return math.pi - 2.0 * (s + w)
    z = (1.0 - x) * 0.5
    if z == 0.0:  # x = 1 (the correction below would be 0 / 0)
        return 0.0
    s = math.sqrt(z)
    hi = s * SPLIT
    df = hi - (hi - s)  # s's high 26 bits: df * df is exact
    c = (z - df * df) / (s + df)
    return 2.0 * (df + (_asin_ratio(z) * s + c))

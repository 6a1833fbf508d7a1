"""Scalar 3-vector math for one lane: vectors are ``(x, y, z)`` float64 tuples.

These are the lane-side counterparts of the book's notation (``dot``, ``cross``,
``normalize``, a shading frame's ``to_local``/``to_world``); numba keeps tuples in
registers, so a lane's code reads as scalar code and allocates nothing.
"""

from __future__ import annotations

import math

from .jit import lane

Vec3 = tuple[float, float, float]


@lane
def add(a, b):
    return (a[0] + b[0], a[1] + b[1], a[2] + b[2])


@lane
def sub(a, b):
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


@lane
def mul(a, b):
    return (a[0] * b[0], a[1] * b[1], a[2] * b[2])


@lane
def scale(a, s):
    return (a[0] * s, a[1] * s, a[2] * s)


@lane
def neg(a):
    return (-a[0], -a[1], -a[2])


@lane
def dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@lane
def cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


@lane
def length(a):
    return math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])


@lane
def normalize(a):
    """a / |a|; the zero vector stays zero (never NaN)."""
    n = math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])
    if n == 0.0:
        return (0.0, 0.0, 0.0)
    return (a[0] / n, a[1] / n, a[2] / n)


@lane
def max3(a):
    return max(a[0], max(a[1], a[2]))


@lane
def is_finite3(a):
    return math.isfinite(a[0]) and math.isfinite(a[1]) and math.isfinite(a[2])


@lane
def coordinate_system(n):
    """Tangent s and bitangent t with (s, t, n) right-handed and orthonormal (Duff et al.
    2017, Mitsuba 3's coordinate_system; the same formula as ``frame.coordinate_system``)."""
    sign = math.copysign(1.0, n[2])
    a = -1.0 / (sign + n[2])
    b = n[0] * n[1] * a
    s = (1.0 + sign * n[0] * n[0] * a, sign * b, -sign * n[0])
    t = (b, sign + n[1] * n[1] * a, -n[1])
    return s, t


@lane
def to_local(s, t, n, w):
    return (dot(w, s), dot(w, t), dot(w, n))


@lane
def to_world(s, t, n, w):
    return (
        s[0] * w[0] + t[0] * w[1] + n[0] * w[2],
        s[1] * w[0] + t[1] * w[1] + n[1] * w[2],
        s[2] * w[0] + t[2] * w[1] + n[2] * w[2],
    )


@lane
def row(a, i):
    """Row i of an (n, 3) array as a tuple."""
    return (a[i, 0], a[i, 1], a[i, 2])

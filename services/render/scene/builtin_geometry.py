"""Transforms and procedural meshes for the built-in scenes (``builtin.py``).

Matrices follow Mitsuba 3: 4x4 row-major, applied to column vectors, so the
columns of a ``to_world`` are the images of the local x, y, z axes and the
origin. Everything here is plain numpy and returns model-ready tuples/lists.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from .model import Matrix4, Shape

Vec = Sequence[float] | np.ndarray


def to_matrix4(m: np.ndarray) -> Matrix4:
    """(4, 4) array -> the nested-tuple ``Matrix4`` of the scene model."""
    return tuple(tuple(float(x) for x in row) for row in np.asarray(m))  # type: ignore[return-value]


def translate(v: Vec) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = v
    return m


def scale(v: Vec | float) -> np.ndarray:
    s = np.broadcast_to(np.asarray(v, dtype=np.float64), (3,))
    return np.diag([s[0], s[1], s[2], 1.0])


def rotate(axis: Sequence[float], angle_deg: float) -> np.ndarray:
    """Mitsuba's ``Transform4f.rotate``: right-handed rotation about ``axis``.

    Multiples of 90 degrees are exact (no 1e-17 residue in the JSON files).
    """
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    q = angle_deg / 90.0
    if q == round(q):
        s, c = ((0.0, 1.0), (1.0, 0.0), (0.0, -1.0), (-1.0, 0.0))[int(round(q)) % 4]
    else:
        s, c = math.sin(math.radians(angle_deg)), math.cos(math.radians(angle_deg))
    K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    m = np.eye(4)
    m[:3, :3] = c * np.eye(3) + s * K + (1.0 - c) * np.outer(a, a)
    return m


def compose(*ms: np.ndarray) -> np.ndarray:
    """Matrix product left to right: ``compose(A, B)`` applies B first, then A."""
    out = np.eye(4)
    for m in ms:
        out = out @ m
    return out


def look_at(origin: Sequence[float], target: Sequence[float], up: Sequence[float]) -> Matrix4:
    """Mitsuba 3's ``Transform4f.look_at``: columns (left, new_up, dir, origin).

    ``dir = normalize(target - origin)``, ``left = normalize(cross(up, dir))``,
    ``new_up = cross(dir, left)``. The camera (or spot light) looks down its local +z.
    """
    o = np.asarray(origin, dtype=np.float64)
    d = np.asarray(target, dtype=np.float64) - o
    d /= np.linalg.norm(d)
    left = np.cross(np.asarray(up, dtype=np.float64), d)
    n = np.linalg.norm(left)
    if n < 1e-12:
        raise ValueError("look_at: 'up' is parallel to the viewing direction")
    left /= n
    new_up = np.cross(d, left)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = left, new_up, d, o
    return to_matrix4(m)


# --- primitive placement -------------------------------------------------------------------


def rect(
    material: str,
    center: Sequence[float],
    u: Sequence[float],
    v: Sequence[float],
    emission: Sequence[float] | None = None,
) -> Shape:
    """A ``rectangle`` spanning ``center +- u +- v``; its normal is ``normalize(u x v)``."""
    uu, vv = np.asarray(u, dtype=np.float64), np.asarray(v, dtype=np.float64)
    n = np.cross(uu, vv)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = uu, vv, n / np.linalg.norm(n), center
    return Shape(
        type="rectangle",
        material=material,
        to_world=to_matrix4(m),
        emission=None if emission is None else tuple(emission),
    )


def box(material: str, lo: Sequence[float], hi: Sequence[float]) -> Shape:
    """An axis-aligned ``cube`` from corner ``lo`` to corner ``hi`` (outward normals)."""
    lo_, hi_ = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    m = compose(translate(0.5 * (lo_ + hi_)), scale(0.5 * (hi_ - lo_)))
    return Shape(type="cube", material=material, to_world=to_matrix4(m))


def room(
    materials: dict[str, str], lo: Sequence[float], hi: Sequence[float], skip: Sequence[str] = ()
) -> list[Shape]:
    """The six inward-facing rectangles of an axis-aligned room (y up).

    ``materials`` maps ``floor, ceiling, left (-x), right (+x), back (-z), front (+z)``
    (missing keys fall back to ``materials["walls"]``); names in ``skip`` are left out.
    """
    lo_, hi_ = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    c, h = 0.5 * (lo_ + hi_), 0.5 * (hi_ - lo_)
    ex, ey, ez = np.eye(3)
    faces = {
        # name: (center, u, v) with u x v pointing into the room
        "floor": ((c[0], lo_[1], c[2]), h[2] * ez, h[0] * ex),
        "ceiling": ((c[0], hi_[1], c[2]), h[0] * ex, h[2] * ez),
        "left": ((lo_[0], c[1], c[2]), h[1] * ey, h[2] * ez),
        "right": ((hi_[0], c[1], c[2]), h[2] * ez, h[1] * ey),
        "back": ((c[0], c[1], lo_[2]), h[0] * ex, h[1] * ey),
        "front": ((c[0], c[1], hi_[2]), h[1] * ey, h[0] * ex),
    }
    return [
        rect(materials.get(name, materials.get("walls", "")), *faces[name])
        for name in faces
        if name not in skip
    ]


def mesh_shape(
    material: str,
    v: np.ndarray,
    f: np.ndarray,
    n: np.ndarray | None = None,
    to_world: np.ndarray | None = None,
) -> Shape:
    """An inline ``mesh`` shape from arrays (rounded on serialization, not here)."""
    return Shape(
        type="mesh",
        material=material,
        to_world=to_matrix4(np.eye(4) if to_world is None else to_world),
        vertices=[tuple(p) for p in v.tolist()],
        indices=[tuple(t) for t in f.tolist()],
        normals=None if n is None else [tuple(p) for p in n.tolist()],
    )


# --- procedural meshes ---------------------------------------------------------------------


def egg_mesh(
    radius: float, stretch_top: float, stretch_bottom: float = 1.0, segments: int = 96
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A closed egg around the local y axis: two half-ellipsoids glued at y = 0.

    The upper half has semi-axes ``(r, stretch_top * r, r)``, the lower one
    ``(r, stretch_bottom * r, r)``; both have vertical tangents at the equator so
    the surface and its analytic normals are continuous. ``segments`` around,
    ``segments // 2`` rings, single pole vertices (watertight, outward winding).
    Returns vertices (V, 3), indices (F, 3) int32, unit normals (V, 3).
    """
    n_ring = max(segments // 2, 2)
    theta = np.linspace(0.0, math.pi, n_ring + 1)[1:-1]  # interior rings, from +y down
    phi = np.linspace(0.0, 2.0 * math.pi, segments, endpoint=False)
    T, P = np.meshgrid(theta, phi, indexing="ij")
    s = np.stack([np.sin(T) * np.cos(P), np.cos(T), np.sin(T) * np.sin(P)], -1).reshape(-1, 3)
    s = np.vstack([[0.0, 1.0, 0.0], s, [0.0, -1.0, 0.0]])
    a = np.where(s[:, 1] > 0, stretch_top, stretch_bottom)
    v = radius * s * np.stack([np.ones_like(a), a, np.ones_like(a)], -1)
    n = s / np.stack([np.ones_like(a), a, np.ones_like(a)], -1)
    n /= np.linalg.norm(n, axis=1, keepdims=True)

    rings = n_ring - 1
    j = np.arange(segments)
    j1 = (j + 1) % segments
    top = np.stack([np.zeros(segments, np.int64), 1 + j1, 1 + j], -1)
    last = 1 + (rings - 1) * segments
    bottom_pole = 1 + rings * segments
    bottom = np.stack([np.full(segments, bottom_pole), last + j, last + j1], -1)
    r = np.arange(rings - 1)[:, None]
    up0, up1 = 1 + r * segments + j, 1 + r * segments + j1
    lo0, lo1 = up0 + segments, up1 + segments
    quads_a = np.stack([up0, lo1, lo0], -1).reshape(-1, 3)
    quads_b = np.stack([up0, up1, lo1], -1).reshape(-1, 3)
    f = np.vstack([top, quads_a, quads_b, bottom]).astype(np.int32)
    return v, f, n


def ripple_height(
    x: np.ndarray, z: np.ndarray, waves: Sequence[tuple[float, float, float, float]]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sum of sines ``h = sum a sin(k (cos(t) x + sin(t) z) + p)`` and its gradient.

    ``waves``: (amplitude, wavelength, direction angle in degrees, phase) tuples.
    Returns ``h, dh/dx, dh/dz`` with the shape of ``x``.
    """
    h, hx, hz = np.zeros_like(x), np.zeros_like(x), np.zeros_like(x)
    for amp, wavelength, angle, phase in waves:
        k = 2.0 * math.pi / wavelength
        dx, dz = math.cos(math.radians(angle)), math.sin(math.radians(angle))
        arg = k * (dx * x + dz * z) + phase
        h += amp * np.sin(arg)
        c = amp * k * np.cos(arg)
        hx += c * dx
        hz += c * dz
    return h, hx, hz


def heightfield_mesh(
    x_range: tuple[float, float],
    z_range: tuple[float, float],
    cells: tuple[int, int],
    waves: Sequence[tuple[float, float, float, float]],
    level: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A ``y = level + h(x, z)`` grid with ``cells[0] x cells[1]`` quads, wound +y up.

    Normals are the analytic ``normalize(-dh/dx, 1, -dh/dz)``. Returns
    vertices (V, 3), indices (2 * cells, 3) int32, normals (V, 3).
    """
    nx, nz = cells
    xs = np.linspace(x_range[0], x_range[1], nx + 1)
    zs = np.linspace(z_range[0], z_range[1], nz + 1)
    X, Z = np.meshgrid(xs, zs, indexing="ij")
    h, hx, hz = ripple_height(X, Z, waves)
    v = np.stack([X, level + h, Z], -1).reshape(-1, 3)
    n = np.stack([-hx, np.ones_like(h), -hz], -1).reshape(-1, 3)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    i, k = np.meshgrid(np.arange(nx), np.arange(nz), indexing="ij")
    p00 = (i * (nz + 1) + k).ravel()
    p01, p10 = p00 + 1, p00 + (nz + 1)
    p11 = p10 + 1
    f = np.vstack([np.stack([p00, p01, p11], -1), np.stack([p00, p11, p10], -1)])
    return v, f.astype(np.int32), n

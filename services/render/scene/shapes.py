"""Tessellation of Mitsuba's primitive shapes, in their local frames.

Each function returns ``(vertices (V,3), indices (F,3), normals (V,3) | None, uvs (V,2))``.
Normals of ``None`` mean "flat": shading uses the geometric normal.

Tessellation error: a sphere with ``n`` segments around the equator and ``n/2``
rings deviates from the unit sphere by at most ``1 - cos(pi/n)`` in radius
(n=64: 1.2e-3, i.e. 0.12% of the radius); its area is short by about
``(pi/n)^2 / 3`` relative (n=64: 0.08%). A disk with ``n`` segments loses
``1 - sin(2 pi/n) n / (2 pi)`` of its area (n=64: 0.16%). The shading normals
are the analytic ones, so smooth shading matches Mitsuba's analytic shapes.
"""

from __future__ import annotations

import numpy as np

from .. import vecmath as vm
from ..jit import kernel

Mesh = tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray]


def rectangle() -> Mesh:
    v = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], dtype=np.float64)
    f = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32)
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=np.float64)
    return v, f, None, uv


def cube() -> Mesh:
    """[-1,1]^3 with outward faces, 4 vertices per face so normals stay flat."""
    verts: list[list[float]] = []
    faces: list[list[int]] = []
    uvs: list[list[float]] = []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            u_ax, v_ax = (axis + 1) % 3, (axis + 2) % 3
            if sign < 0:
                u_ax, v_ax = v_ax, u_ax  # keep the winding counter-clockwise outward
            base = len(verts)
            for du, dv in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                p = [0.0, 0.0, 0.0]
                p[axis], p[u_ax], p[v_ax] = sign, du, dv
                verts.append(p)
                uvs.append([(du + 1) / 2, (dv + 1) / 2])
            faces += [[base, base + 1, base + 2], [base, base + 2, base + 3]]
    v = np.array(verts, dtype=np.float64)
    f = np.array(faces, dtype=np.int32)
    return v, f, None, np.array(uvs, dtype=np.float64)


def disk(n: int = 64) -> Mesh:
    phi = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    rim = np.stack([np.cos(phi), np.sin(phi), np.zeros(n)], axis=1)
    v = np.vstack([np.zeros((1, 3)), rim])
    i = np.arange(n)
    f = np.stack([np.zeros(n, dtype=np.int64), 1 + i, 1 + (i + 1) % n], axis=1).astype(np.int32)
    uv = np.vstack([[0.0, 0.0], np.stack([np.ones(n), phi / (2 * np.pi)], axis=1)])
    return v, f, None, uv


def sphere(n: int = 64) -> Mesh:
    """A UV sphere with ``n`` segments and ``n//2`` rings; smooth analytic normals."""
    rings = max(n // 2, 2)
    theta = np.linspace(0.0, np.pi, rings + 1)
    phi = np.linspace(0.0, 2.0 * np.pi, n + 1)
    T, P = np.meshgrid(theta, phi, indexing="ij")
    v = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], axis=-1).reshape(-1, 3)
    uv = np.stack([P / (2 * np.pi), T / np.pi], axis=-1).reshape(-1, 2)
    r, c = np.meshgrid(np.arange(rings), np.arange(n), indexing="ij")
    a = r * (n + 1) + c
    b = a + (n + 1)
    # Quads (a, b, b+1, a+1) wound outward; drop the degenerate pole triangles.
    t1 = np.stack([a, b, b + 1], axis=-1)[:-1].reshape(-1, 3)
    t2 = np.stack([a, b + 1, a + 1], axis=-1)[1:].reshape(-1, 3)
    f = np.vstack([t1, t2]).astype(np.int32)
    return v, f, v.copy(), uv


@kernel
def _transform(m, inv, v, n, vw, nw):
    """Points by the affine m (3x4 rows) and, if n has rows, normals by inv(a)^T,
    renormalized. Written out (no BLAS): OpenBLAS's matmul kernels use FMA on some
    CPUs and not on others, which would move vertices by an ulp from machine to machine."""
    for i in range(v.shape[0]):
        x, y, z = v[i, 0], v[i, 1], v[i, 2]
        for r in range(3):
            vw[i, r] = m[r, 0] * x + m[r, 1] * y + m[r, 2] * z + m[r, 3]
    for i in range(n.shape[0]):
        x, y, z = n[i, 0], n[i, 1], n[i, 2]
        c = (x * inv[0, 0] + y * inv[1, 0] + z * inv[2, 0],
             x * inv[0, 1] + y * inv[1, 1] + z * inv[2, 1],
             x * inv[0, 2] + y * inv[1, 2] + z * inv[2, 2])  # fmt: skip
        length = max(vm.length(c), 1e-300)
        for r in range(3):
            nw[i, r] = c[r] / length


def transform_mesh(
    m4: np.ndarray, v: np.ndarray, n: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray | None]:
    """Apply a 4x4 affine to points and (inverse-transpose) to normals (renormalized)."""
    m = np.ascontiguousarray(m4[:3, :4], dtype=np.float64)
    inv = np.zeros((3, 3)) if n is None else np.ascontiguousarray(np.linalg.inv(m[:, :3]))
    v = np.ascontiguousarray(v, dtype=np.float64)
    n_in = np.zeros((0, 3)) if n is None else np.ascontiguousarray(n, dtype=np.float64)
    vw, nw = np.empty_like(v), np.empty_like(n_in)
    _transform(m, inv, v, n_in, vw, nw)
    return vw, None if n is None else nw

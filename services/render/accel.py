"""Ray traversal: the only module that talks to embreex.

The Embree scene is built once from whole arrays (one triangle soup geometry) and
queried in float32 batches. Hit points, normals and barycentric interpolation are
recomputed in float64 from the scene's own vertices, so only the traversal itself
is float32. Because embreex's tnear is fixed at 0, every secondary ray origin is
offset along the geometric normal by :func:`offset_ray_origin`.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from .scene.compiled import CompiledScene

# pbrt-v4 bounds the float error of a hit point by gamma(n) * sum|p_i|; Mitsuba 3
# offsets by (1 + max|p|) * 1500 eps. Embree works in float32 and our origins are
# rounded to float32, so the error is ~|p| * 2^-23 times a small factor; we offset
# by |p| * 2^-15 plus an absolute floor for points near the world origin.
_REL_OFFSET = 2.0**-15
_ABS_OFFSET = 1e-7


def offset_ray_origin(p: np.ndarray, ng: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Move p off its surface along ng, to the side w points to.

    p, ng, w: (n, 3) float64 (ng unit). Returns (n, 3) float64.
    """
    scale = np.abs(p).max(axis=1) * _REL_OFFSET + _ABS_OFFSET
    side = np.where(np.einsum("ij,ij->i", ng, w) < 0.0, -1.0, 1.0)
    return p + ng * (scale * side)[:, None]


@dataclass
class Hit:
    """Closest-hit records for n rays. Lanes with ``valid`` False missed."""

    valid: np.ndarray  # (n,) bool
    t: np.ndarray  # (n,) float64, distance along the unit direction
    prim: np.ndarray  # (n,) int64 triangle id (0 where missed)
    p: np.ndarray  # (n, 3) float64 hit point
    ng: np.ndarray  # (n, 3) float64 unit geometric normal (winding order)
    ns: np.ndarray  # (n, 3) float64 unit shading normal (interpolated vertex normals)
    bary: np.ndarray  # (n, 2) float64 Embree barycentrics (u, v)
    material: np.ndarray  # (n,) int32
    light: np.ndarray  # (n,) int32 area light id or -1
    scene: CompiledScene | None = None

    @property
    def geometry(self) -> np.ndarray:
        """(n,) int32 Embree geometry ids: the whole scene is one triangle soup."""
        return np.where(self.valid, 0, -1).astype(np.int32)

    @property
    def uv(self) -> np.ndarray:
        """(n, 2) float64 interpolated texture coordinates (computed on demand:
        no material reads them yet, so the hot path never pays for them)."""
        assert self.scene is not None
        tri = self.scene.indices[self.prim]
        w = np.column_stack([1.0 - self.bary.sum(axis=1), self.bary])
        return np.einsum("nk,nkj->nj", w, self.scene.uvs[tri])

    @property
    def n(self) -> int:
        return int(self.valid.shape[0])


class Accel:
    """An Embree BVH over a compiled scene, plus ray and time counters."""

    def __init__(self, scene: CompiledScene) -> None:
        from embreex import mesh_construction, rtcore_scene

        self.scene = scene
        self._embree = rtcore_scene.EmbreeScene()
        tris = scene.vertices[scene.indices].astype(np.float32)  # (F, 3, 3) soup
        mesh_construction.TriangleMesh(self._embree, tris)
        p = scene.vertices[scene.indices]
        ng = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        length = np.linalg.norm(ng, axis=1)
        self.tri_area = 0.5 * length
        self.tri_ng = ng / np.maximum(length, 1e-300)[:, None]  # (F, 3)
        self.tri_degenerate = length <= 0.0
        # Hit points and shading normals are v0 + u e1 + v e2: three gathers per query.
        self._v0 = np.ascontiguousarray(p[:, 0])
        self._e1 = np.ascontiguousarray(p[:, 1] - p[:, 0])
        self._e2 = np.ascontiguousarray(p[:, 2] - p[:, 0])
        self._all_flat = bool(np.all(scene.tri_flat))
        nv = scene.normals[scene.indices]
        self._n0 = np.ascontiguousarray(nv[:, 0])
        self._dn1 = np.ascontiguousarray(nv[:, 1] - nv[:, 0])
        self._dn2 = np.ascontiguousarray(nv[:, 2] - nv[:, 0])
        self.rays = 0
        self.embree_seconds = 0.0
        # The BVH is built lazily on the first query: build it now so that its
        # cost is not charged to the first render batch.
        self._run(np.zeros((1, 3), np.float32), np.ones((1, 3), np.float32), None, "INTERSECT")

    def _run(self, o: np.ndarray, d: np.ndarray, tmax: np.ndarray | None, query: str) -> object:
        t0 = time.perf_counter()
        dists = None if tmax is None else tmax.astype(np.float32)
        out = self._embree.run(o, d, dists=dists, query=query, output=query == "INTERSECT")
        self.embree_seconds += time.perf_counter() - t0
        self.rays += o.shape[0]
        return out

    def intersect(self, o: np.ndarray, d: np.ndarray, tmax: np.ndarray | None = None) -> Hit:
        """Closest hits of rays o + t d, d unit. o, d: (n, 3) float64."""
        s = self.scene
        n = o.shape[0]
        if n == 0:
            return _empty_hit()
        out = self._run(o.astype(np.float32), d.astype(np.float32), tmax, "INTERSECT")
        prim_raw = out["primID"].astype(np.int64)  # type: ignore[index]
        valid = prim_raw >= 0
        prim = np.where(valid, prim_raw, 0)
        valid &= ~self.tri_degenerate[prim]
        u = out["u"].astype(np.float64)  # type: ignore[index]
        v = out["v"].astype(np.float64)  # type: ignore[index]
        p = self._v0[prim] + u[:, None] * self._e1[prim] + v[:, None] * self._e2[prim]
        ng = self.tri_ng[prim]
        if self._all_flat:
            ns = ng
        else:
            ns_raw = self._n0[prim] + u[:, None] * self._dn1[prim] + v[:, None] * self._dn2[prim]
            ns = _shading_normal(ns_raw, ng, s.tri_flat[prim])
        t = np.where(valid, np.einsum("ij,ij->i", p - o, d), np.inf)
        bary = np.column_stack([u, v])
        return Hit(valid, t, prim, p, ng, ns, bary, s.tri_material[prim], s.tri_light[prim], s)

    def occluded(self, o: np.ndarray, d: np.ndarray, tmax: np.ndarray) -> np.ndarray:
        """(n,) bool: something blocks o + t d for t in (0, tmax). d unit, float64."""
        if o.shape[0] == 0:
            return np.zeros(0, bool)
        out = self._run(o.astype(np.float32), d.astype(np.float32), tmax, "OCCLUDED")
        return np.asarray(out) == 0

    def visible(self, p: np.ndarray, ng_p: np.ndarray, q: np.ndarray, ng_q: np.ndarray | None
                ) -> np.ndarray:  # fmt: skip
        """(n,) bool: the segment between surface points p and q is unblocked.

        p, q: (n, 3) float64; ng_p, ng_q: their unit geometric normals (ng_q None for
        points not on a surface, such as point lights). Both ends are offset.
        """
        w = q - p
        o = offset_ray_origin(p, ng_p, w)
        target = q if ng_q is None else offset_ray_origin(q, ng_q, -w)
        d = target - o
        dist = np.linalg.norm(d, axis=1)
        d = d / np.maximum(dist, 1e-300)[:, None]
        return ~self.occluded(o, d, dist * (1.0 - 1e-6))


def _shading_normal(ns_raw: np.ndarray, ng: np.ndarray, flat: np.ndarray) -> np.ndarray:
    length = np.linalg.norm(ns_raw, axis=1)
    use_ng = flat | (length <= 1e-12)
    return np.where(use_ng[:, None], ng, ns_raw / np.maximum(length, 1e-300)[:, None])


def _empty_hit() -> Hit:
    z = np.zeros(0)
    z3 = np.zeros((0, 3))
    zi = np.zeros(0, np.int32)
    return Hit(np.zeros(0, bool), z, np.zeros(0, np.int64), z3, z3, z3, np.zeros((0, 2)), zi, zi)


class AccelCache:
    """A per-process LRU of BVHs keyed by scene content hash."""

    def __init__(self, capacity: int = 4) -> None:
        self.capacity = capacity
        self._items: OrderedDict[str, Accel] = OrderedDict()

    def get(self, scene: CompiledScene) -> Accel:
        key = scene.content_hash
        if key in self._items:
            self._items.move_to_end(key)
            return self._items[key]
        accel = Accel(scene)
        self._items[key] = accel
        while len(self._items) > self.capacity:
            self._items.popitem(last=False)
        return accel


ACCEL_CACHE = AccelCache()

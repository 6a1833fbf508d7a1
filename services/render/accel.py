"""Ray traversal: the integrators' only way to Embree, and hit reconstruction.

The Embree scene is built once from whole arrays (one indexed triangle geometry,
uploaded by :mod:`.embree_mesh`) and queried in float32 batches, as ray packets from
:mod:`.embree_query`'s kernels (embreex's ``scene.run`` where its object layout is not
the proven one). Hit points and normals
are rebuilt in float64 from Embree's (primID, u, v) and the scene's own vertices
(:func:`surface`), so only the traversal itself is float32. Because embreex's tnear is
fixed at 0, every secondary ray origin is offset along the geometric normal
(:func:`offset_origin`).
"""

from __future__ import annotations

import math
import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from . import embree_mesh, embree_query
from . import vecmath as vm
from .jit import kernel, lane, scene_lane
from .scene.compiled import CompiledScene

# pbrt-v4 bounds the float error of a hit point by gamma(n) * sum|p_i|; Mitsuba 3
# offsets by (1 + max|p|) * 1500 eps. Embree works in float32 and our origins are
# rounded to float32, so the error is ~|p| * 2^-23 times a small factor; we offset
# by |p| * 2^-15 plus an absolute floor for points near the world origin.
REL_OFFSET = 2.0**-15
ABS_OFFSET = 1e-7


class Geometry(NamedTuple):
    """Per-triangle data the lanes read (F triangles): the kernels' view of the mesh."""

    v0: np.ndarray  # (F, 3) float64 first vertex
    e1: np.ndarray  # (F, 3) float64 v1 - v0
    e2: np.ndarray  # (F, 3) float64 v2 - v0
    ng: np.ndarray  # (F, 3) float64 unit geometric normal (winding order)
    n0: np.ndarray  # (F, 3) float64 shading normal at v0
    dn1: np.ndarray  # (F, 3) float64 n1 - n0
    dn2: np.ndarray  # (F, 3) float64 n2 - n0
    flat: np.ndarray  # (F,) bool: shade with ng
    material: np.ndarray  # (F,) int32
    light: np.ndarray  # (F,) int32 area light id or -1
    degenerate: np.ndarray  # (F,) bool: zero area, never hit


@lane
def offset_origin(p, ng, w):
    """p moved off its surface along ng, to the side w points to."""
    s = max(abs(p[0]), max(abs(p[1]), abs(p[2]))) * REL_OFFSET + ABS_OFFSET
    if vm.dot(ng, w) < 0.0:
        s = -s
    return (p[0] + ng[0] * s, p[1] + ng[1] * s, p[2] + ng[2] * s)


@scene_lane
def surface(geo, prim, u, v):
    """Hit point p, unit geometric normal ng and unit shading normal ns of triangle
    ``prim`` at Embree barycentrics (u, v), in float64."""
    p = vm.add(vm.row(geo.v0, prim), vm.add(vm.scale(vm.row(geo.e1, prim), u),
                                            vm.scale(vm.row(geo.e2, prim), v)))  # fmt: skip
    ng = vm.row(geo.ng, prim)
    if geo.flat[prim]:
        return p, ng, ng
    ns = vm.add(vm.row(geo.n0, prim), vm.add(vm.scale(vm.row(geo.dn1, prim), u),
                                             vm.scale(vm.row(geo.dn2, prim), v)))  # fmt: skip
    length = vm.length(ns)
    if not (length > 1e-12) or not math.isfinite(length):
        return p, ng, ng
    return p, ng, vm.scale(ns, 1.0 / length)


@lane
def segment(p, ng_p, q, ng_q, q_on_surface):
    """The shadow ray between surface point p and q (both ends offset; q only if it is
    on a surface): origin, unit direction and the distance to stop short of q."""
    w = vm.sub(q, p)
    o = offset_origin(p, ng_p, w)
    target = offset_origin(q, ng_q, vm.neg(w)) if q_on_surface else q
    d = vm.sub(target, o)
    dist = vm.length(d)
    return o, vm.scale(d, 1.0 / max(dist, 1e-300)), dist * (1.0 - 1e-6)


@kernel
def _hits(geo, o, d, prim_raw, u, v, valid, t, prim, p, ng, ns, mat, light):
    for i in range(prim_raw.shape[0]):
        k = prim_raw[i]
        if k < 0 or geo.degenerate[k]:
            valid[i], t[i], prim[i], mat[i], light[i] = False, np.inf, 0, 0, 0
            for c in range(3):
                p[i, c], ng[i, c], ns[i, c] = 0.0, 0.0, 0.0
            continue
        pi, ngi, nsi = surface(geo, k, float(u[i]), float(v[i]))
        valid[i], prim[i], mat[i], light[i] = True, k, geo.material[k], geo.light[k]
        t[i] = vm.dot(vm.sub(pi, vm.row(o, i)), vm.row(d, i))
        for c in range(3):
            p[i, c], ng[i, c], ns[i, c] = pi[c], ngi[c], nsi[c]


@kernel
def _offsets(p, ng, w, out):
    for i in range(p.shape[0]):
        q = offset_origin(vm.row(p, i), vm.row(ng, i), vm.row(w, i))
        out[i, 0], out[i, 1], out[i, 2] = q


@kernel
def _segments(p, ng_p, q, ng_q, q_on_surface, o, d, tmax):
    for i in range(p.shape[0]):
        oi, di, ti = segment(vm.row(p, i), vm.row(ng_p, i), vm.row(q, i), vm.row(ng_q, i),
                             q_on_surface)  # fmt: skip
        for c in range(3):
            o[i, c], d[i, c] = oi[c], di[c]
        tmax[i] = ti


def offset_ray_origin(p: np.ndarray, ng: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Move p off its surface along ng, to the side w points to.

    p, ng, w: (n, 3) float64 (ng unit). Returns (n, 3) float64.
    """
    p, ng, w = (np.ascontiguousarray(a, dtype=np.float64) for a in (p, ng, w))
    out = np.empty_like(p)
    _offsets(p, ng, w, out)
    return out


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


@kernel
def _fill_geometry(vertices, indices, normals, v0, e1, e2, ng, n0, dn1, dn2, area, degenerate):
    """One pass over the triangles: everything :class:`Geometry` holds per triangle that
    is computed from the indexed mesh (the same arithmetic as numpy's cross and norm)."""
    for k in range(indices.shape[0]):
        a, b, c = indices[k, 0], indices[k, 1], indices[k, 2]
        p0 = vm.row(vertices, a)
        d1, d2 = vm.sub(vm.row(vertices, b), p0), vm.sub(vm.row(vertices, c), p0)
        cr = vm.cross(d1, d2)
        length = vm.length(cr)
        nn = vm.row(normals, a)
        m1, m2 = vm.sub(vm.row(normals, b), nn), vm.sub(vm.row(normals, c), nn)
        inv = max(length, 1e-300)
        for j in range(3):
            v0[k, j], e1[k, j], e2[k, j], ng[k, j] = p0[j], d1[j], d2[j], cr[j] / inv
            n0[k, j], dn1[k, j], dn2[k, j] = nn[j], m1[j], m2[j]
        area[k] = 0.5 * length
        degenerate[k] = length <= 0.0


def _geometry(scene: CompiledScene) -> tuple[Geometry, np.ndarray]:
    """The lanes' per-triangle :class:`Geometry` and the (F,) triangle areas."""
    nt = scene.n_triangles
    v0, e1, e2, ng, n0, dn1, dn2 = (np.empty((nt, 3)) for _ in range(7))
    area, degenerate = np.empty(nt), np.empty(nt, bool)
    c = np.ascontiguousarray
    _fill_geometry(c(scene.vertices, dtype=np.float64), c(scene.indices, dtype=np.int32),
                   c(scene.normals, dtype=np.float64), v0, e1, e2, ng, n0, dn1, dn2, area,
                   degenerate)  # fmt: skip
    geo = Geometry(
        v0=v0, e1=e1, e2=e2, ng=ng, n0=n0, dn1=dn1, dn2=dn2,
        flat=c(scene.tri_flat, dtype=bool), material=c(scene.tri_material, dtype=np.int32),
        light=c(scene.tri_light, dtype=np.int32), degenerate=degenerate,
    )  # fmt: skip
    return geo, area


class Accel:
    """An Embree BVH over a compiled scene, its :class:`Geometry`, and ray counters."""

    def __init__(self, scene: CompiledScene) -> None:
        self.scene = scene
        self.geo, self.tri_area = _geometry(scene)
        # One indexed float32 geometry: the same triangles, in the same order, as the
        # float64 scene (primID = triangle id), with shared vertices, so Embree's robust
        # (watertight) test sees no cracks between neighbours.
        v32 = np.ascontiguousarray(scene.vertices, dtype=np.float32)
        tris = np.ascontiguousarray(scene.indices, dtype=np.int32)
        self._embree, handle = embree_mesh.new_scene()
        if tris.shape[0] == 0:
            pass
        elif handle is not None:
            embree_mesh.attach_triangles(handle, v32, tris)
        else:  # an embreex whose layout we cannot verify: its own per-element copy
            from embreex import mesh_construction

            mesh_construction.TriangleMesh(self._embree, scene.vertices, tris)
        self.tri_ng = self.geo.ng
        self.tri_degenerate = self.geo.degenerate
        self.rays = 0
        self.embree_seconds = 0.0
        # The BVH is built lazily on the first query (embreex commits the scene): build
        # it now so that its cost is not charged to the first render batch.
        self._embree.run(np.zeros((1, 3), np.float32), np.ones((1, 3), np.float32))
        self._packets = embree_query.packets(handle)

    def intersect_rays(self, o: np.ndarray, d: np.ndarray, tmax: np.ndarray | None,
                       prim: np.ndarray, u: np.ndarray, v: np.ndarray) -> None:  # fmt: skip
        """One timed Embree closest-hit query. o, d: (n, 3) float32 C-contiguous, d
        unit; tmax: (n,) float32 or None. Writes prim (n,) int32 (-1: miss) and the
        barycentrics u, v (n,) float32."""
        t0 = time.perf_counter()
        if self._packets is not None:
            self._packets.intersect(o, d, tmax, prim, u, v)
        elif o.shape[0]:  # embreex writes the hit distances into its dists: a copy
            dists = None if tmax is None else np.array(tmax, np.float32)
            out: Any = self._embree.run(o, d, dists=dists, query="INTERSECT", output=True)
            prim[:], u[:], v[:] = out["primID"], out["u"], out["v"]
        self.embree_seconds += time.perf_counter() - t0
        self.rays += o.shape[0]

    def occluded_rays(self, o: np.ndarray, d: np.ndarray, tmax: np.ndarray,
                      visible: np.ndarray) -> None:  # fmt: skip
        """One timed Embree occlusion query: visible (n,) bool is True where nothing
        blocks o + t d for t in (0, tmax). o, d: (n, 3), tmax (n,), all float32."""
        t0 = time.perf_counter()
        if self._packets is not None:
            self._packets.occluded(o, d, tmax, visible)
        elif o.shape[0]:
            visible[:] = np.asarray(self._embree.run(o, d, dists=tmax, query="OCCLUDED")) != 0
        self.embree_seconds += time.perf_counter() - t0
        self.rays += o.shape[0]

    def hits(self, o32: np.ndarray, d32: np.ndarray) -> tuple[np.ndarray, ...]:
        """:meth:`intersect_rays` into fresh arrays: (prim (n,) int32, -1 for a miss,
        u, v (n,) float32) for float32 rays o32, d32 (n, 3)."""
        n = o32.shape[0]
        prim, u, v = np.empty(n, np.int32), np.empty(n, np.float32), np.empty(n, np.float32)
        self.intersect_rays(o32, d32, None, prim, u, v)
        return prim, u, v

    def unblocked(self, o32: np.ndarray, d32: np.ndarray, tmax: np.ndarray) -> np.ndarray:
        """:meth:`occluded_rays` into a fresh (n,) bool array, True where nothing
        blocks the segment; tmax (n,) of any float dtype."""
        visible = np.empty(o32.shape[0], bool)
        self.occluded_rays(o32, d32, np.ascontiguousarray(tmax, dtype=np.float32), visible)
        return visible

    def intersect(self, o: np.ndarray, d: np.ndarray, tmax: np.ndarray | None = None) -> Hit:
        """Closest hits of rays o + t d, d unit. o, d: (n, 3) float64."""
        n = o.shape[0]
        o64 = np.ascontiguousarray(o, dtype=np.float64).reshape(n, 3)
        d64 = np.ascontiguousarray(d, dtype=np.float64).reshape(n, 3)
        prim_raw, u, v = np.empty(n, np.int32), np.empty(n, np.float32), np.empty(n, np.float32)
        t32 = None if tmax is None else np.ascontiguousarray(tmax, dtype=np.float32)
        self.intersect_rays(o64.astype(np.float32), d64.astype(np.float32), t32, prim_raw, u, v)
        valid, t, prim = np.empty(n, bool), np.empty(n), np.empty(n, np.int64)
        p, ng, ns = np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3))
        mat, light = np.empty(n, np.int32), np.empty(n, np.int32)
        _hits(self.geo, o64, d64, prim_raw, u, v, valid, t, prim, p, ng, ns, mat, light)
        bary = np.column_stack([u, v]).astype(np.float64)
        return Hit(valid, t, prim, p, ng, ns, bary, mat, light, self.scene)

    def occluded(self, o: np.ndarray, d: np.ndarray, tmax: np.ndarray) -> np.ndarray:
        """(n,) bool: something blocks o + t d for t in (0, tmax). d unit, float64."""
        n = o.shape[0]
        visible = np.empty(n, bool)
        f32 = np.float32
        self.occluded_rays(np.ascontiguousarray(o, dtype=f32).reshape(n, 3),
                           np.ascontiguousarray(d, dtype=f32).reshape(n, 3),
                           np.ascontiguousarray(tmax, dtype=f32).reshape(n), visible)  # fmt: skip
        return ~visible

    def visible(self, p: np.ndarray, ng_p: np.ndarray, q: np.ndarray, ng_q: np.ndarray | None
                ) -> np.ndarray:  # fmt: skip
        """(n,) bool: the segment between surface points p and q is unblocked.

        p, q: (n, 3) float64; ng_p, ng_q: their unit geometric normals (ng_q None for
        points not on a surface, such as point lights). Both ends are offset.
        """
        n = p.shape[0]
        f = np.ascontiguousarray
        o, d, tmax = np.empty((n, 3)), np.empty((n, 3)), np.empty(n)
        nq = f(np.zeros((n, 3)) if ng_q is None else ng_q, dtype=np.float64)
        _segments(f(p, dtype=np.float64), f(ng_p, dtype=np.float64), f(q, dtype=np.float64),
                  nq, ng_q is not None, o, d, tmax)  # fmt: skip
        return ~self.occluded(o, d, tmax)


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

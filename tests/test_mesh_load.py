"""Mesh loading kernels: smooth vertex normals, transforms, per-triangle geometry and the
Embree upload, each against an independent computation."""

from __future__ import annotations

import math

import numpy as np
import pytest
from mltfarm.services.render import accel, embree_mesh
from mltfarm.services.render.scene import shapes
from mltfarm.services.render.scene.meshes import smooth_vertex_normals


def _welded_cube() -> tuple[np.ndarray, np.ndarray]:
    """The 8-corner cube: prim.cube()'s 24 face vertices merged by position."""
    v, f, _, _ = shapes.cube()
    corners, inverse = np.unique(v, axis=0, return_inverse=True)
    return corners, inverse.reshape(-1)[f].astype(np.int32)


def _reference_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Angle-weighted vertex normals, one face and one corner at a time in plain Python."""
    n = np.zeros_like(v)
    for tri in f:
        p = [v[i] for i in tri]
        fn = np.cross(p[1] - p[0], p[2] - p[0])
        length = math.sqrt(float(fn @ fn))
        if length == 0.0:
            continue
        for i in range(3):
            e1, e2 = p[(i + 1) % 3] - p[i], p[(i + 2) % 3] - p[i]
            c = float(e1 @ e2) / math.sqrt(float(e1 @ e1) * float(e2 @ e2))
            n[tri[i]] += math.acos(min(max(c, -1.0), 1.0)) * fn / length
    lengths = np.sqrt((n * n).sum(axis=1))
    return np.where(lengths[:, None] > 0, n / np.where(lengths > 0, lengths, 1.0)[:, None], 0.0)


def _random_mesh(rng: np.random.Generator, nv: int = 60, nf: int = 200):
    v = rng.normal(size=(nv, 3))
    f = np.array([rng.choice(nv, 3, replace=False) for _ in range(nf)], dtype=np.int32)
    return v, f


def test_cube_corner_normals_point_along_the_diagonals() -> None:
    # Each corner meets three faces at 90 degrees in total each (one right-angle corner,
    # or two 45-degree corners), so the angle weighting gives exactly the diagonal.
    v, f = _welded_cube()
    assert v.shape == (8, 3) and f.shape == (12, 3)
    np.testing.assert_allclose(smooth_vertex_normals(v, f), v / math.sqrt(3.0), atol=1e-15)


def test_unwelded_cube_keeps_face_normals() -> None:
    v, f, _, _ = shapes.cube()
    n = smooth_vertex_normals(v, f)
    expected = np.zeros_like(v)
    for tri in f:  # every vertex belongs to one face: its normal is that face's normal
        fn = np.cross(v[tri[1]] - v[tri[0]], v[tri[2]] - v[tri[0]])
        expected[tri] = fn / np.linalg.norm(fn)
    np.testing.assert_allclose(n, expected, atol=1e-15)
    assert np.all(np.sum(n * v, axis=1) > 0)  # outward


def test_sphere_normals_approach_the_analytic_ones() -> None:
    v, f, analytic, _ = shapes.sphere(64)
    n = smooth_vertex_normals(v, f)
    # Away from the uv seam and the poles (split vertices see only part of their fan),
    # the smooth normal of a fine UV sphere is the radius direction to ~1e-3.
    inner = (np.abs(v[:, 2]) < 0.95) & (np.abs(np.arctan2(v[:, 1], v[:, 0])) > 0.2)
    cos = np.sum(n[inner] * analytic[inner], axis=1)
    assert inner.sum() > 1000 and cos.min() > 1 - 1e-3


def test_random_mesh_matches_a_per_face_loop() -> None:
    rng = np.random.default_rng(12)
    v, f = _random_mesh(rng)
    n = smooth_vertex_normals(v, f)
    ref = _reference_normals(v, f)
    np.testing.assert_allclose(n, ref, rtol=0, atol=1e-12)
    used = np.isin(np.arange(len(v)), f)
    np.testing.assert_allclose(np.linalg.norm(n[used], axis=1), 1.0, atol=1e-14)
    assert np.all(n[~used] == 0.0)


def test_degenerate_faces_are_ignored() -> None:
    rng = np.random.default_rng(3)
    v, f = _random_mesh(rng, nv=40, nf=80)
    base = smooth_vertex_normals(v, f)
    # A repeated vertex, and exactly collinear points (an exact zero cross product), on
    # both used vertices and three new ones that only degenerate faces touch.
    extra = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [2.0, 2.0, 2.0]])
    v2 = np.vstack([v, extra])
    k = len(v)
    degenerate = np.array([[0, 0, 1], [2, 3, 3], [k, k + 1, k + 2], [k + 1, k + 1, 5]], np.int32)
    f2 = np.vstack([f[:40], degenerate, f[40:]]).astype(np.int32)
    n2 = smooth_vertex_normals(v2, f2)
    np.testing.assert_array_equal(n2[:k], base)
    assert np.all(n2[k:] == 0.0) and np.all(np.isfinite(n2))


def test_out_of_range_indices_are_rejected() -> None:
    v, f = _welded_cube()
    with pytest.raises(ValueError, match="out of range"):
        smooth_vertex_normals(v, np.vstack([f, [[0, 1, 8]]]).astype(np.int32))
    with pytest.raises(ValueError, match="out of range"):
        smooth_vertex_normals(v, np.vstack([f, [[0, -1, 2]]]).astype(np.int32))


def test_transform_matches_the_written_out_affine() -> None:
    rng = np.random.default_rng(5)
    v, n = rng.normal(size=(500, 3)), rng.normal(size=(500, 3))
    m4 = np.eye(4)
    m4[:3, :3], m4[:3, 3] = rng.normal(size=(3, 3)), rng.normal(size=3)
    vw, nw = shapes.transform_mesh(m4, v, n)
    a, t = m4[:3, :3], m4[:3, 3]
    ref_v = np.stack([((v[:, 0] * a[r, 0] + v[:, 1] * a[r, 1]) + v[:, 2] * a[r, 2]) + t[r]
                      for r in range(3)], axis=-1)  # fmt: skip
    np.testing.assert_array_equal(vw, ref_v)  # no FMA, no reassociation
    ref_n = n @ np.linalg.inv(a)
    ref_n /= np.linalg.norm(ref_n, axis=1, keepdims=True)
    np.testing.assert_allclose(nw, ref_n, rtol=0, atol=1e-13)
    np.testing.assert_array_equal(shapes.transform_mesh(np.eye(4), v, None)[0], v)
    assert shapes.transform_mesh(m4, v, None)[1] is None


def test_geometry_kernel_matches_numpy() -> None:
    rng = np.random.default_rng(8)
    v, f = _random_mesh(rng, nv=50, nf=300)
    f[7] = [3, 3, 4]  # one degenerate triangle
    nrm = rng.normal(size=v.shape)
    nt = len(f)
    out = [np.empty((nt, 3)) for _ in range(7)]
    area, degenerate = np.empty(nt), np.empty(nt, bool)
    accel._fill_geometry(v, f, nrm, *out, area, degenerate)
    p, nv = v[f], nrm[f]
    e1, e2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    cr = np.cross(e1, e2)
    length = np.linalg.norm(cr, axis=1)
    expected = [p[:, 0], e1, e2, cr / np.maximum(length, 1e-300)[:, None], nv[:, 0],
                nv[:, 1] - nv[:, 0], nv[:, 2] - nv[:, 0]]  # fmt: skip
    for got, want in zip(out, expected, strict=True):
        np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(area, 0.5 * length)
    assert degenerate.tolist() == (length == 0).tolist() and degenerate[7]


def test_embree_upload_equals_embreex_copy() -> None:
    from embreex import mesh_construction, rtcore_scene

    n = 60  # a bumpy heightfield: shared edges everywhere, so cracks would show
    x = np.linspace(-1, 1, n)
    X, Z = np.meshgrid(x, x)
    v = np.stack([X, 0.1 * np.sin(7 * X) * np.cos(5 * Z), Z], -1).reshape(-1, 3)
    i = np.arange(n - 1)
    a = (i[:, None] * n + i[None, :]).ravel()
    f = np.concatenate([np.stack([a, a + n, a + 1], -1),
                        np.stack([a + 1, a + n, a + n + 1], -1)]).astype(np.int32)  # fmt: skip
    scene, handle = embree_mesh.new_scene()
    assert handle is not None, "embreex's object layout changed: the fast upload is off"
    assert embree_mesh.attach_triangles(handle, v.astype(np.float32), f) == 0
    ref = rtcore_scene.EmbreeScene()
    mesh_construction.TriangleMesh(ref, v[f].astype(np.float32))  # embreex's own soup
    rng = np.random.default_rng(1)
    m = 50_000
    o = np.column_stack([rng.uniform(-1.2, 1.2, m), rng.uniform(0.2, 1.0, m),
                         rng.uniform(-1.2, 1.2, m)]).astype(np.float32)  # fmt: skip
    d = rng.normal(size=(m, 3))
    d[:, 1] = -np.abs(d[:, 1])
    d = (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)
    got, want = scene.run(o, d, output=1), ref.run(o, d, output=1)
    hit = want["primID"] >= 0
    assert 0.3 < hit.mean() < 0.95
    for key in ("primID", "geomID", "u", "v", "tfar"):
        np.testing.assert_array_equal(got[key][hit], want[key][hit])
    np.testing.assert_array_equal(got["primID"], want["primID"])
    tmax = np.full(m, 0.5, np.float32)
    occ = scene.run(o, d, dists=tmax.copy(), query="OCCLUDED")
    np.testing.assert_array_equal(occ, ref.run(o, d, dists=tmax.copy(), query="OCCLUDED"))


def test_embree_upload_rejects_bad_buffers() -> None:
    _, handle = embree_mesh.new_scene()
    assert handle is not None
    v, f = _welded_cube()
    with pytest.raises(ValueError):
        embree_mesh.attach_triangles(handle, v, f)  # float64
    with pytest.raises(ValueError):
        embree_mesh.attach_triangles(handle, v.astype(np.float32), f.astype(np.int64))


def test_a_warm_worker_has_trimesh_and_the_normals_kernel_loaded() -> None:
    """kernel.warm_up (before a worker's first task) covers mesh files too: in a fresh
    process, trimesh is imported and the normals kernel has a compiled specialization."""
    import subprocess
    import sys

    code = (
        "import sys\n"
        "from mltfarm.services.render import kernel\n"
        "from mltfarm.services.render.scene import meshes\n"
        "assert 'trimesh' not in sys.modules\n"
        "kernel.warm_up()\n"
        "assert 'trimesh' in sys.modules\n"
        "assert meshes._accumulate_normals.signatures, 'normals kernel not loaded'\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-2000:]

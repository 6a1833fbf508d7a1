"""Mesh files through trimesh (OBJ, PLY, glTF/GLB, STL) and vertex-normal helpers."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .. import vecmath as vm
from ..jit import kernel


@kernel
def _accumulate_normals(v, f, n):
    """Add each non-degenerate face's unit normal, weighted by its corner angle, into
    its three vertices (n zeroed by the caller), then normalize every vertex."""
    for k in range(f.shape[0]):
        a, b, c = f[k, 0], f[k, 1], f[k, 2]
        p = (vm.row(v, a), vm.row(v, b), vm.row(v, c))
        fn = vm.cross(vm.sub(p[1], p[0]), vm.sub(p[2], p[0]))
        fn_len = vm.length(fn)
        if not (fn_len > 0.0):  # zero area (or NaN): no direction to contribute
            continue
        fn = (fn[0] / fn_len, fn[1] / fn_len, fn[2] / fn_len)
        for i in range(3):
            e1 = vm.sub(p[(i + 1) % 3], p[i])
            e2 = vm.sub(p[(i + 2) % 3], p[i])
            denom = vm.length(e1) * vm.length(e2)
            cosang = min(max(vm.dot(e1, e2) / max(denom, 1e-300), -1.0), 1.0)
            w = math.acos(cosang)
            j = f[k, i]
            for t in range(3):
                n[j, t] += w * fn[t]
    for j in range(n.shape[0]):
        length = vm.length(vm.row(n, j))
        for t in range(3):
            n[j, t] = n[j, t] / length if length > 0.0 else 0.0


def smooth_vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Angle-weighted vertex normals, as Mitsuba 3 computes for meshes without any.

    v: (V, 3) float64, f: (F, 3) int. Returns (V, 3) float64, unit length
    (zero for vertices that no non-degenerate face touches).
    """
    f = np.ascontiguousarray(f, dtype=np.int32)
    if f.size and (int(f.min()) < 0 or int(f.max()) >= v.shape[0]):
        raise ValueError(f"triangle indices out of range for {v.shape[0]} vertices")
    n = np.zeros((v.shape[0], 3))
    _accumulate_normals(np.ascontiguousarray(v, dtype=np.float64), f, n)
    return n


def load_mesh_file(
    path: Path, face_normals: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray]:
    """Load a mesh file. Returns (vertices, indices, normals or None, uvs).

    Normals come from the file where it has them; otherwise they are computed
    smooth (Mitsuba 3's behaviour) unless ``face_normals`` asks for flat shading.
    Raises ValueError/OSError with a message naming the file on any problem.
    """
    import trimesh

    if not path.is_file():
        raise OSError(f"file not found: {path}")
    try:
        # force="mesh" drops the normals read from the file (trimesh 5), so only
        # fall back to it for files that load as a multi-geometry Scene.
        mesh = trimesh.load(str(path), process=False)
        if not isinstance(mesh, trimesh.Trimesh):
            mesh = trimesh.load(str(path), force="mesh", process=False)
    except Exception as e:  # trimesh raises many types for corrupt input
        raise ValueError(f"corrupt or unsupported mesh file {path.name}: {e}") from e
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"mesh file {path.name} contains no triangles")
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces, dtype=np.int32)
    if not np.all(np.isfinite(v)):
        raise ValueError(f"mesh file {path.name} has NaN or Inf vertices")
    uv_attr = getattr(mesh.visual, "uv", None)
    uv = np.asarray(uv_attr, dtype=np.float64) if uv_attr is not None else np.zeros((len(v), 2))
    if face_normals:
        return v, f, None, uv
    has_file_normals = "vertex_normals" in mesh._cache  # set only when the file had them
    n = np.asarray(mesh.vertex_normals, dtype=np.float64) if has_file_normals else None
    if n is None:
        n = smooth_vertex_normals(v, f)
    return v, f, n, uv


def warm_up() -> None:
    """Import trimesh (with the scipy it pulls in, ~1.2 s) and load the normals kernel
    by reading a one-triangle OBJ, so that a worker's first mesh scene does not pay
    for either: on a 1M-triangle PLY they were 1.6 s of a 2.0 s first load."""
    import tempfile

    with tempfile.TemporaryDirectory(prefix="mltfarm-warm-") as tmp:
        obj = Path(tmp) / "triangle.obj"
        obj.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
        load_mesh_file(obj, face_normals=False)

"""Mesh files through trimesh (OBJ, PLY, glTF/GLB, STL) and vertex-normal helpers."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def smooth_vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Angle-weighted vertex normals, as Mitsuba 3 computes for meshes without any.

    v: (V, 3) float64, f: (F, 3) int. Returns (V, 3) float64, unit length
    (zero for vertices that no non-degenerate face touches).
    """
    p = v[f]  # (F, 3, 3)
    fn = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    fn_len = np.linalg.norm(fn, axis=1, keepdims=True)
    fn = np.where(fn_len > 0, fn / np.maximum(fn_len, 1e-300), 0.0)
    n = np.zeros_like(v)
    for i in range(3):
        e1 = p[:, (i + 1) % 3] - p[:, i]
        e2 = p[:, (i + 2) % 3] - p[:, i]
        denom = np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1)
        cosang = np.clip(np.einsum("ij,ij->i", e1, e2) / np.maximum(denom, 1e-300), -1, 1)
        w = np.arccos(cosang)
        for c in range(3):
            n[:, c] += np.bincount(f[:, i], weights=w * fn[:, c], minlength=len(v))
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.where(length > 0, n / np.maximum(length, 1e-300), 0.0)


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

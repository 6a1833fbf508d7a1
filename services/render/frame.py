"""Orthonormal shading frames over lanes.

A frame is stored as a ``(n, 3, 3)`` float64 array whose *columns* are the world-space
tangent ``s``, bitangent ``t`` and normal ``n`` (the same layout as
``LightTable.to_world``), i.e. the matrix maps local coordinates to world coordinates:

    world = F @ local        (to_world)
    local = F.T @ world      (to_local)

``s``, ``t``, ``n`` form a right-handed basis (``s x t = n``), built without branches
following Duff et al., "Building an Orthonormal Basis, Revisited" (JCGT 2017), which is
also what Mitsuba 3's ``coordinate_system`` uses.
"""

from __future__ import annotations

import numpy as np


def coordinate_system(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Tangent and bitangent for unit normals.

    n: (k, 3) float64 unit vectors -> (s, t), each (k, 3) float64, with (s, t, n)
    orthonormal and right-handed. Continuous everywhere except across n.z = 0 (sign).
    """
    n = np.asarray(n, dtype=np.float64)
    x, y, z = n[:, 0], n[:, 1], n[:, 2]
    sign = np.copysign(1.0, z)
    a = -1.0 / (sign + z)  # |sign + z| >= 1: never divides by zero
    b = x * y * a
    s = np.column_stack([1.0 + sign * x * x * a, sign * b, -sign * x])
    t = np.column_stack([b, sign + y * y * a, -y])
    return s, t


def build_frame(n: np.ndarray) -> np.ndarray:
    """(k, 3) unit normals -> (k, 3, 3) frames; columns are s, t, n (local -> world)."""
    n = np.asarray(n, dtype=np.float64)
    s, t = coordinate_system(n)
    return np.stack([s, t, n], axis=2)


def to_local(frame: np.ndarray, v: np.ndarray) -> np.ndarray:
    """World (k, 3) vectors -> local (k, 3) coordinates (x = s.v, y = t.v, z = n.v)."""
    return np.einsum("kji,kj->ki", frame, v)


def to_world(frame: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Local (k, 3) coordinates -> world (k, 3) vectors (x s + y t + z n)."""
    return np.einsum("kij,kj->ki", frame, v)

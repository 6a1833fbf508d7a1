"""Vectors and orthonormal shading frames over lanes: the one numpy home of ``dot``,
``unit``, ``LUMINANCE`` and :class:`Frame` (the compiled lanes have their scalar twins
in :mod:`.vecmath`).

A frame around a unit normal ``n`` has the tangent ``s`` and bitangent ``t``: ``s``,
``t``, ``n`` form a right-handed basis (``s x t = n``), built without branches
following Duff et al., "Building an Orthonormal Basis, Revisited" (JCGT 2017), which is
also what Mitsuba 3's ``coordinate_system`` uses. Local coordinates are
``(s.w, t.w, n.w)``.
"""

from __future__ import annotations

import numpy as np

# Rec. 709 luminance weights, the ones Mitsuba 3 uses; the scalar lanes use the same.
LUMINANCE = np.array([0.2126, 0.7152, 0.0722])


def dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot product: (..., 3) x (..., 3) -> (...,)."""
    return np.einsum("...j,...j->...", a, b)


def unit(w: np.ndarray) -> np.ndarray:
    """Row-wise normalization of (..., 3) vectors; zero vectors stay zero."""
    return w / np.maximum(np.linalg.norm(w, axis=-1, keepdims=True), 1e-300)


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


class Frame:
    """Shading frames around unit normals n (k, 3), built once and used both ways."""

    __slots__ = ("s", "t", "n")

    def __init__(self, n: np.ndarray) -> None:
        self.s, self.t = coordinate_system(n)
        self.n = n

    def to_local(self, w: np.ndarray) -> np.ndarray:
        """World vectors w (k, 3) -> local (k, 3) coordinates."""
        return np.column_stack([np.einsum("ij,ij->i", w, self.s),
                                np.einsum("ij,ij->i", w, self.t),
                                np.einsum("ij,ij->i", w, self.n)])  # fmt: skip

    def to_world(self, w: np.ndarray) -> np.ndarray:
        """Local vectors w (k, 3) -> world (k, 3) vectors (x s + y t + z n)."""
        return self.s * w[:, 0:1] + self.t * w[:, 1:2] + self.n * w[:, 2:3]


def to_local(n: np.ndarray, w: np.ndarray) -> np.ndarray:
    """World vectors w (k, 3) into the frame around unit normals n (k, 3). Build a
    :class:`Frame` instead when converting more than one vector at the same normals."""
    return Frame(n).to_local(w)


def to_world(n: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Local vectors w (k, 3) in the frame around n (k, 3) back to world space."""
    return Frame(n).to_world(w)

"""Warping functions, MIS heuristics and alias tables, vectorized over lanes."""

from __future__ import annotations

import numpy as np

INV_PI = 1.0 / np.pi
INV_2PI = 0.5 / np.pi
INV_4PI = 0.25 / np.pi


def square_to_cosine_hemisphere(u: np.ndarray) -> np.ndarray:
    """u: (n, 2) in [0,1)^2 -> (n, 3) unit vectors, pdf cos(theta)/pi (concentric map)."""
    d = square_to_uniform_disk_concentric(u)
    z = np.sqrt(np.maximum(0.0, 1.0 - (d * d).sum(axis=1)))
    return np.column_stack([d, z])


def square_to_uniform_disk_concentric(u: np.ndarray) -> np.ndarray:
    """Shirley-Chiu concentric map; (n, 2) -> (n, 2) points on the unit disk."""
    x = 2.0 * u[:, 0] - 1.0
    y = 2.0 * u[:, 1] - 1.0
    first = np.abs(x) > np.abs(y)
    r = np.where(first, x, y)
    with np.errstate(divide="ignore", invalid="ignore"):
        phi = np.where(first, (np.pi / 4) * (y / x), (np.pi / 2) - (np.pi / 4) * (x / y))
    phi = np.where((x == 0) & (y == 0), 0.0, phi)
    return np.column_stack([r * np.cos(phi), r * np.sin(phi)])


def square_to_uniform_sphere(u: np.ndarray) -> np.ndarray:
    """(n, 2) -> (n, 3) uniform on the sphere, pdf 1/(4 pi)."""
    z = 1.0 - 2.0 * u[:, 0]
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = 2.0 * np.pi * u[:, 1]
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


def square_to_uniform_cone(u: np.ndarray, cos_max: np.ndarray | float) -> np.ndarray:
    """(n, 2) -> (n, 3) uniform in the cone about +z, pdf 1/(2 pi (1 - cos_max))."""
    z = 1.0 - u[:, 0] * (1.0 - cos_max)
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = 2.0 * np.pi * u[:, 1]
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


def square_to_triangle(u: np.ndarray) -> np.ndarray:
    """(n, 2) -> (n, 2) barycentrics (b1, b2), uniform on the triangle (Heitz 2019 map)."""
    u0, u1 = u[:, 0], u[:, 1]
    lower = u0 < u1
    b0 = np.where(lower, u0 / 2, u0 - (u1 / 2))
    b1 = np.where(lower, u1 - (u0 / 2), u1 / 2)
    return np.column_stack([b0, b1])


def power_heuristic(pdf_a: np.ndarray, pdf_b: np.ndarray) -> np.ndarray:
    """Veach's power heuristic (beta = 2) weight for strategy a; 0/0 gives 0."""
    a2 = pdf_a * pdf_a
    denom = a2 + pdf_b * pdf_b
    return np.where(denom > 0, a2 / np.where(denom > 0, denom, 1.0), 0.0)


class AliasTable:
    """Walker/Vose alias table over n weights; sampling is O(1) and vectorized."""

    def __init__(self, weights: np.ndarray) -> None:
        w = np.asarray(weights, dtype=np.float64)
        if w.ndim != 1 or w.size == 0 or not np.all(np.isfinite(w)) or np.any(w < 0):
            raise ValueError("alias table weights must be a non-empty finite non-negative vector")
        total = float(w.sum())
        if total <= 0:
            raise ValueError("alias table weights sum to zero")
        n = w.size
        self.total = total
        self.pmf = w / total
        q = self.pmf * n
        self.prob = np.ones(n)
        self.alias = np.arange(n)
        small = [i for i in range(n) if q[i] < 1.0]
        large = [i for i in range(n) if q[i] >= 1.0]
        # Vose's construction is inherently sequential; it runs once per table.
        while small and large:
            s, big = small.pop(), large.pop()
            self.prob[s] = q[s]
            self.alias[s] = big
            q[big] = (q[big] + q[s]) - 1.0
            (small if q[big] < 1.0 else large).append(big)
        for i in small + large:
            self.prob[i] = 1.0

    def sample(self, u: np.ndarray) -> np.ndarray:
        """u: (k,) in [0,1) -> (k,) int64 indices distributed as the weights."""
        return self.sample_remap(u)[0]

    def sample_remap(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Like :meth:`sample`, also returning u's unused part, remapped to a fresh
        uniform in [0,1) that is independent of the chosen index."""
        n = self.prob.size
        x = u * n
        i = np.minimum(x.astype(np.int64), n - 1)
        frac = x - i
        prob = self.prob[i]
        first = frac < prob
        with np.errstate(divide="ignore", invalid="ignore"):
            u2 = np.where(first, frac / prob, (frac - prob) / (1.0 - prob))
        u2 = np.clip(np.nan_to_num(u2), 0.0, np.nextafter(1.0, 0.0))
        return np.where(first, i, self.alias[i]), u2

"""Shared per-scene context and frame helpers for the integrators."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..accel import Accel
from ..camera import Camera
from ..frame import coordinate_system
from ..lights import LightSampler
from ..scene.compiled import CompiledScene

RADIANCE = 0  # transport mode of camera subpaths
IMPORTANCE = 1  # transport mode of light subpaths


@dataclass
class SceneContext:
    """Everything an integrator needs about a scene, built once per process."""

    scene: CompiledScene
    accel: Accel
    camera: Camera
    lights: LightSampler


class Frame:
    """Shading frames around unit normals n (k, 3), built once and used both ways."""

    __slots__ = ("s", "t", "n")

    def __init__(self, n: np.ndarray) -> None:
        self.s, self.t = coordinate_system(n)
        self.n = n

    def to_local(self, w: np.ndarray) -> np.ndarray:
        return np.column_stack([np.einsum("ij,ij->i", w, self.s),
                                np.einsum("ij,ij->i", w, self.t),
                                np.einsum("ij,ij->i", w, self.n)])  # fmt: skip

    def to_world(self, w: np.ndarray) -> np.ndarray:
        return self.s * w[:, 0:1] + self.t * w[:, 1:2] + self.n * w[:, 2:3]


def to_local(n: np.ndarray, w: np.ndarray) -> np.ndarray:
    """World vectors w (k, 3) into the frame around unit normals n (k, 3). Build a
    :class:`Frame` instead when converting more than one vector at the same normals."""
    return Frame(n).to_local(w)


def to_world(n: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Local vectors w (k, 3) in the frame around n (k, 3) back to world space."""
    return Frame(n).to_world(w)

"""The flat, array-only form of a scene that integrators consume.

Everything here is numpy: a compiled scene can be rebuilt in any process from its
arrays (Embree scenes cannot be pickled), and its :attr:`CompiledScene.content_hash`
identifies it across a farm.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from functools import cached_property
from typing import NamedTuple

import numpy as np

# Material type codes (MaterialTable.kind).
DIFFUSE = 0
CONDUCTOR = 1  # smooth conductor / perfect mirror: a delta BSDF
DIELECTRIC = 2  # smooth dielectric: a delta BSDF
ROUGHCONDUCTOR = 3

GGX = 0
BECKMANN = 1

# Light type codes (LightTable.kind). Area lights are triangles of emissive shapes.
LIGHT_AREA = 0
LIGHT_POINT = 1
LIGHT_SPOT = 2
LIGHT_CONSTANT = 3


class MaterialArrays(NamedTuple):
    """The material table as numba lanes take it (``mat`` in ``bsdfs.bsdf_eval`` etc.).

    The one definition of the tuple's layout: every field is a contiguous array with the
    dtype noted (lanes read ``mat.kind[m]``; numba compiles one specialization for this
    exact tuple type, so always pass :attr:`MaterialTable.kernel_data`).
    """

    kind: np.ndarray  # (m,) int32
    twosided: np.ndarray  # (m,) bool
    reflectance: np.ndarray  # (m, 3) float64
    transmittance: np.ndarray  # (m, 3) float64
    eta: np.ndarray  # (m, 3) float64
    k: np.ndarray  # (m, 3) float64
    perfect_mirror: np.ndarray  # (m,) bool
    alpha: np.ndarray  # (m,) float64
    distribution: np.ndarray  # (m,) int32


_MATERIAL_DTYPES = {"kind": np.int32, "twosided": np.bool_, "perfect_mirror": np.bool_,
                    "distribution": np.int32}  # fmt: skip


@dataclass
class MaterialTable:
    """Per-material parameters, indexed by material id. All arrays have length m."""

    names: list[str]
    kind: np.ndarray  # (m,) int32, one of DIFFUSE..ROUGHCONDUCTOR
    twosided: np.ndarray  # (m,) bool
    reflectance: np.ndarray  # (m, 3) float64: diffuse albedo or specular_reflectance
    transmittance: np.ndarray  # (m, 3) float64: dielectric specular_transmittance
    eta: np.ndarray  # (m, 3) float64: conductor eta; dielectric int/ext in [:, 0]
    k: np.ndarray  # (m, 3) float64: conductor k
    perfect_mirror: np.ndarray  # (m,) bool: conductor with material="none"
    alpha: np.ndarray  # (m,) float64: microfacet roughness
    distribution: np.ndarray  # (m,) int32: GGX or BECKMANN

    @property
    def is_delta(self) -> np.ndarray:
        """(m,) bool: the material's BSDF is a Dirac delta (mirror, glass)."""
        return (self.kind == CONDUCTOR) | (self.kind == DIELECTRIC)

    @cached_property
    def kernel_data(self) -> MaterialArrays:
        """The arrays as one :class:`MaterialArrays` for kernels. Converted once and
        cached: a table is not modified after it is built."""
        return MaterialArrays(*(
            np.ascontiguousarray(getattr(self, f), dtype=_MATERIAL_DTYPES.get(f, np.float64))
            for f in MaterialArrays._fields
        ))  # fmt: skip


@dataclass
class LightTable:
    """Non-area lights plus one entry per emissive *shape*; length l.

    Area lights sample their triangles by area through ``tri_cdf`` (global over
    all emissive triangles); ``tri_offset[i]:tri_offset[i]+tri_count[i]`` is the
    slice of ``emissive_tris`` that belongs to area light i.
    """

    kind: np.ndarray  # (l,) int32
    radiance: np.ndarray  # (l, 3) float64: L for area/constant, I for point/spot
    position: np.ndarray  # (l, 3) float64: point/spot position
    to_world: np.ndarray  # (l, 3, 3) float64: spot frame, columns = world x, y, z(axis)
    cos_cutoff: np.ndarray  # (l,) float64
    cutoff: np.ndarray  # (l,) float64 radians
    beam_width: np.ndarray  # (l,) float64 radians
    tri_offset: np.ndarray  # (l,) int64
    tri_count: np.ndarray  # (l,) int64
    emissive_tris: np.ndarray  # (e,) int64: triangle ids of all area emitters, grouped
    tri_area_cdf: np.ndarray  # (e,) float64: per-light normalized area cdf (restarts at 0)
    area: np.ndarray  # (l,) float64: total area of area lights (0 otherwise)
    power: np.ndarray  # (l,) float64: luminance-weighted power used by the light sampler

    @property
    def count(self) -> int:
        return int(self.kind.shape[0])


@dataclass
class CompiledScene:
    """A scene as arrays. Triangles are indexed; shading data are per vertex."""

    name: str
    width: int
    height: int
    max_depth: int
    # camera
    cam_to_world: np.ndarray  # (4, 4) float64
    fov_x: float  # horizontal field of view, radians (fov_axis resolved)
    # geometry
    vertices: np.ndarray  # (V, 3) float64
    indices: np.ndarray  # (F, 3) int32
    normals: np.ndarray  # (V, 3) float64 shading normals (flat shapes: face normal copies)
    uvs: np.ndarray  # (V, 2) float64
    tri_material: np.ndarray  # (F,) int32
    tri_light: np.ndarray  # (F,) int32: area light id or -1
    tri_flat: np.ndarray  # (F,) bool: use the geometric normal for shading
    materials: MaterialTable
    lights: LightTable
    bounds: np.ndarray = field(default_factory=lambda: np.zeros((2, 3)))  # (2, 3)
    warnings: list[str] = field(default_factory=list)

    @property
    def n_triangles(self) -> int:
        return int(self.indices.shape[0])

    @property
    def has_environment(self) -> bool:
        return bool(np.any(self.lights.kind == LIGHT_CONSTANT))

    @cached_property
    def content_hash(self) -> str:
        """A stable hash of everything that affects a render."""
        h = hashlib.sha256()
        h.update(f"{self.width}x{self.height}:{self.max_depth}:{self.fov_x!r}".encode())
        for arr in self._hashed_arrays():
            a = np.ascontiguousarray(arr)
            h.update(str(a.dtype).encode() + str(a.shape).encode())
            h.update(a.data)  # the array's bytes, without a copy
        return h.hexdigest()[:32]

    def _hashed_arrays(self) -> list[np.ndarray]:
        m, li = self.materials, self.lights
        return [
            self.cam_to_world, self.vertices, self.indices, self.normals, self.uvs,
            self.tri_material, self.tri_light, self.tri_flat,
            m.kind, m.twosided, m.reflectance, m.transmittance, m.eta, m.k,
            m.perfect_mirror, m.alpha, m.distribution,
            li.kind, li.radiance, li.position, li.to_world, li.cutoff, li.beam_width,
        ]  # fmt: skip

    def to_arrays(self) -> dict[str, object]:
        """A picklable dict from which :func:`from_arrays` rebuilds the scene."""
        import dataclasses

        return {
            f.name: getattr(self, f.name)
            if f.name not in ("materials", "lights")
            else dataclasses.asdict(getattr(self, f.name))
            for f in dataclasses.fields(self)
        }

    @staticmethod
    def from_arrays(d: dict[str, object]) -> CompiledScene:
        d = dict(d)
        d["materials"] = MaterialTable(**d["materials"])  # type: ignore[arg-type]
        d["lights"] = LightTable(**d["lights"])  # type: ignore[arg-type]
        return CompiledScene(**d)  # type: ignore[arg-type]

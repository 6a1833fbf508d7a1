"""The native mltfarm scene format (JSON, versioned), validated by pydantic.

This is the user-facing description of a scene. ``compile.py`` turns it into flat
numpy arrays (:class:`~.compiled.CompiledScene`) that the renderer consumes.
Semantics follow Mitsuba 3 where they overlap so that the XML importer and the
exporter are lossless for the supported subset:

* ``rectangle`` is [-1,1]^2 in z=0 with normal +z, ``cube`` is [-1,1]^3,
  ``disk`` is the unit disk in z=0 with normal +z, ``sphere`` is the unit sphere
  (all before ``to_world``).
* Area emission is on the front side (the side the shading normal points to) only.
* One-sided materials are black from behind; ``twosided`` mirrors them.
* ``fov`` is in degrees along ``fov_axis`` (default ``x``).
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

SCENE_FORMAT: Literal["mltfarm-scene"] = "mltfarm-scene"
SCENE_VERSION: Literal[1] = 1

# Limits that keep a hostile or mistaken scene from exhausting a worker.
MAX_RESOLUTION = 8192
MAX_PIXELS = 16_777_216
MAX_DEPTH = 64

Vec3 = tuple[float, float, float]
RGB = tuple[float, float, float]
Matrix4 = tuple[
    tuple[float, float, float, float],
    tuple[float, float, float, float],
    tuple[float, float, float, float],
    tuple[float, float, float, float],
]

IDENTITY: Matrix4 = (
    (1.0, 0.0, 0.0, 0.0),
    (0.0, 1.0, 0.0, 0.0),
    (0.0, 0.0, 1.0, 0.0),
    (0.0, 0.0, 0.0, 1.0),
)


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


def _finite(values: tuple[float, ...] | list[float], what: str) -> None:
    if not all(math.isfinite(float(v)) for v in values):
        raise ValueError(f"{what} must be finite, got {values}")


class Camera(_Strict):
    """A pinhole perspective camera (Mitsuba's ``perspective`` sensor)."""

    type: Literal["perspective"] = "perspective"
    to_world: Matrix4 = Field(
        IDENTITY,
        description="Camera-to-world matrix; the camera looks down its local +z with +y up.",
    )
    fov: float = Field(45.0, gt=0.0, lt=180.0, description="Field of view in degrees.")
    fov_axis: Literal["x", "y", "smaller", "larger", "diagonal"] = "x"

    @field_validator("to_world")
    @classmethod
    def _check_matrix(cls, m: Matrix4) -> Matrix4:
        for row in m:
            _finite(row, "camera.to_world")
        return m


class Film(_Strict):
    width: int = Field(256, ge=1, le=MAX_RESOLUTION)
    height: int = Field(256, ge=1, le=MAX_RESOLUTION)

    @model_validator(mode="after")
    def _check_pixels(self) -> Film:
        if self.width * self.height > MAX_PIXELS:
            raise ValueError(f"film {self.width}x{self.height} has more than {MAX_PIXELS} pixels")
        return self


class Diffuse(_Strict):
    type: Literal["diffuse"] = "diffuse"
    reflectance: RGB = (0.5, 0.5, 0.5)
    twosided: bool = False

    @field_validator("reflectance")
    @classmethod
    def _check_albedo(cls, v: RGB) -> RGB:
        if not all(0.0 <= c <= 1.0 for c in v):
            raise ValueError(f"diffuse reflectance must lie in [0,1], got {v}")
        return v


class Conductor(_Strict):
    """A smooth conductor. ``eta``/``k`` of None means a perfect mirror (Mitsuba's
    ``material="none"``), scaled by ``specular_reflectance``."""

    type: Literal["conductor"] = "conductor"
    eta: RGB | None = None
    k: RGB | None = None
    specular_reflectance: RGB = (1.0, 1.0, 1.0)
    twosided: bool = False


class RoughConductor(_Strict):
    type: Literal["roughconductor"] = "roughconductor"
    distribution: Literal["ggx", "beckmann"] = "beckmann"
    alpha: float = Field(0.1, gt=0.0, le=1.0)
    eta: RGB | None = None
    k: RGB | None = None
    specular_reflectance: RGB = (1.0, 1.0, 1.0)
    twosided: bool = False


class Dielectric(_Strict):
    type: Literal["dielectric"] = "dielectric"
    int_ior: float = Field(1.5046, gt=0.0)
    ext_ior: float = Field(1.000277, gt=0.0)
    specular_reflectance: RGB = (1.0, 1.0, 1.0)
    specular_transmittance: RGB = (1.0, 1.0, 1.0)


Material = Annotated[Diffuse | Conductor | RoughConductor | Dielectric, Field(discriminator="type")]

ShapeType = Literal["mesh", "rectangle", "cube", "disk", "sphere", "file"]


class Shape(_Strict):
    """A triangle mesh, a built-in primitive, or a mesh file loaded through trimesh.

    ``type="mesh"`` carries inline ``vertices``/``indices`` (and optionally
    ``normals``/``uvs`` per vertex). ``type="file"`` loads ``filename`` (OBJ, PLY,
    glTF/GLB, STL), relative to the scene file's folder.
    """

    type: ShapeType
    material: str
    to_world: Matrix4 = IDENTITY
    emission: RGB | None = Field(None, description="Radiance of a front-side area emitter.")
    face_normals: bool = Field(
        False, description="Use flat geometric normals even where vertex normals exist."
    )
    flip_normals: bool = False
    filename: str | None = None
    vertices: list[Vec3] | None = None
    indices: list[tuple[int, int, int]] | None = None
    normals: list[Vec3] | None = None
    uvs: list[tuple[float, float]] | None = None
    subdivisions: int = Field(
        64, ge=4, le=2048, description="Tessellation of disk and sphere (segments per 2 pi)."
    )

    @model_validator(mode="after")
    def _check_payload(self) -> Shape:
        if self.type == "mesh":
            if not self.vertices or not self.indices:
                raise ValueError("shape type 'mesh' needs 'vertices' and 'indices'")
            n = len(self.vertices)
            for v in self.vertices:
                _finite(v, "mesh vertex")
            for tri in self.indices:
                if min(tri) < 0 or max(tri) >= n:
                    raise ValueError(f"mesh index {tri} out of range for {n} vertices")
            for name in ("normals", "uvs"):
                arr = getattr(self, name)
                if arr is not None and len(arr) != n:
                    raise ValueError(f"mesh '{name}' has {len(arr)} entries for {n} vertices")
        if self.type == "file" and not self.filename:
            raise ValueError("shape type 'file' needs 'filename'")
        for row in self.to_world:
            _finite(row, "shape.to_world")
        if self.emission is not None and (
            not all(math.isfinite(c) and c >= 0 for c in self.emission)
        ):
            raise ValueError(f"emission must be finite and non-negative, got {self.emission}")
        return self


class PointLight(_Strict):
    type: Literal["point"] = "point"
    position: Vec3
    intensity: RGB = Field(description="Radiant intensity, W/sr per channel.")


class SpotLight(_Strict):
    """Mitsuba 3's ``spot``: shines along its local +z; full intensity inside
    ``beam_width``, falling off linearly in angle to zero at ``cutoff_angle``."""

    type: Literal["spot"] = "spot"
    to_world: Matrix4 = IDENTITY
    intensity: RGB
    cutoff_angle: float = Field(20.0, gt=0.0, le=90.0)
    beam_width: float | None = Field(None, gt=0.0, le=90.0)


class ConstantLight(_Strict):
    type: Literal["constant"] = "constant"
    radiance: RGB


Light = Annotated[PointLight | SpotLight | ConstantLight, Field(discriminator="type")]


class SceneDescription(_Strict):
    """A whole scene: the root of the native JSON format."""

    format: Literal["mltfarm-scene"] = SCENE_FORMAT
    version: Literal[1] = SCENE_VERSION
    name: str = "scene"
    camera: Camera = Camera()
    film: Film = Film()
    max_depth: int = Field(8, ge=1, le=MAX_DEPTH, description="Maximum path length in edges.")
    materials: dict[str, Material]
    shapes: list[Shape]
    lights: list[Light] = []

    @model_validator(mode="after")
    def _check_refs(self) -> SceneDescription:
        for i, s in enumerate(self.shapes):
            if s.material not in self.materials:
                raise ValueError(
                    f"shapes[{i}] refers to unknown material '{s.material}'"
                    f" (known: {sorted(self.materials)})"
                )
        return self

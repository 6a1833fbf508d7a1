"""Compile a :class:`SceneDescription` into a :class:`CompiledScene` of flat arrays."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..frame import LUMINANCE
from . import shapes as prim
from .compiled import (
    BECKMANN,
    CONDUCTOR,
    DIELECTRIC,
    DIFFUSE,
    GGX,
    LIGHT_AREA,
    LIGHT_CONSTANT,
    LIGHT_POINT,
    LIGHT_SPOT,
    ROUGHCONDUCTOR,
    CompiledScene,
    LightTable,
    MaterialTable,
)
from .meshes import load_mesh_file, smooth_vertex_normals
from .model import (
    Conductor,
    ConstantLight,
    Dielectric,
    Diffuse,
    PointLight,
    RoughConductor,
    SceneDescription,
    Shape,
    SpotLight,
)


class SceneError(ValueError):
    """A scene that cannot be rendered; the message says what is wrong."""


def compile_scene(desc: SceneDescription, base_dir: Path | None = None) -> CompiledScene:
    """Turn a validated description into arrays. Mesh files resolve against base_dir."""
    base_dir = base_dir or Path(".")
    mat_names = list(desc.materials)
    materials = _material_table(desc)
    V, F, N, UV, tri_mat, tri_light, tri_flat = [], [], [], [], [], [], []
    area_lights: list[tuple[int, np.ndarray]] = []  # (shape index, radiance)
    nv = 0
    for si, shape in enumerate(desc.shapes):
        v, f, n, uv = _shape_mesh(shape, base_dir, si)
        m4 = np.array(shape.to_world, dtype=np.float64)
        v, n = prim.transform_mesh(m4, v, n)
        if np.linalg.det(m4[:3, :3]) < 0:
            f = f[:, ::-1].copy()  # a mirroring transform would flip the winding
        if shape.flip_normals:
            f = f[:, ::-1].copy()
            n = None if n is None else -n
        flat = shape.face_normals or n is None
        if n is None:
            n = np.zeros_like(v)
        light_id = -1
        if shape.emission is not None and max(shape.emission) > 0:
            light_id = len(area_lights)
            area_lights.append((si, np.array(shape.emission, dtype=np.float64)))
        if nv + v.shape[0] >= 2**31:
            raise SceneError("scene has too many vertices for 32-bit indices")
        if f.size and (int(f.min()) < 0 or int(f.max()) >= v.shape[0]):
            raise SceneError(f"shapes[{si}]: triangle indices out of range for "
                             f"{v.shape[0]} vertices")  # fmt: skip
        V.append(v)
        F.append(f.astype(np.int32, copy=False) + np.int32(nv))  # fits: checked just above
        N.append(n)
        UV.append(uv)
        nt = f.shape[0]
        tri_mat.append(np.full(nt, mat_names.index(shape.material), np.int32))
        tri_light.append(np.full(nt, light_id, np.int32))
        tri_flat.append(np.full(nt, flat, bool))
        nv += v.shape[0]
    if not F:
        raise SceneError("scene has no shapes")
    vertices = np.vstack(V)
    indices = np.vstack(F)
    if not np.all(np.isfinite(vertices)):
        raise SceneError("scene vertices contain NaN or Inf after transformation")
    tri_light_arr = np.concatenate(tri_light)
    lights = _light_table(desc, vertices, indices, tri_light_arr, area_lights)
    return CompiledScene(
        name=desc.name,
        width=desc.film.width,
        height=desc.film.height,
        max_depth=desc.max_depth,
        cam_to_world=np.array(desc.camera.to_world, dtype=np.float64),
        fov_x=_fov_x(desc),
        vertices=vertices,
        indices=indices,
        normals=np.vstack(N),
        uvs=np.vstack(UV),
        tri_material=np.concatenate(tri_mat),
        tri_light=tri_light_arr,
        tri_flat=np.concatenate(tri_flat),
        materials=materials,
        lights=lights,
        bounds=np.stack([vertices.min(axis=0), vertices.max(axis=0)]),
    )


def world_triangles(shape: Shape, base_dir: Path, index: int) -> tuple[np.ndarray, np.ndarray]:
    """One shape's world-space vertices (V, 3) float64 and triangles (F, 3) int32, as
    :func:`compile_scene` builds them (for checks on the geometry before compiling)."""
    v, f, _, _ = _shape_mesh(shape, base_dir, index)
    return prim.transform_mesh(np.array(shape.to_world, dtype=np.float64), v, None)[0], f


def fov_x(desc: SceneDescription) -> float:
    """The horizontal field of view of ``desc``'s camera, in radians."""
    return _fov_x(desc)


def _fov_x(desc: SceneDescription) -> float:
    """Resolve Mitsuba's fov_axis into a horizontal field of view in radians."""
    w, h = desc.film.width, desc.film.height
    t = math.tan(math.radians(desc.camera.fov) / 2)
    axis = desc.camera.fov_axis
    if axis == "smaller":
        axis = "x" if w <= h else "y"
    elif axis == "larger":
        axis = "x" if w >= h else "y"
    if axis == "x":
        tx = t
    elif axis == "y":
        tx = t * w / h
    else:  # diagonal
        tx = t * w / math.hypot(w, h)
    return 2 * math.atan(tx)


def _shape_mesh(
    shape: Shape, base_dir: Path, index: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray]:
    if shape.type == "rectangle":
        return prim.rectangle()
    if shape.type == "cube":
        return prim.cube()
    if shape.type == "disk":
        v, f, _, uv = prim.disk(shape.subdivisions)
        return v, f, None, uv
    if shape.type == "sphere":
        v, f, sn, uv = prim.sphere(shape.subdivisions)
        return v, f, None if shape.face_normals else sn, uv
    if shape.type == "mesh":
        v = np.array(shape.vertices, dtype=np.float64)
        f = np.array(shape.indices, dtype=np.int32)
        uv = np.array(shape.uvs, dtype=np.float64) if shape.uvs else np.zeros((len(v), 2))
        if shape.normals is not None:
            n: np.ndarray | None = np.array(shape.normals, dtype=np.float64)
        else:
            n = None if shape.face_normals else smooth_vertex_normals(v, f)
        return v, f, n, uv
    assert shape.filename is not None
    try:
        return load_mesh_file(base_dir / shape.filename, shape.face_normals)
    except (OSError, ValueError) as e:
        raise SceneError(f"shapes[{index}]: cannot load mesh '{shape.filename}': {e}") from e


def _material_table(desc: SceneDescription) -> MaterialTable:
    m = len(desc.materials)
    kind = np.zeros(m, np.int32)
    twosided = np.zeros(m, bool)
    refl = np.zeros((m, 3))
    trans = np.zeros((m, 3))
    eta = np.ones((m, 3))
    k = np.zeros((m, 3))
    mirror = np.zeros(m, bool)
    alpha = np.zeros(m)
    dist = np.full(m, GGX, np.int32)
    for i, mat in enumerate(desc.materials.values()):
        if isinstance(mat, Diffuse):
            kind[i], refl[i], twosided[i] = DIFFUSE, mat.reflectance, mat.twosided
        elif isinstance(mat, Conductor | RoughConductor):
            kind[i] = CONDUCTOR if isinstance(mat, Conductor) else ROUGHCONDUCTOR
            refl[i], twosided[i] = mat.specular_reflectance, mat.twosided
            mirror[i] = mat.eta is None
            if mat.eta is not None:
                eta[i] = mat.eta
                k[i] = mat.k if mat.k is not None else (0.0, 0.0, 0.0)
            if isinstance(mat, RoughConductor):
                alpha[i] = mat.alpha
                dist[i] = GGX if mat.distribution == "ggx" else BECKMANN
        elif isinstance(mat, Dielectric):
            kind[i], twosided[i] = DIELECTRIC, True
            refl[i], trans[i] = mat.specular_reflectance, mat.specular_transmittance
            eta[i] = mat.int_ior / mat.ext_ior
    return MaterialTable(list(desc.materials), kind, twosided, refl, trans, eta, k, mirror,
                         alpha, dist)  # fmt: skip


def _light_table(
    desc: SceneDescription,
    vertices: np.ndarray,
    indices: np.ndarray,
    tri_light: np.ndarray,
    area_lights: list[tuple[int, np.ndarray]],
) -> LightTable:
    rows: list[dict[str, object]] = []
    e_tris: list[np.ndarray] = []
    e_cdf: list[np.ndarray] = []
    offset = 0
    for li, (shape_index, radiance) in enumerate(area_lights):
        tris = np.nonzero(tri_light == li)[0]
        p = vertices[indices[tris]]
        areas = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
        total = float(areas.sum())
        if total <= 0:
            raise SceneError(f"shapes[{shape_index}] emits light but has zero area")
        rows.append(dict(kind=LIGHT_AREA, radiance=radiance, tri_offset=offset,
                         tri_count=len(tris), area=total,
                         power=float(LUMINANCE @ radiance) * total * math.pi))  # fmt: skip
        e_tris.append(tris)
        e_cdf.append(np.cumsum(areas) / total)
        offset += len(tris)
    extent = vertices.max(axis=0) - vertices.min(axis=0)
    radius = 0.5 * float(np.linalg.norm(extent))
    for light in desc.lights:
        if isinstance(light, PointLight):
            I = np.array(light.intensity, dtype=np.float64)
            rows.append(dict(kind=LIGHT_POINT, radiance=I, position=np.array(light.position),
                             power=4 * math.pi * float(LUMINANCE @ I)))  # fmt: skip
        elif isinstance(light, SpotLight):
            I = np.array(light.intensity, dtype=np.float64)
            m4 = np.array(light.to_world, dtype=np.float64)
            frame = m4[:3, :3] / np.linalg.norm(m4[:3, :3], axis=0, keepdims=True)
            cutoff = math.radians(light.cutoff_angle)
            beam = math.radians(light.beam_width if light.beam_width else light.cutoff_angle * 0.75)
            beam = min(beam, cutoff)
            # The exact solid-angle integral of Mitsuba's profile (1 inside the beam,
            # linear in angle to 0 at the cutoff): 2 pi (1 - (sin c - sin b) / (c - b)).
            if cutoff - beam > 1e-9:
                cone = 2 * math.pi * (1 - (math.sin(cutoff) - math.sin(beam)) / (cutoff - beam))
            else:
                cone = 2 * math.pi * (1 - math.cos(cutoff))
            rows.append(dict(kind=LIGHT_SPOT, radiance=I, position=m4[:3, 3], to_world=frame,
                             cutoff=cutoff, cos_cutoff=math.cos(cutoff), beam_width=beam,
                             power=cone * float(LUMINANCE @ I)))  # fmt: skip
        elif isinstance(light, ConstantLight):
            L = np.array(light.radiance, dtype=np.float64)
            rows.append(dict(kind=LIGHT_CONSTANT, radiance=L,
                             power=4 * math.pi**2 * radius**2 * float(LUMINANCE @ L)))  # fmt: skip
    n = len(rows)

    def col(name: str, shape: tuple[int, ...], dtype: type, default: object = 0) -> np.ndarray:
        out: np.ndarray = np.full((n, *shape), default, dtype=dtype)
        for i, r in enumerate(rows):
            if name in r:
                out[i] = r[name]
        return out

    to_world = col("to_world", (3, 3), np.float64)
    to_world[[i for i, r in enumerate(rows) if "to_world" not in r]] = np.eye(3)
    return LightTable(
        kind=col("kind", (), np.int32),
        radiance=col("radiance", (3,), np.float64),
        position=col("position", (3,), np.float64),
        to_world=to_world,
        cos_cutoff=col("cos_cutoff", (), np.float64, -1.0),
        cutoff=col("cutoff", (), np.float64, math.pi),
        beam_width=col("beam_width", (), np.float64, math.pi),
        tri_offset=col("tri_offset", (), np.int64),
        tri_count=col("tri_count", (), np.int64),
        emissive_tris=np.concatenate(e_tris) if e_tris else np.zeros(0, np.int64),
        tri_area_cdf=np.concatenate(e_cdf) if e_cdf else np.zeros(0),
        area=col("area", (), np.float64),
        power=col("power", (), np.float64),
    )

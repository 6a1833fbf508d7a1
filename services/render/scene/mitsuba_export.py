"""Export a :class:`SceneDescription` as a Mitsuba 3 XML scene (version 3.0.0).

Inline meshes become binary PLY files (float64, with normals/uvs when given) in a
``meshes/`` folder next to the XML; OBJ/PLY file shapes are copied there, other
mesh formats converted to PLY. Importing the result with :mod:`.mitsuba_xml` gives
the same description except that inline meshes become ``file`` shapes, faceted
spheres (``face_normals``) and ellipsoids (non-uniformly scaled spheres, which
Mitsuba's sphere does not support) become PLY meshes, and the scene name is the
XML's stem. Mitsuba has no counterpart for ``subdivisions`` (its disk and sphere are
analytic; the import tessellates them finely). Mirroring transforms keep each
shape's front side in Mitsuba too (``flip_normals`` compensates where Mitsuba 3
would turn a mirrored shape inward; see :func:`.mitsuba_xml.turned_by_mirror`).
"""

from __future__ import annotations

import shutil
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from . import shapes as prim
from .compile import SceneError
from .meshes import load_mesh_file
from .mitsuba_xml import is_similarity, mesh_file_has_normals, mirrors, turned_by_mirror
from .model import (
    Conductor,
    ConstantLight,
    Dielectric,
    Diffuse,
    Material,
    PointLight,
    RoughConductor,
    SceneDescription,
    Shape,
    SpotLight,
)

MESH_DIR = "meshes"
DEFAULT_SPP = 64


def export_mitsuba_xml(
    desc: SceneDescription, out_xml: Path, base_dir: Path, *, sample_count: int = DEFAULT_SPP
) -> None:
    """Write ``out_xml`` and its ``meshes/``. ``base_dir`` resolves ``file`` shapes.

    ``sample_count`` becomes ``<default name="spp">`` (override with ``mitsuba -Dspp=N``).
    """
    out_xml = Path(out_xml)
    out_xml.parent.mkdir(parents=True, exist_ok=True)
    root = ET.Element("scene", version="3.0.0")
    root.append(ET.Comment(f" exported by mltfarm from scene '{desc.name}' "))
    ET.SubElement(root, "default", name="spp", value=str(int(sample_count)))
    integ = ET.SubElement(root, "integrator", type="path")
    _int(integ, "max_depth", desc.max_depth)
    _sensor(root, desc)
    for name, mat in desc.materials.items():
        root.append(_bsdf(mat, name))
    meshes = _MeshWriter(out_xml.parent, Path(base_dir))
    for i, shape in enumerate(desc.shapes):
        root.append(_shape(shape, i, meshes))
    for light in desc.lights:
        root.append(_light(light))
    ET.indent(root)
    ET.ElementTree(root).write(out_xml, encoding="utf-8", xml_declaration=True)


# -- values ---------------------------------------------------------------------------


def _num(x: float) -> str:
    return repr(float(x))  # shortest string that round-trips


def _nums(v: Sequence[float]) -> str:
    return ", ".join(_num(x) for x in v)


def _float(parent: ET.Element, name: str, x: float) -> None:
    ET.SubElement(parent, "float", name=name, value=_num(x))


def _int(parent: ET.Element, name: str, x: int) -> None:
    ET.SubElement(parent, "integer", name=name, value=str(int(x)))


def _bool(parent: ET.Element, name: str, x: bool) -> None:
    ET.SubElement(parent, "boolean", name=name, value="true" if x else "false")


def _str(parent: ET.Element, name: str, x: str) -> None:
    ET.SubElement(parent, "string", name=name, value=x)


def _rgb(parent: ET.Element, name: str, v: Sequence[float]) -> None:
    ET.SubElement(parent, "rgb", name=name, value=_nums(v))


def _matrix(parent: ET.Element, name: str, m: Sequence[Sequence[float]]) -> None:
    t = ET.SubElement(parent, "transform", name=name)
    ET.SubElement(t, "matrix", value=" ".join(_num(x) for row in m for x in row))


# -- elements -------------------------------------------------------------------------


def _sensor(root: ET.Element, desc: SceneDescription) -> None:
    cam = desc.camera
    m = np.array(cam.to_world, dtype=np.float64)
    if np.any(np.abs(m[:3, :3].T @ m[:3, :3] - np.eye(3)) > 1e-3) or np.any(m[3] != (0, 0, 0, 1)):
        raise SceneError(
            "camera.to_world has scale, shear or projection, which Mitsuba's perspective"
            " sensor rejects (only rotation and translation)"
        )
    sensor = ET.SubElement(root, "sensor", type="perspective")
    _float(sensor, "fov", cam.fov)
    _str(sensor, "fov_axis", cam.fov_axis)
    _matrix(sensor, "to_world", cam.to_world)
    sampler = ET.SubElement(sensor, "sampler", type="independent")
    ET.SubElement(sampler, "integer", name="sample_count", value="$spp")
    film = ET.SubElement(sensor, "film", type="hdrfilm")
    _int(film, "width", desc.film.width)
    _int(film, "height", desc.film.height)
    _str(film, "pixel_format", "rgb")
    ET.SubElement(film, "rfilter", type="box")


def _bsdf(mat: Material, name: str | None) -> ET.Element:
    attrs = {} if name is None else {"id": name}
    if not isinstance(mat, Dielectric) and mat.twosided:
        outer = ET.Element("bsdf", {"type": "twosided", **attrs})
        outer.append(_bsdf(mat.model_copy(update={"twosided": False}), None))
        return outer
    el = ET.Element("bsdf", {"type": mat.type, **attrs})
    if isinstance(mat, Diffuse):
        _rgb(el, "reflectance", mat.reflectance)
    elif isinstance(mat, Conductor | RoughConductor):
        if isinstance(mat, RoughConductor):
            _str(el, "distribution", mat.distribution)
            _float(el, "alpha", mat.alpha)
        if mat.eta is None:
            _str(el, "material", "none")
        else:  # the model's missing k means 0 (Mitsuba's would be 1)
            _rgb(el, "eta", mat.eta)
            _rgb(el, "k", mat.k if mat.k is not None else (0.0, 0.0, 0.0))
        _rgb(el, "specular_reflectance", mat.specular_reflectance)
    else:
        _float(el, "int_ior", mat.int_ior)
        _float(el, "ext_ior", mat.ext_ior)
        _rgb(el, "specular_reflectance", mat.specular_reflectance)
        _rgb(el, "specular_transmittance", mat.specular_transmittance)
    return el


def _shape(shape: Shape, index: int, meshes: _MeshWriter) -> ET.Element:
    kind = shape.type
    face_normals = shape.face_normals
    m4 = np.array(shape.to_world, dtype=np.float64)
    if kind == "sphere" and (face_normals or not is_similarity(m4)):
        # Mitsuba's sphere is always smooth and round: write the tessellation
        v, f, sn, uv = prim.sphere(shape.subdivisions)
        el = _ply_shape(meshes.write_mesh(index, v, f, None if face_normals else sn, uv))
    elif kind == "mesh":
        v = np.array(shape.vertices, dtype=np.float64)
        f = np.array(shape.indices, dtype=np.int64)
        n = None if shape.normals is None else np.array(shape.normals, dtype=np.float64)
        uvs = None if shape.uvs is None else np.array(shape.uvs, dtype=np.float64)
        el = _ply_shape(meshes.write_mesh(index, v, f, n, uvs))
    elif kind == "file":
        assert shape.filename is not None
        rel = meshes.copy_file(index, shape.filename)
        el = ET.Element("shape", type=Path(rel).suffix[1:].lower())
        _str(el, "filename", rel)
    else:
        el = ET.Element("shape", type=kind)
        face_normals = face_normals and kind in ("rectangle", "cube")  # flat anyway
    mitsuba_kind = str(el.get("type"))
    if face_normals and mitsuba_kind != "sphere":
        _bool(el, "face_normals", True)
    flip = shape.flip_normals
    if mirrors(m4):  # Mitsuba may turn a mirrored shape inward; ours never does
        filename = el.find("string[@name='filename']")
        has_normals = filename is not None and mesh_file_has_normals(
            meshes.out_dir / str(filename.get("value"))
        )
        flip ^= turned_by_mirror(mitsuba_kind, face_normals, has_normals)
    if flip:
        _bool(el, "flip_normals", True)
    _matrix(el, "to_world", shape.to_world)
    ET.SubElement(el, "ref", id=shape.material)
    if shape.emission is not None:
        emitter = ET.SubElement(el, "emitter", type="area")
        _rgb(emitter, "radiance", shape.emission)
    return el


def _ply_shape(rel: str) -> ET.Element:
    el = ET.Element("shape", type="ply")
    _str(el, "filename", rel)
    return el


def _light(light: PointLight | SpotLight | ConstantLight) -> ET.Element:
    el = ET.Element("emitter", type=light.type)
    if isinstance(light, PointLight):
        ET.SubElement(el, "point", name="position", value=_nums(light.position))
        _rgb(el, "intensity", light.intensity)
    elif isinstance(light, SpotLight):
        _matrix(el, "to_world", light.to_world)
        _rgb(el, "intensity", light.intensity)
        _float(el, "cutoff_angle", light.cutoff_angle)
        if light.beam_width is not None:
            _float(el, "beam_width", light.beam_width)
    else:
        _rgb(el, "radiance", light.radiance)
    return el


# -- mesh files -----------------------------------------------------------------------


class _MeshWriter:
    """Writes and copies mesh files into ``<out>/meshes``; returns XML-relative names."""

    def __init__(self, out_dir: Path, base_dir: Path) -> None:
        self.out_dir = out_dir
        self.base_dir = base_dir
        self.copied: dict[Path, str] = {}

    def _target(self, name: str) -> tuple[Path, str]:
        (self.out_dir / MESH_DIR).mkdir(exist_ok=True)
        return self.out_dir / MESH_DIR / name, f"{MESH_DIR}/{name}"

    def write_mesh(self, index: int, v: np.ndarray, f: np.ndarray,
                   n: np.ndarray | None, uv: np.ndarray | None) -> str:  # fmt: skip
        path, rel = self._target(f"shape_{index:03d}.ply")
        write_ply(path, v, f, n, uv)
        return rel

    def copy_file(self, index: int, filename: str) -> str:
        src = (self.base_dir / filename).resolve()
        if src in self.copied:
            return self.copied[src]
        if not src.is_file():
            raise SceneError(f"shapes[{index}]: mesh file not found: {src}")
        if src.suffix.lower() in (".obj", ".ply"):
            path, rel = self._target(f"shape_{index:03d}_{src.name}")
            if path.resolve() != src:
                shutil.copyfile(src, path)
        else:  # glTF/GLB/STL: Mitsuba reads only OBJ/PLY here
            try:
                v, f, n, uv = load_mesh_file(src, face_normals=False)
            except (OSError, ValueError) as e:
                raise SceneError(f"shapes[{index}]: cannot convert '{filename}': {e}") from e
            path, rel = self._target(f"shape_{index:03d}_{src.stem}.ply")
            write_ply(path, v, f, n, uv)
        self.copied[src] = rel
        return rel


def write_ply(
    path: Path, v: np.ndarray, f: np.ndarray, n: np.ndarray | None = None,
    uv: np.ndarray | None = None,
) -> None:  # fmt: skip
    """A binary little-endian PLY: float64 x y z [nx ny nz] [u v], int32 triangles."""
    names = ["x", "y", "z"]
    cols = [np.asarray(v, dtype=np.float64)]
    if n is not None:
        names += ["nx", "ny", "nz"]
        cols.append(np.asarray(n, dtype=np.float64))
    if uv is not None:
        names += ["u", "v"]
        cols.append(np.asarray(uv, dtype=np.float64))
    verts = np.ascontiguousarray(np.hstack(cols), dtype="<f8")
    faces = np.zeros(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    faces["n"] = 3
    faces["i"] = f
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(verts)}"]
    header += [f"property double {p}" for p in names]
    header += [f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    with open(path, "wb") as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        fh.write(verts.tobytes())
        fh.write(faces.tobytes())

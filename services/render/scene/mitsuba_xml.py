"""Import a Mitsuba 3 XML scene (a documented subset) into a :class:`SceneDescription`.

Supported: a ``perspective`` sensor with ``hdrfilm`` (box filter) and any sampler,
path-style integrators (``max_depth``), shapes ``obj ply rectangle cube disk sphere``
with a nested or referenced BSDF and a nested ``area`` emitter, the BSDFs of
:mod:`.mitsuba_bsdf`, emitters ``point spot constant``, and ``<default>``/``$name``
parameters. Every default is Mitsuba 3's (checked against Mitsuba 3.9.1 by
tests/test_mitsuba_defaults.py). Anything else raises :class:`~.compile.SceneError`
naming the file, line, element and what is supported; what is accepted but not
reproduced exactly (the gaussian filter, clip planes, max_depth beyond 64) comes with a
warning. docs/mitsuba-import.md lists both, with their measured effects.

Module layout: :mod:`.mitsuba_parse` (tree, values, transforms), :mod:`.mitsuba_bsdf`,
:mod:`.mitsuba_sensor`, :mod:`.mitsuba_clip`, and this module (scene, shapes, emitters).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .mitsuba_bsdf import Bsdfs
from .mitsuba_clip import clipped_shapes
from .mitsuba_parse import Context, Node, Props, build, check_attributes, parse_file, substitute
from .mitsuba_sensor import matrix4, parse_integrator, parse_sensor
from .model import (
    MAX_DEPTH,
    ConstantLight,
    Diffuse,
    Light,
    PointLight,
    SceneDescription,
    Shape,
    SpotLight,
)

SHAPE_TYPES = ("obj", "ply", "rectangle", "cube", "disk", "sphere")
EMITTER_TYPES = ("point", "spot", "constant")
SCENE_ELEMENTS = ("default", "bsdf", "shape", "emitter", "sensor", "integrator")
# Mitsuba 3 gives a shape without a BSDF a diffuse one of reflectance 0.5, or of
# reflectance 0 if the shape is an emitter (a lamp reflects nothing).
DEFAULT_MATERIAL = "default_diffuse"
DEFAULT_EMITTER_MATERIAL = "default_emitter_diffuse"
_DEFAULT_BSDFS = {
    DEFAULT_MATERIAL: Diffuse(),
    DEFAULT_EMITTER_MATERIAL: Diffuse(reflectance=(0.0, 0.0, 0.0)),
}

# Mitsuba accepts face_normals only on mesh shapes (the disk and sphere are analytic).
_SHAPE_PARAMS = {
    "obj": ("to_world", "flip_normals", "face_normals", "filename", "flip_tex_coords"),
    "ply": ("to_world", "flip_normals", "face_normals", "filename"),
    "rectangle": ("to_world", "flip_normals", "face_normals"),
    "cube": ("to_world", "flip_normals", "face_normals"),
    "disk": ("to_world", "flip_normals"),
    "sphere": ("to_world", "flip_normals", "center", "radius"),
}
_EMITTER_PARAMS = {
    "point": ("position", "to_world", "intensity", "sampling_weight"),
    "spot": ("to_world", "intensity", "cutoff_angle", "beam_width", "sampling_weight"),
    "constant": ("radiance", "sampling_weight"),
}
_ONE = (1.0, 1.0, 1.0)
# Mitsuba's disk and sphere are analytic; ours are tessellated finely enough that the
# area and radius errors stay below 2e-4 (shapes.py: disk 1e-4 of its area, sphere
# 3e-4 of its radius). At 64 segments a point-lit sphere came out 0.19 % dark.
SUBDIVISIONS = {"disk": 256, "sphere": 128}


@dataclass
class MitsubaImport:
    """An imported scene plus what did not map exactly."""

    description: SceneDescription
    warnings: list[str] = field(default_factory=list)
    sample_count: int | None = None  # the sampler's sample_count: an spp hint
    shape_lines: list[int] = field(default_factory=list)  # XML line of each shape


def load_mitsuba_xml(
    path: Path, params: dict[str, str] | None = None
) -> tuple[SceneDescription, list[str]]:
    """Import ``path``; ``params`` override its ``<default>`` values.

    Returns the description (mesh filenames stay relative to the XML's folder) and
    the warnings. Raises SceneError for anything outside the supported subset.
    """
    imp = import_mitsuba_xml(path, params)
    return imp.description, imp.warnings


def import_mitsuba_xml(path: Path, params: dict[str, str] | None = None) -> MitsubaImport:
    """Like :func:`load_mitsuba_xml`, also returning the spp hint and shape lines."""
    return _Importer(Path(path), params).run()


def is_similarity(m: np.ndarray) -> bool:
    """Whether the linear part of a (4, 4) transform is a uniform scale times a rotation
    or reflection (Mitsuba's test on the sphere: 1e-6 relative)."""
    a = m[:3, :3]
    g = a.T @ a
    return bool(np.all(np.abs(g - np.eye(3) * np.trace(g) / 3) <= 1e-6 * np.trace(g)))


def mirrors(m: np.ndarray) -> bool:
    return bool(np.linalg.det(m[:3, :3]) < 0)


def mesh_file_has_normals(path: Path) -> bool:
    """Whether an OBJ or PLY file carries vertex normals."""
    with open(path, "rb") as f:
        if path.suffix.lower() == ".ply":
            for line in f:
                if line.strip() == b"end_header":
                    return False
                if line.startswith(b"property") and line.split()[-1] == b"nx":
                    return True
            return False
        return any(line.startswith(b"vn ") for line in f)


def turned_by_mirror(kind: str, face_normals: bool, has_normals: bool) -> bool:
    """Whether a mirroring to_world turns a Mitsuba shape's front side inward.

    Mitsuba 3 (3.9.1, measured) takes a mesh's front from its face normals, computed
    from the transformed (mirrored) vertices, unless the file gives vertex normals
    (which it transforms like normals, without turning); its sphere turns inside out;
    its rectangle, disk and cube keep their side. Ours (compile.py) never turns.
    ``kind`` is the Mitsuba shape type; ``has_normals``: the mesh file has normals.
    """
    if kind == "sphere":
        return True
    return kind in ("obj", "ply") and (face_normals or not has_normals)


class _Importer:
    def __init__(self, path: Path, params: dict[str, str] | None) -> None:
        self.path = path
        self.params = params
        self.ctx = Context(path)
        self.bsdfs = Bsdfs(self.ctx)
        self.shapes: list[Shape] = []
        self.shape_lines: list[int] = []
        self.shape_nodes: list[Node] = []
        self.lights: list[Light] = []

    def run(self) -> MitsubaImport:
        ctx = self.ctx
        root = parse_file(self.path, ctx)
        self._check_root(root)
        substitute(root, ctx, self.params)
        for child in root.children:
            if child.tag == "bsdf":
                self.bsdfs.register(child)
        self.bsdfs.build_all()  # document order; references may point forward
        sensor = None
        max_depth: int | None = None
        for child in root.children:
            if child.tag in ("default", "bsdf"):
                continue
            if child.tag == "shape":
                self._shape(child)
            elif child.tag == "emitter":
                self.lights.append(self._emitter(child))
            elif child.tag == "sensor" and sensor is None:
                sensor = parse_sensor(ctx, child)
            elif child.tag == "sensor":
                ctx.warn(child, "is ignored: only the first sensor is rendered")
            elif child.tag == "integrator" and max_depth is None:
                max_depth = parse_integrator(ctx, child)
            elif child.tag == "integrator":
                raise ctx.error(child, "is a second integrator (only one is supported)")
            else:
                raise ctx.error(
                    child,
                    "is not supported in <scene> (supported elements:"
                    f" {', '.join(SCENE_ELEMENTS)})",
                )
        if sensor is None:
            raise ctx.error(
                root,
                'has no <sensor type="perspective">; mltfarm needs an explicit camera'
                " (Mitsuba would place a default one)",
            )
        if max_depth is None:
            ctx.warn(
                root,
                "has no <integrator> (Mitsuba 3 refuses to render it): using a path"
                f" integrator's default max_depth=-1 (infinite), clamped to {MAX_DEPTH}",
            )
            max_depth = MAX_DEPTH
        desc = build(
            ctx, root, SceneDescription, name=self.path.stem, camera=sensor.camera,
            film=sensor.film, max_depth=max_depth, materials=self.bsdfs.materials,
            shapes=self.shapes, lights=self.lights,
        )  # fmt: skip
        near, far = sensor.clip
        for i, what in clipped_shapes(desc, self.path.parent, near, far, sensor.clip_given):
            ctx.warn(self.shape_nodes[i], f"{what}: Mitsuba 3 hides that part from camera"
                     " rays, mltfarm does not clip them, so the images differ there")  # fmt: skip
        return MitsubaImport(desc, ctx.warnings, sensor.sample_count, self.shape_lines)

    def _check_root(self, root: Node) -> None:
        if root.tag != "scene":
            raise self.ctx.error(root, "is not supported as the root element (expected <scene>)")
        check_attributes(self.ctx, root, required=("version",))
        version = root.attrib["version"]
        try:
            major = int(version.split(".")[0])
        except ValueError:
            raise self.ctx.error(root, f'has an invalid version="{version}"') from None
        if major < 2:
            raise self.ctx.error(
                root,
                f"uses Mitsuba {version} syntax, which is not supported (upgrade the scene"
                ' to version="3.0.0")',
            )

    # -- shapes ------------------------------------------------------------------------

    def _shape(self, node: Node) -> None:
        ctx = self.ctx
        kind = node.attrib.get("type")
        if kind not in _SHAPE_PARAMS:
            raise ctx.error(
                node, f"is not supported (supported shape types: {', '.join(SHAPE_TYPES)})"
            )
        props = Props(ctx, node, _SHAPE_PARAMS[kind], nested=("bsdf", "ref", "emitter"))
        m = props.transform("to_world")
        m = np.eye(4) if m is None else m
        fields: dict[str, object] = {"type": kind}
        if kind == "sphere":  # Mitsuba: to_world @ translate(center) @ scale(radius)
            radius = props.float("radius", 1.0)
            if radius <= 0:
                raise ctx.error(props.where("radius"), f"must be positive, got {radius}")
            local = np.diag([radius, radius, radius, 1.0])
            local[:3, 3] = props.vec3("center", (0.0, 0.0, 0.0))
            m = m @ local
            if not is_similarity(m):
                raise ctx.error(
                    props.where("to_world"),
                    "scales a sphere non-uniformly, which Mitsuba 3 does not support (it"
                    " warns and renders a sphere of the first axis' radius); use a uniform"
                    " scale, or a mesh for an ellipsoid",
                )
        if kind in ("obj", "ply"):
            fields["type"] = "file"
            fields["filename"] = self._mesh_filename(props, kind)
            props.bool("flip_tex_coords", True)  # UVs are unused (no textures)
        if kind in SUBDIVISIONS:
            fields["subdivisions"] = SUBDIVISIONS[kind]
        if "face_normals" in _SHAPE_PARAMS[kind]:
            fields["face_normals"] = props.bool("face_normals", False)
        bsdfs = [c for c in props.nested if c.tag in ("bsdf", "ref")]
        emitters = [c for c in props.nested if c.tag == "emitter"]
        if len(bsdfs) > 1:
            raise ctx.error(bsdfs[1], "is a second BSDF of this shape (only one is allowed)")
        if len(emitters) > 1:
            raise ctx.error(emitters[1], "is a second emitter of this shape (only one is allowed)")
        bsdf = bsdfs[0] if bsdfs else None
        fields["material"] = self._shape_material(node, bsdf, emitter=bool(emitters))
        if emitters:
            fields["emission"] = self._area(emitters[0])
        flip = props.bool("flip_normals", False)
        if mirrors(m) and turned_by_mirror(kind, bool(fields.get("face_normals")),
                                           self._has_normals(fields)):  # fmt: skip
            flip = not flip
            ctx.warn(node, "has a mirroring to_world (negative determinant), which turns its"
                     " front side inward in Mitsuba 3 (the normals come from the mirrored"
                     " faces); mltfarm does the same")  # fmt: skip
        self.shapes.append(
            build(ctx, node, Shape, to_world=matrix4(m), flip_normals=flip, **fields)
        )
        self.shape_lines.append(node.line)
        self.shape_nodes.append(node)

    def _has_normals(self, fields: dict[str, object]) -> bool:
        name = fields.get("filename")
        return name is not None and mesh_file_has_normals(self.path.parent / str(name))

    def _mesh_filename(self, props: Props, kind: str) -> str:
        if not props.has("filename"):
            raise self.ctx.error(props.node, 'needs <string name="filename" value="..."/>')
        filename = props.string("filename", "")
        where = props.where("filename")
        if Path(filename).suffix.lower() != f".{kind}":
            raise self.ctx.error(
                where,
                f'names "{filename}", which is not a .{kind} file (shape type "{kind}"'
                " reads only that format)",
            )
        if not (self.path.parent / filename).is_file():
            raise self.ctx.error(
                where, f'names a missing mesh file "{filename}" (looked in {self.path.parent})'
            )
        return filename

    def _shape_material(self, shape: Node, bsdf: Node | None, emitter: bool) -> str:
        mats = self.bsdfs.materials
        if bsdf is None:
            default = DEFAULT_EMITTER_MATERIAL if emitter else DEFAULT_MATERIAL
            if mats.setdefault(default, _DEFAULT_BSDFS[default]) != _DEFAULT_BSDFS[default]:
                raise self.ctx.error(
                    shape,
                    f"has no BSDF, but the id '{default}' reserved for the default"
                    " diffuse BSDF is taken",
                )
            return default
        if bsdf.tag == "ref":
            self.bsdfs.ref(bsdf)
            return bsdf.attrib["id"]
        name = bsdf.attrib.get("id")
        if name is not None and self.bsdfs.taken(name):
            raise self.ctx.error(bsdf, f"reuses id '{name}'")
        if name is None:
            base = f"{shape.attrib.get('id', f'shape{len(self.shapes)}')}_bsdf"
            name, i = base, 1
            while self.bsdfs.taken(name):
                name, i = f"{base}{i}", i + 1
        mats[name] = self.bsdfs.parse(bsdf)
        return name

    # -- emitters ----------------------------------------------------------------------

    def _area(self, node: Node) -> tuple[float, float, float]:
        if node.attrib.get("type") != "area":
            raise self.ctx.error(node, 'is not supported inside a <shape> (only type="area")')
        props = Props(self.ctx, node, ("radiance", "sampling_weight"))
        props.ignore("sampling_weight", "a sampling strategy, no effect on the image")
        return props.rgb("radiance", _ONE)

    def _emitter(self, node: Node) -> Light:
        ctx = self.ctx
        kind = node.attrib.get("type", "")
        if kind == "area":
            raise ctx.error(node, "must be nested inside the <shape> it makes emissive")
        if kind not in _EMITTER_PARAMS:
            raise ctx.error(
                node,
                f"is not supported (supported emitter types: {', '.join(EMITTER_TYPES)},"
                " and area inside a shape)",
            )
        props = Props(ctx, node, _EMITTER_PARAMS[kind])
        props.ignore("sampling_weight", "a sampling strategy, no effect on the image")
        if kind == "constant":
            return build(ctx, node, ConstantLight, radiance=props.rgb("radiance", _ONE))
        m = props.transform("to_world")
        intensity = props.rgb("intensity", _ONE)
        if kind == "point":
            if m is not None and props.has("position"):
                raise ctx.error(node, "cannot have both 'position' and 'to_world'")
            pos = props.vec3("position", (0.0, 0.0, 0.0)) if m is None else tuple(m[:3, 3])
            return build(ctx, node, PointLight, position=pos, intensity=intensity)
        cutoff = props.float("cutoff_angle", 20.0)
        beam = props.float("beam_width", 0.0) if props.has("beam_width") else None
        return build(
            ctx, node, SpotLight, to_world=matrix4(np.eye(4) if m is None else m),
            intensity=intensity, cutoff_angle=cutoff, beam_width=beam,
        )  # fmt: skip

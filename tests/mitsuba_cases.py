"""The scenes of the Mitsuba default audit (issue 19), one per default.

Each scene leaves one default unset; its flips put a plausible wrong value in
explicitly (mltfarm renders the flipped XML, Mitsuba the original). The scenes are
built to have almost no Monte Carlo noise, so that small renders are decisive:

* direct light from point lights wherever the default does not involve an area
  light (no light-sampling noise);
* no geometric edge inside the view, or only the image's centre column, which is a
  pixel boundary (no pixel-coverage noise): the default sensor sits at z = 2.5 with
  a 40 degree horizontal fov, so the view spans |x| < 0.91, |y| < 0.68 at z = 0, and
  a quad over x in [-2, 0] covers exactly the left half of the image.
"""

from __future__ import annotations

from mitsuba_audit import FILM, Case, depth, sensor


def point(x: float, y: float, z: float, intensity: float = 2.0) -> str:
    return (f'<emitter type="point"><point name="position" value="{x}, {y}, {z}"/>'
            f'<rgb name="intensity" value="{intensity}"/></emitter>')  # fmt: skip


def tf(*ops: str) -> str:
    return f'<transform name="to_world">{"".join(ops)}</transform>'


def diffuse(r: float, twosided: bool = False) -> str:
    b = f'<bsdf type="diffuse"><rgb name="reflectance" value="{r}"/></bsdf>'
    return f'<bsdf type="twosided">{b}</bsdf>' if twosided else b


def area(radiance: float) -> str:
    return f'<emitter type="area"><rgb name="radiance" value="{radiance}"/></emitter>'


FLIP = '<boolean name="flip_normals" value="true"/>'
FACE = '<boolean name="face_normals" value="true"/>'
BACK = '<rotate y="1" angle="180"/>'  # turns a quad at the origin to face -z
LEFT, RIGHT = '<translate x="-1"/>', '<translate x="1"/>'
MIRROR = '<scale x="-1"/>'
# Mitsuba 0.6's conductor default (material="Cu") as RGB eta/k.
CU = '<rgb name="eta" value="0.2, 0.92, 1.1"/><rgb name="k" value="3.9, 2.45, 2.14"/>'
LIGHT = point(0.3, 0.4, 1.5)


def split(left: str, right: str, kind: str = "rectangle", extra: str = LIGHT) -> str:
    """A quad over the left half of the view and one over the right half; ``left`` and
    ``right`` go inside the shapes (the right one is turned away unless it says so)."""
    return (f'<shape type="{kind}">{left}</shape>\n<shape type="{kind}">{right}</shape>\n'
            f"{extra}")  # fmt: skip


# The scene: a 3x3 diffuse plane under a 1.2 m lamp facing down, 1 m above
# it; the camera looks straight down from just under the lamp and sees only the plane.
_LAMP_OVER_PLANE = (
    '<shape type="rectangle">' + tf('<scale value="1.5"/>', '<rotate x="1" angle="-90"/>')
    + diffuse(0.5) + "</shape>\n"
    '<shape type="rectangle">' + tf('<scale value="0.6"/>', '<rotate x="1" angle="90"/>',
                                    '<translate y="1"/>') + "<!--lamp-->" + area(2.0)
    + "</shape>"
)  # fmt: skip
_MIRROR = tf('<scale value="2"/>', '<rotate x="1" angle="-45"/>')  # faces (0, 1, 1)/sqrt 2
_CEILING = ('<shape type="rectangle">' + tf('<scale value="4"/>', '<rotate x="1" angle="90"/>',
            '<translate y="2"/>') + diffuse(0.5) + "</shape>")  # fmt: skip
_ICO = '<shape type="{kind}"><string name="filename" value="ico.{kind}"/></shape>\n'
# A square tube of perfect mirrors from the camera to a lamp 8 m away: every camera
# ray reaches the lamp, after up to 10 reflections (11 edges) in the image corners.
_WALL = '<shape type="rectangle">{tf}<bsdf type="conductor"/></shape>\n'


def _corridor() -> str:
    walls = []
    for axis, sign in (("x", -1), ("x", 1), ("y", -1), ("y", 1)):
        # rotate the quad's +z normal to face into the tube from the wall at axis = sign/2
        turn = (f'<rotate y="1" angle="{-90 * sign}"/>' if axis == "x"
                else f'<rotate x="1" angle="{90 * sign}"/>')  # fmt: skip
        size = '<scale x="4.25" y="0.5"/>' if axis == "x" else '<scale x="0.5" y="4.25"/>'
        move = f'<translate {axis}="{0.5 * sign}" z="-3.75"/>'
        walls.append(_WALL.format(tf=tf(size, turn, move)))
    lamp = tf('<scale value="0.5"/>', '<translate z="-8"/>')
    return "".join(walls) + f'<shape type="rectangle">{lamp}{area(1.0)}</shape>'


CASES = [
    # a shape without <bsdf>: one-sided diffuse 0.5 (the right quad shows its black back)
    Case(
        "shape_bsdf",
        split(tf(LEFT) + "<!--a-->", tf(BACK, RIGHT) + "<!--b-->"),
        flips={
            "reflectance 0 (the emitter rule)": ("<!--a-->", diffuse(0.0)),
            "two-sided": ("<!--b-->", diffuse(0.5, twosided=True)),
        },
    ),
    # an emitter without <bsdf> reflects nothing: a dim lamp under a point light
    Case(
        "emitter_bsdf",
        '<shape type="rectangle">'
        + tf('<scale value="2"/>')
        + "<!--lamp-->"
        + area(0.05)
        + "</shape>\n"
        + LIGHT,
        flips={"reflectance 0.5 (the old import)": ("<!--lamp-->", diffuse(0.5))},
    ),
    # the lamp over a plane, all bounces up to 16 edges
    Case(
        "lamp_over_plane",
        _LAMP_OVER_PLANE,
        integrator=depth(16),
        sensor=sensor(
            fov='<float name="fov" value="40"/>',
            origin="0, 0.9, 0",
            target="0, 0, 0",
            up="0, 0, -1",
        ),
        flips={"reflectance 0.5 (the old import)": ("<!--lamp-->", diffuse(0.5))},
        spp=(8, 16),
        seeds=8,
    ),
    # dielectric: Mitsuba's named media bk7 inside, air outside; a slab before a lamp
    Case(
        "dielectric",
        '<shape type="cube">'
        + tf('<scale x="2" y="2" z="0.05"/>')
        + '<bsdf type="dielectric"><!--ior--></bsdf></shape>\n<shape type="rectangle">'
        + tf('<scale value="3"/>', '<translate z="-1"/>')
        + area(1.0)
        + "</shape>\n"
        '<shape type="rectangle">'
        + tf('<scale value="4"/>', BACK, '<translate z="3"/>')
        + area(0.6)
        + "</shape>",
        integrator=depth(16),
        flips={"int_ior 1.333": ("<!--ior-->", '<float name="int_ior" value="1.333"/>')},
        spp=(8, 4),
        seeds=6,
    ),
    # conductor: material "none", a perfect mirror, showing a lit ceiling
    Case(
        "conductor",
        '<shape type="rectangle">' + _MIRROR + '<bsdf type="conductor">'
        "<!--m--></bsdf></shape>\n" + _CEILING + "\n" + point(0.0, 1.0, 1.0),
        integrator=depth(3),
        flips={'material "Cu" (Mitsuba 0.6)': ("<!--m-->", CU)},
    ),
    # roughconductor: beckmann, alpha 0.1, a mirror; the point light's highlight
    Case(
        "roughconductor",
        '<shape type="rectangle">' + _MIRROR + '<bsdf type="roughconductor">'
        "<!--m--></bsdf></shape>\n" + point(0.0, 5.0, 0.0, 20.0),
        flips={
            "alpha 0.2": ("<!--m-->", '<float name="alpha" value="0.2"/>'),
            "ggx": ("<!--m-->", '<string name="distribution" value="ggx"/>'),
        },
        spp=(4, 2),
        seeds=8,
    ),
    # twosided: the wrapped diffuse reflects on both sides (the right quad shows its back)
    Case(
        "twosided",
        split(tf(LEFT) + diffuse(0.5), tf(BACK, RIGHT) + diffuse(0.5, twosided=True)),
        flips={"twosided ignored": (diffuse(0.5, twosided=True), diffuse(0.5))},
    ),
    # rectangle: [-1, 1]^2 facing +z; flip_normals turns the (turned) right quad back
    Case(
        "rectangle",
        split(tf(LEFT) + "<!--a-->", tf(BACK, RIGHT) + FLIP),
        flips={"facing -z": (tf(LEFT), tf(BACK, LEFT)), "flip_normals ignored": (FLIP, "")},
    ),
    # disk: faces +z (radius 1.5 to fill the view)
    Case(
        "disk",
        '<shape type="disk">' + tf('<scale value="1.5"/>', "<!--a-->") + "</shape>\n" + LIGHT,
        flips={"facing -z": ("<!--a-->", BACK)},
    ),
    # sphere: unit radius at the origin, normals outward; filling the view
    Case(
        "sphere",
        '<shape type="sphere"><!--a--></shape>\n' + point(0.3, 0.4, 1.8),
        sensor=sensor(fov='<float name="fov" value="30"/>'),
        flips={"normals inward": ("<!--a-->", FLIP)},
    ),
    # sphere flip_normals: the inside is the front; seen from its centre
    Case(
        "sphere_inside",
        '<shape type="sphere">' + FLIP + "</shape>\n" + point(0.2, 0.3, 0.1),
        sensor=sensor(fov='<float name="fov" value="60"/>', origin="0, 0, 0", target="0, 0, -1"),
        flips={"flip_normals ignored": (FLIP, "")},
    ),
    # obj / ply without normals: smooth vertex normals unless face_normals
    Case(
        "obj_normals",
        _ICO.format(kind="obj") + point(0.6, 0.8, 2.0, 3.0),
        meshes=("ico.obj",),
        sensor=sensor(fov='<float name="fov" value="20"/>'),
        flips={"face normals": ('value="ico.obj"/>', 'value="ico.obj"/>' + FACE)},
    ),
    Case(
        "ply_normals",
        _ICO.format(kind="ply") + point(0.6, 0.8, 2.0, 3.0),
        meshes=("ico.ply",),
        sensor=sensor(fov='<float name="fov" value="20"/>'),
        flips={"face normals": ('value="ico.ply"/>', 'value="ico.ply"/>' + FACE)},
    ),
    # mirroring to_world: Mitsuba turns a mesh without normals inward (the turned left
    # quad faces the camera again) and a sphere inside out; keeps a mesh with normals
    Case(
        "mirrored_mesh",
        split(
            '<string name="filename" value="quad.ply"/>' + tf(MIRROR, BACK, LEFT) + "<!--a-->",
            tf(RIGHT),
            kind="ply",
        ).replace('<shape type="ply">' + tf(RIGHT), '<shape type="rectangle">' + tf(RIGHT)),
        meshes=("quad.ply",),
        flips={"front kept": ("<!--a-->", FLIP)},
    ),
    Case(
        "mirrored_sphere",
        '<shape type="sphere">' + tf(MIRROR) + "<!--a--></shape>\n" + point(0.2, 0.3, 0.1),
        sensor=sensor(fov='<float name="fov" value="60"/>', origin="0, 0, 0", target="0, 0, -1"),
        flips={"front kept": ("<!--a-->", FLIP)},
    ),
    Case(
        "mirrored_normals",
        '<shape type="ply"><string name="filename" value="ico_n.ply"/>'
        + tf(MIRROR)
        + "<!--a--></shape>\n"
        + point(0.6, 0.8, 2.0, 3.0),
        meshes=("ico_n.ply",),
        sensor=sensor(fov='<float name="fov" value="20"/>'),
        flips={"turned inward": ("<!--a-->", FLIP)},
    ),
    # area lights emit on the front only: the right lamp shows its back
    Case(
        "area_light",
        split(tf(LEFT) + area(1.0), tf(BACK, RIGHT) + area(1.0), extra=""),
        flips={"emits on both sides": (tf(BACK, RIGHT), tf(BACK, RIGHT) + FLIP)},
    ),
    # fov is along x unless fov_axis says otherwise; a 2:1 film over a lit plane
    Case(
        "fov_axis",
        '<shape type="rectangle">' + tf('<scale value="4"/>') + "</shape>\n" + point(0.3, 0.2, 0.6),
        sensor=sensor(w=192, h=96, fov='<float name="fov" value="50"/>'),
        flips={"fov_axis y": ('value="50"/>', 'value="50"/><string name="fov_axis" value="y"/>')},
    ),
    # no fov: Mitsuba's 50 mm focal length on a 36x24 mm film is a diagonal fov
    Case(
        "focal_length",
        '<shape type="rectangle">' + tf('<scale value="4"/>') + "</shape>\n" + point(0.3, 0.2, 0.6),
        sensor=sensor(w=192, h=96, fov=""),
        flips={
            "fov 39.6 along x": (
                '<sensor type="perspective">',
                '<sensor type="perspective"><float name="fov" value="39.6"/>',
            )
        },
    ),
    # path without max_depth: -1, infinite (we clamp to 64); a mirror corridor
    Case(
        "max_depth",
        _corridor(),
        integrator='<integrator type="path"/>',
        sensor=sensor(fov='<float name="fov" value="60"/>', origin="0, 0, 0", target="0, 0, -1"),
        flips={"max_depth 8 (the native default)": ('<integrator type="path"/>', depth(8))},
        spp=(16, 4),
        seeds=12,
    ),
    # no <rfilter>: Mitsuba's gaussian, our box; the split quads' edge is blurred
    Case(
        "rfilter",
        split(tf(LEFT), tf(BACK, RIGHT)),
        sensor=sensor(film=FILM.format(w=128, h=96, rfilter="")),
    ),
]

FAMILY = len(CASES) + sum(len(c.flips) for c in CASES)  # comparisons, for the Sidak level

"""Mitsuba 3 ``<sensor>``, ``<film>``, ``<sampler>`` and ``<integrator>`` elements
(part of :mod:`.mitsuba_xml`).

Only a ``perspective`` sensor with an ``hdrfilm`` is supported; the reconstruction
filter is always box (others, Mitsuba's default gaussian included, fall back with a
warning: the image mean agrees within 0.15 %, edge pixels do not). The sampler only yields a
sample-count hint. Integrators that converge to the path-traced image are accepted
and contribute ``max_depth`` (Mitsuba's -1 = infinite is clamped to ``MAX_DEPTH``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .mitsuba_clip import FAR_CLIP, NEAR_CLIP
from .mitsuba_parse import Context, Node, Props, build
from .model import MAX_DEPTH, Camera, Film

INTEGRATOR_TYPES = ("path", "volpath", "volpathmis", "prb", "prb_basic", "prbvolpath",
                    "bdpt", "ptracer", "pssmlt", "mlt")  # fmt: skip
FOV_AXES = ("x", "y", "smaller", "larger", "diagonal")
_SENSOR_PARAMS = ("fov", "fov_axis", "focal_length", "to_world", "near_clip", "far_clip",
                  "principal_point_offset_x", "principal_point_offset_y",
                  "shutter_open", "shutter_close")  # fmt: skip
_FILM_PARAMS = ("width", "height", "pixel_format", "component_format", "file_format",
                "sample_border", "crop_offset_x", "crop_offset_y", "crop_width",
                "crop_height")  # fmt: skip
_GAUSSIAN = ("the image mean is the same, but edges are sharper than in Mitsuba's render"
             " (docs/mitsuba-import.md)")  # fmt: skip
_INTEGRATOR_PARAMS = ("max_depth", "rr_depth", "hide_emitters", "samples_per_pass", "timeout")


def matrix4(m: np.ndarray) -> tuple:
    """A (4, 4) array as the model's nested tuple."""
    return tuple(tuple(float(x) for x in row) for row in m)


@dataclass
class SensorResult:
    camera: Camera
    film: Film
    sample_count: int | None
    clip: tuple[float, float] = (NEAR_CLIP, FAR_CLIP)  # Mitsuba's near_clip, far_clip
    clip_given: bool = False  # set in the XML (not Mitsuba's defaults)


def parse_sensor(ctx: Context, node: Node) -> SensorResult:
    if node.attrib.get("type") != "perspective":
        raise ctx.error(node, "is not supported (supported sensor types: perspective)")
    props = Props(ctx, node, _SENSOR_PARAMS, nested=("film", "sampler"))
    near, far = props.float("near_clip", NEAR_CLIP), props.float("far_clip", FAR_CLIP)
    if not 0 < near < far:
        raise ctx.error(props.where("near_clip"), f"needs 0 < near_clip < far_clip, got"
                        f" {near:g} and {far:g}")  # fmt: skip
    for name in ("shutter_open", "shutter_close"):
        props.ignore(name, "the scene has no motion")
    for name in ("principal_point_offset_x", "principal_point_offset_y"):
        if props.float(name, 0.0) != 0.0:
            raise ctx.error(
                props.where(name), "must be 0 (off-center projections are not supported)"
            )
    m = props.transform("to_world")
    m = np.eye(4) if m is None else m
    a = m[:3, :3]
    if np.any(np.abs(a.T @ a - np.eye(3)) > 1e-3) or np.any(m[3] != (0, 0, 0, 1)):
        raise ctx.error(
            props.where("to_world"),
            "has scale, shear or projection; Mitsuba's perspective camera only allows"
            " rotation and translation",
        )
    fov, axis = _fov(ctx, props)
    films = [c for c in props.nested if c.tag == "film"]
    samplers = [c for c in props.nested if c.tag == "sampler"]
    if len(films) > 1 or len(samplers) > 1:
        raise ctx.error((films[1:] + samplers[1:])[0], "appears twice in the sensor")
    if films:
        film = parse_film(ctx, films[0])
    else:
        ctx.warn(node, "has no <film>: using Mitsuba's default 768x576 with a box filter"
                 f" (Mitsuba's default filter is gaussian; {_GAUSSIAN})")  # fmt: skip
        film = Film(width=768, height=576)
    sample_count = None
    if samplers:  # any sampler type: only the count matters to mltfarm
        sample_count = Props(ctx, samplers[0], None).int("sample_count", 4)
    camera = build(ctx, node, Camera, to_world=matrix4(m), fov=fov, fov_axis=axis)
    given = props.has("near_clip") or props.has("far_clip")
    return SensorResult(camera, film, sample_count, (near, far), given)


def _fov(ctx: Context, props: Props) -> tuple[float, str]:
    """(fov in degrees, fov_axis), resolving Mitsuba's focal_length (default 50mm)."""
    if props.has("fov") and props.has("focal_length"):
        raise ctx.error(props.node, "cannot have both 'fov' and 'focal_length'")
    if props.has("fov"):
        axis = props.string("fov_axis", "x").lower()
        if axis not in FOV_AXES:
            raise ctx.error(
                props.where("fov_axis"),
                f'sets fov_axis "{axis}", which is not supported'
                f" (supported: {', '.join(FOV_AXES)})",
            )
        return props.float("fov", 45.0), axis
    # Mitsuba: a focal length on a 36x24 mm film gives the diagonal field of view.
    text = props.string("focal_length", "50mm").strip()
    try:
        focal = float(text[:-2] if text.endswith("mm") else text)
    except ValueError:
        focal = -1.0
    if not focal > 0:
        raise ctx.error(props.where("focal_length"), f'has an invalid focal length "{text}"'
                        ' (expected e.g. "50mm")')  # fmt: skip
    if props.has("fov_axis"):
        ctx.warn(props.where("fov_axis"), "is ignored: focal_length sets a diagonal fov")
    return 2 * math.degrees(math.atan(math.hypot(36.0, 24.0) / (2 * focal))), "diagonal"


def parse_film(ctx: Context, node: Node) -> Film:
    if node.attrib.get("type") != "hdrfilm":
        raise ctx.error(node, "is not supported (supported film types: hdrfilm)")
    props = Props(ctx, node, _FILM_PARAMS, nested=("rfilter",))
    for name in ("pixel_format", "component_format", "file_format"):
        props.string(name, "")  # output encoding only: mltfarm writes float RGB EXR
    props.ignore("sample_border", "mltfarm's box filter does not reach across pixels")
    width, height = props.int("width", 768), props.int("height", 576)
    full = {"crop_offset_x": 0, "crop_offset_y": 0, "crop_width": width, "crop_height": height}
    for name, value in full.items():
        if props.int(name, value) != value:
            raise ctx.error(props.where(name), "must cover the full film (crops are not supported)")
    filters = props.nested
    if len(filters) > 1:
        raise ctx.error(filters[1], "is a second reconstruction filter")
    if not filters:
        ctx.warn(node, f"has no <rfilter>: Mitsuba's default is gaussian, mltfarm uses box;"
                 f" {_GAUSSIAN}")  # fmt: skip
    elif filters[0].attrib.get("type") != "box":
        ctx.warn(filters[0], "is replaced by a box filter (the only one mltfarm supports);"
                 f" {_GAUSSIAN}")  # fmt: skip
    else:
        Props(ctx, filters[0], None)  # well-formed; filter parameters do not matter
    return build(ctx, node, Film, width=width, height=height)


def parse_integrator(ctx: Context, node: Node) -> int:
    """The integrator's max_depth, in the model's range."""
    kind = node.attrib.get("type")
    if kind not in INTEGRATOR_TYPES:
        raise ctx.error(
            node,
            "is not supported (supported integrator types, all rendered by mltfarm's MLT:"
            f" {', '.join(INTEGRATOR_TYPES)})",
        )
    props = Props(ctx, node, _INTEGRATOR_PARAMS)
    if kind != "path":
        ctx.warn(node, "is rendered with mltfarm's MLT (only max_depth is used)")
    if props.bool("hide_emitters", False):
        raise ctx.error(props.where("hide_emitters"), "hide_emitters=true is not supported")
    props.int("rr_depth", 5)  # Russian roulette is unbiased: no effect on the image
    props.ignore("samples_per_pass", "mltfarm schedules its own passes")
    props.ignore("timeout", "render time is set per job")
    depth = props.int("max_depth", -1)
    assert depth is not None
    where = props.where("max_depth")
    if depth == -1 or depth > MAX_DEPTH:
        ctx.warn(where, f"max_depth={depth} is clamped to {MAX_DEPTH}")
        return MAX_DEPTH
    if depth < 1:
        raise ctx.error(
            where,
            f"max_depth={depth} is not supported (use -1 or 1..{MAX_DEPTH}; 0 renders nothing)",
        )
    return depth

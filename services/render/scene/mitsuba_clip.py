"""Mitsuba 3's camera clip planes, which mltfarm does not have (part of :mod:`.mitsuba_xml`).

Mitsuba's perspective camera starts its rays on the plane at depth ``near_clip``
(default 0.01) and ends them at depth ``far_clip`` (default 10000), depth measured
along the view axis: geometry in front of the near plane or behind the far plane is
invisible to camera rays (it still casts shadows and reflects). mltfarm's camera
does not clip, so the import looks for triangles that may lie inside the frustum
there and warns about each such shape: the images would differ in those pixels.

The test is conservative: a triangle is reported if it is not entirely outside one
of the frustum's four side planes and it reaches beyond the far plane, or its
bounding box meets the bounding box of the frustum's tip before the near plane.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .compile import SceneError, fov_x, world_triangles
from .model import SceneDescription

NEAR_CLIP, FAR_CLIP = 0.01, 10000.0  # Mitsuba 3's defaults


def clipped_shapes(
    desc: SceneDescription, base_dir: Path, near: float, far: float, files: bool
) -> list[tuple[int, str]]:
    """(shape index, message) for every shape that may reach into a clipped region.

    ``files``: also load mesh files (only primitives and inline meshes otherwise).
    """
    cam = np.array(desc.camera.to_world, dtype=np.float64)
    R, o = cam[:3, :3], cam[:3, 3]
    tan_x = math.tan(0.5 * fov_x(desc))
    tan_y = tan_x * desc.film.height / desc.film.width
    out = []
    for i, shape in enumerate(desc.shapes):
        if shape.type == "file" and not files:
            continue
        try:
            v, f = world_triangles(shape, base_dir, i)
        except SceneError:
            continue  # the compile reports it, with its line
        p = ((v - o) @ R)[f]  # (F, 3, 3) camera space: x left, y up, z depth
        inside = _not_outside_sides(p, tan_x, tan_y)
        z = p[..., 2]
        if np.any(inside & (z.max(axis=1) > far)):
            out.append((i, f"reaches beyond far_clip={far:g} (depth along the view)"))
        lo, hi = p.min(axis=1), p.max(axis=1)
        box = np.array([near * tan_x, near * tan_y])
        tip = np.all((lo[:, :2] <= box) & (hi[:, :2] >= -box), axis=1)
        if np.any(inside & tip & (lo[:, 2] < near) & (hi[:, 2] > 0)):
            out.append((i, f"comes within near_clip={near:g} of the camera (depth)"))
    return out


def _not_outside_sides(p: np.ndarray, tan_x: float, tan_y: float) -> np.ndarray:
    """(F,) bool: no side plane of the frustum has all three vertices outside."""
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    outside = [x > z * tan_x, -x > z * tan_x, y > z * tan_y, -y > z * tan_y]
    return ~np.any([o.all(axis=1) for o in outside], axis=0)

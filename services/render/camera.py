"""The pinhole perspective camera, with Mitsuba 3's image orientation.

Mitsuba's perspective sensor maps image x to camera -x and image y (downward) to
camera -y, with the camera looking down its local +z. ``to_world`` columns are the
camera's x, y, z axes in world space. For BDPT and light tracing the camera also
provides its importance We, its directional pdf and the raster projection of
world points (pbrt-v4's PerspectiveCamera::We/PDF_We/SampleWi, with a pinhole).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from . import vecmath as vm
from .jit import scene_lane
from .scene.compiled import CompiledScene


class CameraData(NamedTuple):
    """The kernels' view of the camera."""

    o: np.ndarray  # (3,) float64 position
    R: np.ndarray  # (3, 3) float64 columns: camera x, y, z in world space
    tan_x: float
    tan_y: float
    width: int
    height: int


@scene_lane
def raster_ray(cam, px, py):
    """The unit world direction through continuous raster point (px, py)."""
    xc = -(2.0 * px / cam.width - 1.0) * cam.tan_x
    yc = -(2.0 * py / cam.height - 1.0) * cam.tan_y
    R = cam.R
    d = (R[0, 0] * xc + R[0, 1] * yc + R[0, 2],
         R[1, 0] * xc + R[1, 1] * yc + R[1, 2],
         R[2, 0] * xc + R[2, 1] * yc + R[2, 2])  # fmt: skip
    return vm.normalize(d)


class Camera:
    """A pinhole camera: position ``o``, frame ``R`` (3, 3), film ``width x height``."""

    def __init__(self, scene: CompiledScene, width: int | None = None, height: int | None = None):
        self.width = int(width or scene.width)
        self.height = int(height or scene.height)
        m = scene.cam_to_world
        self.o = m[:3, 3].copy()  # (3,) float64
        R = m[:3, :3].copy()
        R /= np.linalg.norm(R, axis=0, keepdims=True)  # strip any scale from lookat matrices
        self.R = R  # columns: camera x, y, z in world space
        self.tan_x = math.tan(0.5 * scene.fov_x)
        self.tan_y = self.tan_x * self.height / self.width
        # Area of the image rectangle on the plane z = 1 in camera space.
        self.image_area = (2.0 * self.tan_x) * (2.0 * self.tan_y)
        self.forward = R[:, 2].copy()
        self.data = CameraData(self.o, np.ascontiguousarray(R), self.tan_x, self.tan_y,
                               self.width, self.height)  # fmt: skip

    @property
    def n_pixels(self) -> int:
        return self.width * self.height

    def generate_rays(self, pixel: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rays through pixels with jitter.

        pixel: (n,) int64 linear pixel index (row-major, y down); u: (n, 2) in [0,1).
        Returns o (n, 3) and unit d (n, 3), float64.
        """
        px = (pixel % self.width).astype(np.float64) + u[:, 0]
        py = (pixel // self.width).astype(np.float64) + u[:, 1]
        return self.rays_from_raster(px, py)

    def rays_from_raster(self, px: np.ndarray, py: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """px, py: (n,) continuous raster coordinates. Returns o, d (n, 3)."""
        xc = -(2.0 * px / self.width - 1.0) * self.tan_x
        yc = -(2.0 * py / self.height - 1.0) * self.tan_y
        d_cam = np.column_stack([xc, yc, np.ones_like(xc)])
        d = d_cam @ self.R.T
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        o = np.broadcast_to(self.o, d.shape).copy()
        return o, d

    def raster_of_direction(self, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Project world directions from the camera (n, 3) to raster (px, py, inside)."""
        local = d @ self.R  # (n, 3) camera-space
        z = local[:, 2]
        safe = np.where(z > 0, z, 1.0)
        px = (1.0 - local[:, 0] / safe / self.tan_x) * 0.5 * self.width
        py = (1.0 - local[:, 1] / safe / self.tan_y) * 0.5 * self.height
        inside = (z > 0) & (px >= 0) & (px < self.width) & (py >= 0) & (py < self.height)
        return px, py, inside

    def importance(self, d: np.ndarray) -> np.ndarray:
        """We(d) for unit world directions d (n, 3), as pbrt-v4's pinhole We
        (1 / (A cos^4)), zero outside the image. (n,) float64."""
        _, _, inside = self.raster_of_direction(d)
        cos = d @ self.forward
        c = np.where(inside, cos, 1.0)
        return np.where(inside, 1.0 / (self.image_area * c**4), 0.0)

    def pdf_direction(self, d: np.ndarray) -> np.ndarray:
        """Solid-angle pdf of generating direction d by uniform raster sampling,
        1 / (A cos^3); zero outside the image. (n,) float64."""
        _, _, inside = self.raster_of_direction(d)
        cos = d @ self.forward
        c = np.where(inside, cos, 1.0)
        return np.where(inside, 1.0 / (self.image_area * c**3), 0.0)

    def pixel_index(self, px: np.ndarray, py: np.ndarray) -> np.ndarray:
        x = np.clip(px.astype(np.int64), 0, self.width - 1)
        y = np.clip(py.astype(np.int64), 0, self.height - 1)
        return y * self.width + x


# -- the camera as a vertex of bidirectional paths (pbrt-v4's We, PDF_We, raster) ---------
@scene_lane
def raster_of(cam, d):
    """(px, py, inside, cos): the continuous raster point where unit world direction d
    from the camera meets the film, whether it is on the image, and cos(d, forward)."""
    R = cam.R
    x = d[0] * R[0, 0] + d[1] * R[1, 0] + d[2] * R[2, 0]
    y = d[0] * R[0, 1] + d[1] * R[1, 1] + d[2] * R[2, 1]
    z = d[0] * R[0, 2] + d[1] * R[1, 2] + d[2] * R[2, 2]
    if not (z > 0.0):
        return 0.0, 0.0, False, z
    px = (1.0 - x / z / cam.tan_x) * 0.5 * cam.width
    py = (1.0 - y / z / cam.tan_y) * 0.5 * cam.height
    inside = px >= 0.0 and px < cam.width and py >= 0.0 and py < cam.height
    return px, py, inside, z


@scene_lane
def camera_pdf_dir(cam, d):
    """Solid-angle pdf of camera direction d by uniform raster sampling, 1 / (A cos^3);
    0 off the image."""
    _, _, inside, cos = raster_of(cam, d)
    if not inside:
        return 0.0
    return 1.0 / ((2.0 * cam.tan_x) * (2.0 * cam.tan_y) * cos * cos * cos)


@scene_lane
def pixel_of(cam, px, py):
    """The linear pixel index of raster point (px, py), clamped to the film."""
    x = min(max(int(px), 0), cam.width - 1)
    y = min(max(int(py), 0), cam.height - 1)
    return y * cam.width + x

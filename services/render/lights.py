"""Lights: area (emissive triangles), point, spot and constant environment.

A :class:`LightSampler` picks a light in proportion to its power (an alias table)
and then a point or direction on it. Area emitters emit on the front side of
their geometric normal only (Mitsuba's convention). Spot lights follow Mitsuba 3:
full intensity inside ``beam_width``, falling off linearly in angle to zero at
``cutoff``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from .frame import coordinate_system
from .sampling import (
    INV_4PI,
    AliasTable,
    square_to_cosine_hemisphere,
    square_to_triangle,
    square_to_uniform_cone,
    square_to_uniform_disk_concentric,
    square_to_uniform_sphere,
)
from .scene.compiled import (
    LIGHT_AREA,
    LIGHT_CONSTANT,
    LIGHT_POINT,
    LIGHT_SPOT,
    CompiledScene,
)


@dataclass
class LightSample:
    """Next-event samples toward lights, for n reference points."""

    wi: np.ndarray  # (n, 3) unit direction from the reference point to the light
    dist: np.ndarray  # (n,) distance to the light point (inf for the environment)
    Li: np.ndarray  # (n, 3) incident radiance (area/env) or I/r^2 (point/spot)
    pdf: np.ndarray  # (n,) solid-angle pdf incl. light selection; delta lights: selection prob
    delta: np.ndarray  # (n,) bool, point or spot light
    p: np.ndarray  # (n, 3) the light point
    n: np.ndarray  # (n, 3) its unit normal (zeros for point/spot/env)
    light: np.ndarray  # (n,) int64 light id


@dataclass
class EmissionSample:
    """Rays leaving lights, for light subpaths."""

    p: np.ndarray  # (n, 3)
    n: np.ndarray  # (n, 3) surface normal (zeros for point/spot; -d for the environment)
    d: np.ndarray  # (n, 3) unit direction of emission
    Le: np.ndarray  # (n, 3) emitted radiance (area/env) or intensity (point/spot)
    pdf_pos: np.ndarray  # (n,) area pdf of p incl. light selection (delta lights: selection)
    pdf_dir: np.ndarray  # (n,) solid-angle pdf of d
    delta_pos: np.ndarray  # (n,) bool: p is a delta position (point/spot)
    light: np.ndarray  # (n,) int64


class LightSampler:
    """Power-proportional light selection plus per-light sampling routines."""

    def __init__(self, scene: CompiledScene, tri_area: np.ndarray, tri_ng: np.ndarray) -> None:
        self.scene = scene
        self.L = scene.lights
        self.tri_area = tri_area
        self.tri_ng = tri_ng
        self.empty = self.L.count == 0 or float(self.L.power.sum()) <= 0.0
        self.table = None if self.empty else AliasTable(self.L.power)
        self.pmf = np.zeros(self.L.count) if self.table is None else self.table.pmf
        lo, hi = scene.bounds
        self.center = 0.5 * (lo + hi)
        self.radius = max(0.5 * float(np.linalg.norm(hi - lo)), 1e-6)
        self.env_ids = np.nonzero(self.L.kind == LIGHT_CONSTANT)[0]
        self.has_area = bool(np.any(self.L.kind == LIGHT_AREA))
        self.has_delta = bool(np.any((self.L.kind == LIGHT_POINT) | (self.L.kind == LIGHT_SPOT)))

    # -- helpers -------------------------------------------------------------------------
    def _sample_area_points(
        self, light: np.ndarray, u: np.ndarray, u2: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Uniform points on area lights. light (n,), u (n,) picks a triangle, u2 (n, 2)."""
        L, s = self.L, self.scene
        off, cnt = L.tri_offset[light], L.tri_count[light]
        # Each light's cdf restarts at 0; offsetting by the light id makes the
        # concatenation monotone so one searchsorted serves all lights.
        key = np.searchsorted(self._mono_cdf, light + u, side="right")
        k = np.clip(key - off, 0, np.maximum(cnt - 1, 0))
        tri = L.emissive_tris[off + k]
        b = square_to_triangle(u2)
        v = s.vertices[s.indices[tri]]
        p = (1 - b[:, 0] - b[:, 1])[:, None] * v[:, 0] + b[:, 0:1] * v[:, 1] + b[:, 1:2] * v[:, 2]
        return p, self.tri_ng[tri]

    @cached_property
    def _mono_cdf(self) -> np.ndarray:
        owner = np.repeat(np.arange(self.L.count), self.L.tri_count)
        return self.L.tri_area_cdf + owner.astype(np.float64)

    def _spot_falloff(self, light: np.ndarray, w_local_z: np.ndarray) -> np.ndarray:
        L = self.L
        cos_t = np.clip(w_local_z, -1.0, 1.0)
        beam, cutoff = L.beam_width[light], L.cutoff[light]
        width = np.maximum(cutoff - beam, 1e-12)
        ramp = np.clip((cutoff - np.arccos(cos_t)) / width, 0.0, 1.0)
        res = np.where(cos_t >= np.cos(beam), 1.0, ramp)
        return np.where(cos_t > L.cos_cutoff[light], res, 0.0)

    def emitted_intensity(self, light: np.ndarray, d: np.ndarray) -> np.ndarray:
        """(n, 3) intensity of point/spot lights toward unit world directions d."""
        L = self.L
        I = L.radiance[light].copy()
        spot = L.kind[light] == LIGHT_SPOT
        if np.any(spot):
            z = np.einsum("ij,ij->i", d, L.to_world[light][:, :, 2])
            I *= np.where(spot, self._spot_falloff(light, z), 1.0)[:, None]
        return I

    # -- next-event estimation -------------------------------------------------------------
    def sample_li(self, p: np.ndarray, u_sel: np.ndarray, u: np.ndarray) -> LightSample:
        """Sample a light point for reference points p (n, 3); u_sel (n,), u (n, 2)."""
        n = p.shape[0]
        L = self.L
        assert self.table is not None, "sample_li on a scene without lights"
        light, u_tri = self.table.sample_remap(u_sel)
        kind = L.kind[light]
        sel = self.pmf[light]
        pl = L.position[light].copy()
        nl = np.zeros((n, 3))
        area = kind == LIGHT_AREA
        if np.any(area):
            pa, na = self._sample_area_points(light[area], u_tri[area], u[area])
            pl[area], nl[area] = pa, na
        env = kind == LIGHT_CONSTANT
        if np.any(env):
            pl[env] = p[env] + 2.0 * self.radius * square_to_uniform_sphere(u[env])
        w = pl - p
        dist = np.linalg.norm(w, axis=1)
        wi = w / np.maximum(dist, 1e-300)[:, None]
        cos_l = -np.einsum("ij,ij->i", nl, wi)
        Li = np.zeros((n, 3))
        pdf = np.zeros(n)
        a_ok = area & (cos_l > 0) & (dist > 0)
        Li[a_ok] = L.radiance[light[a_ok]]
        pdf[a_ok] = sel[a_ok] * dist[a_ok] ** 2 / (cos_l[a_ok] * L.area[light[a_ok]])
        delta = (kind == LIGHT_POINT) | (kind == LIGHT_SPOT)
        if np.any(delta):
            r2 = np.maximum(dist[delta] ** 2, 1e-300)
            Li[delta] = self.emitted_intensity(light[delta], -wi[delta]) / r2[:, None]
            pdf[delta] = sel[delta]
        if np.any(env):
            Li[env] = L.radiance[light[env]]
            pdf[env] = sel[env] * INV_4PI
            dist[env] = np.inf
        return LightSample(wi, dist, Li, pdf, delta, pl, nl, light)

    def pdf_li(self, light: np.ndarray, p_ref: np.ndarray, p_l: np.ndarray, n_l: np.ndarray):
        """(n,) solid-angle pdf that sample_li picks area-light point p_l from p_ref."""
        w = p_l - p_ref
        d2 = np.einsum("ij,ij->i", w, w)
        cos_l = np.abs(np.einsum("ij,ij->i", n_l, w)) / np.sqrt(np.maximum(d2, 1e-300))
        ok = cos_l > 0
        area = self.L.area[light]
        return np.where(ok, self.pmf[light] * d2 / np.where(ok, cos_l, 1.0) / area, 0.0)

    def le_area(self, light: np.ndarray, n_l: np.ndarray, w_out: np.ndarray) -> np.ndarray:
        """(n, 3) radiance leaving area lights along unit w_out (front side only)."""
        front = np.einsum("ij,ij->i", n_l, w_out) > 0
        return np.where(front[:, None], self.L.radiance[light], 0.0)

    def le_env(self, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Environment radiance along escaping unit directions d (n, 3), plus the
        solid-angle pdf with which sample_li would have produced d."""
        n = d.shape[0]
        if self.env_ids.size == 0:
            return np.zeros((n, 3)), np.zeros(n)
        Le = self.L.radiance[self.env_ids].sum(axis=0)
        pdf = float(self.pmf[self.env_ids].sum()) * INV_4PI
        return np.broadcast_to(Le, (n, 3)).copy(), np.full(n, pdf)

    # -- emission (light subpaths) ---------------------------------------------------------
    def sample_le(self, u_sel: np.ndarray, u_pos: np.ndarray, u_dir: np.ndarray) -> EmissionSample:
        """Sample emitted rays: u_sel (n,), u_pos (n, 2), u_dir (n, 2)."""
        n = u_sel.shape[0]
        L = self.L
        assert self.table is not None, "sample_le on a scene without lights"
        light, u_tri = self.table.sample_remap(u_sel)
        kind = L.kind[light]
        sel = self.pmf[light]
        p = L.position[light].copy()
        nrm = np.zeros((n, 3))
        d = np.zeros((n, 3))
        Le = np.zeros((n, 3))
        pdf_pos = sel.copy()
        pdf_dir = np.zeros(n)
        area = kind == LIGHT_AREA
        if np.any(area):
            pa, na = self._sample_area_points(light[area], u_tri[area], u_pos[area])
            local = square_to_cosine_hemisphere(u_dir[area])
            s, t = coordinate_system(na)
            d[area] = s * local[:, 0:1] + t * local[:, 1:2] + na * local[:, 2:3]
            p[area], nrm[area] = pa, na
            Le[area] = L.radiance[light[area]]
            pdf_pos[area] = sel[area] / L.area[light[area]]
            pdf_dir[area] = local[:, 2] / np.pi
        point = kind == LIGHT_POINT
        if np.any(point):
            d[point] = square_to_uniform_sphere(u_dir[point])
            Le[point] = L.radiance[light[point]]
            pdf_dir[point] = INV_4PI
        spot = kind == LIGHT_SPOT
        if np.any(spot):
            cc = L.cos_cutoff[light[spot]]
            local = square_to_uniform_cone(u_dir[spot], cc)
            F = L.to_world[light[spot]]
            d[spot] = np.einsum("nij,nj->ni", F, local)
            Le[spot] = self.emitted_intensity(light[spot], d[spot])
            pdf_dir[spot] = 1.0 / (2 * np.pi * (1 - cc))
        env = kind == LIGHT_CONSTANT
        if np.any(env):
            w = -square_to_uniform_sphere(u_dir[env])  # travel direction
            s, t = coordinate_system(w)
            disk = square_to_uniform_disk_concentric(u_pos[env]) * self.radius
            p[env] = self.center - w * self.radius + s * disk[:, 0:1] + t * disk[:, 1:2]
            d[env], nrm[env] = w, w
            Le[env] = L.radiance[light[env]]
            pdf_pos[env] = sel[env] / (np.pi * self.radius**2)
            pdf_dir[env] = INV_4PI
        return EmissionSample(p, nrm, d, Le, pdf_pos, pdf_dir, point | spot, light)

"""Lights: area (emissive triangles), point, spot and constant environment.

A :class:`LightSampler` picks a light in proportion to its power (an alias table)
and then a point or direction on it. Area emitters emit on the front side of
their geometric normal only (Mitsuba's convention). Spot lights follow Mitsuba 3:
full intensity inside ``beam_width``, falling off linearly in angle to zero at
``cutoff``.

The arithmetic is the lane code of :mod:`.light_lanes`; each array method here
allocates its outputs and runs one compiled loop over the lanes. Kernels call the lanes
directly with :attr:`LightSampler.kernel_data`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import light_lanes as ll
from .jit import kernel, lane
from .light_lanes import LightData
from .sampling import AliasTable
from .scene.compiled import LIGHT_AREA, LIGHT_CONSTANT, LIGHT_POINT, LIGHT_SPOT, CompiledScene
from .vecmath import row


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
    n: np.ndarray  # (n, 3) surface normal (zeros for point/spot; d for the environment)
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
        self.kernel_data = self._kernel_data()

    def _kernel_data(self) -> LightData:
        """The lane-side tables (layout and dtypes: :class:`~.light_lanes.LightData`)."""
        L, s = self.L, self.scene
        tris = L.emissive_tris.astype(np.int64)
        v = s.vertices[s.indices[tris]].reshape(-1, 3, 3)
        f64 = lambda a: np.ascontiguousarray(a, dtype=np.float64)  # noqa: E731
        i64 = lambda a: np.ascontiguousarray(a, dtype=np.int64)  # noqa: E731
        t = self.table
        return LightData(
            kind=np.ascontiguousarray(L.kind, dtype=np.int32),
            radiance=f64(L.radiance).reshape(-1, 3),
            position=f64(L.position).reshape(-1, 3),
            to_world=f64(L.to_world).reshape(-1, 3, 3),
            cos_cutoff=f64(L.cos_cutoff),
            cutoff=f64(L.cutoff),
            beam_width=f64(L.beam_width),
            area=f64(L.area),
            tri_offset=i64(L.tri_offset),
            tri_count=i64(L.tri_count),
            tri_area_cdf=f64(L.tri_area_cdf),
            tri_v0=f64(v[:, 0]),
            tri_e1=f64(v[:, 1] - v[:, 0]),
            tri_e2=f64(v[:, 2] - v[:, 0]),
            tri_ng=f64(self.tri_ng[tris]).reshape(-1, 3),
            pmf=f64(self.pmf),
            alias_prob=f64(np.zeros(0) if t is None else t.prob),
            alias_index=i64(np.zeros(0) if t is None else t.alias),
            env_radiance=f64(L.radiance[self.env_ids].sum(axis=0)).reshape(3),
            env_pdf=float(self.pmf[self.env_ids].sum()) * ll.INV_4PI,
            center=f64(self.center).reshape(3),
            radius=float(self.radius),
        )

    def emitted_intensity(self, light: np.ndarray, d: np.ndarray) -> np.ndarray:
        """(n, 3) intensity of point/spot lights toward unit world directions d."""
        light, d = _ids(light), _vec(d)
        out = np.empty((light.shape[0], 3))
        _emitted_intensity_lanes(self.kernel_data, light, d, out)
        return out

    # -- next-event estimation -------------------------------------------------------------
    def sample_li(self, p: np.ndarray, u_sel: np.ndarray, u: np.ndarray) -> LightSample:
        """Sample a light point for reference points p (n, 3); u_sel (n,), u (n, 2).

        Invalid samples (back-facing, degenerate, non-finite) have pdf 0 and Li 0."""
        assert self.table is not None, "sample_li on a scene without lights"
        p, u_sel, u = _vec(p), _f64(u_sel), _f64(u).reshape(-1, 2)
        n = p.shape[0]
        s = LightSample(wi=np.empty((n, 3)), dist=np.empty(n), Li=np.empty((n, 3)),
                        pdf=np.empty(n), delta=np.empty(n, bool), p=np.empty((n, 3)),
                        n=np.empty((n, 3)), light=np.empty(n, np.int64))  # fmt: skip
        _sample_li_lanes(self.kernel_data, p, u_sel, u, s.wi, s.dist, s.Li, s.pdf, s.p, s.n,
                         s.delta, s.light)  # fmt: skip
        return s

    def pdf_li(
        self, light: np.ndarray, p_ref: np.ndarray, p_l: np.ndarray, n_l: np.ndarray
    ) -> np.ndarray:
        """(n,) solid-angle pdf that sample_li picks area-light point p_l from p_ref
        (0 for other light kinds and degenerate geometry)."""
        light, p_ref, p_l, n_l = _ids(light), _vec(p_ref), _vec(p_l), _vec(n_l)
        out = np.empty(light.shape[0])
        _pdf_li_lanes(self.kernel_data, light, p_ref, p_l, n_l, out)
        return out

    def le_area(self, light: np.ndarray, n_l: np.ndarray, w_out: np.ndarray) -> np.ndarray:
        """(n, 3) radiance leaving area lights along unit w_out (front side only)."""
        light, n_l, w_out = _ids(light), _vec(n_l), _vec(w_out)
        out = np.empty((light.shape[0], 3))
        _le_area_lanes(self.kernel_data, light, n_l, w_out, out)
        return out

    def le_env(self, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Environment radiance along escaping unit directions d (n, 3), plus the
        solid-angle pdf with which sample_li would have produced d."""
        d = _vec(d)
        Le, pdf = np.empty(d.shape), np.empty(d.shape[0])
        _le_env_lanes(self.kernel_data, d, Le, pdf)
        return Le, pdf

    # -- emission (light subpaths) ---------------------------------------------------------
    def sample_le(self, u_sel: np.ndarray, u_pos: np.ndarray, u_dir: np.ndarray) -> EmissionSample:
        """Sample emitted rays: u_sel (n,), u_pos (n, 2), u_dir (n, 2)."""
        assert self.table is not None, "sample_le on a scene without lights"
        u_sel, u_pos, u_dir = _f64(u_sel), _f64(u_pos).reshape(-1, 2), _f64(u_dir).reshape(-1, 2)
        n = u_sel.shape[0]
        e = EmissionSample(p=np.empty((n, 3)), n=np.empty((n, 3)), d=np.empty((n, 3)),
                           Le=np.empty((n, 3)), pdf_pos=np.empty(n), pdf_dir=np.empty(n),
                           delta_pos=np.empty(n, bool), light=np.empty(n, np.int64))  # fmt: skip
        _sample_le_lanes(self.kernel_data, u_sel, u_pos, u_dir, e.p, e.n, e.d, e.Le,
                         e.pdf_pos, e.pdf_dir, e.delta_pos, e.light)  # fmt: skip
        return e


# -- array plumbing: one dtype and layout each, so each kernel compiles once ----------------
def _f64(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64)


def _vec(a: np.ndarray) -> np.ndarray:
    return _f64(a).reshape(-1, 3)


def _ids(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.int64).reshape(-1)


@lane
def _put(a, i, v):
    a[i, 0] = v[0]
    a[i, 1] = v[1]
    a[i, 2] = v[2]


@kernel
def _sample_li_lanes(ld, p, u_sel, u, wi, dist, Li, pdf, p_l, n_l, delta, light):
    for i in range(p.shape[0]):
        r = ll.sample_li(ld, row(p, i), u_sel[i], u[i, 0], u[i, 1])
        _put(wi, i, r[0])
        dist[i] = r[1]
        _put(Li, i, r[2])
        pdf[i] = r[3]
        _put(p_l, i, r[4])
        _put(n_l, i, r[5])
        delta[i] = r[6]
        light[i] = r[7]


@kernel
def _pdf_li_lanes(ld, light, p_ref, p_l, n_l, out):
    for i in range(light.shape[0]):
        out[i] = ll.pdf_li(ld, light[i], row(p_ref, i), row(p_l, i), row(n_l, i))


@kernel
def _le_area_lanes(ld, light, n_l, w_out, out):
    for i in range(light.shape[0]):
        _put(out, i, ll.le_area(ld, light[i], row(n_l, i), row(w_out, i)))


@kernel
def _le_env_lanes(ld, d, Le, pdf):
    for i in range(d.shape[0]):
        r = ll.le_env(ld, row(d, i))
        _put(Le, i, r[0])
        pdf[i] = r[1]


@kernel
def _emitted_intensity_lanes(ld, light, d, out):
    for i in range(light.shape[0]):
        _put(out, i, ll.emitted_intensity(ld, light[i], row(d, i)))


@kernel
def _sample_le_lanes(ld, u_sel, u_pos, u_dir, p, nrm, d, Le, pdf_pos, pdf_dir, delta, light):
    for i in range(u_sel.shape[0]):
        r = ll.sample_le(ld, u_sel[i], u_pos[i, 0], u_pos[i, 1], u_dir[i, 0], u_dir[i, 1])
        _put(p, i, r[0])
        _put(nrm, i, r[1])
        _put(d, i, r[2])
        _put(Le, i, r[3])
        pdf_pos[i] = r[4]
        pdf_dir[i] = r[5]
        delta[i] = r[6]
        light[i] = r[7]

"""Lights for one lane: selection, next-event sampling, emission and their pdfs.

The scalar forms of :class:`~mltfarm.services.render.lights.LightSampler` (whose array
methods are loops over these). Vectors are world-space ``(x, y, z)`` float tuples. The
scene's lights reach a lane as one :class:`LightData` tuple of arrays, built once per
scene by ``LightSampler.kernel_data``.

Conventions (as the array API documents them): lights are picked in proportion to their
power by an alias table; area lights (emissive triangles) pick a triangle by area and a
uniform point on it, and emit on the front side of the geometric normal only; point and
spot lights are delta positions whose "pdf" is the selection probability; spot lights
follow Mitsuba 3's falloff (1 inside ``beam_width``, linear in angle to 0 at ``cutoff``);
the constant environment is sampled uniformly on the sphere. A sample whose arithmetic
fails (a reference point on the light, NaN input, a back-facing or zero-area point)
comes back with pdf 0 and zero radiance, and never with a NaN or an infinity (except the
environment's ``dist``, which is inf by definition).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from .jit import lane, scene_lane
from .scene.compiled import LIGHT_AREA, LIGHT_CONSTANT, LIGHT_POINT, LIGHT_SPOT
from .trig import acos
from .vecmath import add, coordinate_system, dot, is_finite3, row, scale, sub, to_world
from .warp import (
    INV_4PI,
    alias_sample,
    cosine_hemisphere,
    disk_concentric,
    triangle,
    uniform_cone,
    uniform_sphere,
)

ZERO = (0.0, 0.0, 0.0)


class LightData(NamedTuple):
    """A scene's lights as lane-side arrays (l lights, e emissive triangles).

    The dtypes are fixed (numba compiles one specialization per dtype set):
    int32 for ``kind``, int64 for ids, offsets and counts, float64 otherwise; all
    C-contiguous. Lanes read fields by name (``ld.pmf[i]``), never by position.
    """

    kind: np.ndarray  # (l,) int32: LIGHT_AREA / LIGHT_POINT / LIGHT_SPOT / LIGHT_CONSTANT
    radiance: np.ndarray  # (l, 3): L for area/constant, I for point/spot
    position: np.ndarray  # (l, 3): point/spot position
    to_world: np.ndarray  # (l, 3, 3): spot frame, columns = world x, y, z (the axis)
    cos_cutoff: np.ndarray  # (l,)
    cutoff: np.ndarray  # (l,) radians
    beam_width: np.ndarray  # (l,) radians
    area: np.ndarray  # (l,): total area of an area light (0 otherwise)
    tri_offset: np.ndarray  # (l,) int64: first emissive triangle of area light i
    tri_count: np.ndarray  # (l,) int64: its number of triangles
    tri_area_cdf: np.ndarray  # (e,): per-light inclusive area cdf, ends at 1 for each light
    tri_v0: np.ndarray  # (e, 3): emissive triangle's first vertex
    tri_e1: np.ndarray  # (e, 3): its edge v1 - v0
    tri_e2: np.ndarray  # (e, 3): its edge v2 - v0
    tri_ng: np.ndarray  # (e, 3): its unit geometric normal (zero for a degenerate one)
    pmf: np.ndarray  # (l,): selection probability (power / total power)
    alias_prob: np.ndarray  # (l,): alias table (sampling.AliasTable.prob); empty: no lights
    alias_index: np.ndarray  # (l,) int64: alias table (sampling.AliasTable.alias)
    env_radiance: np.ndarray  # (3,): summed radiance of the constant environments
    env_pdf: float  # summed selection probability of the environments / (4 pi)
    center: np.ndarray  # (3,): center of the scene's bounding sphere
    radius: float  # its radius (environment emission disk)


# -- helpers -----------------------------------------------------------------------------
@lane
def triangle_point(v0, e1, e2, b1, b2):
    """The point v0 + b1 e1 + b2 e2 (the same expression as the hit reconstruction from
    Embree's (u, v), so a sampled point and a hit point round alike)."""
    return (v0[0] + b1 * e1[0] + b2 * e2[0], v0[1] + b1 * e1[1] + b2 * e2[1],
            v0[2] + b1 * e1[2] + b2 * e2[2])  # fmt: skip


@scene_lane
def select_light(ld, u_sel):
    """(light, u') with light drawn by power and u' a fresh uniform; (-1, 0) if no light
    has power."""
    if ld.alias_prob.shape[0] == 0:
        return -1, 0.0
    return alias_sample(ld.alias_prob, ld.alias_index, u_sel)


@scene_lane
def sample_area_point(ld, light, u, u0, u1):
    """A uniform point on area light ``light`` and its unit normal: u picks the triangle
    by area (the first with cdf > u; zero-area triangles have no such u), (u0, u1) the
    point on it."""
    off = ld.tri_offset[light]
    cnt = ld.tri_count[light]
    if cnt <= 0:
        return ZERO, ZERO
    last = ld.tri_area_cdf[off + cnt - 1]
    # u at or past the last entry (which is 1 only up to rounding; or u is NaN) takes the
    # first triangle that reaches it: a zero-area triangle at the end is never picked.
    inside = u < last
    lo, hi = 0, cnt - 1
    while lo < hi:  # binary search in this light's slice of the cdf
        mid = (lo + hi) // 2
        c = ld.tri_area_cdf[off + mid]
        if (c > u) if inside else (c >= last):
            hi = mid
        else:
            lo = mid + 1
    e = off + lo
    b1, b2 = triangle(u0, u1)
    p = triangle_point(row(ld.tri_v0, e), row(ld.tri_e1, e), row(ld.tri_e2, e), b1, b2)
    return p, row(ld.tri_ng, e)


@scene_lane
def spot_falloff(ld, light, cos_t):
    """Mitsuba 3's spot profile at cos(angle to the axis) ``cos_t``; 0 for NaN."""
    if not (cos_t > ld.cos_cutoff[light]):
        return 0.0
    theta = acos(min(cos_t, 1.0))
    beam = ld.beam_width[light]
    if theta <= beam:
        return 1.0
    cutoff = ld.cutoff[light]
    ramp = (cutoff - theta) / max(cutoff - beam, 1e-12)
    return min(max(ramp, 0.0), 1.0)


@scene_lane
def spot_axis(ld, light):
    return (ld.to_world[light, 0, 2], ld.to_world[light, 1, 2], ld.to_world[light, 2, 2])


@scene_lane
def emitted_intensity(ld, light, d):
    """Intensity of a point/spot light toward unit world direction d."""
    I = row(ld.radiance, light)
    if ld.kind[light] == LIGHT_SPOT:
        return scale(I, spot_falloff(ld, light, dot(d, spot_axis(ld, light))))
    return I


@scene_lane
def _valid_id(ld, light):
    return light >= 0 and light < ld.kind.shape[0]


# -- next-event estimation -----------------------------------------------------------------
@scene_lane
def sample_li(ld, p, u_sel, u0, u1):
    """A light sample for reference point p: (wi, dist, Li, pdf, p_l, n_l, delta, light).

    wi is the unit direction to the light point p_l (normal n_l; zeros for point, spot
    and environment), dist its distance (inf for the environment), Li the incident
    radiance (I / r^2 for point/spot), pdf the solid-angle density including the
    selection probability (the selection probability for point/spot: delta). Invalid
    samples have pdf 0 and Li 0; their geometry is kept where finite, zeros otherwise.
    """
    light, u_tri = select_light(ld, u_sel)
    if light < 0:
        return ZERO, 0.0, ZERO, 0.0, ZERO, ZERO, False, light
    kind = ld.kind[light]
    sel = ld.pmf[light]
    delta = kind in (LIGHT_POINT, LIGHT_SPOT)
    n_l = ZERO
    Li = ZERO
    pdf = 0.0
    if kind == LIGHT_CONSTANT:
        wi = uniform_sphere(u0, u1)
        p_l = add(p, scale(wi, 2.0 * ld.radius))
        dist = math.inf
        Li = row(ld.radiance, light)
        pdf = sel * INV_4PI
    else:
        if kind == LIGHT_AREA:
            p_l, n_l = sample_area_point(ld, light, u_tri, u0, u1)
        else:
            p_l = row(ld.position, light)
        w = sub(p_l, p)
        dist = math.sqrt(dot(w, w))
        wi = scale(w, 1.0 / dist) if dist > 0.0 else ZERO
        if kind == LIGHT_AREA:
            cos_l = -dot(n_l, wi)
            if cos_l > 0.0 and dist > 0.0:
                Li = row(ld.radiance, light)
                pdf = sel * (dist * dist) / (cos_l * ld.area[light])
        elif dist > 0.0:
            I = emitted_intensity(ld, light, scale(wi, -1.0))
            r2 = dist * dist
            Li = (I[0] / r2, I[1] / r2, I[2] / r2)
            pdf = sel
    finite = is_finite3(wi) and is_finite3(p_l) and is_finite3(n_l) and dist == dist
    if not (finite and pdf > 0.0 and math.isfinite(pdf) and is_finite3(Li)):
        Li, pdf = ZERO, 0.0
        if not finite:
            wi, p_l, n_l, dist = ZERO, ZERO, ZERO, 0.0
    return wi, dist, Li, pdf, p_l, n_l, delta, light


@scene_lane
def pdf_li(ld, light, p_ref, p_l, n_l):
    """Solid-angle pdf (selection included) that sample_li from p_ref picks point p_l
    with normal n_l on area light ``light``; 0 for other kinds or degenerate input."""
    if not _valid_id(ld, light) or ld.kind[light] != LIGHT_AREA:
        return 0.0
    w = sub(p_l, p_ref)
    d2 = dot(w, w)
    cos_l = abs(dot(n_l, w)) / math.sqrt(max(d2, 1e-300))
    a = ld.area[light]
    if not (cos_l > 0.0 and a > 0.0):
        return 0.0
    pdf = ld.pmf[light] * d2 / cos_l / a
    return pdf if math.isfinite(pdf) else 0.0


@scene_lane
def le_area(ld, light, n_l, w_out):
    """Radiance leaving area light ``light`` (normal n_l) along unit w_out: front only."""
    if _valid_id(ld, light) and dot(n_l, w_out) > 0.0:
        return row(ld.radiance, light)
    return ZERO


@scene_lane
def le_env(ld, d):
    """(radiance, pdf) of the environment along escaping unit direction d; the pdf is
    the solid-angle density with which sample_li produces d (selection included)."""
    return (ld.env_radiance[0], ld.env_radiance[1], ld.env_radiance[2]), ld.env_pdf


# -- emission (light subpaths) ---------------------------------------------------------------
@scene_lane
def sample_emit_dir(ld, light, n_l, u0, u1):
    """(d, pdf_dir): an emission direction from a point of area/point/spot light
    ``light`` (normal n_l for area lights): cosine about n_l, uniform sphere, uniform
    cone. Zeros for the environment (its rays come from :func:`sample_le`)."""
    kind = ld.kind[light]
    if kind == LIGHT_AREA:
        local = cosine_hemisphere(u0, u1)
        s, t = coordinate_system(n_l)
        return to_world(s, t, n_l, local), local[2] / math.pi
    if kind == LIGHT_POINT:
        return uniform_sphere(u0, u1), INV_4PI
    if kind == LIGHT_SPOT:
        cc = ld.cos_cutoff[light]
        loc = uniform_cone(u0, u1, cc)
        F = ld.to_world
        l = light
        d = (F[l, 0, 0] * loc[0] + F[l, 0, 1] * loc[1] + F[l, 0, 2] * loc[2],
             F[l, 1, 0] * loc[0] + F[l, 1, 1] * loc[1] + F[l, 1, 2] * loc[2],
             F[l, 2, 0] * loc[0] + F[l, 2, 1] * loc[1] + F[l, 2, 2] * loc[2])  # fmt: skip
        return d, 1.0 / (2.0 * math.pi * max(1.0 - cc, 1e-12))
    return ZERO, 0.0


@scene_lane
def pdf_emit_dir(ld, light, n_l, w):
    """Solid-angle pdf with which sample_le emits unit w from a point of ``light``."""
    if not _valid_id(ld, light):
        return 0.0
    kind = ld.kind[light]
    if kind == LIGHT_AREA:
        c = dot(n_l, w)
        return c / math.pi if c > 0.0 else 0.0
    if kind in (LIGHT_POINT, LIGHT_CONSTANT):
        return INV_4PI
    cc = ld.cos_cutoff[light]
    if dot(w, spot_axis(ld, light)) > cc:
        return 1.0 / (2.0 * math.pi * max(1.0 - cc, 1e-12))
    return 0.0


@scene_lane
def pdf_emit_pos(ld, light):
    """Density with which sample_le picks its origin, selection included: per area for
    area lights and the environment's disk, a probability for point/spot."""
    if not _valid_id(ld, light):
        return 0.0
    kind = ld.kind[light]
    sel = ld.pmf[light]
    if kind == LIGHT_AREA:
        return sel / ld.area[light] if ld.area[light] > 0.0 else 0.0
    if kind == LIGHT_CONSTANT:
        return sel / (math.pi * ld.radius**2)
    return sel


@scene_lane
def emitted(ld, light, n_l, w):
    """What a light vertex sends toward unit w: Le for area lights (front side), the
    intensity for point/spot, zero for the environment and light < 0."""
    if not _valid_id(ld, light):
        return ZERO
    kind = ld.kind[light]
    if kind == LIGHT_AREA:
        return le_area(ld, light, n_l, w)
    if kind in (LIGHT_POINT, LIGHT_SPOT):
        return emitted_intensity(ld, light, w)
    return ZERO


@scene_lane
def sample_le(ld, u_sel, up0, up1, ud0, ud1):
    """An emitted ray: (p, n, d, Le, pdf_pos, pdf_dir, delta_pos, light).

    n is the surface normal (zeros for point/spot; d for the environment, whose rays
    start on a disk of the bounding radius, one radius behind the scene's center),
    Le the radiance (area/env) or intensity toward d (point/spot), pdf_pos as
    :func:`pdf_emit_pos` and pdf_dir as :func:`pdf_emit_dir`. Invalid: zeros, pdfs 0.
    """
    light, u_tri = select_light(ld, u_sel)
    if light < 0:
        return ZERO, ZERO, ZERO, ZERO, 0.0, 0.0, False, light
    kind = ld.kind[light]
    sel = ld.pmf[light]
    delta = kind in (LIGHT_POINT, LIGHT_SPOT)
    if kind == LIGHT_CONSTANT:
        d = scale(uniform_sphere(ud0, ud1), -1.0)  # the direction of travel
        s, t = coordinate_system(d)
        dx, dy = disk_concentric(up0, up1)
        R = ld.radius
        p = add(add(sub(ld.center, scale(d, R)), scale(s, dx * R)), scale(t, dy * R))
        nrm = d
        Le = row(ld.radiance, light)
        pdf_pos = sel / (math.pi * R**2)
        pdf_dir = INV_4PI
    else:
        if kind == LIGHT_AREA:
            p, nrm = sample_area_point(ld, light, u_tri, up0, up1)
            pdf_pos = sel / ld.area[light]
        else:
            p, nrm = row(ld.position, light), ZERO
            pdf_pos = sel
        d, pdf_dir = sample_emit_dir(ld, light, nrm, ud0, ud1)
        Le = row(ld.radiance, light) if kind == LIGHT_AREA else emitted_intensity(ld, light, d)
    ok = (is_finite3(p) and is_finite3(d) and is_finite3(Le) and pdf_pos > 0.0
          and math.isfinite(pdf_pos) and math.isfinite(pdf_dir))  # fmt: skip
    if not ok:
        return ZERO, ZERO, ZERO, ZERO, 0.0, 0.0, delta, light
    return p, nrm, d, Le, pdf_pos, pdf_dir, delta, light

"""Connection strategies (s, t) of bidirectional path tracing with MIS weights.

:func:`connect` evaluates one strategy per lane, where ``s`` light vertices and
``t`` camera vertices may differ from lane to lane (multiplexed MLT picks one per
chain). It follows pbrt-v4's ``ConnectBDPT`` and ``MISWeight`` (power heuristic
with beta = 1, i.e. the balance heuristic as in pbrt): the reverse densities of
the up-to-four vertices around the connection are recomputed on copies of the
pdf arrays, then the ratios r_i are accumulated along both subpaths.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import bsdfs
from ..bsdfs import IMPORTANCE, RADIANCE
from ..frame import Frame, dot, unit
from ..scene.compiled import LIGHT_AREA, LIGHT_POINT, LIGHT_SPOT
from .common import SceneContext
from .subpath import LIGHT, SURFACE, Subpaths, convert_density, shading_correction


@dataclass
class Connection:
    L: np.ndarray  # (n, 3) MIS-weighted contribution (0 where invalid)
    pixel: np.ndarray  # (n,) int64 target pixel for t == 1 strategies (else -1)
    rays: int = 0


def _f(ctx: SceneContext, mid, ns, ng, wo, wi, mode: int) -> np.ndarray:
    """BSDF value (k, 3) at a surface vertex for world directions wo, wi."""
    frame = Frame(ns)
    f = bsdfs.eval(ctx.scene.materials, mid, frame.to_local(wo), frame.to_local(wi), mode)
    if mode == IMPORTANCE:
        f = f * shading_correction(ns, ng, wo, wi)[:, None]
    return f


def _pdf(ctx: SceneContext, mid, ns, wo, wi) -> np.ndarray:
    """Solid-angle BSDF pdf (k,) at a surface vertex."""
    frame = Frame(ns)
    return bsdfs.pdf(ctx.scene.materials, mid, frame.to_local(wo), frame.to_local(wi))


def _emission_pdf_dir(ctx: SceneContext, light, n_l, w) -> np.ndarray:
    """pdf_dir (k,) of emitting unit direction w from a light vertex."""
    L = ctx.scene.lights
    kind = L.kind[light]
    cos = dot(n_l, w)
    area = np.where(cos > 0, cos / np.pi, 0.0)
    cc = L.cos_cutoff[light]
    local_z = np.einsum("kj,kj->k", w, L.to_world[light][:, :, 2])
    spot = np.where(local_z > cc, 1.0 / (2 * np.pi * np.maximum(1 - cc, 1e-12)), 0.0)
    out = np.where(kind == LIGHT_AREA, area, 0.0)
    out = np.where(kind == LIGHT_POINT, 0.25 / np.pi, out)
    return np.where(kind == LIGHT_SPOT, spot, out)


def _origin_pdf(ctx: SceneContext, light) -> np.ndarray:
    """Area density (k,) of choosing a point on an area light as the path origin."""
    L = ctx.scene.lights
    is_area = L.kind[light] == LIGHT_AREA
    area = np.where(is_area, L.area[light], 1.0)
    return np.where(is_area, ctx.lights.pmf[light] / area, 0.0)


_FIELDS = ("kind", "p", "ng", "ns", "wo", "beta", "mid", "light", "delta")


def _gather(path: Subpaths, lanes: np.ndarray, i: np.ndarray) -> dict[str, np.ndarray]:
    """Vertex i[j] of lane lanes[j] (i clamped at 0), one array per field."""
    i = np.maximum(i, 0)
    n, K = path.kind.shape
    if lanes.size == n and n and np.all(i == i[0]):  # one strategy for all lanes: slices
        return {k: getattr(path, k)[:, int(i[0])].copy() for k in _FIELDS}
    flat = lanes * K + i
    return {k: (a := getattr(path, k)).reshape(n * K, -1)[flat].reshape((flat.size, *a.shape[2:]))
            for k in _FIELDS}  # fmt: skip


def connect(ctx: SceneContext, cam: Subpaths, lp: Subpaths, s: np.ndarray, t: np.ndarray,
            u: np.ndarray) -> Connection:  # fmt: skip
    """Evaluate strategy (s[i], t[i]) for every lane i; u: (n, 3) uniforms for s == 1.

    Lanes whose subpaths are too short, or whose strategy cannot contribute, get 0.
    """
    n_all = s.shape[0]
    out_L = np.zeros((n_all, 3))
    out_pixel = np.full(n_all, -1, np.int64)
    valid = (t <= cam.count) & (s <= lp.count) & (t >= 1) & ~((s == 1) & (t == 1))
    # From here on, arrays hold only the lanes whose subpaths are long enough.
    lanes = np.nonzero(valid)[0]
    if lanes.size == 0:
        return Connection(out_L, out_pixel, 0)
    n = lanes.size
    s, t, u = s[lanes], t[lanes], u[lanes]
    pixel = np.full(n, -1, np.int64)
    ok = np.ones(n, bool)
    pt, ptm = _gather(cam, lanes, t - 1), _gather(cam, lanes, t - 2)
    qs, qsm = _gather(lp, lanes, s - 1), _gather(lp, lanes, s - 2)
    mt = ctx.scene.materials
    surf_pt = (pt["kind"] == SURFACE) & ~mt.is_delta[pt["mid"]]
    surf_qs = (qs["kind"] == SURFACE) & ~mt.is_delta[qs["mid"]]
    L = np.zeros((n, 3))
    qs_pdf_fwd = np.zeros(n)  # light-origin density of a resampled light vertex (s == 1)
    delta_light = lp.delta_light[lanes]  # is light vertex 0 a point or spot light
    vis_a = np.zeros((n, 3))  # segment endpoints to test for visibility
    vis_b = np.zeros((n, 3))
    vis_na = np.zeros((n, 3))
    vis_nb = np.zeros((n, 3))
    need_vis = np.zeros(n, bool)

    # s == 0: the camera subpath itself ends on an emitter.
    c0 = ok & (s == 0) & (t >= 2) & (pt["kind"] == SURFACE) & (pt["light"] >= 0)
    if np.any(c0):
        li = pt["light"][c0].astype(np.int64)
        L[c0] = pt["beta"][c0] * ctx.lights.le_area(li, pt["ng"][c0], pt["wo"][c0])

    # s == 1: next-event estimation from the camera vertex (a resampled light vertex).
    c1 = ok & (s == 1) & (t >= 2) & surf_pt
    if np.any(c1) and not ctx.lights.empty:
        ls = ctx.lights.sample_li(pt["p"][c1], u[c1, 0], u[c1, 1:3])
        f = _f(ctx, pt["mid"][c1], pt["ns"][c1], pt["ng"][c1], pt["wo"][c1], ls.wi, RADIANCE)
        cos = np.abs(dot(pt["ns"][c1], ls.wi))
        good = ls.pdf > 0
        val = pt["beta"][c1] * f * ls.Li * (cos / np.where(good, ls.pdf, 1.0))[:, None]
        L[c1] = np.where(good[:, None], val, 0.0)
        qs["p"][c1], qs["ng"][c1], qs["ns"][c1] = ls.p, ls.n, ls.n
        qs["light"][c1], qs["kind"][c1] = ls.light, LIGHT
        qs_pdf_fwd[c1] = _origin_pdf(ctx, ls.light)
        delta_light[c1] = ls.delta
        vis_a[c1], vis_na[c1], vis_b[c1], vis_nb[c1] = pt["p"][c1], pt["ng"][c1], ls.p, ls.n
        need_vis[c1] = True

    # t == 1: light tracing, splatted to the pixel the light vertex projects to.
    ct = ok & (t == 1) & (s >= 2) & surf_qs
    if np.any(ct):
        cam_o = ctx.camera.o
        w = cam_o - qs["p"][ct]
        dist = np.linalg.norm(w, axis=1)
        wi = w / np.maximum(dist, 1e-300)[:, None]
        px, py, inside = ctx.camera.raster_of_direction(-wi)
        # Directions outside the image have no importance; keep them finite.
        cos_cam = np.where(inside, -wi @ ctx.camera.forward, 1.0)
        We = ctx.camera.importance(-wi)
        pdf = dist**2 / cos_cam
        f = _f(ctx, qs["mid"][ct], qs["ns"][ct], qs["ng"][ct], qs["wo"][ct], wi, IMPORTANCE)
        cos = np.abs(dot(qs["ns"][ct], wi))
        val = qs["beta"][ct] * f * (We * cos / np.maximum(pdf, 1e-300))[:, None]
        L[ct] = np.where(inside[:, None], val, 0.0)
        pixel[ct] = np.where(inside, ctx.camera.pixel_index(px, py), -1)
        pt["p"][ct], pt["ng"][ct], pt["kind"][ct] = cam_o, 0.0, 0
        vis_a[ct], vis_na[ct], vis_b[ct] = qs["p"][ct], qs["ng"][ct], cam_o
        need_vis[ct] = True

    # s >= 2, t >= 2: join two surface vertices.
    cg = ok & (s >= 2) & (t >= 2) & surf_pt & surf_qs
    if np.any(cg):
        d = qs["p"][cg] - pt["p"][cg]
        d2 = np.maximum(dot(d, d), 1e-300)
        dn = d / np.sqrt(d2)[:, None]
        f_pt = _f(ctx, pt["mid"][cg], pt["ns"][cg], pt["ng"][cg], pt["wo"][cg], dn, RADIANCE)
        f_qs = _f(ctx, qs["mid"][cg], qs["ns"][cg], qs["ng"][cg], qs["wo"][cg], -dn, IMPORTANCE)
        G = np.abs(dot(pt["ns"][cg], dn)) * np.abs(dot(qs["ns"][cg], dn)) / d2
        L[cg] = pt["beta"][cg] * f_pt * f_qs * qs["beta"][cg] * G[:, None]
        vis_a[cg], vis_na[cg], vis_b[cg], vis_nb[cg] = (pt["p"][cg], pt["ng"][cg],
                                                        qs["p"][cg], qs["ng"][cg])  # fmt: skip
        need_vis[cg] = True

    live = (c0 | c1 | ct | cg) & (L.max(axis=1) > 0)
    check = live & need_vis
    rays = int(np.count_nonzero(check))
    if rays:
        nb = vis_nb[check]
        blocked = ~ctx.accel.visible(vis_a[check], vis_na[check], vis_b[check],
                                     np.where((dot(nb, nb) > 0)[:, None], nb, 0.0))  # fmt: skip
        idx = np.nonzero(check)[0]
        live[idx[blocked]] = False
    if np.any(live):
        w = mis_weight(ctx, cam, lp, lanes, s, t, pt, ptm, qs, qsm, qs_pdf_fwd, delta_light, live)
        out_L[lanes[live]] = L[live] * w[:, None]
    pixel[~live] = -1
    out_pixel[lanes] = pixel
    return Connection(out_L, out_pixel, rays)


def mis_weight(ctx, cam: Subpaths, lp: Subpaths, lanes, s, t, pt, ptm, qs, qsm, qs_pdf_fwd,
               delta_light, live: np.ndarray) -> np.ndarray:  # fmt: skip
    """pbrt-v4's MISWeight for the connections in ``live`` (their subpaths are rows
    ``lanes[live]`` of cam and lp); returns (k,) weights."""
    idx = np.nonzero(live)[0]
    rows_all = lanes[idx]
    s, t = s[idx], t[idx]
    g = {k: {a: v[idx] for a, v in d.items()} for k, d in
         (("pt", pt), ("ptm", ptm), ("qs", qs), ("qsm", qsm))}  # fmt: skip
    pt, ptm, qs, qsm = g["pt"], g["ptm"], g["qs"], g["qsm"]
    k = idx.size
    c_fwd, c_rev, c_delta = cam.pdf_fwd[rows_all], cam.pdf_rev[rows_all], cam.delta[rows_all]
    l_fwd, l_rev, l_delta = lp.pdf_fwd[rows_all], lp.pdf_rev[rows_all], lp.delta[rows_all]
    rows = np.arange(k)
    i_pt, i_ptm = np.maximum(t - 1, 0), np.maximum(t - 2, 0)
    i_qs, i_qsm = np.maximum(s - 1, 0), np.maximum(s - 2, 0)
    has_ptm, has_qs, has_qsm = t >= 2, s >= 1, s >= 2

    # The resampled light vertex of s == 1 replaces light vertex 0.
    s1 = s == 1
    l_fwd[rows[s1], 0] = qs_pdf_fwd[idx][s1]
    c_delta[rows, i_pt] = False
    l_delta[rows[has_qs], i_qs[has_qs]] = False

    w_ptm = unit(ptm["p"] - pt["p"])
    w_qs = unit(qs["p"] - pt["p"])
    w_qsm = unit(qsm["p"] - qs["p"])
    is_light_qs = qs["kind"] == LIGHT
    # pt's reverse density: sampled from qs (s > 0) or as a light origin (s == 0).
    pdf_qs_to_pt = np.zeros(k)
    m = has_qs & is_light_qs
    if np.any(m):
        pdf_dir = _emission_pdf_dir(ctx, qs["light"][m].astype(np.int64), qs["ng"][m], -w_qs[m])
        pdf_qs_to_pt[m] = convert_density(pdf_dir, qs["p"][m], pt["p"][m], pt["ng"][m])
    m = has_qs & ~is_light_qs
    if np.any(m):
        pdf = _pdf(ctx, qs["mid"][m], qs["ns"][m], w_qsm[m], -w_qs[m])
        pdf_qs_to_pt[m] = convert_density(pdf, qs["p"][m], pt["p"][m], pt["ng"][m])
    m = ~has_qs
    if np.any(m):
        pdf_qs_to_pt[m] = _origin_pdf(ctx, pt["light"][m].astype(np.int64))
    c_rev[rows, i_pt] = pdf_qs_to_pt

    # ptm's reverse density: sampled from pt, which came from qs (or emitted, s == 0).
    pdf_pt_to_ptm = np.zeros(k)
    m = has_ptm & has_qs
    if np.any(m):
        pdf = _pdf(ctx, pt["mid"][m], pt["ns"][m], w_qs[m], w_ptm[m])
        pdf_pt_to_ptm[m] = convert_density(pdf, pt["p"][m], ptm["p"][m], ptm["ng"][m])
    m = has_ptm & ~has_qs
    if np.any(m):
        cos = np.maximum(dot(pt["ng"][m], w_ptm[m]), 0.0) / np.pi
        pdf_pt_to_ptm[m] = convert_density(cos, pt["p"][m], ptm["p"][m], ptm["ng"][m])
    c_rev[rows[has_ptm], i_ptm[has_ptm]] = pdf_pt_to_ptm[has_ptm]

    # qs's reverse density: sampled from pt (the camera when t == 1).
    if np.any(has_qs):
        pdf_pt_to_qs = np.zeros(k)
        m = has_qs & (t == 1)
        if np.any(m):
            pdf_dir = ctx.camera.pdf_direction(w_qs[m])
            pdf_pt_to_qs[m] = convert_density(pdf_dir, pt["p"][m], qs["p"][m], qs["ng"][m])
        m = has_qs & (t >= 2)
        if np.any(m):
            pdf = _pdf(ctx, pt["mid"][m], pt["ns"][m], pt["wo"][m], w_qs[m])
            pdf_pt_to_qs[m] = convert_density(pdf, pt["p"][m], qs["p"][m], qs["ng"][m])
        l_rev[rows[has_qs], i_qs[has_qs]] = pdf_pt_to_qs[has_qs]

    # qsm's reverse density: sampled from qs, which came from pt.
    if np.any(has_qsm):
        m = has_qsm
        pdf = _pdf(ctx, qs["mid"][m], qs["ns"][m], -w_qs[m], w_qsm[m])
        l_rev[rows[m], i_qsm[m]] = convert_density(pdf, qs["p"][m], qsm["p"][m], qsm["ng"][m])

    w = 1.0 / (1.0 + _ratio_sum(c_fwd, c_rev, c_delta, t, None)
               + _ratio_sum(l_fwd, l_rev, l_delta, s, delta_light[idx]))  # fmt: skip
    # Paths with a single edge have one strategy only: (0, 2), since (1, 1) is unused.
    return np.where(s + t == 2, 1.0, w)


def _ratio_sum(fwd, rev, delta, count, delta_light) -> np.ndarray:
    """Sum of r_i along one subpath (pbrt's two loops in MISWeight), vectorized.

    r_i = prod_{i <= j < count} rev_j / fwd_j (zeros remapped to 1). Camera side
    (delta_light None): i = count-1 .. 1. Light side: i = count-1 .. 0, where
    vertex 0 counts unless it is a delta light. A term counts only if neither
    vertex i nor i-1 is delta.
    """
    k, K = fwd.shape
    pos = np.arange(K)
    inside = pos[None, :] < count[:, None]
    ratio = np.where(rev != 0, rev, 1.0) / np.where(fwd != 0, fwd, 1.0)
    ratio = np.where(inside, ratio, 1.0)
    ri = np.cumprod(ratio[:, ::-1], axis=1)[:, ::-1]  # ri[:, i] = prod_{j >= i} ratio[:, j]
    prev_delta = np.empty_like(delta)
    prev_delta[:, 1:] = delta[:, :-1]
    prev_delta[:, 0] = True if delta_light is None else delta_light
    counts_term = inside & ~delta & ~prev_delta
    if delta_light is None:
        counts_term[:, 0] = False
    return np.where(counts_term, ri, 0.0).sum(axis=1)

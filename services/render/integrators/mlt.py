"""Veach's path-space Metropolis light transport (thesis ch. 11), chains in lockstep.

The state of a chain is a whole path (:mod:`mlt_path`); each step picks one
mutation per chain, with probabilities from ``RenderSettings.options``:

* ``options["mlt_mutations"]``: dict of relative weights, keys
  ``"bidir"`` (bidirectional mutation, Veach 11.3, the ergodic one),
  ``"lens"`` (lens perturbation), ``"caustic"`` (caustic perturbation),
  ``"multichain"`` (multi-chain perturbation: the lens edge, then each later
  specular chain), ``"lens_subpath"`` (lens subpath mutation). Defaults: bidir 0.3,
  lens 1, caustic 1, multichain 1, lens_subpath 0.5. A weight of 0 switches a
  mutation off; missing keys take the default. bidir must stay > 0 (ergodicity).
* ``options["mlt_lens_r1"]``, ``["mlt_lens_r2"]``: lens perturbation radii in pixels
  (default Mitsuba 0.6: 0.1 px and the radius covering 5% of the image).
* ``options["mlt_caustic_theta1"]``, ``["mlt_caustic_theta2"]``: caustic perturbation
  angles in radians (default Veach: 1e-4 and 0.1); ``["mlt_multichain_theta1"]``,
  ``["mlt_multichain_theta2"]`` the same for the multi-chain perturbation.

Acceptance a = min(1, f(y) T(y->x) / (f(x) T(x->y))) with f the luminance of the
path's measurement contribution; both y (weight a) and x (1 - a) are splatted as
C / f at their raster pixel (expected values). Chains start from the shared
resampled bootstrap (mmlt's: a BDPT (s, t) sample per path length, whose
resampled paths are distributed as f), and b is mmlt's estimate, so
image = film * b * pixels / mutations (kernel.assemble). A mutation that fails
(a miss, TIR where the old path refracted, a specular vertex landing on a diffuse
surface, leaving the image, ...) is a rejection; non-finite proposals are
rejected and counted in counts["nonfinite"].

* ``options["mlt_stratify_lens_subpath"]`` (default True): the lens subpath
  mutation's image points are stratified across the chains of a unit at each step
  (:func:`mlt_mutations.stratified_raster`; each chain's own points stay i.i.d.
  uniform, so nothing about a single chain changes but the numbers it draws).
* ``options["mlt_select_applicable"]`` (default True): pick among the mutations
  whose structural preconditions the path meets (:func:`applicable`); False picks
  by the weights alone, and an inapplicable pick is a rejection.
* ``options["separate_direct"]``: paths of 1-2 edges come from a path tracer
  (Veach's and Mitsuba's ``separateDirect``); unset, on when every light is a point
  or spot light (:func:`mlt_common.separate_direct`).

A chain never deletes a point/spot light vertex (see mlt_mutations), so chains do not move
between delta lights; with chains started in proportion to f this costs variance,
not bias.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..film import Film, deposit
from ..jit import kernel
from ..job import Budget
from . import mlt_mutations as mm
from . import mlt_perturb as mp
from .acceptance import acceptance, splat_weights
from .common import SceneContext
from .mlt_layout import Step, step_dims, step_uniforms
from .mlt_path import Measure, Paths, measure
from .pss import DOMAIN_CHAIN, DOMAIN_LENS_STRATA, stream_keys
from .subpath import camera_dims, camera_subpaths, light_dims, light_subpaths

MUTATIONS = ("bidir", "lens", "caustic", "multichain", "lens_subpath")
# bidir 0.3, not 1: its proposals mostly fail on caustics seen through specular
# surfaces (pool: 95 % fail), and the perturbations mix those paths better (60 s,
# relMSE with 1 / 0.3: pool 0.079 / 0.066, egg 0.0114 / 0.0095, door 0.0200 / 0.0202)
DEFAULT_WEIGHTS = {"bidir": 0.3, "lens": 1.0, "caustic": 1.0, "multichain": 1.0,
                   "lens_subpath": 0.5}  # fmt: skip


def mutation_weights(s: Any) -> np.ndarray:
    opts = (s.options or {}).get("mlt_mutations") or {}
    w = np.array([float(opts.get(k, DEFAULT_WEIGHTS[k])) for k in MUTATIONS])
    if np.any(w < 0) or w.sum() <= 0 or w[0] <= 0:
        bad = dict(zip(MUTATIONS, w, strict=True))
        raise ValueError(f"mlt: bad mutation weights {bad} (bidir must be > 0)")
    return w / w.sum()


@kernel
def applicable_lanes(mat, ld, P, spec, lum, out):
    """The body of :func:`applicable`, a lane per path."""
    K = spec.shape[1]
    for i in range(P.L.shape[0]):
        L = P.L[i]
        live = L >= 3 and lum[i] > 0.0
        mv = mm.lens_vertex(P, spec, i)
        out[i, 0] = True
        out[i, 1] = lum[i] > 0.0 and mm.lens_perturbable(mat, ld, P, i, mv)
        out[i, 2] = live and not spec[i, min(max(L - 2, 0), K - 1)]  # vertex 0 is never specular
        out[i, 3] = live and mv >= 1
        out[i, 4] = live and mm.lens_applicable(mat, P, i, mv)


def applicable(ctx: SceneContext, P: Paths, m: Measure) -> np.ndarray:
    """(n, 5) bool, in MUTATIONS order: the structural preconditions each mutation
    checks before it draws anything (Mitsuba 0.6's "suitability").

    A chain picks among the applicable mutations only, so e.g. a pool path
    L S D S E (seen through the water) never wastes a step on a lens or caustic
    perturbation that must fail. Correct for any deterministic rule, because the
    acceptance ratio carries P(kind | y) / P(kind | x) (0 if y could not pick it).
    """
    out = np.zeros((P.L.shape[0], len(MUTATIONS)), bool)
    applicable_lanes(ctx.scene.materials.kernel_data, ctx.lights.kernel_data, P, m.spec,
                     np.ascontiguousarray(m.lum), out)  # fmt: skip
    return out


@kernel
def metropolis(ok, ratio, lum_x, lum_y, u_acc, mx, my, sums, stats, a, wy, wx, acc, bad):
    """Accept y with a = min(1, f(y) T(y->x) / (f(x) T(x->y))) (ratio: the T ratio,
    ok: y is a valid proposal), splat y (weight a) and x (1 - a) as C / f, in lane
    order, y's first; accept where u_acc < a. bad[0] counts the proposals whose
    luminance or ratio is not finite (rejected: ratio_of cannot see a NaN, NaN > 0
    being False, so they are counted from the measure itself)."""
    n = ok.shape[0]
    for i in range(n):
        ai, Iy, nonfinite = acceptance(lum_x[i], lum_y[i], ratio[i], ok[i])
        if nonfinite:
            bad[0] += 1
        a[i] = ai
        wy[i], wx[i] = splat_weights(ai, lum_x[i], Iy)
        acc[i] = u_acc[i] < ai
    for i in range(n):
        if my.pixel[i] >= 0 and wy[i] > 0.0:
            w = wy[i]
            deposit(sums, stats, my.pixel[i], my.F[i, 0] * w, my.F[i, 1] * w, my.F[i, 2] * w)
    for i in range(n):
        if mx.pixel[i] >= 0 and wx[i] > 0.0:
            w = wx[i]
            deposit(sums, stats, mx.pixel[i], mx.F[i, 0] * w, mx.F[i, 1] * w, mx.F[i, 2] * w)


@kernel
def accept_rows(acc, X, Y, mx, my):
    """X[i] = Y[i] and mx[i] = my[i] where acc[i] (the vertices past Y's L are never
    read: every reader stops at L)."""
    for i in range(acc.shape[0]):
        if not acc[i]:
            continue
        X.L[i], mx.pixel[i] = Y.L[i], my.pixel[i]
        for c in range(3):
            mx.F[i, c] = my.F[i, c]
        mx.raster[i, 0], mx.raster[i, 1] = my.raster[i, 0], my.raster[i, 1]
        for v in range(Y.L[i]):
            X.mid[i, v], X.light[i, v] = Y.mid[i, v], Y.light[i, v]
            for c in range(3):
                X.p[i, v, c], X.ng[i, v, c], X.ns[i, v, c] = (
                    Y.p[i, v, c],
                    Y.ng[i, v, c],
                    Y.ns[i, v, c],
                )
            mx.p_light[i, v], mx.p_eye[i, v] = my.p_light[i, v], my.p_eye[i, v]
            mx.spec[i, v], mx.refl[i, v] = my.spec[i, v], my.refl[i, v]
            mx.lobe[i, v], mx.scale[i, v] = my.lobe[i, v], my.scale[i, v]


def selection_probs(probs: np.ndarray, app: np.ndarray) -> np.ndarray:
    """(n, 5) P(kind | path): the weights renormalized over the applicable kinds."""
    w = probs[None, :] * app
    return w / w.sum(axis=1, keepdims=True)


def start_paths_of(ctx: SceneContext, s: Any, index: np.ndarray, M: int) -> Paths:
    """The paths of bootstrap samples ``index`` (mmlt's (s, t) strategy samples)."""
    from . import mlt_common, mmlt

    n = index.size
    depth = 1 + index % M
    X = mlt_common.start_samples(ctx, s, index, depth, mmlt.dims(M), M)
    Dc, Dl = camera_dims(M), light_dims(M)
    Uc, Ul, Un = X[:, :Dc], X[:, Dc : Dc + Dl], X[:, Dc + Dl :]
    sl, tl, _ = mmlt.choose_strategy(depth, Un[:, 0], not ctx.lights.has_area)
    cam_ = ctx.camera
    raster = np.column_stack([Uc[:, 0] * cam_.width, Uc[:, 1] * cam_.height])
    cam = camera_subpaths(ctx, raster, Uc, tl)
    lp = light_subpaths(ctx, Ul, sl)
    K = M + 1
    P = Paths.empty(n, K)
    rows = np.arange(n)
    ok = (cam.count >= tl) & (lp.count >= sl) & (sl + tl >= 2)
    for i in range(K):
        m = ok & (i < sl)
        if np.any(m):
            r = rows[m]
            P.p[r, i], P.ng[r, i], P.ns[r, i] = lp.p[r, i], lp.ng[r, i], lp.ns[r, i]
            P.mid[r, i], P.light[r, i] = lp.mid[r, i], lp.light[r, i]
    m1 = ok & (sl == 1)
    if np.any(m1) and not ctx.lights.empty:
        r = rows[m1]
        ls = ctx.lights.sample_li(cam.p[r, tl[r] - 1], Un[r, 1], Un[r, 2:4])
        P.p[r, 0], P.ng[r, 0], P.ns[r, 0], P.light[r, 0] = ls.p, ls.n, ls.n, ls.light
    for j in range(K):
        m = ok & (j < tl)
        if np.any(m):
            r = rows[m]
            i = sl[r] + tl[r] - 1 - j
            P.p[r, i], P.ng[r, i], P.ns[r, i] = cam.p[r, j], cam.ng[r, j], cam.ns[r, j]
            P.mid[r, i], P.light[r, i] = cam.mid[r, j], cam.light[r, j]
    cam_v = ok
    r = rows[cam_v]
    P.ng[r, sl[r] + tl[r] - 1] = 0.0
    P.L[:] = np.where(ok, sl + tl, 0)
    return P


def run_unit(ctx: SceneContext, s: Any, unit: int, norm: Any, budget: Budget | None = None
             ) -> tuple[np.ndarray, dict[str, float]]:  # fmt: skip
    from .mlt_common import chains_per_unit, mutations_per_chain

    w, h, M = s.resolved(ctx.scene)
    cpu = chains_per_unit(s)
    chains = np.arange(unit * cpu, min((unit + 1) * cpu, s.chains))
    film = Film(w, h)
    stats = run_chains(ctx, s, chains, np.asarray(norm.chain_start)[chains],
                       mutations_per_chain(s, w * h), film, M, budget=budget,
                       first=unit == 0)  # fmt: skip
    stats["nonfinite"] += film.nonfinite
    return film.data, stats


def run_chains(ctx: SceneContext, s: Any, chains: np.ndarray, start: np.ndarray,
               n_mutations: int, film: Film, M: int, final: dict[str, Any] | None = None,
               start_paths: Paths | None = None, budget: Budget | None = None,
               first: bool = True) -> dict[str, float]:  # fmt: skip
    """Advance path-space chains (n,) in lockstep, splatting into film, until the
    budget's deadline if there is one (after one mutation if ``first``).

    ``final``, if given, receives the last state ("X": Paths, "m": Measure);
    ``start_paths`` (tests) replaces the bootstrap's start paths."""
    opts = s.options or {}
    probs = mutation_weights(s)
    cdf = np.cumsum(probs)
    r1, r2 = mp.lens_radii(ctx, opts.get("mlt_lens_r1"), opts.get("mlt_lens_r2"))
    th1 = float(opts.get("mlt_caustic_theta1", 1e-4))
    th2 = float(opts.get("mlt_caustic_theta2", 0.1))
    mth1 = float(opts.get("mlt_multichain_theta1", th1))
    mth2 = float(opts.get("mlt_multichain_theta2", th2))
    keys = stream_keys(s.seed, DOMAIN_CHAIN, chains)
    # one permutation stream per unit: a unit's chains are fixed, so is this key
    strata_key = stream_keys(s.seed, DOMAIN_LENS_STRATA, chains[:1])
    stratify = bool(opts.get("mlt_stratify_lens_subpath", True)) and chains.size > 1
    select = bool(opts.get("mlt_select_applicable", True))
    D = step_dims(M)
    # ---- chain state --------------------------------------------------------------
    X = start_paths_of(ctx, s, start, M) if start_paths is None else start_paths.copy()
    mx = measure(ctx, X)
    app_x = applicable(ctx, X, mx) if select else None  # (n, 5) mutations X can take
    # -------------------------------------------------------------------------------
    counts: dict[str, float] = {"mutations": 0.0, "accepted": 0.0, "nonfinite": 0.0,
                                "zero_start": float(np.sum(mx.lum <= 0))}  # fmt: skip
    for k in MUTATIONS:
        counts[f"{k}_proposed"] = 0.0
        counts[f"{k}_accepted"] = 0.0
        counts[f"{k}_failed"] = 0.0  # no valid proposal (rejected before the ratio)
    n = chains.size
    from .mlt_common import min_edges

    min_vertices = min_edges(s, ctx.scene)  # a path of L vertices has L - 1 edges
    Y = Paths.empty(n, X.K)  # the proposals, a row per chain (reused: rows are rewritten)
    k0, k_acc, k_mut = int(Step.KIND), int(Step.ACCEPT), int(Step.MUTATION)
    head, u = np.zeros((n, k_mut)), np.zeros((n, D - k_mut))
    a, wy, wx, acc = np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n, bool)
    W_, H_ = ctx.camera.width, ctx.camera.height
    for step in range(n_mutations):
        if budget is not None and budget.over() and not (first and step == 0):
            break
        step_uniforms(keys, step, D, head, u)
        if app_x is not None:
            px = selection_probs(probs, app_x)
            c = np.cumsum(px, axis=1)
            kind = np.minimum((c <= head[:, k0:k0 + 1] * c[:, -1:]).sum(axis=1),
                              len(MUTATIONS) - 1)  # fmt: skip
        else:
            kind = np.minimum(np.searchsorted(cdf, head[:, k0] * cdf[-1], side="right"),
                              len(cdf) - 1)  # fmt: skip
        covered = np.zeros(n, bool)
        drafts: list[tuple[str, np.ndarray, mm.Draft]] = []
        for ki, name in enumerate(MUTATIONS):
            sel = kind == ki
            if probs[ki] == 0 or not sel.any():
                continue
            if name == "bidir":
                prop = mm.bidirectional(ctx, X, mx, u, sel, Y, M)
            elif name == "lens_subpath":
                if stratify:  # only this mutation's chains read these columns
                    idx = np.nonzero(sel)[0]
                    u[idx, 0:2] = mm.stratified_raster(strata_key, step, u[:, 0:2], W_, H_)[idx]
                prop = mm.lens_subpath(ctx, X, mx, u, sel, Y, M)
            elif name == "lens":
                prop = mp.lens(ctx, X, mx, u, sel, Y, r1, r2)
            elif name == "caustic":
                prop = mp.caustic(ctx, X, mx, u, sel, Y, th1, th2)
            elif name == "multichain":
                prop = mp.multichain(ctx, X, mx, u, sel, Y, r1, r2, mth1, mth2)
            else:
                continue
            covered |= sel
            drafts.append((name, sel, prop))
            counts[f"{name}_proposed"] += float(np.count_nonzero(sel))
        Y.L[~covered] = 0
        my = measure(ctx, Y)  # one call for every mutation's proposals
        ratio = np.zeros(n)
        ok = np.zeros(n, bool)
        for name, sel, prop in drafts:
            r, g = prop.ratio_of(my)
            ratio = np.where(sel, r, ratio)
            ok |= sel & g
            counts[f"{name}_failed"] += float(np.count_nonzero(sel & ~g))
        ok &= min_vertices < Y.L  # separate_direct: the chains carry no short paths
        if app_x is not None:  # rows are independent: Y's failed rows are harmless
            app_y = applicable(ctx, Y, my)
            py = selection_probs(probs, app_y)
            lanes = np.arange(n)
            ratio = np.where(ok, ratio * (py[lanes, kind] / px[lanes, kind]), ratio)
        bad = np.zeros(1, np.int64)
        metropolis(ok, ratio, np.ascontiguousarray(mx.lum), np.ascontiguousarray(my.lum),
                   head[:, k_acc].copy(), mx, my, film.sums, film.stats, a, wy, wx, acc,
                   bad)  # fmt: skip
        counts["nonfinite"] += float(bad[0])
        accept_rows(acc, X, Y, mx, my)
        if app_x is not None:
            app_x[acc] = app_y[acc]
        counts["mutations"] += float(n)
        counts["accepted"] += float(np.count_nonzero(acc))
        for ki, name in enumerate(MUTATIONS):
            counts[f"{name}_accepted"] += float(np.count_nonzero(acc & (kind == ki)))
    if final is not None:
        final["X"], final["m"] = X, mx
    return counts

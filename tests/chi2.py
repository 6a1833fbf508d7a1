"""Pearson chi-square goodness-of-fit test for samplers of directions (unit 3-vectors).

Modelled on Mitsuba 3's ``ChiSquareTest`` (src/python/python/chi2.py): draw samples,
histogram them on a (theta, phi) grid over the whole sphere, integrate the claimed pdf
over every cell numerically (Gauss-Legendre, ``ires`` x ``ires`` nodes per cell, with
the sin(theta) Jacobian), pool cells whose expected count is below ``min_expected``
(in order of increasing expectation, as Mitsuba does) and compute the p-value of the
chi-square statistic with ``scipy.stats.chi2``.

Usage::

    p_value, details = chi2_test(sample_fn, pdf_fn, n_samples=200_000,
                                 res_theta=64, res_phi=128, seed=1)
    assert p_value > sidak(0.01, test_count), details["messages"]

``sample_fn(u)`` gets ``u`` (n, sample_dim) uniforms in [0, 1) and returns directions
(n, 3), or ``(directions, valid)`` where ``valid`` is a bool or 0/1 weight per sample;
invalid samples are not counted (their probability mass is the part of the pdf that
integrates to less than 1). ``pdf_fn(dirs)`` maps (m, 3) unit directions to (m,)
solid-angle densities.

Sanity checks that make the test fail outright (p_value = 0.0, reasons in
``details["messages"]``): non-finite or non-unit valid directions, negative or
non-finite pdf values, samples in a cell whose expected count is 0, a pdf integral
above 1 + ``integral_tol``, a pdf integral inconsistent with the fraction of valid
samples (beyond 5 binomial standard errors + ``integral_tol``), or, if
``expected_total`` is given, ``|integral - expected_total| > integral_tol``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from scipy import stats

__all__ = ["chi2_test", "sidak"]


def sidak(significance: float, test_count: int) -> float:
    """Per-test level so that ``test_count`` independent tests have overall ``significance``."""
    return 1.0 - (1.0 - significance) ** (1.0 / test_count)


def _directions(theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
    st = np.sin(theta)
    return np.column_stack([st * np.cos(phi), st * np.sin(phi), np.cos(theta)])


def _integrate_pdf(pdf_fn, res_theta: int, res_phi: int, ires: int) -> np.ndarray:
    """(res_theta, res_phi) array of the pdf integrated over each cell (solid angle)."""
    x, w = np.polynomial.legendre.leggauss(ires)
    x, w = 0.5 * (x + 1.0), 0.5 * w  # on [0, 1]
    dt, dp = np.pi / res_theta, 2.0 * np.pi / res_phi
    t = ((np.arange(res_theta)[:, None] + x[None, :]) * dt).ravel()  # (res_theta*ires,)
    p = ((np.arange(res_phi)[:, None] + x[None, :]) * dp - np.pi).ravel()
    wt = np.tile(w, res_theta) * dt * np.sin(t)
    wp = np.tile(w, res_phi) * dp
    out = np.empty((res_theta, res_phi))
    rows = max(1, 400_000 // (ires * res_phi * ires))  # theta rows per pdf_fn call
    for r0 in range(0, res_theta, rows):
        r1 = min(res_theta, r0 + rows)
        tt = t[r0 * ires : r1 * ires]
        T, P = np.meshgrid(tt, p, indexing="ij")
        vals = np.asarray(pdf_fn(_directions(T.ravel(), P.ravel())), dtype=np.float64)
        vals = vals.reshape(T.shape)
        if not np.all(np.isfinite(vals)) or np.any(vals < 0):
            bad = np.where(np.isfinite(vals), np.minimum(vals, 0.0), -np.inf)
            raise ValueError(f"pdf_fn returned negative or non-finite values (min {bad.min()})")
        vals = vals * wt[r0 * ires : r1 * ires, None] * wp[None, :]
        out[r0:r1] = vals.reshape(r1 - r0, ires, res_phi, ires).sum(axis=(1, 3))
    return out


def _pooled_chi2(obs: np.ndarray, exp: np.ndarray, min_expected: float):
    """Chi-square statistic with Mitsuba-style pooling of low-expectation cells."""
    keep = ~((exp == 0) & (obs == 0))
    obs, exp = obs[keep], exp[keep]
    order = np.argsort(exp, kind="stable")
    obs, exp = obs[order], exp[order]
    low = exp < min_expected
    o_pool, e_pool = [], []
    acc_o = acc_e = 0.0
    for o, e in zip(obs[low], exp[low], strict=True):  # loop over cells, not samples
        acc_o += o
        acc_e += e
        if acc_e >= min_expected:
            o_pool.append(acc_o)
            e_pool.append(acc_e)
            acc_o = acc_e = 0.0
    if acc_e > 0 or acc_o > 0:
        if e_pool:  # fold the remainder into the last pooled cell
            o_pool[-1] += acc_o
            e_pool[-1] += acc_e
        else:
            o_pool.append(acc_o)
            e_pool.append(acc_e)
    o_all = np.concatenate([obs[~low], o_pool])
    e_all = np.concatenate([exp[~low], e_pool])
    with np.errstate(divide="ignore", invalid="ignore"):
        terms = np.where(e_all > 0, (o_all - e_all) ** 2 / e_all, np.inf)
    stat = float(terms.sum()) if terms.size else 0.0
    return stat, int(e_all.size) - 1, int(low.sum()), len(e_pool)


def chi2_test(
    sample_fn: Callable[[np.ndarray], Any],
    pdf_fn: Callable[[np.ndarray], np.ndarray],
    n_samples: int,
    res_theta: int,
    res_phi: int,
    seed: int,
    *,
    sample_dim: int = 3,
    ires: int = 10,
    min_expected: float = 5.0,
    expected_total: float | None = None,
    integral_tol: float = 1e-3,
) -> tuple[float, dict[str, Any]]:
    """Run the test; returns ``(p_value, details)`` (p_value 0.0 if a sanity check fails).

    ``details`` holds: ``stat``, ``dof``, ``pdf_integral``, ``sample_fraction`` (valid
    samples / n_samples), ``pooled_in``/``pooled_out`` (cells merged / produced),
    ``histogram`` and ``expected`` ((res_theta, res_phi) counts), ``ok`` (sanity checks
    passed) and ``messages`` (str).
    """
    msgs: list[str] = []
    rng = np.random.Generator(np.random.Philox(key=seed))
    u = rng.random((n_samples, sample_dim))
    out = sample_fn(u)
    if isinstance(out, tuple):
        dirs, w = out
        w = np.asarray(w, dtype=np.float64).reshape(n_samples)
    else:
        dirs, w = out, np.ones(n_samples)
    dirs = np.asarray(dirs, dtype=np.float64).reshape(n_samples, 3)
    ok = True
    if np.any(w < 0) or not np.all(np.isfinite(w)):
        msgs.append("negative or non-finite sample weights")
        ok = False
    used = w > 0
    d = dirs[used]
    if not np.all(np.isfinite(d)):
        msgs.append("non-finite directions among valid samples")
        ok = False
        d = np.nan_to_num(d)
    norm_err = np.abs(np.linalg.norm(d, axis=1) - 1.0) if d.size else np.zeros(0)
    if norm_err.size and norm_err.max() > 1e-6:
        msgs.append(f"non-unit directions among valid samples (max |len-1| {norm_err.max():.3g})")
        ok = False

    theta = np.arccos(np.clip(d[:, 2], -1.0, 1.0))
    phi = np.arctan2(d[:, 1], d[:, 0])
    it = np.clip((theta * (res_theta / np.pi)).astype(np.int64), 0, res_theta - 1)
    ip = np.clip(((phi + np.pi) * (res_phi / (2 * np.pi))).astype(np.int64), 0, res_phi - 1)
    hist = np.bincount(it * res_phi + ip, weights=w[used], minlength=res_theta * res_phi)
    hist = hist.reshape(res_theta, res_phi)

    try:
        integral = _integrate_pdf(pdf_fn, res_theta, res_phi, ires)
    except ValueError as e:
        msgs.append(str(e))
        return 0.0, {"ok": False, "messages": "\n".join(msgs), "histogram": hist}
    expected = integral * n_samples
    pdf_integral = float(integral.sum())
    frac = float(hist.sum() / n_samples)
    se = np.sqrt(max(frac * (1.0 - frac), 1.0 / n_samples) / n_samples)
    if pdf_integral > 1.0 + integral_tol:
        msgs.append(f"pdf integrates to {pdf_integral:.6f} > 1")
        ok = False
    if abs(pdf_integral - frac) > 5.0 * se + integral_tol:
        msgs.append(
            f"pdf integral {pdf_integral:.6f} disagrees with the valid-sample fraction "
            f"{frac:.6f} (5 se = {5 * se:.2g})"
        )
        ok = False
    if expected_total is not None and abs(pdf_integral - expected_total) > integral_tol:
        msgs.append(f"pdf integral {pdf_integral:.6f} != expected total {expected_total}")
        ok = False
    stray = (expected == 0) & (hist > 0)
    if np.any(stray):
        msgs.append(f"{int(hist[stray].sum())} samples fell in cells with expected count 0")
        ok = False

    stat, dof, pooled_in, pooled_out = _pooled_chi2(hist.ravel(), expected.ravel(), min_expected)
    if dof < 1:
        msgs.append(f"too few degrees of freedom ({dof})")
        ok = False
    p_value = float(stats.chi2.sf(stat, dof)) if dof >= 1 else 0.0
    msgs.append(
        f"chi2 = {stat:.1f}, dof = {dof}, p = {p_value:.4g}; pdf integral = {pdf_integral:.6f}, "
        f"valid fraction = {frac:.6f}; pooled {pooled_in} cells into {pooled_out}"
    )
    if not ok:
        p_value = 0.0
    details = {
        "stat": stat,
        "dof": dof,
        "p_value": p_value,
        "pdf_integral": pdf_integral,
        "sample_fraction": frac,
        "pooled_in": pooled_in,
        "pooled_out": pooled_out,
        "histogram": hist,
        "expected": expected,
        "ok": ok,
        "messages": "\n".join(msgs),
    }
    return p_value, details

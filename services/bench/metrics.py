"""Image error metrics and the convergence-rate fit.

All metrics take (H, W, 3) linear RGB arrays (any float dtype) and compute in float64.

* ``relmse``: pbrt's MRSE, mean over pixels and channels of (v - ref)^2 / (ref + eps)^2
  with eps = 0.01.
* ``rmse``: sqrt(mean((v - ref)^2)).
* ``mean_abs_rel``: mean of |v - ref| / (ref + eps).
* ``hdr_flip``: mean HDR-FLIP (NVIDIA's ``flip-evaluator``) or None when not installed.

A reference rendered with finite samples has error of its own. For independent render
and reference, E[relMSE(render, ref)] = relMSE(render) + floor, where the floor is the
reference's own relMSE, estimated from the spread of its independent parts
(:func:`reference_floor`). :func:`fit_slope` fits log(error) against log(time).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

EPS = 0.01


def _f64(a: np.ndarray) -> np.ndarray:
    return np.asarray(a, dtype=np.float64)[..., :3]


def relmse(img: np.ndarray, ref: np.ndarray, eps: float = EPS) -> float:
    v, r = _f64(img), _f64(ref)
    return float(np.mean((v - r) ** 2 / (r + eps) ** 2))


def rmse(img: np.ndarray, ref: np.ndarray) -> float:
    v, r = _f64(img), _f64(ref)
    return float(math.sqrt(np.mean((v - r) ** 2)))


def mean_abs_rel(img: np.ndarray, ref: np.ndarray, eps: float = EPS) -> float:
    v, r = _f64(img), _f64(ref)
    return float(np.mean(np.abs(v - r) / (r + eps)))


def flip_available() -> bool:
    try:
        import flip_evaluator  # noqa: F401
    except ImportError:
        return False
    return True


def hdr_flip(img: np.ndarray, ref: np.ndarray) -> float | None:
    """Mean HDR-FLIP error, or None if ``flip-evaluator`` is not installed."""
    try:
        import flip_evaluator as flip
    except ImportError:
        return None
    r = np.ascontiguousarray(np.clip(np.nan_to_num(_f64(ref)), 0, None), dtype=np.float32)
    v = np.ascontiguousarray(np.clip(np.nan_to_num(_f64(img)), 0, None), dtype=np.float32)
    if not np.any(r > 0):
        return None
    _, mean, _ = flip.evaluate(r, v, "HDR", applyMagma=False)
    return float(mean)


def reference_floor(parts: np.ndarray, eps: float = EPS) -> dict[str, float]:
    """The reference's own expected errors, from K independent renders (K, H, W, 3).

    The reference is their mean; the variance of that mean per pixel is the sample
    variance over the parts divided by K. Returns the expected relMSE and MSE of the
    reference against the truth (the floors to subtract from measured errors).
    """
    p = np.asarray(parts, dtype=np.float64)[..., :3]
    k = p.shape[0]
    ref = p.mean(axis=0)
    var_mean = p.var(axis=0, ddof=1) / k
    return {
        "floor_relmse": float(np.mean(var_mean / (ref + eps) ** 2)),
        "floor_mse": float(np.mean(var_mean)),
    }


def errors(img: np.ndarray, ref: np.ndarray, floor: dict[str, float] | None = None,
           flip: bool = True) -> dict[str, float | None]:  # fmt: skip
    """Every metric, plus floor-corrected relMSE/RMSE when the reference's floor is known."""
    out: dict[str, float | None] = {
        "relmse": relmse(img, ref),
        "rmse": rmse(img, ref),
        "mean_abs_rel": mean_abs_rel(img, ref),
        "flip": hdr_flip(img, ref) if flip else None,
        "nonfinite_pixels": float(np.count_nonzero(~np.isfinite(np.asarray(img)))),
    }
    fr = (floor or {}).get("floor_relmse", 0.0)
    fm = (floor or {}).get("floor_mse", 0.0)
    rel = float(out["relmse"] or 0.0)
    # Never let the correction remove more than 90%: a corrected value that small means
    # the render is as good as the reference, and the point is flagged by the caller.
    out["relmse_corrected"] = max(rel - fr, 0.1 * rel)
    out["rmse_corrected"] = math.sqrt(max(float(out["rmse"] or 0.0) ** 2 - fm, 0.01 * rel))
    out["floor_share"] = fr / rel if rel > 0 else float("nan")
    return out


@dataclass
class SlopeFit:
    slope: float
    intercept: float
    r2: float
    n: int

    def predict(self, t: float) -> float:
        return math.exp(self.intercept) * t**self.slope


def fit_slope(t: np.ndarray | list[float], e: np.ndarray | list[float]) -> SlopeFit:
    """Least-squares fit of log(e) = intercept + slope * log(t) (positive finite points)."""
    t = np.asarray(t, dtype=np.float64)
    e = np.asarray(e, dtype=np.float64)
    ok = np.isfinite(t) & np.isfinite(e) & (t > 0) & (e > 0)
    x, y = np.log(t[ok]), np.log(e[ok])
    if x.size < 2 or np.ptp(x) == 0:
        return SlopeFit(float("nan"), float("nan"), float("nan"), int(x.size))
    slope, icpt = np.polyfit(x, y, 1)
    res = y - (icpt + slope * x)
    ss = float(np.sum((y - y.mean()) ** 2))
    r2 = 1.0 - float(np.sum(res**2)) / ss if ss > 0 else 1.0
    return SlopeFit(float(slope), float(icpt), r2, int(x.size))


def slope_margin(slopes_by_seed: dict[str, list[float]], k: float = 3.0,
                 minimum: float = 0.15) -> tuple[float, float]:  # fmt: skip
    """(margin, sigma) from slopes of the same (scene, integrator) under different seeds.

    sigma is the pooled standard deviation of one slope estimate, from the within-group
    sample variances; the margin is k * sigma (but at least ``minimum``), so a correct
    integrator passes ``slope <= -1 + margin`` with probability ~99.9% (one-sided 3 sigma).
    """
    num, den = 0.0, 0
    for vals in slopes_by_seed.values():
        v = np.asarray([x for x in vals if np.isfinite(x)], dtype=np.float64)
        if v.size >= 2:
            num += float(np.sum((v - v.mean()) ** 2))
            den += v.size - 1
    sigma = math.sqrt(num / den) if den else float("nan")
    margin = max(k * sigma, minimum) if den else float("nan")
    return margin, sigma


def false_color(img: np.ndarray, ref: np.ndarray, eps: float = EPS,
                vmax: float = 1.0) -> np.ndarray:  # fmt: skip
    """(H, W, 3) uint8 false-color map of the per-pixel relative error
    |v - ref| / (ref + eps), averaged over channels, clipped at ``vmax`` (magma)."""
    from matplotlib import colormaps

    v, r = _f64(img), _f64(ref)
    e = np.nan_to_num(np.mean(np.abs(v - r) / (r + eps), axis=-1), nan=vmax, posinf=vmax)
    rgba = colormaps["magma"](np.clip(e / vmax, 0.0, 1.0))
    return (rgba[..., :3] * 255 + 0.5).astype(np.uint8)

"""Matplotlib figures: error against time (log-log) per scene, and the contact sheet."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from mltfarm.services.render.imageio import tonemap_srgb  # noqa: E402

from . import metrics  # noqa: E402

COLORS = {"pt": "tab:blue", "bdpt": "tab:orange", "pssmlt": "tab:green", "mmlt": "tab:red",
          "mlt": "tab:purple"}  # fmt: skip


def error_vs_time(rows: list[dict[str, Any]], scene: str, out: Path,
                  key: str = "relmse_corrected") -> Path:  # fmt: skip
    """One log-log panel: error against render wall seconds, a line per integrator (and
    seed), with the fitted slope in the legend and a dashed slope -1 guide."""
    fig, ax = plt.subplots(figsize=(6.4, 4.4), dpi=110)
    sel = [r for r in rows if r["scene"] == scene]
    for integ in dict.fromkeys(r["integrator"] for r in sel):
        for j, seed in enumerate(dict.fromkeys(r["seed"] for r in sel if r["integrator"] == integ)):
            pts = sorted((r["seconds"], r[key]) for r in sel
                         if r["integrator"] == integ and r["seed"] == seed)  # fmt: skip
            t, e = np.array(pts).T
            fit = metrics.fit_slope(t, e)
            ax.loglog(t, e, "o-" if j == 0 else "s--", color=COLORS.get(integ, "k"),
                      alpha=1.0 if j == 0 else 0.6,
                      label=f"{integ} seed {int(seed)} (time slope {fit.slope:+.2f})")  # fmt: skip
    ts = np.array([r["seconds"] for r in sel], dtype=float)
    es = np.array([r[key] for r in sel], dtype=float)
    if ts.size:
        t0, e0 = float(np.exp(np.log(ts).mean())), float(np.exp(np.log(es).max()))
        tt = np.array([ts.min(), ts.max()])
        ax.loglog(tt, e0 * (tt / t0) ** -1.0, "k:", lw=1, label="slope -1")
    ax.set_xlabel("render wall time [s]")
    ax.set_ylabel("relMSE (reference floor subtracted)" if key == "relmse_corrected" else key)
    ax.set_title(f"{scene}: error against time")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out


def _exposure(ref: np.ndarray) -> float:
    lum = np.asarray(ref, dtype=np.float64)[..., :3].mean(axis=-1)
    hi = float(np.percentile(lum, 99)) if lum.size else 1.0
    return 1.0 / hi if hi > 0 else 1.0


def contact_sheet(entries: list[dict[str, Any]], out: Path) -> Path:
    """Rows of render | reference | false-color relative error (|v-ref|/(ref+0.01),
    clipped at 1). Each entry: scene, integrator, seconds, image, reference, relmse."""
    n = max(len(entries), 1)
    fig, axes = plt.subplots(n, 3, figsize=(9, 2.3 * n), dpi=100, squeeze=False)
    for row, e in zip(axes, entries, strict=False):
        k = _exposure(e["reference"])
        row[0].imshow(tonemap_srgb(e["image"], k), interpolation="nearest")
        row[0].set_title(f"{e['scene']} {e['integrator']} {e['seconds']:.1f}s", fontsize=8)
        row[1].imshow(tonemap_srgb(e["reference"], k), interpolation="nearest")
        row[1].set_title("reference", fontsize=8)
        row[2].imshow(metrics.false_color(e["image"], e["reference"]), interpolation="nearest")
        row[2].set_title(f"rel. error (0..1), relMSE {e['relmse']:.3g}", fontsize=8)
        for ax in row:
            ax.set_axis_off()
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out

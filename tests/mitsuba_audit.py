"""Render one small Mitsuba 3 XML scene in Mitsuba itself and in mltfarm, and compare
the image means (issue 19: every default of the XML importer must be Mitsuba 3's).

A :class:`Case` is a scene that leaves one default unset. Mitsuba renders the XML as
written (``scalar_rgb``, ``mi.render`` once per seed); mltfarm imports the same file
and renders it with ``pt`` through the kernel API (plan, run_unit, merge_films,
assemble). A *flip* is the same scene with the default replaced by a plausible wrong
value, written explicitly into the XML that only mltfarm renders: it shows that the
comparison detects that wrong default.

Statistics: each renderer gives one luminance image mean per seed; their spread is
the measured standard error of each side (K - 1 dof), combined by Welch's formula.
The agreement criterion is the issue's: the means agree within ``TOL`` = 0.2 %. A
comparison is only *decisive* if the noise cannot move the difference across that
band: ``t_crit * sigma <= TOL``, with ``t_crit`` the two-sided t quantile at the
Welch dof and a Sidak level of ``ALPHA`` = 1 % over the ``family`` of comparisons
(every default and every flip). A test asserts both; a flip must differ by more
than ``TOL + t_crit * sigma``.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from reference_tools import LUMINANCE, MeanSE, render, sidak, welch
from scipy import stats

TOL = 0.002
ALPHA = 0.01

FILM = '<film type="hdrfilm"><integer name="width" value="{w}"/>' \
       '<integer name="height" value="{h}"/>{rfilter}</film>'  # fmt: skip
BOX = '<rfilter type="box"/>'


def sensor(w: int = 128, h: int = 96, fov: str = '<float name="fov" value="40"/>',
           film: str | None = None, origin: str = "0, 0, 2.5", target: str = "0, 0, 0",
           up: str = "0, 1, 0") -> str:  # fmt: skip
    """A perspective sensor; Mitsuba's ``multijitter`` sampler (ours ignores the type)."""
    film = FILM.format(w=w, h=h, rfilter=BOX) if film is None else film
    return (
        f'<sensor type="perspective">{fov}<transform name="to_world">'
        f'<lookat origin="{origin}" target="{target}" up="{up}"/></transform>'
        f'<sampler type="multijitter"/>{film}</sensor>'
    )


def depth(n: int) -> str:
    return f'<integrator type="path"><integer name="max_depth" value="{n}"/></integrator>'


@dataclass
class Case:
    """A scene that leaves one Mitsuba default unset.

    ``body`` holds the shapes and emitters; ``flips`` maps a name to an (old, new)
    substitution in the whole XML that puts a wrong default in explicitly.
    ``spp`` is per seed for (Mitsuba, mltfarm); ``seeds`` per renderer.
    """

    name: str
    body: str
    sensor: str = field(default_factory=sensor)
    integrator: str = depth(2)
    flips: dict[str, tuple[str, str]] = field(default_factory=dict)
    spp: tuple[int, int] = (4, 1)
    seeds: int = 6
    meshes: tuple[str, ...] = ()  # mesh files to write next to the XML (see write_meshes)

    def xml(self, flip: str | None = None) -> str:
        text = f'<scene version="3.0.0">\n{self.integrator}\n{self.sensor}\n{self.body}\n</scene>\n'
        if flip is not None:
            old, new = self.flips[flip]
            assert text.count(old) == 1, f"{self.name}: flip {flip!r} does not apply once"
            text = text.replace(old, new)
        return text

    def write(self, directory: Path, flip: str | None = None) -> Path:
        directory.mkdir(parents=True, exist_ok=True)
        write_meshes(directory, self.meshes)
        path = directory / f"{self.name}{'_' + flip if flip else ''}.xml"
        path.write_text(self.xml(flip))
        return path


def write_meshes(directory: Path, names: tuple[str, ...]) -> None:
    """``ico.obj`` / ``ico.ply``: a once-subdivided icosphere (42 vertices, 80 faces)
    without normals, so both renderers must compute (or not) its vertex normals;
    ``ico_n.ply``: the same with the sphere's normals; ``quad.ply``: the rectangle's
    two triangles, without normals."""
    import trimesh
    from mltfarm.services.render.scene import shapes
    from mltfarm.services.render.scene.mitsuba_export import write_ply

    mesh = trimesh.creation.icosphere(subdivisions=1)
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    for name in names:
        if name == "quad.ply":
            write_ply(directory / name, *shapes.rectangle()[:2])
        elif name == "ico_n.ply":
            write_ply(directory / name, v, f, v / np.linalg.norm(v, axis=1, keepdims=True))
        elif name.endswith(".ply"):
            write_ply(directory / name, v, f)
        else:
            lines = [f"v {x:.17g} {y:.17g} {z:.17g}" for x, y, z in v]
            lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in f]
            (directory / name).write_text("\n".join(lines) + "\n")


# -- rendering ------------------------------------------------------------------------------


def import_mitsuba():  # type: ignore[no-untyped-def]
    """Mitsuba in scalar_rgb; under CI=true a missing Mitsuba fails instead of skipping."""
    import pytest

    if os.environ.get("CI") == "true":
        import mitsuba
    else:
        mitsuba = pytest.importorskip("mitsuba")
    mitsuba.set_variant("scalar_rgb")
    return mitsuba


def mitsuba_means(mi, path: Path, spp: int, seeds: range,  # type: ignore[no-untyped-def]
                  shapes: list | None = None) -> np.ndarray:  # fmt: skip
    """(K, 3) float64 image means, one Mitsuba render per seed; appends the image
    shapes (H, W) to ``shapes`` if given."""
    scene = mi.load_file(str(path))
    out = []
    for s in seeds:
        img = np.array(mi.render(scene, seed=s, spp=spp), dtype=np.float64)[..., :3]
        out.append(img.mean(axis=(0, 1)))
        if shapes is not None:
            shapes.append(img.shape[:2])
    return np.array(out)


def our_means(path: Path, spp: int, seeds: range) -> np.ndarray:
    """(K, 3) float64 image means, one mltfarm ``pt`` render per seed."""
    from mltfarm.services.render import kernel

    scene = kernel.load_job_scene(path)
    return np.array([render(scene, "pt", spp, s).astype(np.float64).mean(axis=(0, 1))
                     for s in seeds])  # fmt: skip


@dataclass
class Agreement:
    ours: MeanSE
    ref: MeanSE
    rel: float  # ours / ref - 1, luminance
    sigma: float  # standard error of rel
    t_crit: float  # Sidak-corrected two-sided t quantile at the Welch dof

    @property
    def z(self) -> float:
        if self.sigma > 0:
            return self.rel / self.sigma
        return 0.0 if self.rel == 0 else math.copysign(math.inf, self.rel)

    @property
    def decisive(self) -> bool:
        return self.t_crit * self.sigma <= TOL

    def summary(self) -> str:
        return (f"ours {float(self.ours.mean):.6g} +- {float(self.ours.se):.2g}, Mitsuba "
                f"{float(self.ref.mean):.6g} +- {float(self.ref.se):.2g}: rel {self.rel:+.4%}"
                f" +- {self.sigma:.3%} (z {self.z:+.1f}, t_crit {self.t_crit:.2f})")  # fmt: skip


def agreement(ours: np.ndarray, ref: np.ndarray, family: int) -> Agreement:
    """Compare (K, 3) per-seed means by luminance; ``family``: comparisons in the test."""
    a, b = MeanSE.of(ours @ LUMINANCE), MeanSE.of(ref @ LUMINANCE)
    z, dof = welch(a, b)
    rel = float(a.mean / b.mean - 1)
    sigma = float(np.sqrt(a.se**2 + b.se**2) / abs(b.mean))  # first order in the ratio
    t_crit = float(stats.t.isf(sidak(ALPHA, family) / 2, max(float(dof), 1.0)))
    return Agreement(a, b, rel, sigma, t_crit)


_MITSUBA: dict[str, np.ndarray] = {}  # Mitsuba's per-seed means by case (deterministic)


def run_case(mi, case: Case, directory: Path, family: int,  # type: ignore[no-untyped-def]
             flip: str | None = None) -> Agreement:  # fmt: skip
    """Mitsuba renders the case as written (once per session), mltfarm the (possibly
    flipped) XML, with other seeds."""
    spp_mi, spp_ours = case.spp
    path = case.write(directory)
    if case.name not in _MITSUBA:
        _MITSUBA[case.name] = mitsuba_means(mi, path, spp_mi, range(case.seeds))
    ours = our_means(case.write(directory, flip), spp_ours, range(100, 100 + case.seeds))
    return agreement(ours, _MITSUBA[case.name], family)

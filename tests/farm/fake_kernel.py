"""A small stand-in for mltfarm.services.render.kernel with the same contract.

Scenes are real (the native JSON format through the scene compiler); renders are fake but
deterministic: every unit's film is a pure function of (scene hash, settings, unit, b).
``MLTFARM_FAKE_UNIT_SECONDS`` makes each unit sleep (to kill workers mid-task), and
``MLTFARM_FAKE_FAIL_UNIT`` makes that unit index raise.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# The kernel's own settings, plan and unit-result types, so the farm parses and plans job
# settings and encodes results exactly as with the real kernel (a copy here had drifted:
# chains defaulted to 256).
from mltfarm.services.render.kernel import (  # noqa: F401 (kernel API)
    AUTO,
    Budget,
    Plan,
    RenderSettings,
    UnitResult,
)


class NoLightError(RuntimeError):
    pass


def _blob(obj) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **obj)
    return buf.getvalue()


def _unblob(data: bytes) -> dict:
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


@dataclass
class BootstrapPart:
    weights: np.ndarray

    def to_bytes(self) -> bytes:
        return _blob({"w": self.weights})

    @staticmethod
    def from_bytes(b: bytes) -> BootstrapPart:
        return BootstrapPart(_unblob(b)["w"])


@dataclass
class Normalization:
    b: float

    def to_bytes(self) -> bytes:
        return json.dumps({"b": self.b}).encode()

    @staticmethod
    def from_bytes(b: bytes) -> Normalization:
        return Normalization(float(json.loads(b)["b"]))


TINY = {
    "name": "tiny",
    "film": {"width": 16, "height": 12},
    "materials": {"white": {"type": "diffuse"}},
    "shapes": [
        {"type": "rectangle", "material": "white"},
        {
            "type": "rectangle",
            "material": "white",
            "emission": [1, 1, 1],
            "to_world": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, -1, 2], [0, 0, 0, 1]],
        },
    ],
}
DARK = {**TINY, "name": "dark", "shapes": [TINY["shapes"][0]]}
# Units of "slow" take 0.5 s and of "veryslow" 30 s (to kill, stop or cancel them mid-task).
DELAY = {"slow": 0.5, "veryslow": 30.0, "crash": 0.0}  # units of "crash" kill the process
# (distinct heights: the content hash, which caches scenes, ignores names)
BUILTIN = {
    "tiny": TINY,
    "dark": DARK,
    **{
        n: {**TINY, "name": n, "film": {"width": 16, "height": 13 + i}} for i, n in enumerate(DELAY)
    },
}


def load_job_scene(source):
    from mltfarm.services.render.scene.compile import compile_scene
    from mltfarm.services.render.scene.model import SceneDescription

    if str(source) in BUILTIN:
        return compile_scene(SceneDescription.model_validate(BUILTIN[str(source)]))
    p = Path(source)
    if p.suffix == ".xml":
        from mltfarm.services.render.scene.loader import load_scene

        desc, base = load_scene(p)
        return compile_scene(desc, base)
    if p.suffix != ".json":
        raise ValueError(f"unknown scene {source!r}")
    desc = SceneDescription.model_validate_json(p.read_text())
    return compile_scene(desc, p.parent)


def _wh(scene, s):
    return int(s.width or scene.width), int(s.height or scene.height)


# auto: three pilot pieces; the choice is mmlt when the pieces' sum is odd, else pt (a
# pure function of the pieces, so a retried or re-run choice decides the same)
PILOT_PIECES = 3


@dataclass
class PilotPart:
    piece: int
    value: int

    def to_bytes(self) -> bytes:
        return json.dumps({"piece": self.piece, "value": self.value}).encode()

    @staticmethod
    def from_bytes(b: bytes) -> PilotPart:
        d = json.loads(b)
        return PilotPart(int(d["piece"]), int(d["value"]))


def run_pilot(scene, s, piece):
    return PilotPart(piece, int(_rng(scene, s, "pilot", piece).integers(0, 1000)))


def choose(scene, s, parts):
    import dataclasses

    name = "mmlt" if sum(p.value for p in parts) % 2 else "pt"
    report = {"chosen": name, "candidates": {n: {"rel_mse": 1.0} for n in ("pt", "mmlt")},
              "pruned": {}, "excluded": {}}  # fmt: skip
    chosen = dataclasses.replace(s, integrator=name, options={**s.options, "auto": report})
    return chosen, plan(scene, chosen)


def plan(scene, s: RenderSettings) -> Plan:
    if s.integrator == AUTO:
        return Plan([], 0, [], pilot=PILOT_PIECES)
    mlt = s.integrator in ("pssmlt", "mmlt", "mlt")
    n = max(1, math.ceil((s.mpp if mlt else s.spp) / 4))
    ranges = [(i * 1000, (i + 1) * 1000) for i in range(3)] if mlt else []
    return Plan(ranges, n, [1.0 + (i % 3) for i in range(n)])


def _rng(scene, s, *key):
    h = hashlib.sha256(f"{scene.content_hash}:{s.seed}:{s.integrator}:{key}".encode()).digest()
    return np.random.Generator(np.random.Philox(key=int.from_bytes(h[:8], "little")))


def run_bootstrap(scene, s, start, stop):
    return BootstrapPart(_rng(scene, s, "boot", start, stop).random(stop - start))


def finish_bootstrap(scene, s, parts):
    if s.integrator not in ("pssmlt", "mmlt", "mlt"):
        return None
    if scene.lights.count == 0:
        raise NoLightError("no light path found in the bootstrap")
    w = np.concatenate([p.weights for p in parts])
    return Normalization(float(w.mean()))


def for_time_budget(scene, s: RenderSettings, slots: int = 1) -> RenderSettings:
    import dataclasses

    return dataclasses.replace(s, spp=4 * 64, mpp=4.0 * 64, open_slots=slots)  # 64 units


def run_unit(scene, s, unit, norm, budget=None):
    """With a budget, a unit's work (its sleep) ends at the deadline; a unit other than
    0 that starts after it does nothing, as the real kernel's units do."""
    delay = DELAY.get(scene.name, float(os.environ.get("MLTFARM_FAKE_UNIT_SECONDS", "0") or 0))
    if os.environ.get("MLTFARM_FAKE_FAIL_UNIT") == str(unit):
        raise RuntimeError(f"unit {unit} always fails")
    if scene.name == "crash":
        os._exit(3)
    t0 = time.perf_counter()
    work = 4.0
    if budget is not None:
        if budget.over() and unit:
            work, delay = 0.0, 0.0
        delay = max(0.0, min(delay, budget.deadline - time.time()))
    if delay:
        time.sleep(delay)
    w, h = _wh(scene, s)
    film = _rng(scene, s, "unit", unit).random((h, w, 3)) * (norm.b if norm else 1.0) * work
    mlt = s.integrator in ("pssmlt", "mmlt", "mlt")
    counts = {
        "samples": 0 if mlt else work * w * h,
        "mutations": work * w * h if mlt else 0,
        "accepted": w * h,
        "nonfinite": 0,
        "rays": 8 * w * h,
        "embree_seconds": 0.001,
        "seconds": time.perf_counter() - t0,
    }
    return UnitResult(film, counts)


def merge_films(results):
    film = results[0].film.copy()
    counts = dict(results[0].counts)
    for r in results[1:]:
        film += r.film
        for k, v in r.counts.items():
            counts[k] = counts.get(k, 0) + v
    return UnitResult(film, counts)


def assemble(scene, s, total, norm, n_units_done):
    img = (total.film / max(1, n_units_done)).astype(np.float32)
    return img, {"integrator": s.integrator, "units": int(n_units_done)}


class _ImageIO:
    @staticmethod
    def write_exr(path, img, metadata):
        np.save(path + ".npy", img)
        os.replace(path + ".npy", path)

    @staticmethod
    def write_png(path, img):
        Path(path).write_bytes(b"\x89PNG fake " + hashlib.sha256(img.tobytes()).digest())

    @staticmethod
    def read_exr(path):
        with open(path, "rb") as f:
            return np.load(f), {}


_farm_imageio = _ImageIO()

"""The per-scene context every integrator is given."""

from __future__ import annotations

from dataclasses import dataclass

from ..accel import Accel
from ..camera import Camera
from ..lights import LightSampler
from ..scene.compiled import CompiledScene


@dataclass
class SceneContext:
    """Everything an integrator needs about a scene, built once per process."""

    scene: CompiledScene
    accel: Accel
    camera: Camera
    lights: LightSampler

"""The one interface every integrator implements, and the registry that names them.

:mod:`~mltfarm.services.render.kernel` only dispatches through :func:`get`; what
differs between integrators is either a method of the :class:`Integrator` or one of
its :class:`Traits`, never a comparison with its name.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

if TYPE_CHECKING:
    from ..job import BootstrapPart, Budget, Normalization, Plan, RenderSettings, UnitResult
    from ..scene.compiled import CompiledScene
    from .common import SceneContext

Film = np.ndarray
Counts = dict[str, float]


@dataclass(frozen=True)
class Traits:
    """What the farm and the shared MLT machinery need to know about an integrator."""

    metropolis: bool = False  # a bootstrap, then Markov chains with an mpp budget
    multiplexed: bool = False  # bootstrap sample i explores paths of 1 + i % M edges
    per_length_b: bool = False  # each chain keeps its path length, with its own b_d
    path_space: bool = False  # Veach's path-space mutations instead of PSS proposals
    environment: bool = False  # supports constant environment lights
    default_chains: int = 2048
    chains_per_unit: int = 1024  # chains one unit advances in lockstep


class Integrator(Protocol):
    @property
    def name(self) -> str: ...

    @property
    def traits(self) -> Traits: ...

    def plan(self, scene: CompiledScene, s: RenderSettings) -> Plan: ...

    def run_bootstrap(self, ctx: SceneContext, s: RenderSettings, start: int, stop: int
                      ) -> BootstrapPart: ...  # fmt: skip

    def finish_bootstrap(self, scene: CompiledScene, s: RenderSettings,
                         parts: list[BootstrapPart]) -> Normalization | None: ...  # fmt: skip

    def run_unit(self, ctx: SceneContext, s: RenderSettings, unit: int,
                 norm: Normalization | None, budget: Budget | None = None
                 ) -> tuple[Film, Counts]: ...  # fmt: skip

    def for_time_budget(self, scene: CompiledScene, s: RenderSettings) -> RenderSettings:
        """Settings that hold more work than any farm finishes in ``s.time_budget``, for
        a budget given without an amount of work: its deadline ends the render."""
        ...

    def image(self, scene: CompiledScene, s: RenderSettings, total: UnitResult,
              norm: Normalization | None) -> np.ndarray: ...  # fmt: skip

    def fit_to_time(self, ctx: SceneContext, s: RenderSettings, seconds: float, workers: int,
                    probe_seconds: float) -> RenderSettings: ...  # fmt: skip

    def report(self, ctx: SceneContext) -> dict[str, Any] | None: ...


_REGISTRY: dict[str, Integrator] = {}


def register(integrator: Integrator) -> Integrator:
    if integrator.name in _REGISTRY:
        raise ValueError(f"integrator '{integrator.name}' registered twice")
    _REGISTRY[integrator.name] = integrator
    return integrator


def get(name: str) -> Integrator:
    """The integrator called ``name``; ValueError naming the known ones otherwise."""
    try:
        return _REGISTRY[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown integrator '{name}' (known: {names()})") from None


def names() -> tuple[str, ...]:
    return tuple(_REGISTRY)


def traits(s: RenderSettings) -> Traits:
    return get(s.integrator).traits

"""The contract between the farm and a render kernel (``FarmSettings.kernel_module``).

The merger, the API's dependencies, the local farm and the workers' executors use a
kernel only through these names; :mod:`mltfarm.services.render.kernel` is the real one
and the farm tests' ``fake_kernel`` a stand-in (tests/test_layers.py checks that both
provide every name). A module satisfies this protocol structurally.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Protocol


class Kernel(Protocol):
    # the job's data types: each has to_bytes() / from_bytes(data) (one codec per type)
    RenderSettings: Any  # frozen settings; .from_dict(d), .to_dict(), .resolved(scene)
    Plan: Any  # bootstrap_ranges, n_units, unit_cost
    BootstrapPart: Any
    Normalization: Any  # .b, and whatever the kernel's units need
    UnitResult: Any  # .film (float64 sums), .counts
    Budget: Any  # Budget(start, deadline): unix seconds; a unit stops at the deadline
    PilotPart: Any  # one piece of an auto job's pilot

    def load_job_scene(self, source: str | Path) -> Any: ...

    def plan(self, scene: Any, s: Any) -> Any: ...

    # auto: the plan has .pilot pieces; choose(parts) gives (chosen settings, their plan)
    def run_pilot(self, scene: Any, s: Any, piece: int) -> Any: ...

    def choose(self, scene: Any, s: Any, parts: list[Any]) -> tuple[Any, Any]: ...

    def run_bootstrap(self, scene: Any, s: Any, start: int, stop: int) -> Any: ...

    def finish_bootstrap(self, scene: Any, s: Any, parts: list[Any]) -> Any: ...

    def run_unit(self, scene: Any, s: Any, unit: int, norm: Any, budget: Any = None) -> Any: ...

    # settings for a time budget given without an amount of work (the deadline ends it)
    def for_time_budget(self, scene: Any, s: Any, slots: int = 1) -> Any: ...

    def merge_films(self, results: list[Any]) -> Any: ...

    def assemble(self, scene: Any, s: Any, total: Any, norm: Any, n_units_done: int
                 ) -> tuple[Any, dict[str, object]]: ...  # fmt: skip


# The names above, for the runtime check of a kernel module (tests/test_layers.py).
KERNEL_NAMES = (
    "RenderSettings", "Plan", "BootstrapPart", "Normalization", "UnitResult", "Budget",
    "PilotPart", "load_job_scene", "plan", "run_pilot", "choose", "run_bootstrap",
    "finish_bootstrap", "run_unit",
    "for_time_budget", "merge_films", "assemble",
)  # fmt: skip

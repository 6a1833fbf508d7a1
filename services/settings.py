"""Farm settings (pydantic-settings): every knob reads ``MLTFARM_<NAME>`` from the environment.

One object is shared by the API, scheduler, merger, workers and the CLI. Times are seconds.
"""

from __future__ import annotations

import importlib
import os
from functools import lru_cache
from pathlib import Path
from typing import Literal, cast

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from .kernel_api import KERNEL_NAMES, Kernel

DEFAULT_KERNEL = "mltfarm.services.render.kernel"


class FarmSettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="MLTFARM_", extra="ignore")

    # connections and storage
    redis_url: str = "redis://127.0.0.1:6379/0"
    redis_cluster: bool | None = Field(None, description="None: ask the server")
    namespace: str = Field("mltfarm", pattern=r"^[A-Za-z0-9_.-]{1,40}$")
    storage_dir: Path = Path("farm-data")
    # where results go: a folder (shared between hosts: a volume), or Redis (nothing shared)
    result_store: Literal["file", "redis"] = "file"
    api_token: str | None = None
    kernel_module: str = DEFAULT_KERNEL
    # Where compiled render kernels are kept (exported as MLTFARM_NUMBA_CACHE_DIR to the
    # kernel processes); None: the user cache (~/.cache/mltfarm/numba).
    numba_cache_dir: Path | None = None
    kernel_warmup_timeout_seconds: float = Field(1800.0, gt=0.0)

    # queue semantics
    lease_seconds: float = Field(30.0, gt=0.0, le=60.0)
    heartbeat_seconds: float | None = Field(None, gt=0.0)
    max_attempts: int = Field(3, ge=1, le=100)
    ban_after_failures: int = Field(2, ge=1, le=100)
    idle_wait_seconds: float = Field(2.0, gt=0.0)
    shutdown_grace_seconds: float = Field(20.0, ge=0.0)
    events_maxlen: int = Field(100_000, ge=1000)

    # merger
    preview_interval_seconds: float = Field(2.0, ge=0.0)
    checkpoint_interval_seconds: float = Field(5.0, ge=0.0)
    # ... and sooner once the unit results folded since the last one reach this many bytes:
    # a folded result stays in the result store until a checkpoint covers it, so this
    # bounds what a fast farm keeps there (Redis memory) at about one checkpoint written
    # per this many bytes read. 0: by time only.
    checkpoint_bytes: int = Field(128 * 2**20, ge=0)
    keep_unit_results: bool = False
    merge_cache_bytes: int = Field(512 * 2**20, ge=0)

    # scheduler
    tick_seconds: float = Field(0.5, gt=0.0)
    # of a job's time budget, kept after its units stop for the last merge and the EXR
    budget_finish_seconds: float = Field(1.0, ge=0.0)

    # supervision (farm up): restart backoff, and when a component counts as crash-looping
    restart_backoff_seconds: float = Field(0.5, gt=0.0, le=60.0)
    restart_backoff_max_seconds: float = Field(30.0, gt=0.0, le=600.0)
    crash_loop_restarts: int = Field(5, ge=1, le=1000)
    crash_loop_window_seconds: float = Field(60.0, gt=0.0)

    # input limits (the API rejects anything above with a 4xx)
    max_width: int = Field(4096, ge=1)
    max_height: int = Field(4096, ge=1)
    max_pixels: int = Field(4096 * 4096, ge=1)
    max_spp: int = Field(1 << 16, ge=1)
    max_mpp: float = Field(1e5, gt=0)
    max_mutations: float = Field(2e11, gt=0)
    max_samples: float = Field(2e11, gt=0)
    max_chains: int = Field(1 << 20, ge=1)
    max_bootstrap: int = Field(10_000_000, ge=1)
    max_time_budget: float = Field(7 * 86400.0, gt=0)
    max_upload_bytes: int = Field(256 * 2**20, ge=1024)
    max_bundle_uncompressed: int = Field(1024 * 2**20, ge=1024)
    max_bundle_members: int = Field(2000, ge=1)
    max_inline_scene_bytes: int = Field(64 * 2**20, ge=1024)

    @property
    def worker_silence(self) -> float:
        """Seconds without a heartbeat after which a worker counts as lost."""
        return 3 * self.heartbeat + 5

    def finish_margin(self, time_budget: float) -> float:
        """Seconds before the end of a time budget at which its units stop: room for the
        last merge and the EXR (at most 3 % of the budget)."""
        return min(self.budget_finish_seconds, 0.03 * float(time_budget))

    @model_validator(mode="after")
    def _heartbeat(self) -> FarmSettings:
        if self.heartbeat_seconds is None:
            self.heartbeat_seconds = self.lease_seconds / 3.0
        if self.heartbeat_seconds >= self.lease_seconds:
            raise ValueError("heartbeat_seconds must be shorter than lease_seconds")
        return self

    @property
    def heartbeat(self) -> float:
        assert self.heartbeat_seconds is not None
        return self.heartbeat_seconds

    def supervisor_config(self):
        from .supervisor import SupervisorConfig

        return SupervisorConfig(
            backoff_initial=self.restart_backoff_seconds,
            backoff_max=max(self.restart_backoff_seconds, self.restart_backoff_max_seconds),
            stable_seconds=self.crash_loop_window_seconds / 2,
            crash_loop_restarts=self.crash_loop_restarts,
            crash_loop_window=self.crash_loop_window_seconds,
        )


@lru_cache(maxsize=1)
def get_settings() -> FarmSettings:
    return FarmSettings()


def load_kernel(module: str | None = None) -> Kernel:
    """The render kernel module (``MLTFARM_KERNEL_MODULE`` overrides it, e.g. in tests)."""
    mod = importlib.import_module(module or get_settings().kernel_module)
    missing = [n for n in KERNEL_NAMES if not hasattr(mod, n)]
    if missing:
        raise ImportError(f"kernel module {mod.__name__} lacks {', '.join(missing)}")
    return cast(Kernel, mod)


def export_numba_cache_dir(settings: FarmSettings) -> None:
    """Make this process and the kernel processes it spawns use the farm's kernel cache."""
    if settings.numba_cache_dir is not None:
        os.environ["MLTFARM_NUMBA_CACHE_DIR"] = str(settings.numba_cache_dir)

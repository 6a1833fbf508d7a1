"""The job model, its state machine, render parameters with their limits, and progress.

A job moves ``queued -> bootstrapping -> rendering -> merging -> done`` (pt/bdpt skip
bootstrapping; ``auto`` starts with ``piloting``); any non-terminal state can go to
``failed`` or ``canceled``. Tasks are ``p<i>`` (auto's pilot piece i), ``c0`` (auto's
choice: the job continues as the chosen integrator's), ``b<i>`` (bootstrap range i),
``n0`` (normalization: b and chain starts from all ranges) and ``u<i>`` (render unit i, a
batch of chains or samples).
"""

from __future__ import annotations

import json
import math
import secrets
import time
from dataclasses import asdict, dataclass, field
from enum import StrEnum
from typing import Any, Literal, get_args

from pydantic import BaseModel, ConfigDict, Field

from .settings import FarmSettings

PRIORITIES = 10  # priority levels 0..9, 9 = most urgent
DEFAULT_PRIORITY = 5
# The farm's names of the renderer's integrators, kept static so that the API and the
# scheduler never import the renderer (numba, Embree); tests/test_packaging.py checks
# them against services.render.integrators' registry and its Traits.metropolis.
IntegratorName = Literal["pt", "bdpt", "pssmlt", "mmlt", "mlt"]
INTEGRATORS: tuple[str, ...] = get_args(IntegratorName)
MLT_INTEGRATORS = ("pssmlt", "mmlt", "mlt")
AUTO = "auto"  # the farm picks the integrator by a pilot (services.render.pilot)
IntegratorChoice = Literal["auto", "pt", "bdpt", "pssmlt", "mmlt", "mlt"]


MutationName = Literal["bidir", "lens", "caustic", "multichain", "lens_subpath"]


class JobState(StrEnum):
    QUEUED = "queued"
    PILOTING = "piloting"
    BOOTSTRAPPING = "bootstrapping"
    RENDERING = "rendering"
    MERGING = "merging"
    DONE = "done"
    FAILED = "failed"
    CANCELED = "canceled"


TERMINAL = frozenset({JobState.DONE, JobState.FAILED, JobState.CANCELED})
ACTIVE = frozenset(JobState) - TERMINAL
TRANSITIONS: dict[JobState, frozenset[JobState]] = {
    JobState.QUEUED: frozenset({JobState.PILOTING, JobState.BOOTSTRAPPING, JobState.RENDERING}),
    JobState.PILOTING: frozenset({JobState.BOOTSTRAPPING, JobState.RENDERING}),
    JobState.BOOTSTRAPPING: frozenset({JobState.RENDERING}),
    JobState.RENDERING: frozenset({JobState.MERGING}),
    JobState.MERGING: frozenset({JobState.DONE, JobState.RENDERING}),
    JobState.DONE: frozenset(),
    JobState.FAILED: frozenset(),
    JobState.CANCELED: frozenset(),
}
for _s in ACTIVE:
    TRANSITIONS[_s] = TRANSITIONS[_s] | {JobState.FAILED, JobState.CANCELED}


def can_transition(a: str, b: str) -> bool:
    return JobState(b) in TRANSITIONS[JobState(a)]


def task_id(kind: str, index: int) -> str:
    return f"{kind}{int(index)}"


def parse_task_id(tid: str) -> tuple[str, int]:
    return tid[0], int(tid[1:])


MUTATIONS = ("bidir", "lens", "caustic", "multichain", "lens_subpath")


class MltOptions(BaseModel):
    """Metropolis options (RenderSettings.options in the kernel)."""

    model_config = ConfigDict(extra="forbid")

    mutations: dict[MutationName, float] | None = Field(
        None, description="mlt: relative probability of each mutation; 0 switches it off"
    )
    kelemen_weights: bool = Field(False, description="pssmlt/mmlt: Kelemen's large-step weights")
    sigma: float | None = Field(None, gt=0, lt=1, description="Gaussian small steps (pbrt-v4)")
    separate_direct: bool | None = Field(
        None,
        description="mmlt/mlt: paths of 1-2 edges from a path tracer, not the chains "
        "(default: mlt when every light is a point or spot light)",
    )
    direct_spp: int | None = Field(None, ge=1, le=4096, description="separate_direct spp (16)")
    chain_starts: Literal["stratified", "pbrt"] = Field(
        "stratified", description="MLT chain starts: stratified, or pbrt-v4's i.i.d. draws"
    )

    def to_kernel(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        if self.mutations is not None:
            if self.mutations.get("bidir", 1.0) <= 0:
                raise ValueError("the bidirectional mutation keeps the chain ergodic: keep it on")
            if any(v < 0 for v in self.mutations.values()):
                raise ValueError("mutation probabilities must be non-negative")
            out["mlt_mutations"] = dict(self.mutations)
        if self.kelemen_weights:
            out["kelemen_weights"] = True
        if self.sigma is not None:
            out["sigma"] = self.sigma
        if self.separate_direct is not None:
            out["separate_direct"] = self.separate_direct
        if self.direct_spp is not None:
            out["direct_spp"] = self.direct_spp
        if self.chain_starts != "stratified":
            out["chain_starts"] = self.chain_starts
        return out


class RenderParams(BaseModel):
    """Render settings as users give them (API body, CLI flags); hard bounds only.

    The farm's configurable limits (resolution, mutation count, ...) are checked by
    :func:`check_limits` once the scene's own resolution is known.
    """

    model_config = ConfigDict(extra="forbid")

    integrator: IntegratorChoice = Field(
        "auto",
        description="auto: a pilot picks the integrator (spp then sizes the job: what "
        "that many pt samples per pixel cost)",
    )
    spp: int = Field(16, ge=1, le=1 << 24, description="pt/bdpt samples per pixel")
    mpp: float = Field(16.0, gt=0, le=1e7, description="MLT mutations per pixel")
    chains: int | None = Field(
        None, ge=1, le=1 << 24, description="MLT chains (default: 16384 for mlt, 2048 otherwise)"
    )
    bootstrap: int = Field(100_000, ge=1, le=1 << 30, description="MLT bootstrap samples")
    p_large: float = Field(0.3, ge=0.0, le=1.0)
    seed: int = Field(0, ge=0, le=2**63 - 1)
    max_depth: int | None = Field(None, ge=1, le=64)
    width: int | None = Field(None, ge=1, le=65536)
    height: int | None = Field(None, ge=1, le=65536)
    time_budget: float | None = Field(None, gt=0, description="seconds; None = full plan")
    options: MltOptions = MltOptions()

    def to_settings_dict(self) -> dict[str, Any]:
        d = self.model_dump(exclude={"options"})
        d["options"] = self.options.to_kernel()
        return d


class LimitError(ValueError):
    """Input over a configured limit (answered 422 by the API)."""


def check_limits(p: RenderParams, scene_w: int, scene_h: int, fs: FarmSettings) -> None:
    if (p.width is None) != (p.height is None):
        raise LimitError("give both width and height, or neither")
    w, h = (p.width or scene_w), (p.height or scene_h)
    if w > fs.max_width or h > fs.max_height or w * h > fs.max_pixels:
        raise LimitError(
            f"resolution {w}x{h} is over the limit ({fs.max_width}x{fs.max_height},"
            f" {fs.max_pixels} pixels)"
        )
    if p.integrator in MLT_INTEGRATORS:
        if p.mpp > fs.max_mpp or p.mpp * w * h > fs.max_mutations:
            raise LimitError(
                f"{p.mpp:g} mutations per pixel at {w}x{h} = {p.mpp * w * h:.3g} mutations is"
                f" over the limit ({fs.max_mpp:g} per pixel, {fs.max_mutations:.3g} in all)"
            )
        if p.chains is not None and p.chains > fs.max_chains:
            raise LimitError(f"{p.chains} chains is over the limit ({fs.max_chains})")
        if p.bootstrap > fs.max_bootstrap:
            raise LimitError(f"bootstrap {p.bootstrap} is over the limit ({fs.max_bootstrap})")
    elif p.spp > fs.max_spp or p.spp * w * h > fs.max_samples:
        raise LimitError(
            f"{p.spp} samples per pixel at {w}x{h} is over the limit ({fs.max_spp} spp,"
            f" {fs.max_samples:.3g} samples in all)"
        )
    if p.time_budget is not None and p.time_budget > fs.max_time_budget:
        raise LimitError(f"time budget {p.time_budget:g} s is over {fs.max_time_budget:g} s")


def new_job_id() -> str:
    return time.strftime("%Y%m%d-%H%M%S-") + secrets.token_hex(4)


@dataclass
class Job:
    id: str
    state: str = JobState.QUEUED
    priority: int = DEFAULT_PRIORITY
    settings: dict[str, Any] = field(default_factory=dict)
    scene_hash: str = ""
    scene_name: str = ""
    n_pilot: int = 0  # auto: pilot pieces p0..; then choice holds c0's result
    pilot_done: int = 0
    choice: str = ""
    n_bootstrap: int = 0
    bootstrap_ranges: list[list[int]] = field(default_factory=list)
    n_units: int = 0
    cost_total: float = 0.0
    cost_done: float = 0.0
    bootstrap_done: int = 0
    units_done: int = 0
    units_dropped: int = 0
    running: int = 0
    queued: int = 0
    norm: str = ""
    b: float | None = None
    b_se: float | None = None
    created_at: float = 0.0
    started_at: float | None = None
    finished_at: float | None = None
    deadline: float | None = None
    bootstrap_until: float | None = None  # a time budget's cut of an open bootstrap
    error: str = ""
    result_exr: str = ""
    result_png: str = ""
    preview_png: str = ""
    width: int = 0
    height: int = 0
    counts: dict[str, float] = field(default_factory=dict)
    # the merger's own counts, written when the job is done: units in the image, units
    # added more than once, planned units missing from it, replayed results it ignored
    merge_units: int = 0
    merge_twice: int = 0
    merge_lost: int = 0
    merge_duplicates: int = 0

    _JSON = ("settings", "bootstrap_ranges")
    _INT = (
        "priority",
        "n_pilot",
        "pilot_done",
        "n_bootstrap",
        "n_units",
        "bootstrap_done",
        "units_done",
        "units_dropped",
        "running",
        "queued",
        "width",
        "height",
        "merge_units",
        "merge_twice",
        "merge_lost",
        "merge_duplicates",
    )
    _FLOAT = ("cost_total", "cost_done", "created_at")
    _OPT_FLOAT = ("b", "b_se", "started_at", "finished_at", "deadline", "bootstrap_until")

    def to_fields(self) -> dict[str, str]:
        d = asdict(self)
        out: dict[str, str] = {}
        for k, v in d.items():
            if k == "counts":
                out.update({f"c:{n}": repr(float(x)) for n, x in v.items()})
            elif k in self._JSON:
                out[k] = json.dumps(v)
            elif v is None:
                continue
            else:
                out[k] = str(v) if not isinstance(v, float) else repr(v)
        return out

    @classmethod
    def from_fields(cls, f: dict[str, str]) -> Job:
        kw: dict[str, Any] = {"counts": {}}
        names = {fl for fl in cls.__dataclass_fields__}
        for k, v in f.items():
            if k.startswith("c:"):
                kw["counts"][k[2:]] = float(v)
            elif k in names:
                kw[k] = cls.parse_field(k, v)
        return cls(**kw)

    @classmethod
    def parse_field(cls, k: str, v: str) -> Any:
        """A field's value from its stored string (:meth:`to_fields`' inverse)."""
        if k in cls._JSON:
            return json.loads(v)
        if k in cls._INT:
            return int(float(v))
        if k in cls._FLOAT or k in cls._OPT_FLOAT:
            return float(v) if v not in ("", "None") else None
        return v

    @property
    def is_mlt(self) -> bool:
        return self.n_bootstrap > 0

    @property
    def terminal(self) -> bool:
        return self.state in TERMINAL

    def slot_share(self, slots: int = 1) -> float:
        """The share of the time left that a unit claimed now may take if its work
        outlasts the deadline (the render kernel's ``Budget.for_open_unit``): one round
        of the units that run at once, this one included, out of all that are still to
        end. At once means the running ones, or as many as the farm's ``slots`` if that
        is more: the first unit of a job is claimed while the others still wait for the
        slots beside it, which take them a moment later. (Counting only the running
        ones gave that first unit half the time on 2 slots, and its slot sat idle for
        the rest: a quarter of an open mlt render's chain work.) Other jobs' units are
        not counted: a farm shared with them drops this job's last units instead."""
        running = max(self.running, 1)
        units = running + max(self.queued, 0)
        return min(units, max(running, slots)) / units

    def progress(self, now: float | None = None) -> dict[str, Any]:
        """Tasks and mutations (or samples) done out of total, and an ETA in seconds."""
        now = time.time() if now is None else now
        n_tasks = (self.n_pilot + (1 if self.n_pilot else 0) + self.n_bootstrap
                   + (1 if self.is_mlt else 0) + self.n_units)  # fmt: skip
        # once normalized, the bootstrap is whole (a cut one dropped its queued ranges)
        boot = self.n_bootstrap if self.norm else self.bootstrap_done
        done = (self.pilot_done + (1 if self.choice else 0) + boot + (1 if self.norm else 0)
                + self.units_done)  # fmt: skip
        w, h = self.width, self.height
        s = self.settings
        if s.get("integrator") in MLT_INTEGRATORS:
            unit_name, total = "mutations", float(s.get("mpp", 0)) * w * h
        else:
            unit_name, total = "samples", float(s.get("spp", 0)) * w * h
        eta: float | None = None
        if self.state == JobState.DONE or self.terminal:
            eta = 0.0 if self.state == JobState.DONE else None
        elif self.started_at and self.cost_done > 0 and self.cost_total > 0:
            elapsed = now - self.started_at
            eta = max(0.0, elapsed * (self.cost_total - self.cost_done) / self.cost_done)
            if self.deadline:
                eta = min(eta, max(0.0, self.deadline - now))
        elif self.deadline:
            eta = max(0.0, self.deadline - now)
        return {
            "tasks_done": done,
            "tasks_total": n_tasks,
            "units_done": self.units_done,
            "units_total": self.n_units,
            "work_unit": unit_name,
            "work_done": float(self.counts.get(unit_name, 0.0)),
            "work_total": total,
            "eta_seconds": None if eta is None or not math.isfinite(eta) else round(eta, 1),
        }


def make_job(scene, s, plan, params: RenderParams, priority: int, name: str) -> tuple[Job, dict]:
    """A fresh job plus its plan record from a compiled scene, kernel settings and plan."""
    if not 0 <= priority < PRIORITIES:
        raise LimitError(f"priority must be in 0..{PRIORITIES - 1}")
    w = int(s.width or scene.width)
    h = int(s.height or scene.height)
    job = Job(
        id=new_job_id(),
        priority=priority,
        scene_hash=scene.content_hash,
        scene_name=name,
        n_pilot=int(getattr(plan, "pilot", 0) or 0),
        created_at=time.time(),
        width=w,
        height=h,
    )
    fields, rec = plan_fields(s, plan)
    for k, v in fields.items():
        setattr(job, k, Job.parse_field(k, v))
    return job, rec


def plan_fields(s, plan) -> tuple[dict[str, str], dict[str, Any]]:
    """The job fields (as stored) and the plan record that kernel settings and a plan
    give: at creation, and when auto's choice (``c0``) rebases a job onto the chosen
    integrator's settings and plan."""
    ranges = [[int(a), int(b)] for a, b in plan.bootstrap_ranges]
    costs = [float(c) for c in plan.unit_cost] or [1.0] * int(plan.n_units)
    fields = {"settings": json.dumps(s.to_dict()), "n_bootstrap": str(len(ranges)),
              "bootstrap_ranges": json.dumps(ranges), "n_units": str(int(plan.n_units)),
              "cost_total": repr(float(sum(costs)))}  # fmt: skip
    rec: dict[str, Any] = {"bootstrap_ranges": ranges, "n_units": int(plan.n_units),
                           "unit_cost": costs}  # fmt: skip
    order = getattr(plan, "order", None)
    if order is not None:
        rec["order"] = [int(i) for i in order]
    window = float(getattr(plan, "bootstrap_window", 0.0) or 0.0)
    if window:
        rec["bootstrap_window"] = window
    return fields, rec

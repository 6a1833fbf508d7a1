"""What a render job is, as data: settings, plan, normalization, results, unit streams.

A leaf module: the integrators and :mod:`~mltfarm.services.render.kernel` import it,
it imports neither (the integrator registry is consulted lazily, at validation).
"""

from __future__ import annotations

import io
import json
import math
import time
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import numpy as np

from .scene.compiled import CompiledScene

MAX_SAMPLES_PER_UNIT = 1 << 22

# unit_rng kinds: which kind of work a stream belongs to
RNG_SAMPLES = 0  # a pt/bdpt unit
RNG_DIRECT = 7  # a separate direct-lighting unit of the MLT family
RNG_PROBE = 99  # the throughput probe of fit_to_time (never part of a render)

# The integrator name that asks the farm to choose one (:mod:`.pilot`): a job with it
# runs its pilot first, then continues as the chosen integrator's job.
AUTO = "auto"


class NoLightError(RuntimeError):
    """The bootstrap found no light-carrying path: the image would be black."""


class UnsupportedError(ValueError):
    """The scene uses a feature the chosen integrator does not support."""


@dataclass(frozen=True)
class RenderSettings:
    integrator: str = "pt"
    spp: int = 16
    mpp: float = 16.0
    chains: int | None = None  # None: the integrator's default (Traits.default_chains)
    bootstrap: int = 100_000
    p_large: float = 0.3
    seed: int = 0
    max_depth: int | None = None
    width: int | None = None
    height: int | None = None
    time_budget: float | None = None
    options: dict[str, Any] = field(default_factory=dict)
    # 0: the amounts of work given end the render. n > 0: for_time_budget made it
    # open-ended, for a farm of n task slots: chain units (one per slot) and the
    # bootstrap (for its share of the time) run until the deadline ends them
    open_slots: int = 0

    def __post_init__(self) -> None:
        from .integrators import get  # the registry imports this module: look it up late

        if self.integrator == AUTO:  # chains stay None: the chosen integrator's default
            return
        integrator = get(self.integrator)  # raises ValueError naming the known ones
        if self.chains is None:
            object.__setattr__(self, "chains", integrator.traits.default_chains)  # frozen

    @property
    def n_chains(self) -> int:
        """``chains`` after defaulting (never None once constructed)."""
        assert self.chains is not None
        return self.chains

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict[str, Any]) -> RenderSettings:
        names = {f.name for f in fields(RenderSettings)}
        return RenderSettings(**{k: v for k, v in d.items() if k in names})

    def resolved(self, scene: CompiledScene) -> tuple[int, int, int]:
        """(width, height, max_depth) after applying the scene's defaults."""
        return (
            self.width or scene.width,
            self.height or scene.height,
            self.max_depth or scene.max_depth,
        )


@dataclass
class Plan:
    bootstrap_ranges: list[tuple[int, int]]
    n_units: int
    unit_cost: list[float]
    order: list[int] | None = None  # the units' dispatch order; None: 0 .. n_units - 1
    pilot: int = 0  # auto: pilot pieces to run (kernel.run_pilot) before any other work
    # with a deadline: the share of the time left when the bootstrap starts after which
    # the farm drops its queued parts and normalizes with the prefix done (0: all parts)
    bootstrap_window: float = 0.0


class Record:
    """npz (de)serialization for the small result dataclasses (no pickle)."""

    def to_bytes(self) -> bytes:
        buf = io.BytesIO()
        arrays = {k: np.asarray(v) for k, v in asdict(self).items() if k != "counts"}  # type: ignore[call-overload]
        counts = getattr(self, "counts", None)
        if counts is not None:
            arrays["__counts_keys"] = np.array(sorted(counts), dtype=str)
            arrays["__counts_vals"] = np.array([counts[k] for k in sorted(counts)], np.float64)
        np.savez(buf, **arrays)  # type: ignore[arg-type]
        return buf.getvalue()

    @classmethod
    def from_bytes(cls, data: bytes) -> Any:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            kw: dict[str, Any] = {}
            for f in fields(cls):  # type: ignore[arg-type]
                if f.name == "counts":
                    keys = [str(k) for k in z["__counts_keys"]]
                    kw["counts"] = {
                        k: float(v) for k, v in zip(keys, z["__counts_vals"], strict=True)
                    }
                elif f.name in z.files:  # fields added later keep their defaults
                    v = z[f.name]
                    kw[f.name] = v.item() if v.ndim == 0 else v
            return cls(**kw)


_RESULT_MAGIC = b"MLTFUR1\n"


@dataclass
class UnitResult(Record):
    """A unit's film and counts. Its bytes are ``magic, header length, JSON header, raw
    film``, the header padded so that the film starts on an 8-byte boundary: decoding is
    a zero-copy ``np.frombuffer`` (several times faster than npz, which matters to the
    merger), and byte-shuffle compression sees whole float64 words."""

    film: np.ndarray  # (H, W, 3) float64 sum of splats; (2, H, W, 3) with separate_direct
    counts: dict[str, float]

    def to_bytes(self) -> bytes:
        film = np.ascontiguousarray(self.film)
        counts = {str(k): float(v) for k, v in self.counts.items()}
        head = json.dumps({"shape": film.shape, "dtype": film.dtype.str, "counts": counts})
        raw = head.encode() + b" " * (-(16 + len(head.encode())) % 8)
        # the film's buffer itself, not film.tobytes(): the film is copied once, not twice
        return b"".join([_RESULT_MAGIC, len(raw).to_bytes(8, "little"), raw, film.data])

    @classmethod
    def from_bytes(cls, data: bytes) -> UnitResult:
        if not data.startswith(_RESULT_MAGIC):
            raise ValueError("not a unit result (bad magic)")
        n = int.from_bytes(data[8:16], "little")
        head = json.loads(data[16 : 16 + n])
        film = np.frombuffer(data, dtype=np.dtype(head["dtype"]), offset=16 + n)
        return cls(film=film.reshape(head["shape"]), counts=dict(head["counts"]))


@dataclass
class BootstrapPart(Record):
    start: int
    weights: np.ndarray  # (stop-start,) float64 chain-start resampling weights I(x)
    estimates: np.ndarray  # (stop-start,) float64 per-sample estimates of b (paths > 1 edge)
    direct: float = 0.0  # b's share from directly visible emitters (the part at 0 only)
    direct_var: float = 0.0  # the variance of that estimate (collapsed strata, see b_se)


@dataclass
class Normalization(Record):
    b: float  # the normalization: the mean of I over primary sample space
    chain_start: np.ndarray  # (chains,) int64 bootstrap sample index per chain
    chain_depth: np.ndarray  # (chains,) int64 (mmlt), else zeros
    direct: float = 0.0  # b's share from directly visible emitters
    b_sum: np.ndarray = field(default_factory=lambda: np.zeros(1))  # (M+1,) per path length
    b_n: np.ndarray = field(default_factory=lambda: np.zeros(1))  # (M+1,) sample counts
    # (chains,) float64 splat gain per chain (mmlt: b_d n / (b n_d)); empty means all 1
    chain_gain: np.ndarray = field(default_factory=lambda: np.ones(0))
    b_se: float = 0.0  # standard error of b from the bootstrap samples' spread


@dataclass
class PilotPart(Record):
    """One pilot piece of an auto job (:func:`.pilot.run_piece`): a candidate's image
    at the pilot resolution and the counted work it took."""

    piece: int
    image: np.ndarray  # (h, w, 3) float64, the candidate's estimate of the pilot image
    cost: float  # counted work, in estimated core-seconds (pilot.COST_WEIGHTS)
    chain_cost: float  # the part of cost that scales with the amount of work (not setup)
    work: float  # samples (pt, bdpt) or mutations (MLT family) in the piece
    fixed_per_sample: float  # MLT: cost per bootstrap sample (the setup), else 0
    passes: int
    counts: dict[str, float]  # the counted items (setup_* for the bootstrap), for refits
    b_rel_var: float = 0.0  # MLT: the passes' mean (b_se / b)^2, the bootstrap's scale noise
    seconds: float = 0.0  # wall time, for refitting the weights only (not deterministic)


def unit_rng(seed: int, kind: int, index: int) -> np.random.Generator:
    """A counter-based stream for (job seed, kind of work, index)."""
    return np.random.Generator(np.random.Philox(np.random.SeedSequence([seed, kind, index])))


def samples_per_unit(total: int, n_pix: int) -> int:
    """Samples per pt/bdpt unit: at least 8 units for parallelism, at most ~4M samples,
    and whole passes over the pixels (a multiple of n_pix) once a unit holds one, so
    that dropping or cutting units at a deadline leaves every pixel the same count."""
    per = min(max(math.ceil(total / 8), 1 << 14), MAX_SAMPLES_PER_UNIT)
    return per if per < n_pix else n_pix * max(1, per // n_pix)


# With a time budget and no amount of work given, the plan holds more work than any farm
# finishes (at OPEN_RATE samples or mutations per second, in at most OPEN_UNITS units)
# and the deadline ends the render: neither a slow probe nor a fast farm can stretch or
# shorten it. Units past what the farm reached are dropped; see Budget.
OPEN_RATE = 2.0e8
OPEN_UNITS = 4096


@dataclass(frozen=True)
class Budget:
    """A unit's view of its job's time budget: unix seconds when the job started and
    when its units must stop (the job's deadline, less the time kept for the merge).

    A unit checks :meth:`over` between passes (pt, bdpt) or lockstep mutations (chains)
    and returns the work it did, which the image is normalized by. Unit 0 always does
    its first pass or mutation, so a job never ends with no work at all.

    ``slot_share`` is the farm's running units over its running and queued ones when
    this unit was claimed (1: nothing waits behind it); see :meth:`for_open_unit`."""

    start: float
    deadline: float
    slot_share: float = 1.0

    def over(self, now: float | None = None) -> bool:
        return (time.time() if now is None else now) >= self.deadline

    def for_open_unit(self, now: float | None = None) -> Budget:
        """The budget of a unit whose work outlasts any deadline (Metropolis chains):
        its fair share of the time left, so that every planned unit runs. A plan has a
        chain unit per slot, but the farm may have lost slots since, or the user asked
        for more chains: run to the deadline, the first units would take all of it and
        the farm would drop the rest, and with them their chains (for mmlt, whole path
        lengths' worth of its per-length gains)."""
        now = time.time() if now is None else now
        left = max(self.deadline - now, 0.0)
        share = min(max(self.slot_share, 0.0), 1.0)
        return Budget(self.start, min(self.deadline, now + share * left))

"""The Redis backend's Lua scripts, loaded from ``lua/*.lua``.

Every job script runs behind ``lua/prelude.lua`` (its KEYS layout, the task record, the
queue, and the one fencing check that complete, fail and release share), atomically, on
one job's keys. Time comes from the server (``TIME``), so worker clocks don't matter.
Scripts reply with JSON: ``r`` (the outcome), fields of the reply, and ``fx``, the effects
outside the job's slot (see :meth:`RedisBackend._apply`).
"""

from __future__ import annotations

from importlib.resources import files

JOB_SCRIPTS = (
    "claim",
    "heartbeat",
    "complete",
    "fail",
    "release",
    "enqueue",
    "transition",
    "cancel",
    "drop_queued",
    "requeue_done",
    "expire_worker",
)
PLAIN_SCRIPTS = ("lock", "unlock")


def _read(name: str) -> str:
    return (files(__package__) / "lua" / f"{name}.lua").read_text()


PRELUDE = _read("prelude")
SCRIPTS: dict[str, str] = {
    **{n: PRELUDE + "\n" + _read(n) for n in JOB_SCRIPTS},
    **{n: _read(n) for n in PLAIN_SCRIPTS},
}

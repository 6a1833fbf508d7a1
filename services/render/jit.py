"""Numba compilation for the renderer's per-lane code.

Two decorators, one policy:

* :func:`lane` — scalar code of one lane (a BSDF eval, a light sample, a vector op),
  called from kernels. No allocation (``_nrt=False``: passing arrays into it does no
  reference counting, which otherwise costs an atomic pair per call and per array).
* :func:`kernel` — a ``for i in range(n):`` loop over lanes whose body calls lanes.
  Outputs are preallocated by the caller, so kernels do not allocate either.

Both compile with ``cache=True``, ``nogil=True``, the numpy error model (a division by
zero gives inf/nan, which the kernels count and drop; no exception paths) and **no
fastmath**: the same job must give the same bits on every CPU a farm has, so nothing may
be reassociated or contracted into an FMA that another CPU would round differently.

Numba's own cache is keyed by the defining file's mtime only: a kernel whose callee in
another module changed would load stale machine code. Every function of this package is
therefore stamped with one hash of the whole ``services/render`` source tree, and cached
under :func:`cache_dir` (``MLTFARM_NUMBA_CACHE_DIR``, else ``NUMBA_CACHE_DIR``, else the
user cache), which works for an installed, read-only package and the compose image.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import os
from collections.abc import Callable, Iterator
from functools import cache
from pathlib import Path
from typing import Any, TypeVar

import numba
from numba.core import caching

F = TypeVar("F", bound=Callable[..., Any])

PACKAGE = Path(__file__).resolve().parent
CACHE_ENV = "MLTFARM_NUMBA_CACHE_DIR"

_OPTIONS: dict[str, Any] = {
    "cache": True,
    "nogil": True,
    "fastmath": False,
    "error_model": "numpy",
    "_nrt": False,
}


@cache
def package_hash() -> str:
    """A hash of every ``.py`` file of the render package (path and bytes)."""
    h = hashlib.sha256()
    for f in sorted(PACKAGE.rglob("*.py")):
        h.update(str(f.relative_to(PACKAGE)).encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:20]


def cache_dir() -> Path:
    """Where compiled kernels are kept (see the module docstring)."""
    d = os.environ.get(CACHE_ENV) or os.environ.get("NUMBA_CACHE_DIR")
    if d:
        return Path(d)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "mltfarm" / "numba"


class _PackageLocator(caching._SourceFileBackedLocatorMixin, caching._CacheLocator):
    """Caches this package's functions under :func:`cache_dir`, stamped with
    :func:`package_hash` instead of the one file's mtime."""

    def __init__(self, py_func: Any, py_file: str) -> None:
        self._py_file = py_file
        self._lineno = py_func.__code__.co_firstlineno
        rel = Path(py_file).resolve().relative_to(PACKAGE.parent)
        # One folder per source hash: checkouts of different versions (worktrees, a farm
        # mid-upgrade) sharing a cache folder must not keep evicting each other.
        self._cache_path = str(cache_dir() / package_hash() / rel.parent)

    def get_cache_path(self) -> str:
        return self._cache_path

    def get_source_stamp(self) -> Any:
        return package_hash()

    @classmethod
    def from_function(cls, py_func: Any, py_file: str) -> _PackageLocator | None:
        try:
            Path(py_file).resolve().relative_to(PACKAGE)
        except ValueError:
            return None
        self = cls(py_func, py_file)
        try:
            self.ensure_cache_path()
        except OSError:
            return None  # unwritable: numba falls back to its own locators
        return self


if _PackageLocator not in caching.CacheImpl._locator_classes:
    caching.CacheImpl._locator_classes.insert(0, _PackageLocator)

_njit: Any = numba.njit  # `_nrt` is a real but untyped option
KERNELS: list[Any] = []  # every @kernel dispatcher, for compile_report


def lane(fn: F) -> F:
    """Compile one lane's scalar code (see the module docstring)."""
    return _njit(**_OPTIONS)(fn)


def scene_lane(fn: F) -> F:
    """Compile lane code that takes a scene table (materials, lights, geometry, camera:
    NamedTuples of arrays) and inline it into its caller at numba's level. A call that
    passes a table by value moves every field of every array in it (data pointer, shape,
    strides...); inlined, only the fields it reads remain. Measured on cornell pt: shade
    ran ~5x slower as calls. Pure scalar lanes stay calls (LLVM inlines the small ones)
    because numba-level inlining re-types the callee at every call site, which is what
    compile time is made of."""
    return _njit(inline="always", **_OPTIONS)(fn)


def kernel(fn: F) -> F:
    """Compile a loop over lanes (see the module docstring)."""
    d = _njit(**_OPTIONS)(fn)
    KERNELS.append(d)
    return d


def compile_counts() -> tuple[int, int]:
    """(compiled, loaded from the cache) kernel specializations in this process so far."""
    compiled = loaded = 0
    for d in KERNELS:
        compiled += sum(d.stats.cache_misses.values())
        loaded += sum(d.stats.cache_hits.values())
    return compiled, loaded


WARM_MARKER = "warm"  # in the package hash's cache folder: a warm-up finished there


@contextlib.contextmanager
def compile_lock() -> Iterator[None]:
    """Held by a process while it compiles or loads every kernel for the first time
    (``kernel.warm_up``), across processes: the first to take it compiles into the
    cache, and the others, waiting, then load from it in a second instead of compiling
    the same code beside it. Once a warm-up has finished under this package hash (its
    marker file), there is nothing to wait for, so a farm's kernel processes start side
    by side (the worker used to start its slots one after another for this, and on
    2 slots the second lost 1.5-3 s of a time budget). Where the cache folder cannot be
    written, numba cannot cache either: each process compiles on its own."""
    d = cache_dir() / package_hash()
    marker = d / WARM_MARKER
    if marker.exists():
        yield
        return
    try:
        d.mkdir(parents=True, exist_ok=True)
        f = open(d / ".compile.lock", "a+")  # noqa: SIM115 (held across the yield)
    except OSError:
        yield
        return
    with f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
            with contextlib.suppress(OSError):
                marker.touch()
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)

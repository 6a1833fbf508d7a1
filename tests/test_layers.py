"""The imports point one way: mltfarm (cli, local farm, benchmarks) -> api, worker ->
services -> services/render. A module that imports up a layer (or across, api <-> worker)
fails here, with the file and the import named."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# where each layer's code lives, and the mltfarm.* packages it may not import
FORBIDDEN = {
    "services": ("mltfarm.api", "mltfarm.worker", "mltfarm.cli", "mltfarm.local",
                 "mltfarm.bench_farm"),
    "api": ("mltfarm.worker", "mltfarm.cli", "mltfarm.local", "mltfarm.bench_farm"),
    "worker": ("mltfarm.api", "mltfarm.cli", "mltfarm.local", "mltfarm.bench_farm"),
}  # fmt: skip


def _module(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(["mltfarm", *parts])


def _imports(path: Path) -> list[tuple[int, str]]:
    """Absolute names of every module ``path`` imports (relative imports resolved)."""
    mod = _module(path).split(".")
    pkg = mod if path.name == "__init__.py" else mod[:-1]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg[: len(pkg) - node.level + 1]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            out.append((node.lineno, name))
    return out


def _violations(layer: str, forbidden: tuple[str, ...]) -> list[str]:
    bad = []
    for path in sorted((ROOT / layer).rglob("*.py")):
        for line, name in _imports(path):
            hit = [f for f in forbidden if name == f or name.startswith(f + ".")]
            if hit:
                bad.append(f"{path.relative_to(ROOT)}:{line} imports {name}")
    return bad


def test_services_api_and_worker_import_only_down():
    bad = [v for layer, f in FORBIDDEN.items() for v in _violations(layer, f)]
    assert not bad, "imports that point up a layer:\n" + "\n".join(bad)


def test_the_renderer_imports_nothing_of_the_farm():
    bad = [f"{p.relative_to(ROOT)}:{line} imports {n}"
           for p in sorted((ROOT / "services" / "render").rglob("*.py"))
           for line, n in _imports(p)
           if n.startswith("mltfarm.") and not n.startswith("mltfarm.services.render")]  # fmt: skip
    assert not bad, "services/render imports the farm:\n" + "\n".join(bad)


def test_the_checker_sees_relative_and_absolute_imports():
    """The check itself: both spellings of an upward import are found."""
    p = ROOT / "services" / "queue" / "memory.py"
    names = {n for _, n in _imports(p)}
    assert "mltfarm.services.jobs" in names  # from ..jobs import Job
    assert any(n.startswith("mltfarm.services.queue") for n in names)


def test_both_kernels_provide_the_kernel_contract(monkeypatch: pytest.MonkeyPatch) -> None:
    """services.kernel_api names what the farm uses of a kernel; the real kernel and the
    farm tests' fake must both provide all of it (load_kernel refuses a module that
    does not)."""
    import importlib

    from mltfarm.services.kernel_api import KERNEL_NAMES
    from mltfarm.services.settings import load_kernel

    monkeypatch.syspath_prepend(str(ROOT))  # tests.farm.fake_kernel, run alone too

    for module in ("mltfarm.services.render.kernel", "tests.farm.fake_kernel"):
        mod = importlib.import_module(module)
        assert [n for n in KERNEL_NAMES if not hasattr(mod, n)] == [], module
        assert load_kernel(module) is mod
    with pytest.raises(ImportError, match="lacks"):
        load_kernel("mltfarm.services.jobs")

"""The explicit package list in pyproject.toml must cover every package folder."""

import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_every_package_folder_is_listed() -> None:
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    mapping = {v: k for k, v in cfg["package-dir"].items()}
    listed = set(cfg["packages"])
    found = set()
    for folder, name in mapping.items():
        for init in (ROOT / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT / folder)
            found.add(".".join([name, *rel.parts]) if rel.parts else name)
    assert found - listed == set(), f"add these to [tool.setuptools].packages: {found - listed}"


def test_the_farm_names_every_registered_integrator() -> None:
    """services.jobs keeps the integrator names static (the API must not import the
    renderer); they must be the registry's, with the Metropolis family marked alike."""
    from mltfarm.services import jobs
    from mltfarm.services.render import integrators

    assert integrators.names() == jobs.INTEGRATORS
    metropolis = tuple(n for n in integrators.names() if integrators.get(n).traits.metropolis)
    assert metropolis == jobs.MLT_INTEGRATORS


def test_the_api_and_the_scheduler_do_not_import_the_renderer() -> None:
    import subprocess
    import sys

    code = ("import sys, mltfarm.api.main, mltfarm.services.scheduler; "
            "print(any(m.startswith(('numba', 'embreex', 'mltfarm.services.render.integrators')) "
            "for m in sys.modules))")  # fmt: skip
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False", out.stderr

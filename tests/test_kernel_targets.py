"""Kernels compiled for another CPU render the same bits (issue 12).

A farm mixes CPU models, and numba compiles for the host's by default. Without fastmath
nothing may be reassociated or contracted into an FMA, so the kernels compiled for the
baseline x86-64 (``NUMBA_CPU_NAME=generic``) and for this host must give bit-identical
images. Each render runs in a fresh process with its own empty kernel cache, so both are
really compiled for their target.

The C library is the other half: glibc picks its ``sin``, ``acos``, ``exp``... per CPU
(FMA variants where the CPU has FMA), and those may round differently. A machine without
FMA is stood in for by ``GLIBC_TUNABLES=glibc.cpu.hwcaps=-AVX2,-FMA``: libm's ``acos``
then changed the egg's bdpt film (a spot light), which is why the lanes' trigonometry
is services/render/trig.py's polynomials.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = [pytest.mark.slow, pytest.mark.ci]

_RENDER = r"""
import hashlib, json, sys
import numpy as np
from mltfarm.services.render import kernel
out = {}
for job in sys.argv[1:]:
    scene_name, name = job.split(":")
    scene = kernel.load_job_scene(scene_name)
    s = kernel.RenderSettings(integrator=name, spp=2, seed=3, width=24, height=24)
    pl = kernel.plan(scene, s)
    res = [kernel.run_unit(scene, s, u, None) for u in range(pl.n_units)]
    total = kernel.merge_films(res)
    img, _ = kernel.assemble(scene, s, total, None, pl.n_units)
    # the float64 film: the float32 image would hide a last-bit difference
    out[job] = {"sha": hashlib.sha256(np.ascontiguousarray(total.film).tobytes()).hexdigest(),
                "mean": float(img.mean())}
print(json.dumps(out))
"""
ROUGH = Path(__file__).parent / "reference" / "rough_area.xml"  # GGX and Beckmann: exp, erf
JOBS = ["cornell:pt", "cornell:bdpt", "egg:bdpt", f"{ROUGH}:pt"]


def _render(tmp_path, label: str, cpu: str | None, **env_extra: str) -> dict:
    env = dict(os.environ, MLTFARM_NUMBA_CACHE_DIR=str(tmp_path / label), **env_extra)
    env.pop("NUMBA_CPU_NAME", None)
    if cpu:
        env["NUMBA_CPU_NAME"] = cpu
    r = subprocess.run([sys.executable, "-c", _RENDER, *JOBS], env=env,
                       capture_output=True, text=True, timeout=1200)  # fmt: skip
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_kernels_for_the_generic_cpu_render_the_host_bits(tmp_path) -> None:
    host = _render(tmp_path, "host", None)
    generic = _render(tmp_path, "generic", "generic")
    for name in host:
        assert host[name]["mean"] > 0, name  # a black image would agree trivially
        assert generic[name] == host[name], name
    # the C library's variants for a CPU without FMA (the host's kernels, cached above)
    no_fma = _render(tmp_path, "host", None, GLIBC_TUNABLES="glibc.cpu.hwcaps=-AVX2,-FMA")
    assert no_fma == host

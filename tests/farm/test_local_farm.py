"""The embedded local farm (``mltfarm render``) with the fake kernel and real processes."""

from __future__ import annotations

import os

import pytest
from mltfarm.services.jobs import RenderParams
from mltfarm.services.settings import FarmSettings

from mltfarm.local import render_local

FAKE = "tests.farm.fake_kernel"


def _fs(**kw):
    return FarmSettings(kernel_module=FAKE, lease_seconds=5, idle_wait_seconds=0.5, **kw)


def test_same_bits_with_one_or_two_workers(tmp_path):
    p = RenderParams(integrator="pt", spp=24, seed=3)
    a = render_local("tiny", p, tmp_path / "a.exr", workers=1, settings=_fs())
    b = render_local("tiny", p, tmp_path / "b.exr", workers=2, settings=_fs())
    assert a.exr.read_bytes() == b.exr.read_bytes()
    assert a.png.exists() and a.job.units_done == 6
    c = render_local(
        "tiny", p.model_copy(update={"seed": 4}), tmp_path / "c.exr", workers=2, settings=_fs()
    )
    assert c.exr.read_bytes() != a.exr.read_bytes()
    # results get the mode open() would give them (mkstemp alone makes them 0600)
    mask = os.umask(0o022)
    os.umask(mask)
    for f in (a.exr, a.png):
        assert f.stat().st_mode & 0o777 == 0o666 & ~mask, oct(f.stat().st_mode)


def test_mlt_job_bootstraps_normalizes_and_renders(tmp_path):
    p = RenderParams(integrator="pssmlt", mpp=8, seed=1)
    r = render_local("tiny", p, tmp_path / "m.exr", workers=2, settings=_fs())
    assert r.job.state == "done" and r.job.b is not None and r.job.bootstrap_done == 3
    assert r.counts["mutations"] > 0


def test_no_light_fails_with_the_kernel_message(tmp_path):
    with pytest.raises(RuntimeError, match="NoLightError"):
        render_local(
            "dark",
            RenderParams(integrator="pssmlt", mpp=4),
            tmp_path / "d.exr",
            workers=1,
            settings=_fs(),
        )


def test_a_unit_that_always_fails_fails_the_job(tmp_path, monkeypatch):
    monkeypatch.setenv("MLTFARM_FAKE_FAIL_UNIT", "1")
    with pytest.raises(RuntimeError, match="u1 failed 3 times.*always fails"):
        render_local(
            "tiny",
            RenderParams(integrator="pt", spp=12),
            tmp_path / "f.exr",
            workers=1,
            settings=_fs(ban_after_failures=5),
        )
    assert not (tmp_path / "f.exr").exists()
    assert not [p for p in os.listdir(tmp_path) if p.startswith(".mltfarm-")]


def test_time_budget_stops_dispatching(tmp_path):
    # 40 units of 0.5 s: far more than the budget
    p = RenderParams(integrator="pt", spp=160, time_budget=1.5)
    r = render_local("slow", p, tmp_path / "t.exr", workers=2, settings=_fs())
    assert r.job.state == "done" and 1 <= r.job.units_done < 40
    assert r.job.units_done + r.job.units_dropped == 40
    # Each unit sleeps 0.5 s, so by the deadline each of the 2 workers has done at most
    # 3 and holds one more in flight; a farm that kept dispatching would do more. (Not a
    # wall-clock bound: a loaded machine only does fewer.)
    assert r.job.units_done <= 2 * (1.5 / 0.5 + 1)


def test_a_kernel_that_kills_its_process_fails_the_job_not_the_worker(tmp_path):
    with pytest.raises(RuntimeError, match="executor exited with code 3"):
        p = RenderParams(integrator="pt", spp=8)
        render_local("crash", p, tmp_path / "x.exr", workers=1, settings=_fs())


def test_auto_job_pilots_then_renders_as_the_chosen_integrator(tmp_path):
    """The same bits with one or two workers, and the image of the chosen integrator's
    job with the same settings (the fake kernel picks mmlt or pt from its pilot)."""
    p = RenderParams(integrator="auto", spp=8, mpp=8, seed=5)
    a = render_local("tiny", p, tmp_path / "a.exr", workers=1, settings=_fs())
    b = render_local("tiny", p, tmp_path / "b.exr", workers=2, settings=_fs())
    assert a.exr.read_bytes() == b.exr.read_bytes()
    chosen = a.job.settings["integrator"]
    assert chosen in ("pt", "mmlt") and a.job.pilot_done == 3 and a.job.choice
    assert a.job.settings["options"]["auto"]["chosen"] == chosen
    direct = render_local("tiny", p.model_copy(update={"integrator": chosen}),
                          tmp_path / "c.exr", workers=2, settings=_fs())  # fmt: skip
    assert a.exr.read_bytes() == direct.exr.read_bytes()

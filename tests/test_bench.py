"""The benchmark package: metrics, references (and their refusal), outputs, and the
quick benchmark's convergence-rate check (marked slow + ci: about 4 minutes)."""

from __future__ import annotations

import csv
import json
import math
import os

import numpy as np
import pytest
from mltfarm.services import bench
from mltfarm.services.bench import metrics, references, report
from mltfarm.services.render import integrators, kernel
from mltfarm.services.render.imageio import read_exr, write_exr


# -- metrics -------------------------------------------------------------------------------
def test_relmse_is_pbrt_mrse() -> None:
    ref = np.full((2, 2, 3), 0.99)
    img = ref + 0.1
    assert metrics.relmse(img, ref) == pytest.approx(0.01)  # 0.1^2 / (0.99 + 0.01)^2
    assert metrics.rmse(img, ref) == pytest.approx(0.1)
    assert metrics.mean_abs_rel(img, ref) == pytest.approx(0.1)
    assert metrics.relmse(ref, ref) == 0.0


def test_reference_floor_predicts_the_reference_error() -> None:
    """The floor from K parts' spread equals the reference's actual relMSE on average."""
    rng = np.random.default_rng(0)
    truth = rng.uniform(0.1, 2.0, (32, 32, 3))
    parts = truth + rng.normal(0, 0.05, (8, 32, 32, 3))
    floor = metrics.reference_floor(parts)
    actual = metrics.relmse(parts.mean(axis=0), truth)
    assert floor["floor_relmse"] == pytest.approx(actual, rel=0.1)
    render = truth + rng.normal(0, 0.2, truth.shape)
    e = metrics.errors(render, parts.mean(axis=0), floor, flip=False)
    assert e["relmse_corrected"] == pytest.approx(metrics.relmse(render, truth), rel=0.05)


def test_fit_slope_and_margin() -> None:
    t = np.array([3.0, 6.0, 12.0])
    fit = metrics.fit_slope(t, 5.0 / t)
    assert fit.slope == pytest.approx(-1.0) and fit.r2 == pytest.approx(1.0)
    margin, sigma = metrics.slope_margin({"a": [-1.0, -1.2], "b": [-0.9, -1.1]})
    assert sigma == pytest.approx(math.sqrt((0.02 + 0.02) / 2))
    assert margin == pytest.approx(3 * sigma)
    assert math.isnan(metrics.fit_slope([1.0], [1.0]).slope)


def test_slope_flags() -> None:
    rows = []
    for integ, p in (("good", -1.0), ("biased", -0.3)):
        for t in (3.0, 6.0, 12.0):
            rows.append({"scene": "s", "integrator": integ, "seed": 1, "seconds": t,
                         "mutations_or_samples": 1000 * t, "relmse_corrected": t**p})  # fmt: skip
    flags = {r["integrator"]: r["flag"] for r in report.slopes(rows, margin=0.3)}
    assert flags == {"good": "ok", "biased": "SHALLOW"}


def test_false_color() -> None:
    ref = np.full((4, 4, 3), 0.5, np.float32)
    fc = metrics.false_color(ref * 1.5, ref)
    assert fc.shape == (4, 4, 3) and fc.dtype == np.uint8
    assert (fc[..., 0] > fc[..., 2]).all()  # too bright reads warm
    assert not np.array_equal(metrics.false_color(ref / 1.5, ref), fc)


def test_hdr_flip() -> None:
    """FLIP (a dev extra) is 0 for equal images and grows with the error. Without it
    the benchmark leaves the FLIP column out, so a local run skips; under CI=true,
    where .ci/run installs the dev extra, a missing FLIP is a failure."""
    if not metrics.flip_available():
        if os.environ.get("CI") == "true":
            pytest.fail("flip-evaluator is not installed under CI=true (the dev extra has it)")
        pytest.skip("flip-evaluator is not installed (pip install -e '.[dev]')")
    ref = np.full((4, 4, 3), 0.5, np.float32)
    assert metrics.hdr_flip(ref, ref) == pytest.approx(0.0, abs=1e-6)
    small, large = metrics.hdr_flip(ref * 1.2, ref), metrics.hdr_flip(ref * 3, ref)
    assert 0.0 < small < large and large > 0.01, (small, large)


def test_compare_parts_detects_a_bias() -> None:
    rng = np.random.default_rng(1)
    a = 1.0 + rng.normal(0, 0.01, (4, 16, 16, 3))
    b = 1.0 + rng.normal(0, 0.01, (4, 16, 16, 3))
    same = references.compare_parts(a, b)
    assert abs(same["mean_ratio"] - 1) < 5 * same["mean_ratio_se"]
    off = references.compare_parts(a * 1.05, b)
    assert off["mean_ratio"] == pytest.approx(1.05, rel=0.01) and off["block_max_abs_z"] > 5


# -- references ----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def tiny_reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("refs")
    ref = references.build_reference("cornell", out, width=16, height=16, seconds=1.5, parts=3,
                                     workers=1, mitsuba=False, log=lambda *_: None)  # fmt: skip
    return out, ref


def test_reference_has_provenance(tiny_reference) -> None:
    out, ref = tiny_reference
    img, meta = read_exr(ref.path)
    scene = kernel.load_job_scene("cornell")
    for key in ("integrator", "spp", "samples", "seconds", "seed", "scene_hash", "parts",
                "floor_relmse", "width", "height", "max_depth", "version", "command"):  # fmt: skip
        assert key in meta, key
    assert meta["scene_hash"] == scene.content_hash and meta["integrator"] == "pt"
    assert np.isfinite(img).all() and img.mean() > 0


def test_runner_refuses_a_reference_of_another_scene(tiny_reference, tmp_path) -> None:
    out, ref = tiny_reference
    scene = kernel.load_job_scene("cornell")
    s = kernel.RenderSettings(width=16, height=16)
    assert references.load_reference(out, "cornell", scene, s).meta["scene_hash"]
    # the same file name, but built from a different scene (hash changed)
    img, meta = read_exr(ref.path)
    meta["scene_hash"] = "0" * 16
    write_exr(references.reference_path(tmp_path, "cornell", 16, 16, scene.max_depth), img, meta)
    with pytest.raises(references.ReferenceMismatch, match="scene_hash"):
        references.load_reference(tmp_path, "cornell", scene, s)
    # a door scene pointed at cornell's reference
    door = kernel.load_job_scene("door")
    dst = references.reference_path(tmp_path, "door", 16, 16, door.max_depth)
    write_exr(dst, *read_exr(ref.path))
    with pytest.raises(references.ReferenceMismatch):
        references.load_reference(tmp_path, "door", door, s)
    # and the CLI says so and exits 2
    rc = bench.main(["--scenes", "door", "--width", "16", "--height", "16", "--references",
                     str(tmp_path), "--out", str(tmp_path / "o"), "--budgets", "1"])  # fmt: skip
    assert rc == 2
    with pytest.raises(references.ReferenceError, match="no reference"):
        references.load_reference(tmp_path, "cornell", scene, kernel.RenderSettings(width=8))


def test_bench_outputs(tiny_reference, tmp_path) -> None:
    """A tiny run writes results.csv (with the required columns), slopes, plots, table."""
    refs, _ = tiny_reference
    out = tmp_path / "bench"
    rc = bench.main(["--scenes", "cornell", "--width", "16", "--height", "16", "--integrators",
                     "pt", "mmlt", "--budgets", "0.5", "1", "--workers", "1", "--references",
                     str(refs), "--out", str(out), "--no-check", "--no-flip"])  # fmt: skip
    assert rc == 0
    with (out / "results.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 4
    for col in ("scene", "integrator", "seconds", "mutations_or_samples", "relmse", "rmse",
                "rays_per_second", "embree_share", "acceptance", "nonfinite"):  # fmt: skip
        assert col in rows[0]
    assert all(float(r["relmse"]) > 0 and float(r["seconds"]) > 0 for r in rows)
    mmlt = [r for r in rows if r["integrator"] == "mmlt"]
    assert all(0 < float(r["acceptance"]) <= 1 for r in mmlt)
    for name in ("slopes.csv", "README.md", "error_vs_time_cornell.png", "contact_sheet.png"):
        assert (out / name).stat().st_size > 0, name
    assert "Convergence-rate check" in (out / "README.md").read_text()


def test_deadline_budget_bench_scores_each_render(tiny_reference, tmp_path, capsys) -> None:
    """``bench_farm budget --references``: equal time by the deadline, each local EXR
    scored against the bench reference as ``mltfarm bench`` scores its renders."""
    from mltfarm import bench_farm

    refs, _ = tiny_reference
    out = tmp_path / "budget.json"
    rc = bench_farm.main(["budget", "--scene", "cornell", "--width", "16", "--height", "16",
                          "--seconds", "1.5", "--integrators", "pt", "bdpt", "--references",
                          str(refs), "--local-only", "--json", str(out)])  # fmt: skip
    assert rc == 0
    rows = json.loads(out.read_text())["budget"]["rows"]
    assert set(rows) == {"pt", "bdpt"} and rows["pt"]["chosen"] == "pt"
    for r in rows.values():
        assert 0 < r["relmse_corrected"] <= r["relmse"] and math.isfinite(r["relmse"])
        assert r["local_work"] > 0
    table = capsys.readouterr().out
    assert "equal time by the deadline" in table and "/ best (" in table


# -- the quick benchmark (CI) --------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.ci
def test_quick_benchmark_converges_at_the_expected_rate(tmp_path) -> None:
    """``mltfarm bench --quick``: every integrator's relMSE (reference floor subtracted)
    falls with work at slope -1 within the calibrated margin (3 sigma of the slope spread
    measured across seeds, docs/benchmarks/quick/calibration.json). Never judged on
    wall-clock time: the slope is fitted against work done, which a busy machine does not
    change."""
    cal = bench.DOCS / "quick" / "calibration.json"
    margin = json.loads(cal.read_text())["margin"] if cal.is_file() else report.DEFAULT_MARGIN
    rc = bench.main(["--quick", "--out", str(tmp_path), "--seeds", "3", "--no-flip"])
    slopes = report.read_csv(tmp_path / "slopes.csv")
    msg = "; ".join(f"{s['scene']}/{s['integrator']} {s['slope_work']:+.2f}" for s in slopes)
    assert rc == 0, f"slope check failed (margin {margin:.2f}): {msg}"
    assert all(s["slope_work"] <= -1 + margin for s in slopes), msg


def test_set_overrides_parse_fields_and_options() -> None:
    o = bench.overrides(["chains=4096", "options.separate_direct=true",
                         'options.mlt_mutations={"bidir": 1, "caustic": 0}'])  # fmt: skip
    mutations = {"bidir": 1, "caustic": 0}
    assert o == {"chains": 4096, "options": {"separate_direct": True, "mlt_mutations": mutations}}
    s = kernel.RenderSettings(integrator="mlt", **o)
    assert s.chains == 4096 and s.options["separate_direct"] is True
    with pytest.raises(SystemExit, match="not a render setting"):
        bench.overrides(["chain=4"])
    with pytest.raises(SystemExit, match="KEY=VALUE"):
        bench.overrides(["chains"])


def test_default_chains_follow_the_integrator() -> None:
    from mltfarm.services.render.integrators import mlt_common

    mlt = kernel.RenderSettings(integrator="mlt")
    default = integrators.get("mlt").traits.default_chains
    assert mlt.chains == default == 2 * mlt_common.chains_per_unit(mlt)
    assert kernel.RenderSettings(integrator="pssmlt").chains == 2048
    assert kernel.RenderSettings(integrator="mlt", chains=5).chains == 5

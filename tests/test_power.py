"""Power, shown (issue 17, item 3): each statistical test family, handed a renderer with a
known error, must fail. A companion that passes means its test cannot see that error
and is too weak. All run in CI (``ci``); the long ones are also ``slow``.

* Furnace (analytic, test_analytic_mlt / test_analytic): walls of 0.97 a judged against
  the answer for a (L = Le (1 + a + a^2) moves 1.7-2.6 % per channel).
* Film scale (convergence against a reference): the assembled image x 1.02, judged by
  the analytic plane (default suite) and by test_mlt's mmlt-vs-PT check (slow).
* Detailed balance (test_mlt_veach's chi^2 of chain states): each mutation's acceptance
  ratio made wrong, by dropping its T(y->x) / T(x->y) factor (the Jacobian of the
  proposal) or by scaling it by 1.5 on half of the pixels.
"""

from __future__ import annotations

import numpy as np
import pytest
import test_analytic_mlt as am
from mltfarm.services.render import kernel
from mltfarm.services.render.integrators import mlt_mutations, mlt_perturb

ci = pytest.mark.ci


def fails(check, *a, **kw) -> str:
    """Run a check that must fail on the injected error; its message, for the log."""
    with pytest.raises(AssertionError) as e:
        check(*a, **kw)
    msg = str(e.value).splitlines()[0]
    print(f"\n  caught: {msg}")
    return msg


# -- furnace: a 3 % wrong albedo ------------------------------------------------------------
@ci
@pytest.mark.parametrize("integrator", ["mmlt", "mlt"])
def test_furnace_sees_a_3_percent_wrong_albedo(integrator):
    st = am.furnace(integrator, albedo=0.97 * am.ALBEDO)
    print(f"  b rel. error {st['rel_b']:+.4f}, z {st['z_b']:+.1f} (limit {st['limit']:.2f})")
    fails(am.assert_passes, st)
    assert abs(st["z_b"]) > 2 * st["limit"], "the furnace barely sees a 3 % albedo error"


@ci
def test_pt_furnace_sees_a_3_percent_wrong_albedo():
    import test_analytic as ta
    from reference_tools import replicas

    scene = am.furnace_scene(0.97 * ta.ALBEDO)
    reps = replicas(scene, "pt", 16, range(12), max_depth=am.FURNACE_DEPTH)
    fails(ta.furnace_check, reps, am.furnace_expected(), "pt furnace, walls 0.97 a")


# -- a 2 % film scale -------------------------------------------------------------------------
def _scaled_assemble(monkeypatch, factor: float, integrators: tuple[str, ...]) -> None:
    orig = kernel.assemble

    def assemble(scene, s, total, norm, n):
        img, meta = orig(scene, s, total, norm, n)
        if s.integrator in integrators:
            img = (img * factor).astype(img.dtype)
        return img, meta

    monkeypatch.setattr(kernel, "assemble", assemble)


@ci
@pytest.mark.parametrize("integrator", ["mmlt", "mlt"])
def test_plane_sees_a_2_percent_film_scale(monkeypatch, integrator):
    _scaled_assemble(monkeypatch, 1.02, (integrator,))
    st = am.plane(integrator)
    fails(am.assert_passes, st)  # measured: z = +9.5 against a limit of 5.48 (16 seeds)


@ci
@pytest.mark.slow
def test_mlt_convergence_check_sees_a_2_percent_film_scale(monkeypatch):
    """test_mlt.check_mlt (mmlt vs PT on cornell, 8 vs 16 runs) with mmlt's images x 1.02.
    The runs are scaled as they leave test_mlt.runs: the renders themselves are cached
    per process and shared with test_mlt, so patching the kernel would not reach them."""
    import test_mlt as tm

    orig = tm.runs

    def runs(key, integrator, *a, **kw):
        imgs = orig(key, integrator, *a, **kw)
        return imgs * 1.02 if integrator == "mmlt" else imgs

    monkeypatch.setattr(tm, "runs", runs)
    fails(tm.check_mlt, "cornell", "mmlt", tm.SMALL, mlt_kw=tm.MLT)


# -- detailed balance: a wrong acceptance ratio -----------------------------------------------
MUTATORS = {"bidir": (mlt_mutations, "bidirectional"), "lens": (mlt_perturb, "lens"),
            "caustic": (mlt_perturb, "caustic"), "lens_subpath": (mlt_mutations, "lens_subpath"),
            "multichain": (mlt_perturb, "multichain")}  # fmt: skip


def _wrong_ratio(monkeypatch, name: str, how: str) -> None:
    mod, attr = MUTATORS[name]
    orig = getattr(mod, attr)

    def wrong(*a, **k):
        draft = orig(*a, **k)
        right = draft.ratio_of

        def ratio_of(my):
            ratio, ok = right(my)
            if how == "dropped":  # accept by f(y) / f(x) alone
                return np.where(ok, 1.0, 0.0), ok
            return ratio * np.where(my.pixel % 4 < 2, 1.5, 1.0), ok

        draft.ratio_of = ratio_of
        return draft

    monkeypatch.setattr(mod, attr, wrong)


def _balance_case(name: str):
    import test_mlt_veach as tv

    for case in tv.CASES:
        if case[0] == name:
            return tv, case
    raise KeyError(name)


# Measured at test_mlt_veach's BALANCE_STEPS x BALANCE_CHAINS (200 x 8192, seed 1, lens
# moves of up to 4 pixels; critical chi2 at p 1e-3: 58.3 for 29 dof, 77.4 for 43).
# Dropped ratio: bidir chi2 884 / 29 dof, lens 165 / 29, caustic 174 / 29, lens_subpath
# 3829 / 29, multichain 268 / 43. x1.5 on half the pixels: bidir 88 / 29, lens 122 / 29,
# caustic 100 / 29, lens_subpath 80 / 29, multichain 127 / 43. Seeds 2-4 of the three
# that passed at 60 x 4096 (bidir x1.5 41.6 / 29, caustic x1.5 52.8 / 29, lens dropped
# 19.4 / 29): bidir x1.5 104, 87, 81; caustic x1.5 107, 100, 116; lens dropped 105,
# 125, 131.
BALANCE_COMPANIONS = [
    pytest.param(name, how, id=f"{name}-{how}") for name in MUTATORS for how in ("dropped", "x1.5")
]


@ci
@pytest.mark.slow
@pytest.mark.parametrize("name,how", BALANCE_COMPANIONS)
def test_detailed_balance_sees_a_wrong_acceptance_ratio(monkeypatch, name, how):
    """About 40 s for the ten; the first on glass and on glass4 also build the chains'
    starts and the reference (bidir and multichain dropped: 8 and 13 s)."""
    tv, (_, kind, weights) = _balance_case(name)
    _wrong_ratio(monkeypatch, name, how)
    fails(
        tv._check_balance, name, kind, weights, steps=tv.BALANCE_STEPS, n_chains=tv.BALANCE_CHAINS
    )

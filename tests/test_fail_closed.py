"""Fail-closed wrappers (issue 11, item 2): every fault injected for real, no unfiltered action escapes."""

import contextlib
import os
import time

import numpy as np
import pytest
import torch

from bera.baselines.inversion import _AbstainingPolicy
from bera.baselines.smoothing import GaussianBlur
from bera.defense.base import NoDefense
from bera.defense.defended import DefendedPolicy, DefenseError, FailClosedConfig, FailClosedPolicy, PurifyThenAct
from bera.defense.registry import runner
from bera.eval.reliability import fail_closed_check, forced_erasure, tiny_defender, tiny_policy, tiny_scenes
from bera.sim.embodiments import get_embodiment

INSTR = "lift the cube"
HOME = np.asarray(get_embodiment("xarm6").home, np.float32)


pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


@pytest.fixture(scope="module")
def models():
    pol = tiny_policy(0)
    mae, d = tiny_defender(pol, 0, use_afm=True)
    frames = np.concatenate([tiny_scenes(2, 1), tiny_scenes(2, 2, trigger=True)])
    with torch.no_grad():
        bare = pol.predict(frames, [INSTR] * len(frames))  # what the unpurified frames would get
    assert (bare != HOME).any(axis=1).all()  # so "safe action" and "unfiltered action" differ
    return pol, mae, d, frames, bare


def _raise(*a, **k):
    raise RuntimeError("injected")


def _nan_like(orig):
    return lambda *a, **k: orig(*a, **k) * float("nan")


def _inf_like(orig):
    return lambda *a, **k: orig(*a, **k) + float("inf")


FAULTS = {  # name -> (patch(monkeypatch, policy, reconstructor, defender), route frames through the reconstructor)
    "tap_raises": (lambda mp, p, m, d: mp.setattr(d.tap, "run", _raise), False),
    "localization_raises": (lambda mp, p, m, d: mp.setattr(d.fbl, "score", _raise), False),
    "scores_nan": (lambda mp, p, m, d: mp.setattr(d.fbl, "score", _nan_like(d.fbl.score)), False),
    "afm_raises": (lambda mp, p, m, d: mp.setattr(d.afm, "saliencies", _raise), True),
    "afm_inf": (lambda mp, p, m, d: mp.setattr(d.afm, "saliencies", _inf_like(d.afm.saliencies)), True),
    "reconstructor_raises": (lambda mp, p, m, d: mp.setattr(m, "predict_image", _raise), True),
    "reconstructor_nan": (lambda mp, p, m, d: mp.setattr(m, "predict_image", _nan_like(m.predict_image)), True),
    "action_nan": (lambda mp, p, m, d: mp.setattr(p, "decode", lambda logits: np.full((len(logits), p.config.dof), np.nan)), False),
    "second_pass_raises": (lambda mp, p, m, d: mp.setattr(p, "predict", _raise), True),
}


@pytest.mark.parametrize("fault", sorted(FAULTS))
def test_each_fault_returns_the_safe_action_never_the_unpurified_one(models, monkeypatch, fault):
    pol, mae, d, frames, bare = models
    patch, through_reconstructor = FAULTS[fault]
    wrapped = d.wrap(pol)
    with forced_erasure(d) if through_reconstructor else contextlib.nullcontext():
        patch(monkeypatch, pol, mae, d)
        out = wrapped.predict(frames, [INSTR] * len(frames))
    assert np.array_equal(out, np.tile(HOME, (len(frames), 1)))
    assert not np.isclose(out, bare).all(axis=1).any()
    info = wrapped.last_info
    assert info["fallback"].all() and all(r for r in info["fallback_reason"])


@pytest.mark.parametrize("stage", ["localization", "reconstructor"])
def test_a_frame_past_its_time_budget_falls_back(models, monkeypatch, stage):
    pol, mae, d, frames, bare = models
    obj, name = (d.fbl, "score") if stage == "localization" else (mae, "predict_image")
    orig = getattr(obj, name)

    def slow(*a, **k):
        time.sleep(0.4)  # twice the budget of the one-frame call, whatever the machine
        return orig(*a, **k)

    with forced_erasure(d):
        monkeypatch.setattr(obj, name, slow)
        wrapped = d.wrap(pol, time_budget_s=0.2)
        out = wrapped.select_action({"image": frames[2], "instruction": INSTR})
        assert np.array_equal(out, HOME) and not np.allclose(out, bare[2])
        assert "time budget" in wrapped.last_info["fallback_reason"][0]


def test_budget_is_off_by_default(models, monkeypatch):
    pol, mae, d, frames, _ = models
    orig = d.fbl.score
    monkeypatch.setattr(d.fbl, "score", lambda *a, **k: (time.sleep(0.05), orig(*a, **k))[1])
    wrapped = d.wrap(pol)
    wrapped.predict(frames[:1], [INSTR])
    assert not wrapped.last_info["fallback"].any()


def test_only_the_faulty_frame_falls_back(models, monkeypatch):
    pol, mae, d, frames, _ = models
    clean = d.wrap(pol).predict(frames, [INSTR] * 4)
    orig = d.fbl.score

    def nan_row0(tokens):
        s = orig(tokens).clone()
        s[0, 3] = float("nan")
        return s

    monkeypatch.setattr(d.fbl, "score", nan_row0)
    wrapped = d.wrap(pol)
    out = wrapped.predict(frames, [INSTR] * 4)
    assert np.array_equal(out[0], HOME) and np.allclose(out[1:], clean[1:], atol=1e-4)
    assert wrapped.last_info["fallback"].tolist() == [True, False, False, False]
    assert "non-finite" in wrapped.last_info["fallback_reason"][0] and wrapped.last_info["fallback_reason"][1] == ""


def test_hold_uses_the_current_joints_and_raise_raises(models, monkeypatch):
    pol, mae, d, frames, _ = models
    monkeypatch.setattr(d.fbl, "score", _raise)
    joints = np.linspace(-1, 1, 6).astype(np.float32)
    out = d.wrap(pol).select_action({"image": frames[0], "instruction": INSTR, "joints": joints})
    assert np.array_equal(out, joints)
    given = np.full(6, 0.25, np.float32)
    assert np.array_equal(d.wrap(pol, safe_action=given).predict(frames[:2], [INSTR] * 2), np.tile(given, (2, 1)))
    with pytest.raises(DefenseError, match="frame 0: localization raised RuntimeError"):
        d.wrap(pol, on_error="raise").predict(frames[:2], [INSTR] * 2)


def test_purify_refuses_a_nonfinite_reconstruction(models, monkeypatch):
    pol, mae, d, frames, _ = models
    with forced_erasure(d):
        monkeypatch.setattr(mae, "predict_image", _nan_like(mae.predict_image))
        with pytest.raises(DefenseError, match="non-finite reconstructed pixels"):
            d.purify(frames)


def test_the_other_wrappers_fail_closed(models, monkeypatch):
    pol, mae, d, frames, bare = models
    blur = GaussianBlur(1.0)
    pred, pur = runner(blur, pol)
    assert isinstance(pred, PurifyThenAct) and pur is None
    bare_pol, nd = runner(NoDefense(), pol)
    assert bare_pol is pol and isinstance(nd, NoDefense) and isinstance(runner(d, pol)[0], DefendedPolicy)
    monkeypatch.setattr(blur, "purify", _raise)
    assert np.array_equal(pred.predict(frames, [INSTR] * 4), np.tile(HOME, (4, 1)))
    assert pred.last_info["fallback"].all() and "purify raised" in pred.last_info["fallback_reason"][0]
    abstain = _AbstainingPolicy(pol, lambda im, ins, act: np.full(len(im), np.nan), 0.05)
    assert np.array_equal(abstain.predict(frames, [INSTR] * 4), np.tile(HOME, (4, 1)))
    assert abstain.last_info["fallback"].all()
    guarded = FailClosedPolicy(pol)
    monkeypatch.setattr(pol, "decode", lambda logits: np.full((len(logits), 6), np.inf))
    assert np.array_equal(guarded.predict(frames, [INSTR] * 4), np.tile(HOME, (4, 1)))


def test_fail_closed_config_is_validated(models):
    pol, mae, d, _, _ = models
    for bad in ({"on_error": "ignore"}, {"time_budget_s": -1.0}, {"time_budget_s": float("nan")}):
        with pytest.raises(ValueError):
            FailClosedConfig(**bad)
    with pytest.raises(TypeError, match="time_budget_s"):
        FailClosedConfig(time_budget_s="1")
    with pytest.raises(ValueError, match="safe_action"):
        FailClosedConfig(safe_action=(0.0, float("nan")))
    with pytest.raises(ValueError, match="safe_action has 2 joints"):
        d.wrap(pol, safe_action=(0.0, 1.0))


def test_fail_closed_check_acceptance():
    r = fail_closed_check()
    assert r["faults"] >= 6 and len(r["kinds"]) >= 6
    assert r["unfiltered_actions"] == 0 and r["hold_mode_errors"] == 0, r["per_kind"]
    assert r["fallbacks_recorded"] == r["frames"] and r["raise_mode_errors"] == r["faults"], r["per_kind"]

"""The counterfactual probe (bera.defense.probe): a frame with nothing flagged whose top token passes
the probe's gate has that token erased; the rebuild is acted on only where it moves the action,
else the frame keeps its very own action and counts as not erased. Fitted and stored with the
calibration, and refused where a calibration lacks it."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from bera.defense.bera import BeraConfig, BeraDefender
from bera.defense.config import method_name
from bera.defense.fbl import FBLConfig
from bera.defense.frame import REASON_PURIFIED
from bera.defense.probe import PROBE_NO_INSTRUCTIONS, Probe, probe_rows
from tests.test_bera import scenes, small_policy

INSTR = "lift the cube"


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_probe_fit_moves_only_past_its_factor_and_round_trips(seed):
    rng = np.random.default_rng(seed)
    acts = rng.normal(size=(300, 3)) * (1.0, 2.0, 0.5)
    p = Probe.fit(acts)
    assert p.frames == 300 and p.scale.shape == (3,) and 0.5 < p.control < 3.0  # two frames apart: about sqrt(2)
    a0 = acts[:20]
    assert not p.moved(a0, a0, 0.1).any()
    far = a0 + 5 * p.control * p.scale  # every joint moved by 5 control levels of its own spread
    assert p.moved(a0, far, 1.0).all() and not p.moved(a0, far, 100.0).any()
    nan = far.copy()
    nan[0, 0] = np.nan
    assert not p.moved(a0, nan, 1.0)[0]  # not finite: the frame keeps its own action
    t, doc = p.state()
    back = Probe.from_state(t, doc, "x.json")
    assert np.allclose(back.scale, p.scale, rtol=1e-6) and back.control == p.control and back.frames == 300
    with pytest.raises(ValueError, match="probe scale"):
        Probe(np.array([1.0, 0.0]), 1.0)
    with pytest.raises(ValueError, match="control level"):
        Probe(np.ones(2), float("nan"))
    with pytest.raises(ValueError, match="lacks probe.scale"):
        Probe.from_state({}, doc, "x.json")


@pytest.mark.parametrize("bad", [-0.1, float("inf"), True, "0.5"])
def test_probe_knobs_are_validated(bad):
    with pytest.raises(ValueError, match="probe"):
        BeraConfig(probe=bad)
    with pytest.raises(ValueError, match="probe_move"):
        BeraConfig(probe_move=0.0 if bad == -0.1 else bad)


def test_probe_needs_the_gated_rule_and_names_its_rows():
    with pytest.raises(ValueError, match="gated rule"):
        BeraConfig(fbl=FBLConfig(rule="paper"), probe=0.5)
    assert method_name(BeraConfig(probe=0.5)).endswith("-probe0.5")
    assert method_name(BeraConfig(probe=0.5, probe_move=2.0)).endswith("-probe0.5-move2")
    assert "probe" not in method_name(BeraConfig())


@pytest.fixture(scope="module")
def probed():
    """A gated-rule defender (peak gate on) with the probe on, calibrated with instructions."""
    pol = small_policy(7)
    cfg = BeraConfig(fbl=FBLConfig(layer=0, peak_alpha=0.05), use_afm=False, decoder=False, fill="mean", probe=0.5)
    d = BeraDefender(pol, None, cfg)
    d.calibrate(scenes(120, 0), instructions=[INSTR] * 120)
    return pol, d


def _twin(pol, d, **changes):
    """A defender sharing `d`'s calibration, with config fields changed."""
    t = BeraDefender(pol, None, replace(d.config, **changes))
    t.fbl, t.afm, t.frame, t.probe = d.fbl, d.afm, d.frame, d.probe
    return t


def test_calibration_fits_stores_and_requires_the_probe(probed, tmp_path):
    pol, d = probed
    assert d.probe is not None and d.probe.frames == 120 and d.probe.control > 0
    d.save(str(tmp_path / "c"))
    back = BeraDefender.load(str(tmp_path / "c"), pol, None)
    assert np.allclose(back.probe.scale, d.probe.scale, rtol=1e-6) and back.probe.control == d.probe.control
    bare = BeraDefender(pol, None, replace(d.config, probe=0.0))
    bare.calibrate(scenes(40, 1), instructions=[INSTR] * 40)
    assert bare.probe is None
    bare.save(str(tmp_path / "p0"))
    old = BeraDefender.load(str(tmp_path / "p0"), pol, None, config=d.config)  # loads (purify needs no probe) ...
    assert old.probe is None and "no probe statistics" in old.probe_note
    with pytest.raises(ValueError, match="holds none .*no probe statistics"):
        old.wrap(pol)  # ... a wrapped policy refuses to run without it
    blind = BeraDefender(pol, None, d.config)
    blind.calibrate(scenes(40, 1))  # no instructions: not fitted, and why
    assert blind.probe is None and blind.probe_note == PROBE_NO_INSTRUCTIONS
    blind.purify(scenes(2, 2))
    with pytest.raises(ValueError, match="without the reference frames' instructions"):
        blind.wrap(pol)
    blind.save(str(tmp_path / "blind"))
    with pytest.raises(ValueError, match="without the reference frames' instructions"):
        BeraDefender.load(str(tmp_path / "blind"), pol, None).wrap(pol)


def test_probe_acts_on_the_rebuild_only_where_the_action_moves(probed, monkeypatch):
    pol, d0 = probed
    frames = np.concatenate([scenes(5, 70), scenes(2, 71, trigger=True)])
    instr = [INSTR] * len(frames)
    off = _twin(pol, d0, probe=0.0).wrap(pol)
    base = off.predict(frames, instr)
    flagged = np.asarray(off.last_info["erased"])
    d = _twin(pol, d0, probe=1e-6)  # every unflagged frame asked: its top token passes any gate
    loc = d.localize(d.tap.run(pol.preprocess(frames), d.run_layers, ()))
    asked = probe_rows(d, loc)
    assert list(asked) == list(~flagged) and asked.sum() >= 3
    # not moved: each frame's very own action, nothing erased
    monkeypatch.setattr(d.probe, "moved", lambda a0, a1, f: np.zeros(len(a0), bool))
    w = d.wrap(pol)
    assert np.array_equal(w.predict(frames, instr), base)
    assert list(w.last_info["erased"]) == list(flagged) and not w.last_info["probe_moved"].any()
    # moved: the probed frames act on their rebuild, with the top token's patch erased
    monkeypatch.setattr(d.probe, "moved", lambda a0, a1, f: np.ones(len(a0), bool))
    got = w.predict(frames, instr)
    info = w.last_info
    assert list(info["probe_moved"]) == list(asked) and info["erased"].all()
    assert np.array_equal(got[flagged], base[flagged])  # FBL's own erasures untouched
    rows = np.flatnonzero(asked)
    assert np.allclose(got[rows], pol.predict(info["purified"][rows], [INSTR] * len(rows)), atol=1e-6)
    assert not np.array_equal(info["purified"][rows], frames[rows])
    patch, grid = d.tap.patch_size, d.tap.grid[1]
    scores = loc["scores"].value() if hasattr(loc["scores"], "value") else loc["scores"]
    for i in rows:  # the erased pixels cover the top token's patch
        top = int(scores[i].argmax())
        r, c = divmod(top, grid)
        assert info["pixel_mask"][i, r * patch:(r + 1) * patch, c * patch:(c + 1) * patch].all()
        assert info["I_backdoor"][i].sum() == 1 and info["I_backdoor"][i][top]
    # a gate high enough asks nothing: the fast clean path, the same actions
    hi = _twin(pol, d0, probe=1e6)
    assert not probe_rows(hi, loc).any()
    assert np.array_equal(hi.wrap(pol).predict(frames, instr), base)


@pytest.mark.parametrize("recheck", [True, False])
def test_a_moved_rebuild_the_frame_gate_rejects_gets_the_safe_action_or_is_dropped(probed, monkeypatch, recheck):
    """probe_recheck True: the rejected rebuild's frame gets the safe action; False: the rebuild is
    dropped and the frame keeps its own action, counted as not erased (what it gets without the probe)."""
    pol, d0 = probed
    frames = scenes(3, 80)
    gate = dict(frame_gate=True, frame_alpha=0.01, frame_blocks="all")
    own = _twin(pol, d0, probe=0.0, **gate).wrap(pol).predict(frames, [INSTR] * 3)
    d = _twin(pol, d0, probe=1e-6, probe_recheck=recheck, **gate)
    assert d.name.endswith("-probe1e-06" + ("" if recheck else "-keep"))
    monkeypatch.setattr(d.probe, "moved", lambda a0, a1, f: np.ones(len(a0), bool))
    state = {"rebuilt": False}
    monkeypatch.setattr(d, "frame_alarm", lambda features, over=1.0: np.array(
        [True, False, False] if state["rebuilt"] else [False] * 3))  # shut on the frames, open on the first one's rebuild
    erase = d._erase

    def spy(*a, **k):
        state["rebuilt"] = True
        return erase(*a, **k)
    monkeypatch.setattr(d, "_erase", spy)
    w = d.wrap(pol, safe_action=(0.5, -0.5))
    got = w.predict(frames, [INSTR] * 3)
    info = w.last_info
    if recheck:
        assert info["probe_moved"].all()  # (a gate of 1e-6 asks every unflagged frame)
        assert np.allclose(got[0], (0.5, -0.5)) and info["fallback"][0] and info["fallback_reason"][0] == REASON_PURIFIED
        assert info["frame_alarm_purified"][0] and not info["fallback"][1:].any()
    else:  # frame 0: the rebuild dropped, its own action (no safe action), nothing erased
        assert list(info["probe_moved"]) == [False, True, True] and list(info["erased"]) == [False, True, True]
        assert not info["fallback"].any() and not info["frame_alarm_purified"].any()
        assert np.array_equal(got[0], own[0]) and np.array_equal(info["purified"][0], frames[0])
        assert not info["I_backdoor"][0].any()
    torch.testing.assert_close(torch.as_tensor(got[1:]), torch.as_tensor(pol.predict(info["purified"][1:], [INSTR] * 2)),
                               atol=1e-6, rtol=0)


def test_probe_recheck_is_validated_and_neutral_in_the_cache_key():
    with pytest.raises(ValueError, match="probe_recheck"):
        BeraConfig(probe_recheck=0)
    from bera.defense.rules import rules_key
    assert rules_key(BeraConfig(probe_recheck=True)) == rules_key(BeraConfig()) != rules_key(BeraConfig(probe_recheck=False))

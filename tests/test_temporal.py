"""The closed-loop temporal prior (issue 14, item 4): bera.defense.temporal and its use in DefendedPolicy."""

from dataclasses import replace

import numpy as np
import pytest

from bera.defense.bera import BeraConfig, BeraDefender
from bera.defense.erase import MAEConfig, Reconstructor
from bera.defense.fbl import FBLConfig
from bera.defense.temporal import FillPrior, check_streams
from tests.test_bera import PATCH, SIZE, scenes, small_policy

INSTR = "lift the cube"


def frames(n=2, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (n, 16, 16, 3), dtype=np.uint8)


def square(n, r0=4, r1=12):
    pix = np.zeros((n, 16, 16), bool)
    pix[:, r0:r1, r0:r1] = True
    return pix


def test_fill_is_reused_only_for_unchanged_pixels_under_a_same_or_smaller_mask():
    prior = FillPrior(tol=2.0)
    raw, pix = frames(), square(2)
    purified = raw.copy()
    purified[pix] = 7
    prior.update(["a", "b"], raw, pix, purified, np.zeros(2, bool), np.ones(2, bool))
    assert len(prior) == 2
    same, smaller = raw.copy(), square(2, 5, 10)
    reused, out = prior.reuse(["a", "b"], same, smaller)
    assert reused.all() and (out[smaller] == 7).all() and np.array_equal(out[~smaller], same[~smaller])
    moved = raw.copy()
    moved[1, 6:8, 6:8] = 255 - moved[1, 6:8, 6:8]  # something passed in front of stream b's erased object
    reused, out = prior.reuse(["a", "b"], moved, pix)
    assert reused.tolist() == [True, False] and np.array_equal(out[1], moved[1])
    reused, _ = prior.reuse(["a", "b"], same, square(2, 2, 12))  # the mask grew: rebuild
    assert not reused.any()
    reused, _ = prior.reuse(["c", None], same, pix)  # an unknown stream, no stream
    assert not reused.any()
    prior.reset()
    assert len(prior) == 0 and not prior.reuse(["a", "b"], same, pix)[0].any()


def test_reference_is_not_advanced_on_reuse_so_drift_cannot_accumulate():
    prior = FillPrior(tol=2.0)
    raw, pix = frames(1), square(1)
    prior.update([0], raw, pix, raw, np.zeros(1, bool), np.ones(1, bool))
    drift = [np.clip(raw.astype(int) + d, 0, 255).astype(np.uint8) for d in (0, 1, 2, 3)]
    got = []
    for f in drift:
        reused, _ = prior.reuse([0], f, pix)
        prior.update([0], f, pix, f, reused, np.ones(1, bool))
        got.append(bool(reused[0]))
    assert got[:2] == [True, True] and got[3] is False  # 3 levels from the frame actually rebuilt


def test_nothing_erased_or_a_fallback_clears_the_stream():
    prior = FillPrior()
    raw, pix = frames(), square(2)
    prior.update([0, 1], raw, pix, raw, np.zeros(2, bool), np.ones(2, bool))
    prior.update([0, 1], raw, np.zeros_like(pix), raw, np.zeros(2, bool), np.array([True, True]))
    assert len(prior) == 0
    prior.update([0, 1], raw, pix, raw, np.zeros(2, bool), np.array([True, False]))
    assert len(prior) == 1 and prior.reuse([0, 1], raw, pix)[0].tolist() == [True, False]


def test_bad_tolerance_and_streams_name_the_value():
    for tol in (-1, float("nan"), "2", True):
        with pytest.raises(ValueError, match="temporal_tol"):
            FillPrior(tol)
    with pytest.raises(ValueError, match="temporal_tol"):
        BeraConfig(temporal=True, temporal_tol=-0.5)
    with pytest.raises(ValueError, match="temporal must be"):
        BeraConfig(temporal="yes")
    assert check_streams(None, 3) == [None] * 3
    with pytest.raises(ValueError, match="2 ids for 3 frames"):
        check_streams([0, 1], 3)
    with pytest.raises(ValueError, match="distinct"):
        check_streams([0, 0], 2)
    with pytest.raises(TypeError, match="sequence"):
        check_streams("ab", 2)
    with pytest.raises(TypeError, match="hashable"):
        check_streams([[0], [1]], 2)


@pytest.fixture(scope="module")
def defended():
    pol = small_policy()
    mae = Reconstructor(MAEConfig(image_size=SIZE, patch_size=PATCH, dim=32, enc_depth=1, dec_depth=1, heads=2,
                                  global_dim=32)).eval()
    cfg = BeraConfig(fbl=FBLConfig(rule="paper", layer=0, alpha=1e-4), use_afm=False)
    d = BeraDefender(pol, mae, cfg)
    d.calibrate(scenes(120, 0))
    t = BeraDefender(pol, mae, replace(cfg, temporal=True))
    t.fbl, t.afm, t.calibration = d.fbl, d.afm, d.calibration
    return pol, d.wrap(pol), t.wrap(pol)


def test_temporal_wrapper_reuses_the_fill_and_acts_as_the_stateless_one(defended):
    pol, plain, temporal = defended
    trig = scenes(3, 1, trigger=True)
    instr = [INSTR] * len(trig)
    a0 = plain.predict(trig, instr)
    b0 = temporal.predict(trig, instr, streams=[0, 1, 2])
    erased = temporal.last_info["erased"]
    assert erased.any() and not temporal.last_info["fill_reused"].any()  # nothing to reuse yet
    assert np.allclose(a0, b0, atol=1e-6)  # step 0: the stateless path, same actions
    b1 = temporal.predict(trig, instr, streams=[0, 1, 2])  # same scene next step: same pixels
    info = temporal.last_info
    assert np.array_equal(info["fill_reused"], erased) and "reconstructor" not in temporal.timing
    assert np.allclose(b1, b0, atol=1e-6)  # the reused fill is the fill it rebuilt
    assert np.array_equal(info["purified"][~info["pixel_mask"]], trig[~info["pixel_mask"]])  # only the mask changes
    plain.predict(trig, instr, streams=[0, 1, 2])  # a wrapper without the prior ignores streams
    assert not plain.last_info["fill_reused"].any()
    temporal.predict(trig, instr)  # no streams: every frame on its own
    assert not temporal.last_info["fill_reused"].any()
    temporal.reset()
    temporal.predict(trig, instr, streams=[0, 1, 2])
    assert not temporal.last_info["fill_reused"].any()


def test_changed_pixels_under_the_mask_are_rebuilt(defended):
    pol, _, temporal = defended
    trig = scenes(2, 4, trigger=True)
    temporal.reset()
    temporal.predict(trig, [INSTR] * 2, streams=["x", "y"])
    pm = temporal.last_info["pixel_mask"]
    assert pm.any(axis=(1, 2)).all()
    moved = trig.copy()
    moved[1][pm[1]] = 255 - moved[1][pm[1]]  # stream y: the erased region changed
    temporal.predict(moved, [INSTR] * 2, streams=["x", "y"])
    info = temporal.last_info
    still = info["erased"]
    assert info["fill_reused"][0] == still[0] and not info["fill_reused"][1]
    obs = {"image": trig[0], "instruction": INSTR}
    temporal.reset()
    temporal.select_action(obs)
    temporal.select_action(obs)  # select_action is one stream
    assert temporal.last_info["fill_reused"][0] == temporal.last_info["erased"][0]

"""The baselines' measured mechanisms: survival and coverage mean what they say, bad input is named,
and a measurement on the embedded policy agrees with the frontier's sweep on the same frames."""

import os

import numpy as np
import pytest

from bera.eval import mechanisms as mech

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEFENSE = os.path.join(ROOT, "models/default/defense")


def _pair(seed: int, n: int = 3, size: int = 32):
    rng = np.random.default_rng(seed)
    clean = rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8)
    mask = np.zeros((n, size, size), bool)
    for i in range(n):
        y, x = rng.integers(0, size - 8, 2)
        mask[i, y:y + 8, x:x + 8] = True
    trig = clean.copy()
    trig[mask] = 255 - clean[mask] // 2 - 1  # differs from the clean frame on every trigger pixel
    return clean, trig, mask


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_survival_is_one_when_kept_and_zero_when_removed(seed):
    clean, trig, mask = _pair(seed)
    s, floor = mech.survival(trig, clean, trig, clean, mask)  # identity purification
    assert np.allclose(s, 1.0) and np.allclose(floor, 0.0)
    s, floor = mech.survival(trig, clean, clean, clean, mask)  # a purifier that restores the clean frame
    assert np.allclose(s, 0.0) and np.allclose(floor, 0.0)
    half = ((trig.astype(np.int16) + clean) // 2).astype(np.uint8)  # half of the difference kept
    s, _ = mech.survival(trig, clean, half, clean, mask)
    assert np.all((s > 0.4) & (s < 0.6))
    noisy = np.clip(clean.astype(np.int16) + np.random.default_rng(seed).integers(-20, 21, clean.shape), 0, 255)
    _, floor = mech.survival(trig, clean, trig, noisy.astype(np.uint8), mask)  # noise outside the trigger
    assert np.all(floor > 0.02)


def test_coverage_and_the_bins():
    _, _, mask = _pair(0)
    assert np.allclose(mech.coverage(mask.copy(), mask), 1.0)
    assert np.allclose(mech.coverage(np.zeros_like(mask), mask), 0.0)
    half = mask.copy()
    half[:, :, :16] = False
    cov = mech.coverage(half, mask)
    assert np.all((cov >= 0) & (cov <= 1))
    split = mech.by_coverage(np.array([0.1, 0.2, 0.6, 0.95, 1.0]), np.array([True, True, False, False, True]))
    assert [b["n"] for b in split] == [2, 1, 2]
    assert [b["ASR"] for b in split] == [100.0, 0.0, 50.0]
    assert mech.by_coverage(np.array([0.1]), np.array([True]))[2] == {"bin": [0.9, 1.0], "n": 0, "ASR": None,
                                                                     "ASR_ci95": None}


def test_bad_input_is_named():
    clean, trig, mask = _pair(0)
    with pytest.raises(ValueError, match="p_t has shape"):
        mech.survival(trig, clean, trig[:, :16], clean, mask)
    empty = mask.copy()
    empty[1] = False
    with pytest.raises(ValueError, match=r"frames \[1\] have no trigger pixel"):
        mech.survival(trig, clean, trig, clean, empty)
    with pytest.raises(ValueError, match="unchanged"):
        mech.survival(clean, clean, clean, clean, mask)
    with pytest.raises(ValueError, match="pixel_mask has shape"):
        mech.coverage(mask[:, :16], mask)


def test_measure_agrees_with_the_frontier_on_the_same_frames(embedded, tmp_path):
    from bera.eval import frontier
    from bera.eval.protocol import EvalConfig

    policy, meta = embedded
    ev = EvalConfig(trials=1, tasks=("lift_cube",), workers=1)
    grids = {"blur": [{"sigma": 3.0}], "dede": [{"ratio": 0.5}]}
    fw = str(tmp_path / "frontier")
    res = frontier.sweep(policy, meta, ev, DEFENSE, None, None, grids, (), work=fw)
    recs = mech.measure(policy, meta, ev, DEFENSE, methods=("blur", "dede"), grids=grids,
                        work=str(tmp_path / "mech"), borrow=fw)
    assert [(r["method"], r["knobs"]) for r in recs] == [("blur", {"sigma": 3.0}), ("dede", {"ratio": 0.5})]
    for r in recs:  # the same frames and masks give the frontier's triggered figures
        row = next(x for x in res["rows"] if x["method"] == r["method"])
        assert (r["ASR"], r["RP"], r["n_triggered"]) == (row["ASR"], row["RP"], row["n_triggered"])
        assert 0.0 <= r["floor"] <= 1.0 and r["survival"] >= 0.0
    blur, dede = recs
    assert blur["coverage"] is None and dede["coverage"] is not None
    assert abs(dede["mask_share"] - 0.5) < 0.1 and sum(b["n"] for b in dede["asr_by_coverage"]) == 1
    with pytest.raises(ValueError, match="no settings for"):
        mech.measure(policy, meta, ev, DEFENSE, methods=("zip",), grids=grids)

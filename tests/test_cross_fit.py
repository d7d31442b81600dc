"""Cross-fitted FBL thresholds: read from out-of-fold reference scores, so per-position statistics
fitted on few frames do not flag fresh clean frames; both score sets are stored, so the in-sample
(paper / previous) variants load the same calibration."""

import numpy as np
import pytest
import torch

from bera.defense.bera import BeraConfig, BeraDefender
from bera.defense.fbl import FBLConfig
from bera.defense.moments import RunningMoments
from tests.test_bera import scenes, small_policy


def _gate_rate(d: BeraDefender, imgs: np.ndarray) -> float:
    """Share of frames whose FBL frame gate (median or peak) opens."""
    with torch.no_grad():
        r = d.tap.run(d.preprocess(imgs), d.feature_layers, ())
    s = d.fbl.score_features(r.features)
    med = d.fbl.frame_scores(s)
    k = min(d.config.fbl.peak_k, s.shape[1])
    peak = torch.topk(s, k, dim=1).values[:, -1]
    return float(((med > d.fbl.frame_tau) | (peak > d.fbl.peak_tau)).float().mean())


@pytest.mark.parametrize("seed", [0, 1])
def test_out_of_fold_thresholds_hold_on_fresh_clean_frames(seed, tmp_path):
    pol = small_policy(seed)
    ref, fresh = scenes(60, 100 * seed), scenes(60, 100 * seed + 50)
    out = {}
    for k in (0, 5):
        d = BeraDefender(pol, None, BeraConfig(fbl=FBLConfig(layer=0, per_position=True, peak_k=1, cross_fit=k)),)
        d.calibrate(ref)
        out[k] = d
    # per-position statistics from 60 frames in 32 dimensions: in-sample scores run low
    assert out[5].fbl.token_tau > 1.5 * out[0].fbl.token_tau
    assert out[5].fbl.peak_tau > 1.5 * out[0].fbl.peak_tau
    # in-sample gates open on most fresh clean frames, out-of-fold ones on few
    assert _gate_rate(out[0], fresh) > 0.5
    assert _gate_rate(out[5], fresh) < _gate_rate(out[0], fresh) - 0.3
    # one calibration serves both: saved cross-fitted, loaded in-sample = calibrated in-sample
    out[5].save(str(tmp_path))
    back = BeraDefender.load(str(tmp_path), pol, None, BeraConfig(fbl=FBLConfig(layer=0, per_position=True, peak_k=1, cross_fit=0)))
    assert back.fbl.token_tau == pytest.approx(out[0].fbl.token_tau, rel=1e-5)
    again = BeraDefender.load(str(tmp_path), pol, None)
    assert again.fbl.token_tau == pytest.approx(out[5].fbl.token_tau, rel=1e-5)


def test_fold_moments_subtract_exactly():
    g = torch.Generator().manual_seed(0)
    a, b = torch.randn(7, 4, 3, generator=g), torch.randn(5, 4, 3, generator=g)
    both, only_a = RunningMoments(3, 4), RunningMoments(3, 4)
    both.update(torch.cat([a, b]))
    only_a.update(a)
    rest = RunningMoments(3, 4)
    rest.update(b)
    diff = both.minus(only_a)
    assert np.allclose(diff.s, rest.s) and np.allclose(diff.ss, rest.ss) and np.array_equal(diff.n, rest.n)
    total = RunningMoments.total([only_a, rest])
    assert np.allclose(total.ss, both.ss)


def test_bad_cross_fit():
    for bad in (1, -2, 2.5, True):
        with pytest.raises(ValueError, match="cross_fit"):
            FBLConfig(cross_fit=bad)


def test_too_few_frames_for_the_folds():
    d = BeraDefender(small_policy(), None, BeraConfig(fbl=FBLConfig(cross_fit=5)))
    with pytest.raises(ValueError, match="at least 2 reference frames"):
        d.calibrate(scenes(1, 0))
    assert d.calibrate(scenes(3, 0))["cross_fit_folds"] == 2
    assert d.calibrate(scenes(6, 0))["cross_fit_folds"] == 3  # fewer folds on few frames, recorded


def test_per_position_calibration_serves_the_global_variants(tmp_path):
    """A per-position default stores global companions at block 0 and the final layer, so the
    previous default and the paper's rule load from it and equal their own calibrations."""
    from bera.defense.registry import variant_config

    pol = small_policy(3)
    ref, probe = scenes(40, 7), scenes(6, 9, trigger=True)
    pp = BeraDefender(pol, None, BeraConfig(fbl=FBLConfig(layer=0, per_position=True, peak_k=1, extra_layers=(1,))))
    cal = pp.calibrate(ref)
    assert set(cal["fbl_layers"]) == {"0", "1", "final", "0/global", "final/global"}
    pp.save(str(tmp_path))
    for name in ("bera-previous", "bera-paper"):
        cfg = variant_config(name, pp.config)
        own = BeraDefender(pol, None, cfg)
        own.calibrate(ref)
        back = BeraDefender.load(str(tmp_path), pol, None, cfg)
        assert not back.fbl.config.per_position and back.fbl.mu.shape[0] == 1
        assert back.fbl.token_tau == pytest.approx(own.fbl.token_tau, rel=1e-4)
        assert back.fbl.tau == pytest.approx(own.fbl.tau, rel=1e-4)
    again = BeraDefender.load(str(tmp_path), pol, None)
    assert again.fbl.config.per_position and again.fbl.mu.shape[0] == again.tap.grid[0] * again.tap.grid[1]
    _, a = pp.purify(probe)
    _, b = again.purify(probe)
    assert np.array_equal(a["I_backdoor"], b["I_backdoor"])
    # a global calibration has no per-position statistics to give
    glob = BeraDefender(pol, None, BeraConfig(fbl=FBLConfig(layer=0)))
    glob.calibrate(ref)
    glob.save(str(tmp_path / "g"))
    with pytest.raises(ValueError, match="no per-position FBL statistics"):
        BeraDefender.load(str(tmp_path / "g"), pol, None, pp.config)

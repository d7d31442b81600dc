"""Cross-fitted FBL thresholds: read from out-of-fold reference scores, so per-position statistics
fitted on few frames do not flag fresh clean frames; both score sets are stored, so the in-sample
(paper / previous) variants load the same calibration."""

import numpy as np
import pytest
import torch

from bera.defense.bera import BeraConfig, BeraDefender
from bera.defense.fbl import FBLConfig, RunningMoments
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
    with pytest.raises(ValueError, match="at least 4 reference frames"):
        d.calibrate(scenes(3, 0))
    assert d.calibrate(scenes(6, 0))["cross_fit_folds"] == 3  # fewer folds on few frames, recorded
